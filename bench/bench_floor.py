"""Cost per frame of the floor estimate and the obstacle clustering (issue 11) at 320×240.

    .venv/bin/python -m bench.bench_floor [--rigs 8] [--batches 7]

The frames are tests/support/floor_scenes.py's rendered scenes (its first ``--rigs`` rigs, six frames each:
one to three boxes at 0.6–2 m, an empty floor), matched with CBMA as the daemon does; the inputs
are the matcher's block centres with a valid disparity (the daemon's block grid: ~250–330 points
per frame). Per frame, as the daemon would run them:

- ``fit``: `service.fusion.floor.fit_floor` (the tracker's floor as the prior),
- ``track``: `FloorTracker.update`,
- ``obstacles``: `service.detect.obstacles.find_obstacles` on the tracked floor's geometry (its
  `RigGeometry` built each frame, as a changing estimate needs),
- ``ids``: `ObstacleTracker.update`,

CPU time of this thread (`time.thread_time`: the daemon's budget is CPU). Every step runs over all
frames in ``--batches`` alternating batches; the best batch's mean per frame counts (the others
measure the neighbours on a shared machine), with the median and 90th percentile per frame of
that batch. For scale, one CBMA call on the same pairs (what the daemon already pays per frame).
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np

from service.detect import obstacles as ob
from service.fusion import floor as fl
from service.fusion import floor_track as ft
from service.stereo import matcher
from tests.support import floor_scenes as scenes


def _frames(rigs: int) -> list[dict]:
    out = []
    for index in range(rigs):
        params = scenes.rig_params(index)
        for frame in scenes.rig_frames(index):
            u, v, d = scenes.stereo_points(frame["disparity"])
            out.append(dict(index=index, params=params, u=u, v=v, d=d, boxes=frame["boxes"]))
    return out


def _run(frames: list[dict]) -> dict[str, np.ndarray]:
    """One pass over the frames (the trackers restart with each rig): CPU seconds per step and frame."""
    clock = time.thread_time
    times = {k: np.zeros(len(frames)) for k in ("fit", "track", "obstacles", "ids")}
    floor_tracker, id_tracker = ft.FloorTracker(), ob.ObstacleTracker()
    track = ids = None
    last_rig = None
    for k, fr in enumerate(frames):
        if fr["index"] != last_rig:
            track, ids, last_rig = None, None, fr["index"]
        p = fr["params"]
        t0 = clock()
        fit = fl.fit_floor(
            fr["u"],
            fr["v"],
            fr["d"],
            focal_px=p["f_px"],
            cx=(scenes.W - 1) / 2.0,
            cy=(scenes.H - 1) / 2.0,
            baseline_cm=p["baseline_cm"],
            min_row_px=0.4 * scenes.H,
            prior=None if track is None else track.estimate,
        )
        t1 = clock()
        track = floor_tracker.update(track, fit)
        t2 = clock()
        found = []
        if track.estimate is not None:
            found = ob.find_obstacles(
                fr["u"], fr["v"], fr["d"], track.estimate.geometry(), (scenes.H, scenes.W), spacing_px=scenes.STEP
            )
        t3 = clock()
        ids, _ = id_tracker.update(ids, found)
        t4 = clock()
        times["fit"][k], times["track"][k], times["obstacles"][k], times["ids"][k] = t1 - t0, t2 - t1, t3 - t2, t4 - t3
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=8, help=f"how many of the test set's {len(scenes.RIGS)} rigs")
    parser.add_argument("--batches", type=int, default=7)
    args = parser.parse_args(argv)
    if not (1 <= args.rigs <= len(scenes.RIGS)) or args.batches < 1:
        print(f"--rigs must be 1..{len(scenes.RIGS)}, --batches positive", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    t = time.perf_counter()
    frames = _frames(args.rigs)
    print(f"{len(frames)} frames of {args.rigs} rigs rendered and matched in {time.perf_counter() - t:.1f} s")
    points = np.array([np.isfinite(f["d"]).sum() for f in frames])
    _run(frames[:6])  # numba's kernels loaded (compiled once, then cached on disk)

    batches = [_run(frames) for _ in range(args.batches)]
    total = [sum(b.values()) for b in batches]
    best = int(np.argmin([tot.mean() for tot in total]))

    # for scale: the matcher on the same kind of pairs (one rig's first frame, the daemon's settings)
    setup = scenes.rig_setup(0)
    rng = np.random.default_rng(0)
    boxes = scenes.rig_frames(0)[0]["boxes"]
    left = cv2.cvtColor(scenes.degrade_webcam(scenes.render_view(setup, "left", boxes), rng=rng), cv2.COLOR_BGR2GRAY)
    right = cv2.cvtColor(scenes.degrade_webcam(scenes.render_view(setup, "right", boxes), rng=rng), cv2.COLOR_BGR2GRAY)
    md = scenes.search_range(setup["params"])
    matcher.disparity(left, right, max_disparity=md, refine=False, fill=False)
    cbma = []
    for _ in range(20):
        t0 = time.thread_time()
        matcher.disparity(left, right, max_disparity=md, refine=False, fill=False)
        cbma.append(time.thread_time() - t0)

    print(f"points per frame (the block grid's valid centres): median {np.median(points):.0f}, max {points.max()}")
    print(f"{'step':<12} {'mean ms':>8} {'median':>8} {'p90':>8}   (best of {args.batches} batches)")
    for name, values in [*batches[best].items(), ("total", total[best])]:
        ms = 1e3 * values
        print(f"{name:<12} {ms.mean():8.3f} {np.median(ms):8.3f} {np.percentile(ms, 90):8.3f}")
    frame_ms = 1e3 * total[best].mean()
    print(f"CBMA disparity of one pair (daemon settings), for scale: {1e3 * min(cbma):.2f} ms")
    print(f"at 30 fps the floor + obstacles cost {frame_ms * 30 / 10:.1f} % of one core ({frame_ms:.2f} ms per frame)")
    # with FloorTracker.due: the fit every frame until converged, then every converged_every-th
    every = ft.FloorTracker().converged_every
    lean = 1e3 * (batches[best]["fit"].mean() / every + batches[best]["track"].mean() / every)
    lean += 1e3 * (batches[best]["obstacles"].mean() + batches[best]["ids"].mean())
    print(f"fitting every {every}th frame once converged: {lean:.2f} ms per frame ({lean * 3:.1f} % at 30 fps)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
