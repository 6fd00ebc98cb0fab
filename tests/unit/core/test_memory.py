"""service.core.memory: heap trim and dropping idle library code from the resident set (real process memory)."""

from __future__ import annotations

import mmap
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.core.memory import Mapping, candidate_mappings, drop_library_text, pages_to_drop, parse_smaps

ROOT = Path(__file__).resolve().parents[3]

# A fresh interpreter: loads the matcher's kernels (numba → LLVM runs), drops LLVM's code pages,
# then checks the kernels still give the same disparities and that LLVM still compiles new code.
_CHILD = r"""
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from service.stereo import matcher as stereo
from service.core.memory import drop_library_text, release_free_memory

def rss_file_kb(key='RssFile:'):
    return int(open('/proc/self/status').read().split(key)[1].split()[0])

rng = np.random.default_rng(1)
left = rng.integers(0, 256, (240, 320), dtype=np.uint8)
right = np.roll(left, -5, axis=1)
before = stereo.disparity(left, right, method="cbma")
rss0, vm0 = rss_file_kb(), rss_file_kb('VmRSS:')
freed_mb = drop_library_text("libllvmlite")
rss1, vm1 = rss_file_kb(), rss_file_kb('VmRSS:')
import gc
gc.collect()
after = stereo.disparity(left, right, method="cbma")
assert np.array_equal(np.nan_to_num(before, nan=-1), np.nan_to_num(after, nan=-1)), "kernels changed"
from numba import njit

@njit
def twice(x):
    return 2 * x

assert twice(21) == 42  # LLVM pages back in when it is needed again
assert release_free_memory() in (True, False)
assert drop_library_text("no-such-library-here") == 0
print(vm0, vm1, freed_mb, rss0, rss1)
"""


def _emulated() -> bool:
    """Under qemu-user: /proc/cpuinfo is the host's, of another architecture than this process's."""
    import platform

    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    machine = platform.machine()
    if machine in ("aarch64", "arm64") or machine.startswith("arm"):
        return "CPU implementer" not in cpuinfo
    if machine in ("x86_64", "i686", "i386"):
        return "vendor_id" not in cpuinfo
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise/malloc_trim: Linux only")
def test_dropping_llvm_code_pages_frees_rss_and_kernels_still_run():
    out = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT)], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    vm0, vm1, freed_mb, rss0, rss1 = (int(x) for x in out.stdout.split()[-5:])
    if _emulated():  # qemu-user: its madvise and /proc/self/status are the emulator's, not this process's;
        return  # what holds there: the kernels ran the same after the call and LLVM still compiled (above)
    assert freed_mb >= 20, f"only {freed_mb} MB of LLVM code was resident/dropped"  # ~106 MB measured (x86_64)
    assert rss1 < rss0 - 20 * 1024
    assert vm1 < vm0 - 20 * 1024, f"VmRSS {vm0 >> 10} MB -> {vm1 >> 10} MB"  # the daemon's RSS budget counts on it


# -- which pages may go: synthetic smaps (a real kernel's, and an emulator's) ------------------

PAGE = 4096
LIB = "/opt/venv/lib/python3.11/site-packages/llvmlite/binding/libllvmlite.so"


def _head(start, end, perms, offset, inode, path, dirty, anon=None, rss=None):
    anon = dirty if anon is None else anon
    rss = (end - start) >> 10 if rss is None else rss
    return (
        f"{start:08x}-{end:08x} {perms} {offset:08x} fe:00 {inode:<10d}                 {path}\n"
        f"Size:               {(end - start) >> 10} kB\nKernelPageSize:        4 kB\nRss:      {rss} kB\n"
        f"Pss:                   {rss} kB\nShared_Clean:          0 kB\nShared_Dirty:          0 kB\n"
        f"Private_Clean:         {rss - dirty} kB\nPrivate_Dirty:      {dirty} kB\nReferenced:      {rss} kB\n"
        f"Anonymous:      {anon} kB\nLazyFree:              0 kB\nAnonHugePages:         0 kB\n"
        f"THPeligible:    0\nProtectionKey:         0\nVmFlags: rd mr mw me\n"
    )


