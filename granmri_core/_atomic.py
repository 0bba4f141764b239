"""Atomic file output: write to a temporary file beside the target, then rename.

A target is either replaced whole or left untouched: readers never see a partial file, and an
error or interrupt (``KeyboardInterrupt``, or SIGTERM through the CLI) removes the temporary
file. Only a hard kill (SIGKILL, power loss) can leave a ``.NAME.*.tmp`` file behind, never a
partial ``NAME``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_path", "atomic_paths"]


def _temp_for(target: Path) -> Path:
    """An empty temporary file in ``target``'s directory (so the rename is atomic)."""
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise InputError("output", str(target), "a file path in an existing directory")
    if target.is_dir():
        raise InputError("output", str(target), "a file path, not a directory")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    except PermissionError:
        raise InputError("output", str(target), "a file path in a writable directory") from None
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates the file 0600; give the output the permissions a plain open() would.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    return tmp


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back while several renames happen, so they all happen or none.

    Python runs signal handlers in the main thread only, so holding them there (a recording
    handler, then the real one re-raised) works whichever thread the OS delivered to.
    """
    if threading.current_thread() is not threading.main_thread():
        yield  # no handler would run here anyway; the main thread sees the signal later
        return
    pending: list[int] = []
    names = [n for n in ("SIGINT", "SIGTERM") if hasattr(signal, n)]
    old = {n: signal.signal(getattr(signal, n), lambda signum, frame: pending.append(signum))
           for n in names}
    try:
        yield
    finally:
        for n, handler in old.items():  # None: a handler not set from Python; use the default
            signal.signal(getattr(signal, n), signal.SIG_DFL if handler is None else handler)
        for signum in pending:
            signal.raise_signal(signum)  # now handled as usual (KeyboardInterrupt, ...)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path that replaces ``path`` only if the block succeeds.

    The temporary file lives in the target's directory so the final
    :func:`os.replace` is atomic on POSIX; on any exception (including
    ``KeyboardInterrupt``) it is removed and the target is left untouched.

    Raises
    ------
    InputError
        If the target's directory does not exist or is not writable, or the target is a
        directory.
    """
    with atomic_paths(path) as (tmp,):
        yield tmp


@contextlib.contextmanager
def atomic_paths(*paths: str | os.PathLike) -> Iterator[tuple[Path, ...]]:
    """Like :func:`atomic_path` for files that belong together (a CSV and its JSON sidecar).

    Yields one temporary path per target. Only when the block succeeds are they renamed onto
    their targets, with SIGINT and SIGTERM held back meanwhile, so that either every target
    is replaced or none is.
    """
    targets = [Path(p) for p in paths]
    temps: list[Path] = []
    done: list[Path] = []
    try:
        for target in targets:
            temps.append(_temp_for(target))
        yield tuple(temps)
        with _signals_deferred():
            try:
                for tmp, target in zip(temps, targets, strict=True):
                    os.replace(tmp, target)
                    done.append(target)
            except OSError:
                for target in done:  # all or none: undo the renames that happened
                    with contextlib.suppress(OSError):
                        target.unlink()
                raise
    except BaseException:
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        raise
