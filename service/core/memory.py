"""Give freed heap memory back to the operating system (glibc's ``malloc_trim``).

The sim's one-off work at start (textures, backgrounds) and the first pass of its loop allocate
and free a few hundred MB in blocks glibc keeps in its heap: RSS stays high although Python holds
little. The daemon calls `release_free_memory` after those phases. A no-op where the C library is
not glibc.

`drop_library_text` also hands back the resident pages of a library that idles after start-up
(numba's LLVM), dropping only pages whose bytes are the file's, so they are read in again as they
were; `drop_idle_library_pages` does so for every mapped file at the end of the daemon's set-up,
so that only the code its loop uses comes back (OpenCV, Zenoh, libpython: ≈ 25 of their ≈ 50 MB).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import mmap
import os
import struct
import sys
from dataclasses import dataclass
from typing import Callable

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


_MADV_DONTNEED = 4  # Linux: drop these pages from the process (file-backed pages are read in again on use)
_CHUNK = 1 << 20  # bytes compared at a time (memory against file)


@dataclass(frozen=True)
class Mapping:
    """One mapping of ``/proc/self/smaps``: its head line and the page counts that matter here."""

    start: int
    end: int
    perms: str  # "r-xp": read, write, execute, private/shared
    offset: int  # into the file, bytes
    dev: str  # "fe:00": major:minor, hexadecimal
    inode: int
    path: str
    private_dirty_kb: int | None = None  # None: the field is absent
    anonymous_kb: int | None = None
    rss_kb: int | None = None  # resident

    @property
    def droppable_kind(self) -> bool:
        """A private, read-only (never writable) mapping of a file: its pages are the file's until proven else."""
        p = self.perms
        return len(p) == 4 and p[0] == "r" and p[1] == "-" and p[3] == "p" and self.inode != 0 and self.path[:1] == "/"


def parse_smaps(text: str) -> list[Mapping]:
    """The mappings of an smaps text (``/proc/PID/smaps``), in order."""
    out: list[Mapping] = []
    fields: dict[str, int] = {}

    def close(head: list[str] | None) -> None:
        if head is not None:
            start, end = (int(x, 16) for x in head[0].split("-"))
            out.append(
                Mapping(
                    start,
                    end,
                    head[1],
                    int(head[2], 16),
                    head[3],
                    int(head[4]),
                    " ".join(head[5:]),
                    fields.get("Private_Dirty"),
                    fields.get("Anonymous"),
                    fields.get("Rss"),
                )
            )

    head = None
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0].endswith(":"):  # "Rss:      12 kB", "VmFlags: rd ex"
            if head is not None and len(parts) >= 2 and parts[1].isdigit():
                fields[parts[0][:-1]] = int(parts[1])
            continue
        if "-" in parts[0] and len(parts) >= 5:
            close(head)
            head, fields = parts, {}
    close(head)
    return out


def candidate_mappings(mappings: list[Mapping], name: str) -> list[Mapping]:
    """The mappings of files whose path contains ``name`` that may hold droppable pages.

    Private, never-writable file mappings that the kernel reports with no anonymous
    (copied-on-write) page. Dirty pages without anonymous ones are the page cache's, dirty because
    the file itself was just written (pip installing it, not yet on disk): they are the file's
    bytes as a read returns them, so they count too (excluding them kept numba's LLVM, ≈ 110 MB,
    resident in a daemon restarted within half a minute of an upgrade). What the kernel reports is
    not trusted further: an emulator (qemu-user reports ``Private_Dirty: 0`` and no anonymous page
    for every mapping) or a sandbox may say so of relocated read-only data (RELRO) too, so every
    page is compared with the file before it is dropped (`pages_to_drop`).
    """
    return [m for m in mappings if name in m.path and m.droppable_kind and not m.anonymous_kb]