# A library as ld.so maps it: ELF header, text, rodata, RELRO (relocated at load: dirty), data;
# then the heap, an anonymous mapping, another library, a shared mapping of the same file.
def _smaps(*, emulated: bool) -> str:
    d = (lambda kb: 0) if emulated else (lambda kb: kb)  # qemu-user: Private_Dirty 0 everywhere
    return "".join(
        [
            _head(0x10000, 0x12000, "r--p", 0x0, 77, LIB, 0),
            _head(0x12000, 0x18000, "r-xp", 0x2000, 77, LIB, 0),
            _head(0x18000, 0x1C000, "r--p", 0x8000, 77, LIB, 0),
            _head(0x1C000, 0x1E000, "r--p", 0xC000, 77, LIB, d(8)),  # RELRO
            _head(0x1E000, 0x1F000, "rw-p", 0xE000, 77, LIB, d(4)),
            _head(0x20000, 0x40000, "rw-p", 0x0, 0, "[heap]", d(128)),
            _head(0x40000, 0x41000, "rw-p", 0x0, 0, "", d(4)),
            _head(0x50000, 0x52000, "r-xp", 0x0, 88, "/usr/lib/libother.so", 0),
            _head(0x60000, 0x61000, "r--s", 0x0, 77, LIB, 0),
        ]
    )


def test_parse_smaps_reads_each_mapping_and_its_counts():
    maps = parse_smaps(_smaps(emulated=False))
    assert [(m.start, m.end, m.perms, m.offset) for m in maps[:5]] == [
        (0x10000, 0x12000, "r--p", 0x0),
        (0x12000, 0x18000, "r-xp", 0x2000),
        (0x18000, 0x1C000, "r--p", 0x8000),
        (0x1C000, 0x1E000, "r--p", 0xC000),
        (0x1E000, 0x1F000, "rw-p", 0xE000),
    ]
    assert len(maps) == 9
    relro = maps[3]
    assert (relro.dev, relro.inode, relro.path) == ("fe:00", 77, LIB)
    assert (relro.private_dirty_kb, relro.anonymous_kb, relro.rss_kb) == (8, 8, 8)
    assert maps[5].path == "[heap]" and maps[6].path == "" and maps[6].inode == 0


def test_a_real_kernel_view_leaves_writable_dirty_and_shared_mappings_out():
    chosen = candidate_mappings(parse_smaps(_smaps(emulated=False)), "libllvmlite")
    assert [(m.perms, m.offset) for m in chosen] == [("r--p", 0x0), ("r-xp", 0x2000), ("r--p", 0x8000)]


class _Process:
    """Memory and file contents for `pages_to_drop`: what each address holds, what the file holds."""

    def __init__(self, maps, file_size):
        rng = np.random.default_rng(7)
        self.file = rng.integers(0, 256, file_size, dtype=np.uint8).tobytes()
        self.memory = {}
        for m in maps:
            if m.path == LIB and m.perms != "r--s":
                data = bytearray(self.file[m.offset : m.offset + (m.end - m.start)])
                data += bytes((m.end - m.start) - len(data))  # past the file's end: zeros (those pages fault)
                self.memory[m.start] = data
        self.reads = []

    def patch(self, address, data):
        for start, data_ in self.memory.items():
            if start <= address < start + len(data_):
                data_[address - start : address - start + len(data)] = data
                return
        raise AssertionError(f"{address:#x} is not mapped")

    def read_memory(self, address, n):
        self.reads.append((address, n))
        for start, data in self.memory.items():
            if start <= address and address + n <= start + len(data):
                return bytes(data[address - start : address - start + n])
        raise AssertionError(f"read of {n} bytes at {address:#x} outside a mapping")

    def read_file(self, mapping, offset, n):
        return self.file[offset : offset + n]


def _pages(runs):
    return {a for start, end in runs for a in range(start, end, PAGE)}


