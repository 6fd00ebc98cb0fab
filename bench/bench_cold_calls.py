"""Library calls replaced by compiled ones, measured inside the daemon's pipeline, paced.

    .venv/bin/python -m bench.bench_cold_calls [--pairs 300] [--passes 4] [--gap-ms 30] [--only NAME ...]

Why: after the ≈ 30 ms between two pairs the pipeline's code and data are cold (bench/bench_paced.py),
and then a library call costs its set-up far more than its pixels: ``cv2.inRange`` ~50 µs,
``cv2.cvtColor`` ~40 µs, ``ndarray.any`` of a few hundred cells ~45 µs (a first call after
the gap, bench/README.md). Each of 2026-12-25's replacements gives the same values (tested) with
one compiled call instead of one or several library calls; this measures each against the calls it
replaced where the daemon makes them. The demo daemon is set up in this process
(`bench.timing.demo_daemon_pairs`); its first ``--pairs`` pairs are processed in order ``--passes`` times
with ``--gap-ms`` of sleep before each, the replacement and the calls it replaced alternating pair by
pair (the other one on the next pair, swapped every pass), so that the machine's drift, larger
here than the differences, falls on both alike. Printed: mean and median thread CPU of
`FrameProcessor.process` each way, the difference, and that difference as StereoBM(13) 320×240/64
calls (timed in the same run, back to back: `bench.bench_daemon.StereoBMClock`).

- ``hsv``: the windows' and strips' HSV, `colour_inputs.hsv_into` (`service.detect.hsv_kernels`)
  against ``cv2.cvtColor`` of the rectangle as one row;
- ``mask``: a window's class mask, bounding box and opening/closing,
  `colour._window_contours` (`mask_kernels.class_mask_crop`) against ``cv2.inRange``,
  ``cv2.boundingRect`` and `mask_kernels.open_close` (tests/oracles/detect_reference.py's `_blob_contours`);
- ``motion``: the motion view, its contrast and its smoothed view, `motion.motion_views`
  (`motion_kernels.reduce_contrast_smooth`) against `reduce_view`, ``cv2.meanStdDev`` and
  ``cv2.GaussianBlur`` (the smoothing within a few ulp: not bit for bit);
- ``near``: the too-close test, `obstacles.too_close_cells` with `any_set` against ``ndarray.any``;
- ``all``: the four together.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from bench.timing import demo_daemon_pairs


def _replaced() -> dict:
    """Per name: (module, attribute, the calls it replaced as a function of the same signature)."""
    import service.daemon.colour_inputs as colour_inputs
    import service.daemon.obstacles as obstacles
    import service.detect.colour as colour
    import service.stereo.motion as motion
    from service.detect.classes import colour_mask
    from tests.oracles import detect_reference

    def hsv_before(bgr, hsv, x0, y0, x1, y1):
        x0, y0 = max(0, int(x0)), max(0, int(y0))
        x1, y1 = min(bgr.shape[1], int(x1)), min(bgr.shape[0], int(y1))
        if x1 <= x0 or y1 <= y0:
            return
        block = np.ascontiguousarray(bgr[y0:y1, x0:x1])
        hsv[y0:y1, x0:x1] = cv2.cvtColor(block.reshape(1, -1, 3), cv2.COLOR_BGR2HSV).reshape(block.shape)

    def mask_before(hsv, colour_class, window):
        x0, y0, x1, y1 = window
        return detect_reference._blob_contours(colour_mask(hsv[y0:y1, x0:x1], colour_class), origin=(x0, y0))

    def motion_before(grey, scale):
        small = motion.reduce_view(grey, scale)
        return small, float(cv2.meanStdDev(small)[1][0, 0]), cv2.GaussianBlur(small, (0, 0), motion.SMOOTH_SIGMA)

    def near_before(near, step, half, *, geometry, shape, max_disparity):
        if not near.any():
            return np.empty(0, np.int64), np.empty(0, np.int64)
        floor = (
            None
            if geometry is None
            else obstacles._floor_too_near(geometry, near.shape, step, half, shape, max_disparity)
        )
        near = np.ascontiguousarray(near, np.bool_)
        cells = near if floor is None else floor
        return obstacles._chain_kernels.too_close_cells(near, cells, floor is not None, obstacles.TOO_CLOSE_MIN_CELLS)

    return {
        "hsv": (colour_inputs, "hsv_into", hsv_before),
        "mask": (colour, "_window_contours", mask_before),
        "motion": (motion, "motion_views", motion_before),
        "near": (obstacles, "too_close_cells", near_before),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=300)
    parser.add_argument("--passes", type=int, default=4)
    parser.add_argument("--gap-ms", type=float, default=30.0)
    parser.add_argument("--only", nargs="+", choices=("hsv", "mask", "motion", "near", "all"), default=None)
    args = parser.parse_args(argv)
    daemon, pairs = demo_daemon_pairs(args.pairs)
    processor = daemon.processor
    table = _replaced()
    now = {name: getattr(module, attr) for name, (module, attr, _) in table.items()}
    from bench.bench_daemon import StereoBMClock, floor_pair

    clock = StereoBMClock(floor_pair())
    for name in args.only or ("hsv", "mask", "motion", "near", "all"):
        names = list(table) if name == "all" else [name]

        def use(replacement: bool) -> None:
            for n in names:
                module, attr, before = table[n]
                setattr(module, attr, now[n] if replacement else before)

        for replacement in (False, True):  # both ways loaded and warm before timing
            use(replacement)
            for pair in pairs[:40]:
                processor.process(pair)
        times = {False: [], True: []}
        for k in range(args.passes):
            processor.colour.reset()
            for i, pair in enumerate(pairs):
                replacement = (i + k) % 2 == 1
                use(replacement)
                time.sleep(args.gap_ms / 1e3)
                start = time.thread_time_ns()
                processor.process(pair)
                times[replacement].append(time.thread_time_ns() - start)
        use(True)
        bm_ms = 1e3 * min(clock.measure_batch() for _ in range(5))
        before, after = (np.array(times[r]) / 1e6 for r in (False, True))
        delta = before.mean() - after.mean()
        print(
            f"{name:7s} process paced: the calls replaced {before.mean():.3f} ms (median {np.median(before):.3f}), "
            f"the compiled call {after.mean():.3f} ms (median {np.median(after):.3f}): "
            f"{1e3 * delta:.0f} µs a pair saved = {delta / bm_ms:.3f} StereoBM calls "
            f"(StereoBM {bm_ms:.2f} ms; {len(before)} pairs each way)",
            flush=True,
        )
    os._exit(0)  # Zenoh's and numba's teardown is slow; nothing is left open


if __name__ == "__main__":
    main()
