"""CPU per pair of the colour inputs (detection, the left and right HSV, the rim match) and the
balls' distance error, with the whole view searched every pair or in tracked windows between full
passes, and with the YUYV views' chroma repeated (OpenCV) or interpolated where it is read.

    .venv/bin/python -m bench.bench_colour_windows [--pairs 600] [--repeats 3] [--scan-every 8]

The demo's daemon parts (``ranging serve --demo``'s config: the sim's rig, its floor, two orange
balls) and ``--pairs`` consecutive pairs of its sim camera as the daemon reads them (YUYV, the
stamps; `service.sim.source.SimSource` unpaced); four `FrameProcessor`s on the same pairs, in
turn: ``colour_scan_every`` 1 (the whole view every pair, as before windows) and ``--scan-every``,
each with ``colour_chroma`` off and on. Timed (``time.thread_time``): `ColourInputs.inputs`
(everything colour in `FrameProcessor.process`) and the whole ``process``, best of ``--repeats``
passes over the pairs; OpenCV StereoBM(13) 320×240/64 batches between them
(`bench.bench_daemon.StereoBMClock`) for the ratio (bench/README.md). The distance error is
bench_daemon's: per true ball the estimate nearest in distance, |error| / true distance; also how
the pairs were searched and how far each way's detections are from the full pass's.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scan-every", type=int, default=8)
    args = parser.parse_args(argv)
    if args.pairs < 2 or args.repeats < 1 or args.scan_every < 2:
        print("--pairs must be at least 2, --repeats positive, --scan-every at least 2", file=sys.stderr)
        return 2

    import cv2
    import numpy as np

    from bench.bench_daemon import StereoBMClock, floor_pair
    from bench.timing import demo_sim_pairs

    cv2.setNumThreads(1)
    parts, pairs = demo_sim_pairs(args.pairs, timeout_s=5.0)
    ways = [(1, False), (args.scan_every, False), (1, True), (args.scan_every, True)]
    procs = {}
    for n, chroma in ways:
        settings = dataclasses.replace(parts.settings, colour_scan_every=n, colour_chroma=chroma)
        procs[n, chroma] = dataclasses.replace(parts, settings=settings).processor()
        procs[n, chroma].warm_up()
    clock = StereoBMClock(floor_pair())
    spent = {w: {"inputs": 0.0, "process": 0.0} for w in ways}

    def timed(w, call):
        def run(*a, **kw):
            t0 = time.thread_time()
            try:
                return call(*a, **kw)
            finally:
                spent[w]["inputs"] += time.thread_time() - t0

        return run

    for w, proc in procs.items():
        proc.colour.inputs = timed(w, proc.colour.inputs)
    best = {w: {"inputs": float("inf"), "process": float("inf")} for w in ways}
    errors = {w: [] for w in ways}
    off_px = {w: 0.0 for w in ways}
    differ = {w: 0 for w in ways}
    for rep in range(args.repeats):
        for s in spent.values():
            s.update(inputs=0.0, process=0.0)
        for k, pair in enumerate(pairs):
            pair = dataclasses.replace(pair, frame=rep * len(pairs) + k)
            order = ways if k % 2 == 0 else ways[::-1]
            got = {}
            for w in order:
                t0 = time.thread_time()
                got[w] = procs[w].process(pair)
                spent[w]["process"] += time.thread_time() - t0
            if k % 50 == 0:
                clock.measure_batch()
            if rep:
                continue
            for w in ways:
                balls = [e for e in got[w].estimates if e.label == "ball"]
                for t in pair.truth or ():
                    if balls:
                        b = min(balls, key=lambda e: abs(e.distance_m - t.distance_m))
                        errors[w].append(100.0 * abs(b.distance_m - t.distance_m) / t.distance_m)
                ref = sorted(got[(1, w[1])].detections, key=lambda d: d.u)
                mine = sorted(got[w].detections, key=lambda d: d.u)
                if len(ref) != len(mine):
                    differ[w] += 1
                    continue
                for x, y in zip(mine, ref):
                    off_px[w] = max(off_px[w], abs(x.u - y.u), abs(x.v - y.v))
        for w in ways:
            for key in ("inputs", "process"):
                best[w][key] = min(best[w][key], 1e3 * spent[w][key] / len(pairs))
    bm = clock.best_ms
    print(f"{args.pairs} consecutive demo pairs (YUYV), best of {args.repeats}; StereoBM(13) 320x240/64 {bm:.3f} ms")
    for w in ways:
        b = best[w]
        e = errors[w]
        name = f"{'full every pair' if w[0] == 1 else f'full every {w[0]}'}, chroma {'interp.' if w[1] else 'repeated'}"
        print(
            f"{name:>34}: colour inputs {b['inputs']:.3f} ms ({b['inputs'] / bm:.3f} StereoBM), "
            f"process {b['process']:.3f} ms ({b['process'] / bm:.3f}); error median {np.median(e):.3f} %, "
            f"p90 {np.percentile(e, 90):.3f} ({len(e)} sightings); passes {procs[w].colour.passes}"
        )
        if w[0] != 1:
            print(
                f"{'':>34}  against the full pass: {differ[w]} pairs differ in count, largest |u, v| {off_px[w]:.2e} px"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