def test_an_emulator_view_drops_no_relocated_page():
    """qemu-user: every Private_Dirty 0, so RELRO looks clean; its bytes are not the file's: kept."""
    maps = parse_smaps(_smaps(emulated=True))
    chosen = candidate_mappings(maps, "libllvmlite")
    assert [(m.perms, m.offset) for m in chosen] == [
        ("r--p", 0x0),
        ("r-xp", 0x2000),
        ("r--p", 0x8000),
        ("r--p", 0xC000),
    ]
    proc = _Process(maps, file_size=0xF000)
    proc.patch(0x1C000 + 16, b"\x01\x02\x03\x04\x05\x06\x07\x08")  # ld.so relocated a pointer in each RELRO page
    proc.patch(0x1D000 + 600, b"\xff" * 8)
    proc.patch(0x15000 + 100, b"\xcc")  # a patched code page (text relocation, a debugger's breakpoint)
    runs = pages_to_drop(chosen, read_memory=proc.read_memory, read_file=proc.read_file, page_size=PAGE)
    dropped = _pages(runs)
    assert not dropped & set(range(0x1C000, 0x1E000, PAGE)), "a relocated (RELRO) page was chosen"
    assert 0x15000 not in dropped, "a patched code page was chosen"
    expected = set(range(0x10000, 0x1C000, PAGE)) - {0x15000}
    assert dropped == expected  # every other page of the header, text and rodata
    assert runs == [(0x10000, 0x15000), (0x16000, 0x1C000)]  # adjacent pages merged into runs


def test_pages_past_the_end_of_the_file_are_not_read_nor_dropped():
    maps = parse_smaps(_smaps(emulated=True))
    chosen = [m for m in candidate_mappings(maps, "libllvmlite") if m.offset == 0x8000]  # rodata: 0x8000-0xC000
    proc = _Process(maps, file_size=0x9000 + 100)  # the file ends 100 bytes into the rodata's 2nd page
    proc.memory = {0x18000: bytearray(proc.file[0x8000:] + bytes(0x1000 - 100))}  # 2 pages; no page past them
    runs = pages_to_drop(chosen, read_memory=proc.read_memory, read_file=proc.read_file, page_size=PAGE)
    assert runs == [(0x18000, 0x1A000)]  # the last page: the file's 100 bytes, then zeros as a fault gives
    assert all(a + n <= 0x1A000 for a, n in proc.reads)
    proc.patch(0x19000 + 200, b"\x01")  # not zero past the end: that page is not the file's
    runs = pages_to_drop(chosen, read_memory=proc.read_memory, read_file=proc.read_file, page_size=PAGE)
    assert runs == [(0x18000, 0x19000)]


def test_a_file_that_cannot_be_checked_keeps_its_pages():
    maps = parse_smaps(_smaps(emulated=True))
    proc = _Process(maps, file_size=0xF000)
    runs = pages_to_drop(
        candidate_mappings(maps, "libllvmlite"),
        read_memory=proc.read_memory,
        read_file=lambda m, offset, n: None,  # replaced since it was mapped, unreadable
        page_size=PAGE,
    )
    assert runs == [] and proc.reads == []


def test_pages_not_resident_are_neither_read_nor_dropped():
    maps = parse_smaps(_smaps(emulated=False))
    text = [m for m in candidate_mappings(maps, "libllvmlite") if m.perms == "r-xp"]  # 6 pages at 0x12000
    proc = _Process(maps, file_size=0xF000)
    runs = pages_to_drop(
        text,
        read_memory=proc.read_memory,
        read_file=proc.read_file,
        page_size=PAGE,
        resident=lambda address, pages: [i % 3 != 1 for i in range(pages)],
    )
    assert _pages(runs) == {0x12000, 0x14000, 0x15000, 0x17000}
    assert sorted(proc.reads) == [(0x12000, PAGE), (0x14000, 2 * PAGE), (0x17000, PAGE)]


