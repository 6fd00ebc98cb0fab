"""The camera's pixel format alone: what reading a pair costs, and what the matcher sees, per format.

    .venv/bin/python -m bench.bench_frame_path [--frames 600]

The demo's rig (`service.daemon.assemble`) played by `SimSource` once per ``cameras.format``:
``mjpg`` (its loop kept as JPEG q90, decoded per pair: what the demo served before issue 20) and
``yuyv`` (kept as a YUYV camera delivers it, its frames without the MJPEG artefacts of the other;
the BGR views converted, the Y planes the grey views).
Each source renders the loop once in this process, then a second pass is timed: ``read`` (thread
CPU of `SimSource.read`, pacing off) and the processor (`FrameProcessor.process`) on those pairs;
the balls' ground-distance error against the sim's truth over the loop (the nearest ball estimate
to each true ball, as bench_daemon matches them). StereoBM(13) 320×240/64 on a rendered floor
pair, timed in the same run, for scale.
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


def run_format(parts, pixel_format: str, frames: int) -> dict:
    """Timings (ms per pair) and ball errors (%) of one pass over ``frames`` loop frames."""
    source = SimSource(parts.sim, fps=0, store=None, pixel_format=pixel_format)
    for _ in range(frames):  # the first pass renders and keeps them
        source.read(1.0)
    processor = parts.processor()
    processor.warm_up()
    read_s = proc_s = 0.0
    errors, found, total = [], 0, 0
    for _ in range(frames):
        t = time.thread_time()
        pair = source.read(1.0)
        read_s += time.thread_time() - t
        t = time.thread_time()
        result = processor.process(pair)
        proc_s += time.thread_time() - t
        balls = [e for e in result.estimates if e.label == "ball"]
        for truth in pair.truth or ():
            total += 1
            if not balls:
                continue
            best = min(balls, key=lambda e: abs(e.distance_m - truth.distance_m))
            err = abs(best.distance_m - truth.distance_m) / truth.distance_m
            found += err < 0.2
            errors.append(100.0 * err)
    source.close()
    return {
        "read": 1e3 * read_s / frames,
        "process": 1e3 * proc_s / frames,
        "median": float(np.median(errors)) if errors else float("nan"),
        "p90": float(np.percentile(errors, 90)) if errors else float("nan"),
        "found": found,
        "total": total,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=600, help="loop frames played (the demo's loop: 600)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    clock = StereoBMClock(floor_pair())
    rows = {}
    for fmt in ("mjpg", "yuyv"):  # the rig of each: a YUYV camera's frames carry no MJPEG artefacts
        parts = assemble(load_config(None, ["serial.url=loop://", f"cameras.format={fmt}"], demo=True))
        rows[fmt] = run_format(parts, "jpeg" if fmt == "mjpg" else "yuyv", args.frames)
    bm_ms = 1e3 * min(clock.measure_batch() for _ in range(5))
    for name, r in rows.items():
        print(
            f"{name}   read {r['read']:.3f} ms/pair ({r['read'] / bm_ms:.2f} StereoBM), process {r['process']:.2f} ms; "
            f"ball distance error median {r['median']:.2f} %, p90 {r['p90']:.2f} %, found {r['found']}/{r['total']}"
        )
    print(f"StereoBM(13) 320x240/64 {bm_ms:.2f} ms (thread CPU, best of 5 batches of 10, same run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
