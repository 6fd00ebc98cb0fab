"""Temporal CBMA alone: the matcher's CPU per pair on the demo's loop, with and without the state.

    .venv/bin/python -m bench.bench_temporal [--frames 300]

The demo's rig (`service.daemon.assemble`, its 160-disparity search range) played by `SimSource`
(its camera format: YUYV, the grey views its Y planes); the daemon's per-pair call of the matcher
(`cbma_stages`, ``keep=False``, no refinement) timed by thread CPU on the same pairs, alternately
single-pair and temporal (`service.stereo.temporal.TemporalState`); the SAD stage and the whole
call; blocks per pair by how they were searched; blocks whose measured disparity differs by more
than 1 px or in validity from the single-pair matcher. The rendered sequences (forward motion,
turning, boards entering, a cut) against their true disparity are the tests'
(tests/unit/stereo/test_temporal.py). StereoBM(13) 320×240/64 for scale, same run.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from bench.bench_daemon import StereoBMClock, floor_pair
from service.core.config import load_config
from service.daemon.assemble import assemble
from service.sim.source import SimSource
from service.stereo.matcher import cbma_stages
from service.stereo.temporal import TemporalState


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300, help="loop frames played")
    parser.add_argument("--mostly", type=float, default=0.5, help="TemporalState(mostly=...)")
    parser.add_argument("--support", type=int, default=2, help="TemporalState(support=...)")
    parser.add_argument("--full-every", type=int, default=15, help="TemporalState(full_every=...)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    parts = assemble(load_config(None, ["serial.url=loop://"], demo=True))
    source = SimSource(parts.sim, fps=0, store=None, pixel_format="yuyv")
    pairs = [source.read(1.0).grey for _ in range(args.frames)]
    source.close()
    proc = parts.processor()
    hot = dict(max_disparity=proc.max_disparity, window=proc.window, keep=False, refine=False)
    state = TemporalState(mostly=args.mostly, full_every=args.full_every, support=args.support)
    warm = TemporalState()
    for left, right in pairs[:3]:  # kernels loaded (the temporal ones from the second pair on)
        cbma_stages(left, right, **hot)
        cbma_stages(left, right, temporal=warm, **hot)
    totals = {"single": 0.0, "temporal": 0.0}
    sad = {"single": 0.0, "temporal": 0.0}
    differing, lost, gained = [], 0, 0
    for left, right in pairs:
        grids = {}
        for name, temporal in (("single", None), ("temporal", state)):
            timings = {}
            t = time.thread_time()
            result = cbma_stages(left, right, temporal=temporal, timings=timings, **hot)
            totals[name] += time.thread_time() - t
            sad[name] += timings["sad"]
            grids[name] = result.filtered
        a, b = grids["single"], grids["temporal"]
        both = np.isfinite(a) & np.isfinite(b)
        differing.append(int((np.abs(a[both] - b[both]) > 1).sum() + (np.isfinite(a) != np.isfinite(b)).sum()))
        lost += int((np.isfinite(a) & ~np.isfinite(b)).sum())
        gained += int((~np.isfinite(a) & np.isfinite(b)).sum())
    bm_ms = 1e3 * min(StereoBMClock(floor_pair()).measure_batch() for _ in range(5))
    n = len(pairs)
    for name in totals:
        print(
            f"{name:9s} matcher {1e3 * totals[name] / n:.3f} ms/pair ({1e3 * totals[name] / n / bm_ms:.2f} StereoBM), "
            f"SAD stage {1e3 * sad[name] / n:.3f} ms"
        )
    ratio = {k: totals["temporal"] / totals["single"] if k == "m" else sad["temporal"] / sad["single"] for k in "ms"}
    print(f"temporal / single: matcher {ratio['m']:.2f}, SAD {ratio['s']:.2f}")
    print("blocks per pair   " + ", ".join(f"{k} {v / n:.1f}" for k, v in state.counts.items()) + f" (of {a.size})")
    print(f"blocks differing  {np.mean(differing):.1f} a pair (>1 px or validity; median filter on)")
    print(f"blocks lost       {lost / n:.2f} a pair (measured single-pair, not temporally); gained {gained / n:.2f}")
    print(f"StereoBM(13) 320x240/64 {bm_ms:.2f} ms (thread CPU, best of 5 batches of 10, same run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
