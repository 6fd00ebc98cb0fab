"""CPU per pair of the colour inputs (detection, the left and right HSV, the rim match) with the
whole view searched every pair or in tracked windows between full passes.

    .venv/bin/python -m bench.bench_colour_windows [--pairs 300] [--repeats 3] [--scan-every 8]

The demo's daemon parts (``ranging serve --demo``'s config: the sim's rig, its floor, two orange
balls) and ``--pairs`` consecutive sim pairs; two `FrameProcessor`s on the same pairs, one with
``colour_scan_every = 1`` (the whole view every pair, as before windows) and one with
``--scan-every``, each pair processed by both in alternating order. Timed (``time.thread_time``):
`ColourInputs.inputs` (everything colour in `FrameProcessor.process`) and the whole ``process``,
best of ``--repeats`` passes over the pairs; OpenCV StereoBM(13) 320×240/64 batches between them
(`bench.bench_daemon.StereoBMClock`) for the ratio (bench/README.md). Also prints how the pairs
were searched (full, windowed, unsure: windows redone in full) and whether the two processors'
detections and ball distances agree.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scan-every", type=int, default=8)
    args = parser.parse_args(argv)
    if args.pairs < 2 or args.repeats < 1 or args.scan_every < 1:
        print("--pairs must be at least 2, --repeats and --scan-every positive", file=sys.stderr)
        return 2

    import cv2

    from bench.bench_daemon import StereoBMClock, floor_pair
    from service.core.config import load_config
    from service.core.model import StereoPair
    from service.daemon.assemble import assemble

    cv2.setNumThreads(1)
    parts = assemble(load_config(None, ["serial.url=loop://"], demo=True))
    pairs = [parts.sim.pair(k)[:2] for k in range(args.pairs)]
    procs = {}
    for n in (1, args.scan_every):
        proc = dataclasses.replace(parts, settings=dataclasses.replace(parts.settings, colour_scan_every=n)).processor()
        proc.warm_up()
        procs[n] = proc
    names = {1: "every pair in full", args.scan_every: f"full every {args.scan_every}"}
    clock = StereoBMClock(floor_pair())
    spent = {n: {"inputs": 0.0, "process": 0.0} for n in procs}

    def timed(n, call):
        def run(*a, **kw):
            t0 = time.thread_time()
            try:
                return call(*a, **kw)
            finally:
                spent[n]["inputs"] += time.thread_time() - t0

        return run

    for n, proc in procs.items():
        proc.colour.inputs = timed(n, proc.colour.inputs)
    best = {n: {"inputs": float("inf"), "process": float("inf")} for n in procs}
    worst_px, worst_rel, differ, balls = 0.0, 0.0, 0, 0
    frame = 0
    for rep in range(args.repeats):
        for s in spent.values():
            s.update(inputs=0.0, process=0.0)
        for k, (left, right) in enumerate(pairs):
            order = list(procs) if k % 2 == 0 else list(procs)[::-1]
            got = {}
            for n in order:
                t0 = time.thread_time()
                got[n] = procs[n].process(StereoPair(left, right, 0, 0, frame))
                spent[n]["process"] += time.thread_time() - t0
            frame += 1
            if k % 50 == 0:
                clock.measure_batch()
            if rep == 0 and len(procs) == 2:
                a, b = (got[n] for n in procs)
                da = sorted(a.detections, key=lambda d: d.u)
                db = sorted(b.detections, key=lambda d: d.u)
                ea = sorted((e for e in a.estimates if e.label == "ball"), key=lambda e: e.u)
                eb = sorted((e for e in b.estimates if e.label == "ball"), key=lambda e: e.u)
                balls += len(eb)
                if len(da) != len(db) or len(ea) != len(eb):
                    differ += 1
                    continue
                for x, y in zip(da, db):
                    worst_px = max(worst_px, abs(x.u - y.u), abs(x.v - y.v))
                for x, y in zip(ea, eb):
                    worst_rel = max(worst_rel, abs(x.distance_m - y.distance_m) / y.distance_m)
        for n in procs:
            for key in ("inputs", "process"):
                best[n][key] = min(best[n][key], 1e3 * spent[n][key] / len(pairs))
    bm = clock.best_ms
    print(f"{args.pairs} consecutive demo pairs, best of {args.repeats}; StereoBM(13) 320x240/64 {bm:.3f} ms")
    for n, proc in procs.items():
        b = best[n]
        print(
            f"{names[n]:>20}: colour inputs {b['inputs']:.3f} ms ({b['inputs'] / bm:.3f} StereoBM), "
            f"process {b['process']:.3f} ms ({b['process'] / bm:.3f} StereoBM); passes {proc.colour.passes}"
        )
    if len(procs) == 2:
        one, many = (best[n] for n in procs)
        print(
            f"windows save {one['inputs'] - many['inputs']:.3f} ms a pair of the colour inputs "
            f"(ratio {many['inputs'] / one['inputs']:.3f}), {(one['inputs'] - many['inputs']) / bm:.3f} StereoBM calls"
        )
        print(
            f"agreement (first pass, {balls} ball estimates): {differ} pairs differ in count; largest detection "
            f"|u, v| difference {worst_px:.2e} px, ball distance {100 * worst_rel:.2e} %"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
