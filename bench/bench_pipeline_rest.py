"""CPU per demo pair of the daemon's per-pair work outside colour detection and the matcher.

    .venv/bin/python -m bench.bench_pipeline_rest [--pairs 200] [--repeats 3] [--set key=value ...]

Sets the demo daemon up (``serial.url=loop://``, Zenoh on a free loopback port), renders
``--pairs`` sim pairs first, then runs the daemon's loop (`Daemon.run`) on them ``--repeats``
times over (`bench.timing.ReplaySource`, as fast as it reads them) with CPU timers
(``time.thread_time``) on public calls (`bench.timing.CpuTimers`). Prints per pair:
``FrameProcessor.process``, ``detect.detect_colour``, the matcher (`service.stereo.matcher`'s
``validate_pair`` + ``cbma_stages``, or ``disparity`` for OpenCV's), REST = process minus those
two (rectify, colour conversions, rim match, fusion, obstacles, sectors), the loop minus
``process`` (messages, Zenoh puts, serial frames; the 1 Hz status), and the calls inside REST
that ``process`` makes: the fusion's (``rim_disparity``, ``estimate_object``), the obstacles' and
sectors' in `service.daemon.obstacles` (`INSIDE_REST`; ``scan`` holds ``sectors.sector_scan``) and
``ObstacleTracker.update`` ("other": the rest of it — rectification, colour conversions, the
plausibility and disparity-range checks, the colour objects' tracker). Timings depend on the
machine's load: compare runs made one after the other.
"""

from __future__ import annotations

import argparse
import socket

from bench.timing import CpuTimers, ReplaySource

# the public calls of `FrameProcessor.process` timed inside REST, by owner (none nested in another)
OBSTACLE_CALLS = (
    "too_close_cells",
    "grid_points",
    "cluster",
    "below_band",
    "surfaces",
    "grid_obstacles",
    "too_close_objects",
    "obstacle_estimate",
    "scan",
)
FUSION_CALLS = ("rim_disparity", "estimate_object")
INSIDE_REST = (*FUSION_CALLS, *OBSTACLE_CALLS, "ObstacleTracker.update")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="extra --set for the demo")
    args = parser.parse_args()

    import cv2

    from service.core.config import load_config
    from service.daemon import obstacles
    from service.daemon.loop import Daemon
    from service.daemon.processor import FrameProcessor
    from service.detect import colour as detect
    from service.detect.obstacles import ObstacleTracker
    from service.fusion import estimate as fusion
    from service.stereo import matcher as stereo

    cv2.setNumThreads(1)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    overrides = [f'zenoh.listen=["tcp/127.0.0.1:{port}"]', "serial.url=loop://", *args.overrides]
    config = load_config(None, overrides, demo=True)
    daemon = Daemon(config, announce=lambda line: None)
    daemon.setup()
    pairs = [daemon.sim.pair(i) for i in range(args.pairs)]
    timers = CpuTimers()
    for owner, names in (
        (detect, ["detect_colour"]),
        (fusion, FUSION_CALLS),
        (obstacles, OBSTACLE_CALLS),
        (FrameProcessor, ["process"]),
    ):
        for name in names:
            timers.wrap(owner, name)
    timers.wrap(ObstacleTracker, "update", key="ObstacleTracker.update")
    for name in ("validate_pair", "cbma_stages", "disparity"):
        timers.wrap(stereo, name, key="matcher")
    n = len(pairs)
    acc = timers.seconds

    def report(rep: int) -> None:
        rest = acc["process"] - acc["detect_colour"] - acc["matcher"]
        print(
            f"run {rep}: process {1e3 * acc['process'] / n:.3f}, "
            f"detect_colour {1e3 * acc['detect_colour'] / n:.3f}, "
            f"matcher {1e3 * acc['matcher'] / n:.3f}, REST {1e3 * rest / n:.3f}, "
            f"loop - process {1e3 * (acc['loop'] - acc['process']) / n:.3f} ms/pair"
        )
        if rep == args.repeats - 1:
            inner = {k: acc[k] for k in INSIDE_REST}
            inner["other"] = rest - sum(inner.values())
            print(
                "inside REST (last run): "
                + ", ".join(f"{k} {1e3 * v / n:.3f}" for k, v in sorted(inner.items(), key=lambda kv: -kv[1]))
                + " ms/pair"
            )
        timers.clear()

    daemon.source.close()  # the sim source set-up opened: the prepared pairs replace it
    daemon.source = ReplaySource(pairs, repeats=args.repeats, stop=daemon.request_stop, on_pass=report)
    timers.time_loop(daemon.source)
    daemon.run(install_signals=False)  # closes the daemon's parts when the replay ends
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