def test_mapping_kind():
    assert Mapping(0, PAGE, "r-xp", 0, "fe:00", 5, LIB).droppable_kind
    assert not Mapping(0, PAGE, "rwxp", 0, "fe:00", 5, LIB).droppable_kind
    assert not Mapping(0, PAGE, "r--s", 0, "fe:00", 5, LIB).droppable_kind  # shared: not ours to drop
    assert not Mapping(0, PAGE, "r--p", 0, "00:00", 0, "[vdso]").droppable_kind


# -- the real process, shown an emulator's smaps ------------------------------------------------

# qemu-user's view of the same process: every Private_Dirty and Anonymous 0. The old rule dropped
# libllvmlite's RELRO then, and LLVM crashed (SIGSEGV) on its next use; the comparison keeps it.
_EMULATED_CHILD = r"""
import gc, re, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from service.stereo import matcher as stereo
from service.core.memory import candidate_mappings, drop_library_text, parse_smaps

rng = np.random.default_rng(1)
left = rng.integers(0, 256, (240, 320), dtype=np.uint8)
right = np.roll(left, -5, axis=1)
before = stereo.disparity(left, right, method="cbma")
real = open('/proc/self/smaps').read()
copied = [m for m in candidate_mappings(parse_smaps(real), "libllvmlite") if m.anonymous_kb]
assert not copied  # a real kernel's view: no mapping with copied-on-write pages is a candidate
# its relocated read-only data (RELRO): pages copied on write (a just-installed file's text may be
# dirty too, in the page cache, and is a candidate: its bytes are the file's)
relro = [m for m in parse_smaps(real) if "libllvmlite" in m.path and "w" not in m.perms and m.anonymous_kb]
any_dirty = sum(m.private_dirty_kb or 0 for m in parse_smaps(real))  # 0: smaps is an emulator's already
emulated = re.sub(r"^(Private_Dirty|Anonymous):\s+\d+", r"\1:      0", real, flags=re.M)
assert all(m.private_dirty_kb == 0 for m in parse_smaps(emulated))
assert {m.start for m in relro} <= {m.start for m in candidate_mappings(parse_smaps(emulated), "libllvmlite")}
freed_mb = drop_library_text("libllvmlite", smaps=emulated)
gc.collect()
after = stereo.disparity(left, right, method="cbma")
assert np.array_equal(np.nan_to_num(before, nan=-1), np.nan_to_num(after, nan=-1)), "kernels changed"
from numba import njit

@njit
def shifted(a, k):
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = a[(i + k) % a.size]
    return out

assert shifted(np.arange(5), 2).tolist() == [2, 3, 4, 0, 1]  # LLVM compiles again: its relocated data is intact
gc.collect()
print(freed_mb, len(relro), any_dirty)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise: Linux only")
def test_an_emulators_smaps_on_the_real_process_keeps_relro_and_llvm_keeps_working():
    out = subprocess.run(
        [sys.executable, "-c", _EMULATED_CHILD, str(ROOT)], capture_output=True, text=True, timeout=240
    )
    assert out.returncode == 0, f"exit {out.returncode}: {out.stderr[-2000:]}"
    freed_mb, n_relro, any_dirty = (int(x) for x in out.stdout.split()[-3:])
    assert n_relro >= 1 or any_dirty == 0  # a kernel: libllvmlite's RELRO copied on write; qemu-user: nothing dirty
    if _emulated():
        return  # qemu-user: it ran and LLVM kept working; what is resident is the emulator's to say
    assert freed_mb >= 20, f"only {freed_mb} MB dropped"  # text and rodata still go


# A fresh interpreter with the daemon's libraries loaded and used (OpenCV, numpy, a numba kernel, a
# Zenoh session): every mapped file's idle pages dropped, then the same work gives the same results.
_CHILD_ALL = r"""
import sys
sys.path.insert(0, sys.argv[1])
import cv2, numpy as np, zenoh
from service.stereo import matcher as stereo
from service.core.memory import drop_idle_library_pages

def status_kb(key):
    return int(open('/proc/self/status').read().split(key)[1].split()[0])

