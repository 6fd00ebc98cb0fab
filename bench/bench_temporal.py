"""Temporal CBMA alone: the matcher's CPU per pair on the demo's loop, with and without the state.

    .venv/bin/python -m bench.bench_temporal [--frames 300] [--outputs] [--lazy]

The demo's rig (`service.daemon.assemble`, its 160-disparity search range) played by `SimSource`
(its camera format: YUYV, the grey views its Y planes); the daemon's per-pair call of the matcher
(`cbma_stages`, ``keep=False``, no refinement) timed by thread CPU on the same pairs, alternately
single-pair and temporal (`service.stereo.temporal.TemporalState`); the SAD stage and the whole
call (``--lazy``: the daemon's own call, ``lazy=True``, the dense map not made); blocks per pair
by how they were searched; blocks whose measured disparity differs by more than 1 px or in
validity from the single-pair matcher. The rendered sequences (forward motion,
turning, boards entering, a cut) against their true disparity are the tests'
(tests/unit/stereo/test_temporal.py). StereoBM(13) 320×240/64 for scale, same run. ``--outputs``:
the daemon's outputs on the same pairs with the switch off and on (`outputs`).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from bench.bench_daemon import StereoBMClock, floor_pair
from bench.timing import demo_sim_pairs
from service.core.config import load_config
from service.daemon.assemble import assemble
from service.stereo.matcher import cbma_stages
from service.stereo.temporal import TemporalState


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300, help="loop frames played")
    parser.add_argument("--mostly", type=float, default=0.5, help="TemporalState(mostly=...)")
    parser.add_argument("--support", type=int, default=2, help="TemporalState(support=...)")
    parser.add_argument("--full-every", type=int, default=15, help="TemporalState(full_every=...)")
    parser.add_argument("--outputs", action="store_true", help="also the daemon's outputs, stereo.temporal off / on")
    parser.add_argument("--lazy", action="store_true", help="lazy=True, the daemon's call (the dense map never read)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    parts, stereo_pairs = demo_sim_pairs(args.frames)
    pairs = [p.grey for p in stereo_pairs]
    proc = parts.processor()
    hot = dict(max_disparity=proc.max_disparity, window=proc.window, keep=False, refine=False, lazy=args.lazy)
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
    if args.outputs:
        outputs(stereo_pairs)
    return 0


def outputs(pairs) -> None:
    """The daemon's per-pair outputs on the same pairs, `FrameProcessor` with ``stereo.temporal``
    off and on: measured blocks (those in the balls' boxes apart), the balls against the sim's
    truth (found within 20 %, error median / p90, as bench_daemon), sectors measured, obstacles."""
    procs = {}
    for flag in ("false", "true"):
        parts = assemble(load_config(None, ["serial.url=loop://", f"stereo.temporal={flag}"], demo=True))
        procs[flag] = parts.processor()
        procs[flag].warm_up()
    stats = {k: dict(blocks=0, ball_blocks=0, errors=[], found=0, total=0, sectors=0, obstacles=0) for k in procs}
    for pair in pairs:
        results = {k: p.process(pair) for k, p in procs.items()}
        boxes = [d.bbox for d in results["false"].detections if d.label == "ball"]
        for k, r in results.items():
            s, grid, step, half = stats[k], r.block_grid, r.block_step, r.block_half
            s["blocks"] += int(np.isfinite(grid).sum())
            for x0, y0, x1, y1 in boxes:  # blocks whose centre lies in the box
                bx0, by0 = max(0, -(-(x0 - half) // step)), max(0, -(-(y0 - half) // step))
                s["ball_blocks"] += int(
                    np.isfinite(grid[by0 : (y1 - 1 - half) // step + 1, bx0 : (x1 - 1 - half) // step + 1]).sum()
                )
            balls = [e for e in r.estimates if e.label == "ball"]
            for t in pair.truth or ():
                s["total"] += 1
                if balls:
                    rel = min(abs(e.distance_m - t.distance_m) for e in balls) / t.distance_m
                    s["found"] += rel < 0.2
                    s["errors"].append(100.0 * rel)
            s["obstacles"] += sum(e.label == "obstacle" for e in r.estimates)
            s["sectors"] += 0 if r.scan is None else int(np.isfinite(r.scan.distances_cm).sum())
    for k, s in stats.items():
        e = np.array(s["errors"])
        print(
            f"stereo.temporal={k:5s} blocks {s['blocks']} (in ball boxes {s['ball_blocks']}), balls found "
            f"{s['found']}/{s['total']}, error median {np.median(e):.3f} % p90 {np.percentile(e, 90):.3f} %, "
            f"sectors measured {s['sectors']}, obstacles {s['obstacles']}"
        )


if __name__ == "__main__":
    raise SystemExit(main())