def pages_to_drop(
    mappings: list[Mapping],
    *,
    read_memory: Callable[[int, int], bytes],
    read_file: Callable[[Mapping, int, int], bytes | None],
    page_size: int,
    resident: Callable[[int, int], list[bool]] | None = None,
) -> list[tuple[int, int]]:
    """(start, end) runs of pages whose bytes in memory are the file's bytes at their offset.

    Only such pages are dropped: reading them in again from the file restores exactly what was
    there. ``read_memory(address, n)`` reads this process's memory; ``read_file(mapping, offset, n)``
    reads the mapped file (fewer bytes at its end; None when the file cannot be checked, e.g. it
    is no longer the mapped one: the mapping is skipped). Pages past the end of the file are
    neither read (SIGBUS) nor dropped; the part of the last page past the end must be zeros.
    ``resident(address, n_pages)``, when given, says which pages are in memory and still the
    file's page-cache pages (``/proc/self/pagemap``): the others are not read (that would bring
    them in) and not dropped. It only saves work: the comparison alone decides what is dropped.
    """
    runs: list[tuple[int, int]] = []

    def add(start: int, end: int) -> None:
        if runs and runs[-1][1] == start:
            runs[-1] = (runs[-1][0], end)
        else:
            runs.append((start, end))

    for m in mappings:
        pos, differ = m.start, 0
        while pos < m.end:
            n = min(_CHUNK, m.end - pos)
            present = resident(pos, n // page_size) if resident is not None else [True] * (n // page_size)
            if not any(present):
                pos += n
                continue
            expected = read_file(m, m.offset + (pos - m.start), n)
            if expected is None:
                log.debug("%s: not the mapped file, or unreadable: its pages are kept", m.path)
                break
            past_end = len(expected) < n
            if past_end:  # the file ends in this chunk: whole pages up to its end only
                n = -(-len(expected) // page_size) * page_size
                expected = expected + bytes(n - len(expected))
            pages = n // page_size
            i = 0
            while i < pages:  # each run of present pages: compared at once, page by page when it differs
                if not present[i]:
                    i += 1
                    continue
                j = i
                while j < pages and present[j]:
                    j += 1
                lo, hi = i * page_size, j * page_size
                actual = read_memory(pos + lo, hi - lo)
                if actual == expected[lo:hi]:
                    add(pos + lo, pos + hi)
                else:  # some pages differ (relocated, patched): keep those, drop the rest
                    for page in range(lo, hi, page_size):
                        if actual[page - lo : page - lo + page_size] == expected[page : page + page_size]:
                            add(pos + page, pos + page + page_size)
                        else:
                            differ += 1
                i = j
            if past_end:
                break
            pos += n
        if differ:
            log.debug(
                "%s (%s at %#x): %d kB differ from the file (relocated or patched): kept",
                m.path,
                m.perms,
                m.offset,
                differ * page_size >> 10,
            )
    return runs


def _pagemap_reader() -> Callable[[int, int], list[bool]] | None:
    """Per page: present and a file page (not copied on write); None where pagemap cannot be read."""
    try:
        f = open("/proc/self/pagemap", "rb", buffering=0)
    except OSError:
        return None
    page_size = mmap.PAGESIZE

    def resident(address: int, pages: int) -> list[bool]:
        data = os.pread(f.fileno(), 8 * pages, 8 * (address // page_size))
        if len(data) < 8 * pages:
            return [True] * pages  # not answered: check every page (the comparison decides)
        words = struct.unpack(f"<{pages}Q", data) if sys.byteorder == "little" else struct.unpack(f">{pages}Q", data)
        return [(w >> 63) & 1 == 1 and (w >> 61) & 1 == 1 for w in words]

    resident.close = f.close  # type: ignore[attr-defined]
    return resident


def _file_reader() -> Callable[[Mapping, int, int], bytes | None]:
    """Read the mapped files, each only when it is still the mapped one (same device and inode)."""
    opened: dict[str, object] = {}

    def read(m: Mapping, offset: int, n: int) -> bytes | None:
        f = opened.get(m.path)
        if f is None:
            try:
                f = open(m.path, "rb")
                st = os.fstat(f.fileno())
                major, minor = (int(x, 16) for x in m.dev.split(":"))
                if (st.st_ino, os.major(st.st_dev), os.minor(st.st_dev)) != (m.inode, major, minor):
                    log.debug("%s is not the mapped file (device or inode differ): its pages are kept", m.path)
                    f.close()
                    f = False
            except (OSError, ValueError) as exc:
                log.debug("%s: cannot be read (%s): its pages are kept", m.path, exc)
                f = False
            opened[m.path] = f
        if f is False:
            return None
        return os.pread(f.fileno(), n, offset)

    read.close = lambda: [f.close() for f in opened.values() if f]  # type: ignore[attr-defined]
    return read


def drop_library_text(name: str, *, smaps: str | None = None) -> int:
    """Drop the resident pages of the shared libraries whose path contains ``name`` that the file restores.

    Code and constant data of a library are the file's bytes: ``madvise(MADV_DONTNEED)`` unmaps
    them and a later use reads them in again from the page cache (a minor fault). Safe by
    construction: only private read-only file mappings are considered (`candidate_mappings`), the
    file must be the mapped one (device and inode), and a page is dropped only when its bytes in
    memory equal the file's (`pages_to_drop`) — relocated read-only data (RELRO) and anything
    patched stay, whatever ``/proc/self/smaps`` says (emulators report every page clean). Used for
    numba's LLVM (``libllvmlite``), which runs while kernels load at start-up (~100 MB of pages)
    and idles afterwards. The library must stay loaded during the call.

    Parameters
    ----------
    name : str
        Part of the libraries' paths.
    smaps : str, optional
        The ``/proc/self/smaps`` text to go by (default: read now); tests pass an emulator's view.

    Returns
    -------
    int
        MB no longer resident (0 where unsupported: not Linux, no such library).
    """
    try:
        if smaps is None:
            with open("/proc/self/smaps") as f:
                smaps = f.read()
        mappings = candidate_mappings(parse_smaps(smaps), name)
        if not mappings:
            return 0
        before = _rss_file_kb()
        read_file, resident = _file_reader(), _pagemap_reader()
        try:
            runs = pages_to_drop(
                mappings,
                read_memory=ctypes.string_at,
                read_file=read_file,
                page_size=mmap.PAGESIZE,
                resident=resident,
            )
        finally:
            read_file.close()  # type: ignore[attr-defined]
            if resident is not None:
                resident.close()  # type: ignore[attr-defined]
        libc = ctypes.CDLL(None, use_errno=True)
        madvise = libc.madvise
        madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        madvise.restype = ctypes.c_int
        for start, end in runs:
            if madvise(start, end - start, _MADV_DONTNEED) != 0:
                log.debug("madvise(%#x, %d) failed: errno %d", start, end - start, ctypes.get_errno())
        return max(0, before - _rss_file_kb()) // 1024
    except (OSError, AttributeError, ValueError):
        return 0


def drop_idle_library_pages() -> int:
    """Drop the resident pages of every mapped file that the file restores (`drop_library_text` of all).

    At start a process touches far more of its libraries than its steady work does (OpenCV's,
    Zenoh's and numpy's initialisation, numba's compiler); called at the end of the daemon's
    set-up (≈ 0.1 s of CPU, which in the loop would make a paced source skip pairs), it leaves
    resident what the loop reads again (a minor fault per page from the page cache, once).
    Returns the MB no longer resident at the call.
    """
    freed = drop_library_text("/")  # every mapped file's path holds a "/"
    release_free_memory()  # the comparison's file reads went through the heap
    return freed


def _rss_file_kb() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    return 0
