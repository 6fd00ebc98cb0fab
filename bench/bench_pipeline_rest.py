"""CPU per demo pair of the daemon's per-pair work outside colour detection and the matcher.

    .venv/bin/python bench/bench_pipeline_rest.py [--pairs 200] [--repeats 3]

Sets the demo daemon up (``serial.url=loop://``, Zenoh on a free loopback port), renders/decodes
``--pairs`` sim pairs first, then calls ``Daemon._handle`` on them ``--repeats`` times with
per-function CPU timers (``time.thread_time``). Prints per pair: ``FrameProcessor.process``,
``detect.detect_colour``, the matcher (``FrameProcessor._disparity``), REST = process minus those
two (rectify, colour conversions, rim match, fusion, obstacles, sectors), ``_handle`` minus
``process`` (messages, Zenoh puts, serial frames), and the functions inside REST. Timings
depend on the machine's load: compare runs made one after the other.
"""

from __future__ import annotations

import argparse
import collections
import functools
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    import cv2

    from service.core.config import load_config
    from service.core.model import StereoPair
    from service.daemon.loop import Daemon
    from service.detect import colour as detect
    from service.fusion import estimate as fusion
    from service.fusion import sectors

    cv2.setNumThreads(1)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = load_config(None, [f'zenoh.listen=["tcp/127.0.0.1:{port}"]', "serial.url=loop://"], demo=True)
    daemon = Daemon(config, announce=lambda line: None)
    daemon.setup()
    try:
        proc = daemon.processor
        pairs = [daemon.sim.pair(i) for i in range(args.pairs)]
        acc: dict[str, float] = collections.defaultdict(float)

        def wrap(owner, name):
            f = getattr(owner, name)

            @functools.wraps(f)
            def timed(*a, **k):
                t = time.thread_time()
                try:
                    return f(*a, **k)
                finally:
                    acc[name] += time.thread_time() - t

            setattr(owner, name, timed)

        for owner, names in (
            (detect, ["detect_colour"]),
            (fusion, ["rim_disparity", "estimate_object"]),
            (sectors, ["obstacle_points", "sector_scan"]),
            (type(proc), ["_disparity", "process", "_obstacles", "_right_hsv", "_plausible", "_ball_disparity_range"]),
            (type(daemon), ["_handle"]),
        ):
            for name in names:
                wrap(owner, name)
        n = len(pairs)
        for rep in range(args.repeats):
            acc.clear()
            for i, (left, right, truth) in enumerate(pairs):
                daemon._handle(StereoPair(left, right, time.time_ns(), time.monotonic_ns(), i, truth=truth))
            rest = acc["process"] - acc["detect_colour"] - acc["_disparity"]
            print(
                f"run {rep}: process {1e3 * acc['process'] / n:.3f}, "
                f"detect_colour {1e3 * acc['detect_colour'] / n:.3f}, "
                f"matcher {1e3 * acc['_disparity'] / n:.3f}, REST {1e3 * rest / n:.3f}, "
                f"_handle - process {1e3 * (acc['_handle'] - acc['process']) / n:.3f} ms/pair"
            )
        inner = [k for k in acc if k not in ("process", "_handle", "detect_colour", "_disparity")]
        print(
            "inside REST (last run): "
            + ", ".join(f"{k} {1e3 * acc[k] / n:.3f}" for k in sorted(inner, key=lambda k: -acc[k]))
            + " ms/pair"
        )
    finally:
        daemon._shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
