"""A small in-process memo of expensive batch fits, keyed by a digest of their inputs.

The dashboard re-fits the same signal under settings that often leave the expensive part
unchanged (a new particle radius rescales <omega^2> of an exact-Rot fit and nothing else,
see :func:`granmri_core.processing.windows.fit_windows`). Results are pure functions of
their inputs, so a hit returns what the fit would compute; entries are never handed out
for modification (callers copy before changing).

Off unless switched on (:func:`enable`): a script calling ``process`` repeatedly (or a
benchmark timing it) gets the fit computed each time; the dashboard switches it on.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np

__all__ = ["digest", "lookup", "store", "clear", "enable", "enabled", "MAX_ENTRIES"]

#: Entries kept (least recently used dropped); each a few MB at most at 512 voxels.
MAX_ENTRIES = 8

_lock = threading.Lock()
_entries: OrderedDict[bytes, object] = OrderedDict()
_enabled = False


def enable(on: bool = True, *, forget: bool = True) -> bool:
    """Switch the memo on or off (off also forgets every entry unless not ``forget``);
    returns the old state."""
    global _enabled
    with _lock:
        old, _enabled = _enabled, bool(on)
        if not on and forget:
            _entries.clear()
    return old


def enabled() -> bool:
    return _enabled


def digest(*parts) -> bytes:
    """A 32-byte key of arrays (dtype, shape and bytes) and plain values (their repr)."""
    h = hashlib.blake2b(digest_size=32)
    for part in parts:
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.view(np.uint8).reshape(-1) if a.size else b"")
        else:
            h.update(repr(part).encode())
        h.update(b"\x00")
    return h.digest()


def lookup(key: bytes):
    """The stored value of ``key`` (marked recently used), or None (also when off)."""
    if not _enabled:
        return None
    with _lock:
        value = _entries.get(key)
        if value is not None:
            _entries.move_to_end(key)
        return value


def store(key: bytes, value) -> None:
    """Keep ``value`` under ``key`` (nothing when off)."""
    if not _enabled:
        return
    with _lock:
        _entries[key] = value
        _entries.move_to_end(key)
        while len(_entries) > MAX_ENTRIES:
            _entries.popitem(last=False)


def clear() -> None:
    """Forget every entry (benchmarks time the fits themselves)."""
    with _lock:
        _entries.clear()