def work():
    rng = np.random.default_rng(2)
    left = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (5, 5), 1.0)
    right = np.roll(left, -6, axis=1)
    hsv = cv2.cvtColor(cv2.merge([left, right, left]), cv2.COLOR_BGR2HSV)
    d = stereo.disparity(left, right, method="cbma")
    return np.nan_to_num(d, nan=-1), hsv, np.fft.rfft(left.astype(np.float64), axis=1)

config = zenoh.Config()
config.insert_json5("mode", '"peer"')
config.insert_json5("scouting/multicast/enabled", "false")
config.insert_json5("listen/endpoints", '[]')
session = zenoh.open(config)
before = work()
file0 = status_kb('RssFile:')
freed = drop_idle_library_pages()
file1 = status_kb('RssFile:')
after = work()
for a, b in zip(before, after):
    assert np.array_equal(a, b), "results changed after the drop"
got = []
sub = session.declare_subscriber("t/drop", lambda s: got.append(bytes(s.payload.to_bytes())))
session.put("t/drop", b"still here")
import time
t0 = time.monotonic()
while not got and time.monotonic() - t0 < 5:
    time.sleep(0.01)
assert got == [b"still here"], got
session.close()
print(freed, file0, file1, status_kb('RssFile:'))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise: Linux only")
def test_dropping_every_librarys_idle_pages_keeps_opencv_numba_and_zenoh_working():
    out = subprocess.run([sys.executable, "-c", _CHILD_ALL, str(ROOT)], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    freed_mb, file0, file1, file_end = (int(x) for x in out.stdout.split()[-4:])
    if _emulated():  # qemu-user: the emulator's memory figures; what holds: the same results after the drop
        return
    assert freed_mb >= 10, f"only {freed_mb} MB of library pages dropped"  # ~45 MB measured (x86_64)
    assert file1 < file0 - 10 * 1024
    assert file_end < file0, "the pages the work reads came back, not all of them"


def _mapping_rss_kb(path: str) -> int:
    """Resident kB of this process's mappings of ``path`` (``/proc/self/smaps``)."""
    return sum(m.rss_kb or 0 for m in parse_smaps(Path("/proc/self/smaps").read_text()) if m.path == path)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise and /proc/self/smaps: Linux only")
def test_a_library_file_just_written_is_dropped_and_reads_back_the_same(tmp_path):
    """A library pip has just written: its page-cache pages are dirty (``Private_Dirty``, no
    anonymous page) until the kernel writes them back, yet they are the file's bytes: dropped like
    any other (before, a daemon restarted right after an upgrade kept numba's LLVM resident), and
    read back unchanged."""
    lib = tmp_path / "libranging-just-written.so"
    data = np.random.default_rng(3).integers(0, 256, 64 * mmap.PAGESIZE, dtype=np.uint8).tobytes()
    lib.write_bytes(data)
    with open(lib, "rb") as f:
        view = mmap.mmap(f.fileno(), len(data), flags=mmap.MAP_PRIVATE, prot=mmap.PROT_READ)
    try:
        assert view[:] == data  # every page read: resident
        if _emulated():  # qemu-user's smaps is its own (no dirty page; its emulated test is the one above)
            pytest.skip("under qemu-user /proc/self/smaps is the emulator's view, without page cache state")
        (mapping,) = [m for m in parse_smaps(Path("/proc/self/smaps").read_text()) if m.path == str(lib)]
        assert not mapping.anonymous_kb
        if not mapping.private_dirty_kb:
            pytest.skip("the kernel wrote the file back before the check (its pages are clean)")
        assert candidate_mappings([mapping], "libranging-just-written") == [mapping]
        assert _mapping_rss_kb(str(lib)) >= 64 * mmap.PAGESIZE // 1024
        drop_library_text("libranging-just-written")
        assert _mapping_rss_kb(str(lib)) == 0
        assert view[:] == data  # read in again from the page cache: the same bytes
    finally:
        view.close()
