"""CPU per demo pair of the daemon's stages outside the matcher and the colour inputs, on the pairs
as the demo's source serves them (YUYV, the right view 10 ms after the left, turning now and then).

    .venv/bin/python -m bench.bench_rest_stages [--pairs 360] [--repeats 4]

Sets the demo daemon up (``serial.url=loop://``, Zenoh on a free loopback port), takes the sim's
first ``--pairs`` pairs as `bench.bench_motion.DemoFrames` serves them (each view converted from its
YUYV bytes when asked for: the skew compensation runs as in the demo), then runs the daemon's loop
(`Daemon.run`) over them ``--repeats`` times (the first pass a warm-up) with CPU timers
(``time.thread_time``, `bench.timing.CpuTimers`) on public calls: the skew compensation
(`SkewCompensation.apply`), the obstacles' and sectors' functions (`service.daemon.obstacles`),
the floor watch, the fusion (``estimate_object``), the messages, the Zenoh puts and serial frames,
``FrameProcessor.process`` and the loop (`CpuTimers.time_loop`: from a read's return to the next).
"REST" is ``process`` less the matcher (``validate_pair`` + ``cbma_stages``) and the colour inputs
(`ColourInputs.inputs`); "publish" the loop less ``process``. Each figure is ms a pair and its
ratio to one OpenCV StereoBM(13) 320×240/64 call timed in the same run (on a demo pair, best of
10 batches of 10 between the passes). Timers add ≈ 1 µs a call. Compare runs one after the other.
"""

from __future__ import annotations

import argparse
import os
import time

from bench.timing import CpuTimers, demo_daemon

OBSTACLE_CALLS = (
    "too_close_cells",
    "grid_points",
    "cluster",
    "below_band",
    "surfaces",
    "grid_obstacles",
    "too_close_objects",
    "subset",
    "scan",
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=360)
    parser.add_argument("--repeats", type=int, default=4, help="passes over the pairs, the first a warm-up (>= 2)")
    args = parser.parse_args()
    if args.repeats < 2 or args.pairs < 1:
        parser.error("--repeats must be >= 2 (the first pass only warms up) and --pairs >= 1")

    import cv2

    from bench.bench_motion import DemoFrames
    from firmware_link.link import SerialLink
    from service.daemon import obstacle_chain, obstacles
    from service.daemon.colour_inputs import ColourInputs
    from service.daemon.floor_watch import FloorWatch
    from service.daemon.motion import SkewCompensation
    from service.daemon.processor import FrameProcessor
    from service.fusion import estimate, sectors
    from service.io.zenoh_io import ZenohOutput
    from service.stereo import matcher
    from service.wire import messages

    daemon = demo_daemon()
    frames = DemoFrames(daemon, args.pairs)
    timers = CpuTimers()
    for owner, names in (
        (obstacles, OBSTACLE_CALLS),
        (obstacle_chain, ("matched_blocks", "points_chain")),
        (sectors, ("sector_scan",)),
        (estimate, ("estimate_object",)),
        (SkewCompensation, ("apply", "for_pair", "right_view")),
        (FloorWatch, ("update",)),
        (FrameProcessor, ("process",)),
        (ColourInputs, ("inputs",)),
        (messages, ("objects_message", "sectors_message", "serial_objects", "serial_sectors")),
        (ZenohOutput, ("publish_objects", "publish_sectors", "publish_truth")),
        (SerialLink, ("send_objects", "send_sectors")),
    ):
        for name in names:
            timers.wrap(owner, name, key=f"{getattr(owner, '__name__', '').rpartition('.')[2]}.{name}")
    for name in ("validate_pair", "cbma_stages"):
        timers.wrap(matcher, name, key="matcher")
    bm = cv2.StereoBM_create(numDisparities=64, blockSize=13)
    sample = frames.pair(args.pairs // 2)
    greys = (cv2.cvtColor(sample.left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(sample.right, cv2.COLOR_BGR2GRAY))
    n = args.pairs
    runs = []

    def stereo_bm_s() -> float:
        best = float("inf")
        for _ in range(10):
            t0 = time.thread_time()
            for _ in range(10):
                bm.compute(*greys)
            best = min(best, (time.thread_time() - t0) / 10)
        return best

    class Source:
        index = 0

        def read(self, timeout_s: float):
            if self.index and self.index % n == 0:
                if self.index > n:  # the first pass warms up
                    runs.append((dict(timers.seconds), stereo_bm_s()))
                timers.clear()
            if self.index >= n * args.repeats:
                daemon.request_stop()
                return None
            self.index += 1
            return frames.pair((self.index - 1) % n)

        def status(self) -> dict:
            return {"state": "ok", "detail": "replay of the demo's pairs", "frames": self.index}

        def close(self) -> None:
            pass

    daemon.source.close()
    daemon.source = Source()
    timers.time_loop(daemon.source)
    daemon.run(install_signals=False)
    seconds, bm_s = min(runs, key=lambda run: run[0]["FrameProcessor.process"] / run[1])  # the least loaded pass
    rows = dict(seconds)
    rows["REST"] = seconds["FrameProcessor.process"] - seconds["matcher"] - seconds["ColourInputs.inputs"]
    rows["publish (loop - process)"] = seconds["loop"] - seconds["FrameProcessor.process"]
    print(f"{len(runs)} passes of {n} pairs, the best; StereoBM(13) {1e3 * bm_s:.3f} ms")
    for key in ("loop", "FrameProcessor.process", "matcher", "ColourInputs.inputs", "REST", "publish (loop - process)"):
        print(f"  {key:34s} {1e3 * rows[key] / n:6.3f} ms/pair  {rows[key] / n / bm_s:6.3f} × StereoBM")
    for key, value in sorted(seconds.items(), key=lambda kv: -kv[1]):
        if key in ("loop", "FrameProcessor.process", "matcher", "ColourInputs.inputs"):
            continue
        print(f"    {key:32s} {1e3 * value / n:6.3f} ms/pair  {value / n / bm_s:6.3f} × StereoBM")
    os._exit(0)  # zenoh's runtime can take seconds to tear down


if __name__ == "__main__":
    raise SystemExit(main())
