"""Cost of one simulated stereo pair (service.sim.rig.SimRig.pair), against OpenCV in the same run.

Timings on a shared machine are noisy: each figure is the median of many calls, and the ratio to
OpenCV's StereoBM on the same pair (single-threaded) is the number to compare across machines.

    .venv/bin/python -m bench.bench_sim [--balls 3] [--frames 300]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from service.sim.rig import SimRig


def interleaved_medians_ms(fns: dict, n: int) -> dict:
    """Median time (ms) of each callable, calls interleaved so that load changes hit all alike."""
    times = {name: [] for name in fns}
    for i in range(n):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn(i)
            times[name].append(time.perf_counter() - t0)
    return {name: 1e3 * float(np.median(t)) for name, t in times.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--balls", type=int, default=3)
    parser.add_argument("--frames", type=int, default=300)
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)

    t0 = time.perf_counter()
    rig = SimRig(balls=args.balls)
    start_s = time.perf_counter() - t0
    clean = SimRig(balls=args.balls, degrade=False)
    left, right, _ = rig.pair(0)
    gl, gr = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    bm = cv2.StereoBM_create(numDisparities=64, blockSize=15)
    n = args.frames

    no_jpeg = SimRig(balls=args.balls, jpeg_quality=None)
    no_shadow = SimRig(balls=args.balls, contact_shadows=0.0)
    ms = interleaved_medians_ms(
        {
            "pair": rig.pair,
            "clean": clean.pair,
            "no_jpeg": no_jpeg.pair,
            "no_shadow": no_shadow.pair,
            "bm": lambda i: bm.compute(gl, gr),
        },
        n,
    )
    pair, pair_clean, pair_no_jpeg, pair_no_shadow, stereo_bm = (
        ms[k] for k in ("pair", "clean", "no_jpeg", "no_shadow", "bm")
    )
    fps = 30.0
    print(f"SimRig start-up: {start_s:.2f} s (static background at 3x3 rays per pixel, both cameras)")
    print(f"pair, {args.balls} balls, shadows, degraded (blur baked in, noise bank, JPEG q75): {pair:.2f} ms median")
    print(
        f"pair without JPEG: {pair_no_jpeg:.2f} ms; without any degradation: {pair_clean:.2f} ms; "
        f"without contact shadows: {pair_no_shadow:.2f} ms"
    )
    print(f"OpenCV StereoBM 64 disparities, 15x15, same pair: {stereo_bm:.2f} ms")
    print(f"ratio pair / StereoBM: {pair / stereo_bm:.2f}")
    print(f"CPU share at {fps:.0f} fps: {pair * fps / 10:.1f} % of one core")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
