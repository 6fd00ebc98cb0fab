"""What a gap between two pairs costs the next pair on this machine: cache lines touched again
after a sleep or a busy wait, on 4 KB and on transparent huge pages.

    .venv/bin/python -m bench.bench_eviction [--lines 512] [--repeats 40]

Why: the daemon works ≈ 3 ms a pair and then waits ≈ 30 ms, and the same per-pair work costs
about twice its back-to-back CPU when paced (`bench/bench_paced.py`). This probe separates the
machine from the pipeline: one byte in each of ``--lines`` distinct cache lines (one per 4 KB
page, so also one TLB entry each) of an 8 MB buffer is read after a gap of 0.1–30 ms, the gap
slept (``time.sleep``: the vCPU may halt) or busy-waited (the core never idles, nothing else of
ours runs), and the same read back to back; then a 1 MB streaming update (prefetchers help). The
same on a buffer advised ``MADV_HUGEPAGE`` (2 MB pages: if the cost were the page walk, it would
fall there). Medians of ``--repeats`` reads, ns per line. Last, what the first call of a few
trivial things costs after 30 ms of sleep against back to back: a Python function, a numba kernel
that reads one element, ``np.zeros(10)``.

Reading it: where the per-line cost after a gap approaches the memory latency (≈ 100–250 ns) and
does so whether the gap is slept or spun, whatever else shares the core and its caches evicted
the working set in that time; only touching fewer distinct lines a pair lowers what the daemon
pays then. On a robot's own board (no other tenants) the same command shows what its own
software leaves in the caches.
"""

from __future__ import annotations

import argparse
import ctypes
import mmap
import time

import numpy as np

from bench.timing import wait_gap

MADV_HUGEPAGE = 14
HUGE = 2 << 20


def _buffer(huge: bool, size: int = 8 << 20) -> tuple[mmap.mmap, np.ndarray, bool]:
    """A touched anonymous buffer (its 2 MB-aligned middle when ``huge``) and whether the kernel
    backs it with huge pages (AnonHugePages grew)."""
    before = _anon_huge_kb()
    m = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    whole = np.frombuffer(m, np.uint8)
    address = whole.ctypes.data
    offset = 0
    if huge:
        start = (address + HUGE - 1) & ~(HUGE - 1)
        offset = start - address
        libc = ctypes.CDLL(None, use_errno=True)
        libc.madvise(ctypes.c_void_p(start), ctypes.c_size_t(size - 2 * HUGE), MADV_HUGEPAGE)
    whole[:] = 1
    return m, whole[offset : offset + size // 2], _anon_huge_kb() > before


def _anon_huge_kb() -> int:
    try:
        with open("/proc/self/smaps_rollup") as f:
            for line in f:
                if line.startswith("AnonHugePages:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _median_ns(work, gap_s: float, spin: bool, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        if gap_s:
            wait_gap(gap_s, spin)
        t = time.perf_counter_ns()
        work()
        times.append(time.perf_counter_ns() - t)
    return float(np.median(times))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lines", type=int, default=512, help="distinct cache lines read (one per 4 KB page)")
    parser.add_argument("--repeats", type=int, default=40)
    args = parser.parse_args()
    if not 1 <= args.lines <= 1024:
        parser.error("--lines must be 1..1024 (one per 4 KB page of a 4 MB span)")
    keep = []
    for huge in (False, True):
        m, view, backed = _buffer(huge)
        keep.append(m)
        index = np.arange(args.lines) * 4096 + 64 * 3
        stream = view[: 1 << 20]

        def lines(view=view, index=index) -> None:
            int(view[index].sum())

        def update(stream=stream) -> None:
            stream += 1

        pages = "2 MB pages" if backed else ("4 KB pages (huge pages not granted)" if huge else "4 KB pages")
        print(f"{pages}: {args.lines} lines, ns a line (median of {args.repeats}); 1 MB += 1, µs")
        back = _median_ns(lines, 0.0, False, args.repeats) / args.lines
        back_mb = _median_ns(update, 0.0, False, args.repeats) / 1e3
        print(f"  back to back           {back:7.1f} ns a line   {back_mb:7.1f} µs a MB")
        for gap_ms in (0.1, 1.0, 3.0, 10.0, 30.0):
            row = []
            for spin in (False, True):
                per_line = _median_ns(lines, gap_ms / 1e3, spin, args.repeats) / args.lines
                per_mb = _median_ns(update, gap_ms / 1e3, spin, args.repeats) / 1e3
                row.append(f"{per_line:7.1f} ns {per_mb:7.1f} µs")
            print(f"  after {gap_ms:5.1f} ms  slept {row[0]}   spun {row[1]}")
    _first_calls(args.repeats)
    return 0


def _first_calls(repeats: int) -> None:
    """The first call of a few trivial things after 30 ms of sleep, and back to back (µs, medians)."""
    from numba import njit

    @njit(cache=False)
    def first_element(a):
        return a[0] + 1

    one = np.zeros(4, np.int64)
    first_element(one)

    def python_call(x):
        return x + 1

    calls = {
        "a Python function": lambda: python_call(1),
        "a numba kernel reading one element": lambda: first_element(one),
        "np.zeros(10)": lambda: np.zeros(10),
    }
    print("first call after 30 ms of sleep / back to back, µs (median)")
    for name, call in calls.items():
        after = _median_ns(call, 0.03, False, repeats) / 1e3
        back = _median_ns(call, 0.0, False, repeats) / 1e3
        print(f"  {name:36s} {after:7.1f} / {back:5.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
