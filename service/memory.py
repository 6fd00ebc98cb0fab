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


_MADV_DONTNEED = 4  # Linux: drop these pages from the process (file-backed text is read in again on use)


def drop_library_text(name: str) -> int:
    """Drop the resident code pages of the shared libraries whose path contains ``name``.

    Only their executable mappings (``r-xp``): code is never written, so its pages are the
    file's and ``madvise(MADV_DONTNEED)`` just unmaps them; code that runs again is paged back in
    from the page cache (a minor fault). Data and relocated read-only segments are left alone
    (dropping those would lose their contents). Used for numba's LLVM (``libllvmlite``), which
    runs while kernels load at start-up (~50 MB of code pages) and idles afterwards.

    Returns
    -------
    int
        MB of code no longer resident (0 where unsupported: not Linux, no such library).
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        madvise = libc.madvise
        madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        madvise.restype = ctypes.c_int
        with open("/proc/self/maps") as maps:
            spans = [line.split() for line in maps]
        before = _rss_file_kb()
        for fields in spans:
            if len(fields) >= 6 and fields[1] == "r-xp" and name in fields[5]:
                start, end = (int(x, 16) for x in fields[0].split("-"))
                if madvise(start, end - start, _MADV_DONTNEED) != 0:
                    log.debug("madvise(%s) failed: errno %d", fields[5], ctypes.get_errno())
        return max(0, before - _rss_file_kb()) // 1024
    except (OSError, AttributeError, ValueError):
        return 0


def _rss_file_kb() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    return 0
