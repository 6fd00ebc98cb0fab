"""Give freed heap memory back to the operating system (glibc's ``malloc_trim``).

The sim's one-off work at start (textures, backgrounds) and the first pass of its loop allocate
and free a few hundred MB in blocks glibc keeps in its heap: RSS stays high although Python holds
little. The daemon calls `release_free_memory` after those phases. A no-op where the C library is
not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

_TRIM = None


def _malloc_trim():
    global _TRIM
    if _TRIM is None:
        _TRIM = False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _TRIM = libc.malloc_trim
            _TRIM.argtypes = [ctypes.c_size_t]
            _TRIM.restype = ctypes.c_int
        except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to do
            log.debug("malloc_trim not available")
    return _TRIM


def release_free_memory() -> bool:
    """Return the heap's free pages to the OS; True when the C library did (glibc)."""
    trim = _malloc_trim()
    return bool(trim and trim(0))
