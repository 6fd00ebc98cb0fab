"""Cost of the colour detector on the demo's pairs: `service.detect.colour.detect_colour` against the
pure-numpy code it replaced (tests/oracles/detect_reference.py) and OpenCV's StereoBM, in the same run.

    .venv/bin/python -m bench.bench_detect [--frames 200] [--step 1]

The demo's simulated rig (``ranging serve --demo``'s config: two orange balls) renders
``--frames`` left views (every ``--step``-th of its 20 s loop; the sim's views are already
rectified); both detectors run on each, interleaved so that load changes hit both alike, on the
HSV image the daemon hands in. Prints CPU (process) time per pair, the ratio of the two, the
ratio to one StereoBM call on a demo pair, how many blobs took the single-circle path and how
many the RANSAC split, and whether the detections agree (largest centre/radius difference).
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np

from bench.timing import observe_calls
from service.core.config import load_config
from service.detect import colour as detect
from service.detect import kernels
from service.detect.classes import classes_from_config
from service.sim.build import make_sim
from tests.oracles import detect_reference as reference


def count_blob_paths(run):
    """``run()`` and how many ball blobs took the single-circle path and how many the RANSAC split.

    Counted on the detector's public kernels (`bench.timing.observe_calls`; this pass is not
    timed): every ball blob's circle fit is one call of `service.detect.kernels.ball_blob`, and
    a blob that fails the single-circle test runs one or more rounds of
    `service.detect.kernels.ransac_step` before the next blob's fit.
    """
    split = []  # per ball blob, in order: whether it ran a RANSAC round

    def ransac_round() -> None:
        split[-1] = True

    with (
        observe_calls(kernels, "ball_blob", lambda: split.append(False)),
        observe_calls(kernels, "ransac_step", ransac_round),
    ):
        result = run()
    return result, {"single circle": split.count(False), "RANSAC split": split.count(True)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--step", type=int, default=1)
    args = parser.parse_args(argv)
    if args.frames < 1 or args.step < 1:
        print("--frames and --step must be positive", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    config = load_config(None, demo=True)
    classes = classes_from_config(config.detect.colours)
    sim = make_sim(config)
    views = [sim.pair(i * args.step)[:2] for i in range(args.frames)]
    lefts = [left for left, _ in views]
    hsvs = [cv2.cvtColor(left, cv2.COLOR_BGR2HSV) for left in lefts]
    detect.warm_kernels()
    bm = cv2.StereoBM_create(numDisparities=64, blockSize=15)
    grey = [cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) for v in views[0]]

    fast, paths = count_blob_paths(
        lambda: [detect.detect_colour(left, classes, hsv=hsv) for left, hsv in zip(lefts, hsvs)]
    )
    slow = [reference.detect_colour(left, classes, hsv=hsv) for left, hsv in zip(lefts, hsvs)]
    worst, mismatched = 0.0, 0
    for a, b in zip(fast, slow):
        if len(a) != len(b) or any(
            x.bbox != y.bbox or x.mask.shape != y.mask.shape or (x.mask != y.mask).any() for x, y in zip(a, b)
        ):
            mismatched += 1
            continue
        for x, y in zip(a, b):
            worst = max(worst, abs(x.u - y.u), abs(x.v - y.v), abs(x.contact_v - y.contact_v))

    times = {"kernels": [], "numpy": [], "bm": []}
    for rep in range(3):
        for left, hsv in zip(lefts, hsvs):
            t0 = time.process_time()
            detect.detect_colour(left, classes, hsv=hsv)
            t1 = time.process_time()
            reference.detect_colour(left, classes, hsv=hsv)
            t2 = time.process_time()
            times["kernels"].append(t1 - t0)
            times["numpy"].append(t2 - t1)
        for _ in range(20):
            t0 = time.process_time()
            bm.compute(*grey)
            times["bm"].append(time.process_time() - t0)
    # mean per pair (process time ticks are coarse: a median of single calls would round), BM median
    ms = {k: 1e3 * float(np.mean(v)) for k, v in times.items() if k != "bm"}
    ms["bm"] = 1e3 * float(np.median(times["bm"]))
    n_det = sum(len(d) for d in fast)
    print(
        f"{args.frames} demo pairs (loop frames 0, {args.step}, {2 * args.step}, ...), {n_det} detections, "
        f"blobs: {paths['single circle']} single circle, {paths['RANSAC split']} RANSAC split"
    )
    print(
        f"detect_colour  {ms['kernels']:.3f} ms/pair (CPU)   numpy reference {ms['numpy']:.3f} ms/pair   "
        f"ratio {ms['numpy'] / ms['kernels']:.2f}x"
    )
    print(
        f"OpenCV StereoBM 320x240/64 on a demo pair: {ms['bm']:.2f} ms   "
        f"(detect_colour / BM = {ms['kernels'] / ms['bm']:.3f})"
    )
    print(
        f"agreement: {mismatched} pairs differ in count/bbox/mask; largest |u, v, contact_v| difference {worst:.2e} px"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
