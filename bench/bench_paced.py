"""The daemon's per-pair processing run back to back and paced as the daemon runs it (a sleep of
one frame period between pairs), with OpenCV StereoBM timed the same two ways.

    .venv/bin/python -m bench.bench_paced [--pairs 300] [--gap-ms 30] [--spin]

Why: the daemon works ≈ 3 ms and then sleeps ≈ 30 ms until the next pair. After that time the
pipeline's code, branch history and data are cold again (other work ran on the core and its shared
caches meanwhile; a busy wait instead of the sleep gives the same, ``--spin``), so the same
`FrameProcessor.process` costs much more CPU paced than back to back, while one StereoBM call,
whose working set is small, costs about the same both ways. Benchmarks that time the stages
back to back therefore understate what the daemon pays; this one shows both, per stage
(``FrameResult.timings_ms``, wall time of each stage, means) and in total (``time.thread_time``
around each call, means), as ms and as StereoBM(13) 320×240/64 calls (the warm figure, as
`bench.bench_daemon` uses it). ``--spin``: the gap is a busy wait on the clock instead of a sleep
(the CPU never idles: whether the cost comes from the idle vCPU's halt or from the time between
pairs; it comes from the time, see the README). The demo daemon is set up in this process
(`bench.timing.demo_daemon_pairs`); its sim serves the first ``--pairs`` pairs once, and each pass
runs them in order after `ColourInputs.reset` (the same windows and full passes each time).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bench.timing import demo_daemon_pairs, interpreter, wait_gap


def _stereobm(pair, gap_s: float, n: int, spin: bool = False) -> float:
    """Mean thread CPU (ms) of one StereoBM(13) 320×240/64 call, ``gap_s`` of sleep before each."""
    import cv2

    bm = cv2.StereoBM_create(numDisparities=64, blockSize=13)
    for _ in range(3):
        bm.compute(*pair)
    total = 0.0
    for _ in range(n):
        if gap_s:
            wait_gap(gap_s, spin)
        t = time.thread_time()
        bm.compute(*pair)
        total += time.thread_time() - t
    return 1e3 * total / n


def _pass(processor, pairs, gap_s: float, spin: bool = False) -> tuple[float, dict]:
    processor.colour.reset()
    cpu, stages = [], []
    for pair in pairs:
        if gap_s:
            wait_gap(gap_s, spin)
        t = time.thread_time()
        result = processor.process(pair)
        cpu.append(time.thread_time() - t)
        stages.append(result.timings_ms)
    means = {k: float(np.mean([s[k] for s in stages])) for k in stages[0]}
    return 1e3 * float(np.mean(cpu)), means


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=300)
    parser.add_argument("--gap-ms", type=float, default=30.0, help="sleep before each paced pair (ms)")
    parser.add_argument("--spin", action="store_true", help="busy-wait the gap instead of sleeping")
    args = parser.parse_args()
    if args.pairs < 10 or not args.gap_ms > 0:
        parser.error("--pairs must be >= 10 and --gap-ms > 0")
    from bench.bench_daemon import floor_pair

    daemon, pairs = demo_daemon_pairs(args.pairs)
    processor = daemon.processor
    for pair in pairs[: min(60, len(pairs))]:  # warm-up: numba, buffers, the floor estimate
        processor.process(pair)
    floor = floor_pair()
    gap = args.gap_ms / 1e3
    rows = []
    paced = "spun" if args.spin else "paced"
    for label, gap_s in (("back to back", 0.0), (paced, gap), ("back to back", 0.0), (paced, gap)):
        bm = _stereobm(floor, gap_s, 100, args.spin)
        ms, stages = _pass(processor, pairs, gap_s, args.spin)
        rows.append((label, ms, stages, bm))
    bm_warm = min(r[3] for r in rows if r[0] == "back to back")
    print(f"{len(pairs)} demo pairs; StereoBM(13) 320x240/64 back to back {bm_warm:.3f} ms (the unit below)")
    for label, ms, stages, bm in rows:
        parts = ", ".join(f"{k} {v:.3f}" for k, v in stages.items())
        print(
            f"  {label:<13} process {ms:.3f} ms = {ms / bm_warm:.2f} StereoBM calls   "
            f"StereoBM itself {bm:.3f} ms ({bm / bm_warm:.2f})   stages (wall ms): {parts}"
        )
    print(f"interpreter {interpreter()}", flush=True)
    os._exit(0)  # the daemon's serial and Zenoh threads are not ours to join here


if __name__ == "__main__":
    raise SystemExit(main())
