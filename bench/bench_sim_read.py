"""The demo's frame source alone: thread CPU of `SimSource.read` on the stored YUYV loop.

    .venv/bin/python -m bench.bench_sim_read [--pairs 450]

The demo's source (`service.io.cameras.sim.open_source`: the loop stored on disk, read a pair at
a time) paced at its 30 fps as the daemon reads it, then unpaced; in the paced pass the part spent
in `SimSource._pair` (the file's read and the conversion) and in the pacing's sleep. StereoBM(13)
320×240/64 on a rendered floor pair, timed in the same run, for scale.
"""

from __future__ import annotations

import argparse
import time

import cv2

from bench.bench_daemon import StereoBMClock, floor_pair
from service.core.config import load_config
from service.daemon.assemble import assemble
from service.io.cameras.sim import open_source


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=450, help="pairs read paced (and 2.7 times as many unpaced)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    clock = StereoBMClock(floor_pair())
    config = load_config(None, ["serial.url=loop://"], demo=True)
    source = open_source(config.cameras, sim=assemble(config).sim)
    for _ in range(30):
        source.read(1.0)
    spent = {"pair": 0.0, "sleep": 0.0}
    pair_of, sleep = source._pair, time.sleep

    def timed(fn, key):
        def call(*args):
            t = time.thread_time()
            try:
                return fn(*args)
            finally:
                spent[key] += time.thread_time() - t

        return call

    source._pair = timed(pair_of, "pair")
    time.sleep = timed(sleep, "sleep")  # the pacing's (`Pacer.wait_until`)
    try:
        t = time.thread_time()
        for _ in range(args.pairs):
            source.read(0.1)
        paced = (time.thread_time() - t) / args.pairs
    finally:
        time.sleep = sleep
        source._pair = pair_of
    source.fps, source._period_ns = 0, 0
    unpaced_n = int(2.7 * args.pairs)
    t = time.thread_time()
    for _ in range(unpaced_n):
        source.read(1.0)
    unpaced = (time.thread_time() - t) / unpaced_n
    source.close()
    bm_ms = 1e3 * min(clock.measure_batch() for _ in range(5))
    n, ms = args.pairs, 1e3
    print(
        f"read paced {ms * paced:.3f} ms/pair ({ms * paced / bm_ms:.3f} StereoBM; "
        f"_pair {ms * spent['pair'] / n:.3f}, sleep {ms * spent['sleep'] / n:.3f}), "
        f"unpaced {ms * unpaced:.3f} ms/pair ({ms * unpaced / bm_ms:.3f} StereoBM)"
    )
    print(f"StereoBM(13) 320x240/64 {bm_ms:.2f} ms (thread CPU, best of 5 batches of 10, same run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
