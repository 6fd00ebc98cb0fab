"""Distances on a turning robot whose two webcams take their views a skew apart (issue 18), with and
without the motion compensation (`service.daemon.motion`), and the estimator's CPU against StereoBM.

    .venv/bin/python -m bench.bench_motion                  # the full set (~25 min on 2 cores)
    .venv/bin/python -m bench.bench_motion --quick          # one rig, 1.2 and 2.5 rad/s, ±12 ms
    .venv/bin/python -m bench.bench_motion --only demo      # the cost over the demo's pairs (~1 min)

Renders of rigs turning in place (tests/support/turning_scenes.py: four rigs, f 264–420 px,
baselines 7–15 cm, heights 25–55 cm, pitches 10–24°, the issue's 293 px / 12 cm / 38 cm / 14°
first), textured boxes at 0.6–1.9 m on a carpet (three layouts a rig), yaw rates 0–3 rad/s, skews
0–16 ms of both signs; every other case has the right view through a second webcam's exposure
(`service.sim.degrade.random_exposure`). Each case is two pairs 1/30 s apart through a fresh
`FrameProcessor` (the known mount, the daemon's defaults), [motion] on and off; the second pair's
obstacles are matched with the boxes' truth (tests/support/floor_scenes.py: within 15 % and the
visible bearings). Then orange balls (two per layout, 0.6–2.5 m). Then the shared
camera-captured scenes (ETH3D, KITTI: ../shared/data) through the processor with [motion] on and
off, skew 0 and standing still with skew 12 ms: the outputs compared bit for bit. Then the CPU
(thread time) of `ImageMotion.update` per pair (turning; standing still with a webcam's noise), and
of the compensated right view, against
OpenCV's StereoBM(15, 64 disparities) on the same 320×240 views in alternating batches
(bench/timing.py's convention: ratios in the same run). ``demo``: the demo daemon's processor
(`Daemon.setup`, the demo's config: turning now and then, cameras 10 ms apart) on ``--demo-pairs``
sim pairs as its source delivers them (capture stamps; YUYV converted just before each pair is
processed, its grey planes), ``--passes`` passes; the
CPU of `SkewCompensation.apply` (the estimate, ``for_pair``, and the compensated right view,
``right_view``) averaged over all the pairs, against StereoBM(13, 64) on the same views in batches between the
passes; the best pass counts.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import math
import sys
import time

import cv2
import numpy as np

from service.calib.calibration import ideal_calibration
from service.core.model import StereoPair
from service.daemon.motion import MotionSettings, PairMotion
from service.daemon.processor import FrameProcessor
from service.stereo import evaluation
from service.stereo import motion as mo
from tests.support import daemon_scenes as ds
from tests.support import turning_scenes as ts

KINDS = ("single", "side", "three")


def summary(rows) -> str:
    expected = sum(r[0] for r in rows)
    found = sum(r[1] for r in rows)
    errs = [e for r in rows for e in r[2]]
    if not expected:
        return "-"
    if not errs:
        return f"{found}/{expected} found (0 %)"
    return (
        f"{found}/{expected} found ({100 * found / expected:.1f} %), median {100 * np.median(errs):.2f} %, "
        f"p90 {100 * np.percentile(errs, 90):.2f} %"
    )


def run_case(index, objects, yaw_rate, skew_s, seed, exposure, classes, score, truth):
    pairs = ts.pairs(index, objects, yaw_rate_rad_s=yaw_rate, skew_s=skew_s, seed=seed, exposure=exposure)
    out = {}
    for motion in (True, False):
        proc = ts.processor(index, motion=motion, classes=classes)
        for pair in pairs:
            result = proc.process(pair)
        out[motion] = score(result.estimates, truth)
        if motion:
            out["flagged"] = proc.motion.last.flagged
    return out


def boxes(args) -> None:
    table = collections.defaultdict(list)
    flagged = 0
    cases = 0
    for index in args.rigs:
        for k in range(args.layouts):
            seed = 500 + 10 * index + k
            lay = ts.box_layout(index, seed, KINDS[k % len(KINDS)])
            if lay is None:
                continue
            boxes_, truth = lay
            prims = ts.box_primitives(boxes_)
            for yaw_rate, skew_ms in itertools.product(args.rates, args.skews):
                exposure = cases % 2 == 1
                cases += 1
                out = run_case(index, prims, yaw_rate, skew_ms / 1e3, seed, exposure, (), ts.box_errors, truth)
                flagged += out["flagged"]
                for motion in (True, False):
                    table[(yaw_rate, abs(skew_ms), motion)].append(out[motion])
                    table[("exposure" if exposure else "clean", yaw_rate, abs(skew_ms), motion)].append(out[motion])
                    table[("rig", index, yaw_rate, abs(skew_ms), motion)].append(out[motion])
        print(f"  rig {index} done ({cases} cases so far)", file=sys.stderr, flush=True)
    print(f"boxes: {cases} cases (rig × layout × yaw rate × skew), {flagged} pairs flagged for motion")
    print(f"{'yaw rad/s':>9} {'|skew| ms':>9}  {'compensated':<58} uncompensated")
    for yaw_rate in args.rates:
        for skew in sorted({abs(s) for s in args.skews}):
            key = (yaw_rate, skew)
            print(f"{yaw_rate:9.1f} {skew:9.0f}  {summary(table[key + (True,)]):<58} {summary(table[key + (False,)])}")
    print("headline (1.2 and 2.5 rad/s, ±12 ms):")
    for yaw_rate in (1.2, 2.5):
        if yaw_rate in args.rates and 12 in {abs(s) for s in args.skews}:
            for tag in ("clean", "exposure"):
                on, off = table[(tag, yaw_rate, 12, True)], table[(tag, yaw_rate, 12, False)]
                print(f"  {yaw_rate} rad/s, {tag:8}: compensated {summary(on)}; uncompensated {summary(off)}")
            for index in args.rigs:
                print(
                    f"  {yaw_rate} rad/s, rig {index}: compensated {summary(table[('rig', index, yaw_rate, 12, True)])}"
                )


def balls(args) -> None:
    table = collections.defaultdict(list)
    for index in args.rigs:
        for k in range(args.layouts):
            seed = 700 + 10 * index + k
            try:
                centres = ts.ball_layout(index, seed)
            except RuntimeError:
                continue
            prims = ts.ball_primitives(centres)
            for yaw_rate in (1.2, 2.5):
                for skew_ms in (12, -12):
                    out = run_case(
                        index, prims, yaw_rate, skew_ms / 1e3, seed, False, (ds.BALL_CLASS,), ts.ball_errors, centres
                    )
                    for motion in (True, False):
                        table[(yaw_rate, motion)].append(out[motion])
    for yaw_rate in (1.2, 2.5):
        print(
            f"balls {yaw_rate} rad/s ±12 ms: compensated {summary(table[(yaw_rate, True)])}; "
            f"uncompensated {summary(table[(yaw_rate, False)])}"
        )


def captured(args) -> None:
    shared = evaluation.SHARED_MIDDLEBURY.parent  # ../shared/data of the main checkout
    if not shared.is_dir():
        shared = evaluation.ROOT.parents[1] / "shared" / "data"  # a worktree under /work/wt
    paths = evaluation.find_scenes([shared / "eth3d", shared / "kitti"])
    same = total = 0
    for path in paths:
        scene = evaluation.load_scene(path)
        h, w = scene.left.shape
        calib = ideal_calibration(f_px=500.0, baseline_cm=10.0, width=w, height=h)
        outs = []
        for motion in (True, False):
            proc = FrameProcessor(
                calib,
                classes=(),
                max_disparity=evaluation.search_range(scene, "cbma"),
                motion=MotionSettings() if motion else None,
            )
            frames = []
            for i, skew_ns in enumerate((0, 0, 12_000_000, 12_000_000)):
                stamp = 1_700_000_000_000_000_000 + i * 33_333_333
                pair = StereoPair(scene.left, scene.right, stamp, stamp, i, skew_ns, stamp, stamp + skew_ns)
                r = proc.process(pair)
                frames.append((r.disparity, r.block_grid))
            outs.append(frames)
        for a, b in zip(*outs):
            total += 1
            same += bool(np.array_equal(a[0], b[0], equal_nan=True) and np.array_equal(a[1], b[1], equal_nan=True))
        print(f"  {scene.name}: {w}×{h}", file=sys.stderr)
    print(
        f"camera-captured scenes ({len(paths)}: ETH3D, KITTI), 4 pairs each (skew 0, 0, 12 ms standing "
        f"still, 12 ms): disparity and block grid bit-identical with [motion] on and off in {same}/{total} pairs"
    )


def timing(args) -> None:
    cv2.setNumThreads(1)
    rate = 2.5
    pairs = ts.pairs(0, [], yaw_rate_rad_s=rate, skew_s=0.012, seed=1, frames=8)
    views = [cv2.cvtColor(p.left, cv2.COLOR_BGR2GRAY) for p in pairs]
    rng = np.random.default_rng(3)  # standing still: one view with a webcam's noise (σ 2 levels) per frame
    still = [np.clip(views[0] + rng.normal(0.0, 2.0, views[0].shape), 0, 255).astype(np.uint8) for _ in range(8)]
    bm = cv2.StereoBM_create(numDisparities=64, blockSize=15)
    est, est_still = mo.ImageMotion(), mo.ImageMotion()
    settings = MotionSettings()
    proc = ts.processor(0, motion=True)
    comp = proc.motion
    pair = pairs[-1]
    motion = PairMotion((700.0, 0.0), (8.4, 0.0), False, "ok")
    times = {"estimate": [], "still": [], "compensated right": [], "bm": []}
    for batch in range(args.batches):
        t0 = time.thread_time()
        for i in range(200):
            est.update(views[i % len(views)], i * 33_333_333)
        times["estimate"].append((time.thread_time() - t0) / 200)
        t0 = time.thread_time()
        for i in range(200):
            est_still.update(still[i % len(still)], (200 * batch + i) * 33_333_333)
        times["still"].append((time.thread_time() - t0) / 200)
        t0 = time.thread_time()
        for _ in range(100):
            comp.right_view(pair.right, motion, proc.geometry)
        times["compensated right"].append((time.thread_time() - t0) / 100)
        t0 = time.thread_time()
        for _ in range(30):
            bm.compute(views[-1], cv2.cvtColor(pair.right, cv2.COLOR_BGR2GRAY))
        times["bm"].append((time.thread_time() - t0) / 30)
    best = {k: 1e3 * min(v) for k, v in times.items()}
    print(
        f"CPU (thread time, best of {args.batches} batches, 320×240, scale {settings.scale}): "
        f"ImageMotion.update {best['estimate']:.3f} ms/pair ({best['estimate'] / best['bm']:.3f} × StereoBM) "
        f"turning at {rate} rad/s, {best['still']:.3f} ms ({best['still'] / best['bm']:.3f} ×) standing still; "
        f"the compensated right view {best['compensated right']:.3f} ms "
        f"({best['compensated right'] / best['bm']:.3f} × StereoBM, only on compensated pairs); "
        f"StereoBM(15, 64) {best['bm']:.3f} ms"
    )


class DemoFrames:
    """The demo sim's first ``count`` pairs, handed out as its source delivers them: each view
    converted from its YUYV bytes (or copied, for MJPEG) when the pair is asked for, as the camera's
    frame is just before the daemon processes it (in the CPU's caches, not cold from memory)."""

    def __init__(self, daemon, count: int) -> None:
        from service.core.yuyv import to_yuyv
        from service.sim.source import camera_format

        sim = daemon.sim
        self.yuyv = camera_format(daemon.config.cameras) == "yuyv"
        self.period_ns, self.skew_ns = round(1e9 / float(getattr(sim, "fps", 30.0))), int(sim.skew_ns)
        self.frames = []
        for k in range(count):
            left, right, _ = sim.pair(k)
            self.size = left.shape[1::-1]
            self.frames.append((to_yuyv(left), to_yuyv(right)) if self.yuyv else (left, right))

    def __len__(self) -> int:
        return len(self.frames)

    def pair(self, k: int) -> StereoPair:
        from service.core.yuyv import from_yuyv

        left, right = self.frames[k]
        grey = None
        if self.yuyv:
            (left, lg), (right, rg) = from_yuyv(left, *self.size), from_yuyv(right, *self.size)
            grey = (lg, rg)
        else:
            left, right = left.copy(), right.copy()
        left_ns = 1_700_000_000_000_000_000 + k * self.period_ns
        return StereoPair(left, right, left_ns, left_ns, k, self.skew_ns, left_ns, left_ns + self.skew_ns, grey=grey)


def demo(args) -> None:

    from bench.timing import CpuTimers, ReplaySource, demo_daemon
    from service.daemon.motion import SkewCompensation

    daemon = demo_daemon()
    try:
        pairs = DemoFrames(daemon, args.demo_pairs)
        proc = daemon.processor
        timers = CpuTimers()
        for name in ("apply", "for_pair", "right_view"):
            timers.wrap(SkewCompensation, name)
        bm = cv2.StereoBM_create(numDisparities=64, blockSize=13)
        greys = []
        for k in range(0, len(pairs), 6):
            p = pairs.pair(k)
            greys.append((cv2.cvtColor(p.left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(p.right, cv2.COLOR_BGR2GRAY)))
        best = None
        for rep in range(args.passes):
            proc.motion.reset()
            timers.clear()
            for k in range(len(pairs)):
                proc.process(pairs.pair(k))
            t0 = time.thread_time()
            for i in range(60):
                bm.compute(*greys[(37 * i) % len(greys)])
            bm_s = (time.thread_time() - t0) / 60
            n = len(pairs)
            row = {k: timers.seconds[k] / n / bm_s for k in ("apply", "for_pair", "right_view")}
            row["bm_ms"], row["compensated"] = 1e3 * bm_s, timers.calls["right_view"]
            row["apply_ms"] = 1e3 * timers.seconds["apply"] / n
            if best is None or row["apply"] < best["apply"]:
                best = row
        print(
            f"demo ({len(pairs)} pairs, {best['compensated']} compensated; best of {args.passes} passes): "
            f"SkewCompensation.apply {best['apply_ms']:.3f} ms a pair = {best['apply']:.3f} StereoBM calls a pair "
            f"(estimate {best['for_pair']:.3f}, compensated right view {best['right_view']:.3f}); "
            f"StereoBM(13, 64) {best['bm_ms']:.3f} ms; states {dict(sorted(proc.motion.states.items()))}"
        )
    finally:  # the daemon's parts closed as at the end of a run: a source that has nothing
        daemon.source.close()
        daemon.source = ReplaySource([], repeats=0, stop=daemon.request_stop)
        daemon.run(install_signals=False)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one rig, 1.2 and 2.5 rad/s, ±12 ms, two layouts")
    parser.add_argument("--batches", type=int, default=7)
    parser.add_argument("--only", choices=("boxes", "balls", "captured", "timing", "demo"), default=None)
    parser.add_argument("--demo-pairs", type=int, default=360, help="demo: sim pairs (12 s: two turns)")
    parser.add_argument("--passes", type=int, default=3, help="demo: passes over the pairs")
    args = parser.parse_args(argv)
    if args.quick:
        args.rigs, args.layouts, args.rates, args.skews = [0], 2, [0.0, 1.2, 2.5], [12, -12]
    else:
        args.rigs, args.layouts = list(range(len(ts.RIGS))), 3
        args.rates, args.skews = [0.0, 0.6, 1.2, 2.5, 3.0], [0, 4, -4, 8, -8, 12, -12, 16, -16]
    start = time.monotonic()
    steps = (("boxes", boxes), ("balls", balls), ("captured", captured), ("timing", timing), ("demo", demo))
    for name, step in steps:
        if args.only in (None, name):
            step(args)
    print(f"({math.ceil(time.monotonic() - start)} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
