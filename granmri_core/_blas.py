"""One BLAS thread inside the batched fits.

The fits' matrix products are skinny: (n_curves, n_p) by (n_p, k^2) with k <= 5. A
multi-threaded BLAS splits each of them across threads and spends longer waiting for them than
computing: measured on 2 cores, a (16384, 20) x (20, 9) product takes 7.5 ms with OpenBLAS's
two threads against 1.1 ms with one, and the joint rotation fit kernel runs at 1.09e4 instead of
9.1e3 voxels/s. :func:`serial_blas` limits the BLAS pools for the duration of a call
(threadpoolctl; ~30 us per call) and restores them after, so a caller's own large products keep
their threads.
"""

from __future__ import annotations

import functools

from threadpoolctl import ThreadpoolController

__all__ = ["serial_blas"]

_CONTROLLER: ThreadpoolController | None = None


def _controller() -> ThreadpoolController:
    global _CONTROLLER
    if _CONTROLLER is None:
        # inspecting the loaded libraries costs ~10 ms: once per process
        _CONTROLLER = ThreadpoolController()
    return _CONTROLLER


def serial_blas(func):
    """Decorator: run ``func`` with one BLAS thread (the pools' sizes restored after)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with _controller().limit(limits=1, user_api="blas"):
            return func(*args, **kwargs)

    return wrapper
