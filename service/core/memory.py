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
    """Drop the resident, unmodified pages of the shared libraries whose path contains ``name``.

    Only read-only mappings whose pages are all clean (``Private_Dirty: 0 kB`` in
    ``/proc/self/smaps``): the code and constant data, which are the file's bytes, so
    ``madvise(MADV_DONTNEED)`` just unmaps them and a later use pages them back in from the page
    cache (a minor fault). Writable data and relocated read-only segments (RELRO: written once
    at load, so dirty) are left alone: dropping those would lose their contents. Used for numba's
    LLVM (``libllvmlite``), which runs while kernels load at start-up (~55 MB of pages) and idles
    afterwards.

    Returns
    -------
    int
        MB no longer resident (0 where unsupported: not Linux, no such library).
    """
    try:
        spans = _clean_read_only_mappings(name)
        if not spans:
            return 0
        libc = ctypes.CDLL(None, use_errno=True)
        madvise = libc.madvise
        madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        madvise.restype = ctypes.c_int
        before = _rss_file_kb()
        for start, end in spans:
            if madvise(start, end - start, _MADV_DONTNEED) != 0:
                log.debug("madvise(%#x, %d) failed: errno %d", start, end - start, ctypes.get_errno())
        return max(0, before - _rss_file_kb()) // 1024
    except (OSError, AttributeError, ValueError):
        return 0


def _clean_read_only_mappings(name: str) -> list[tuple[int, int]]:
    """(start, end) of the file mappings of ``name`` that are read-only and have no dirty page."""
    spans = []
    current = None
    with open("/proc/self/smaps") as smaps:
        for line in smaps:
            head = line.split()
            if head and "-" in head[0] and len(head) >= 5 and not head[0].endswith(":"):
                current = None
                if len(head) >= 6 and name in head[5] and "w" not in head[1]:
                    start, end = (int(x, 16) for x in head[0].split("-"))
                    current = [start, end, None]
                    spans.append(current)
            elif current is not None and head and head[0] == "Private_Dirty:":
                current[2] = int(head[1])
    return [(start, end) for start, end, dirty in spans if dirty == 0]


def _rss_file_kb() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    return 0
