"""Process CPU per pair of the demo's serial path alone: `SerialLink` on the demo's `PtyRelay`.

    .venv/bin/python -m bench.bench_serial_path [--pairs 300] [--runs 3] [--api pair|batch]

Opens the demo's pseudo-terminal pair (`service.io.pty_relay.PtyRelay`, its user side unread, as
when nobody listens) and a `firmware_link.link.SerialLink` on its service side, then sends a pair's
objects (three) and sectors (sixteen) frames 30 times a second as the daemon's loop does (one
`SerialLink.send_pair` call; ``--api batch``: `send_objects` and `send_sectors` in one
`SerialLink.batch`, as the daemon did before), sleeping between pairs; prints the whole process's
CPU (user + system, every thread: the caller's, the link's writer and reader, the relay) per pair,
each run and the best.
"""

from __future__ import annotations

import argparse
import resource
import time


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=300)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--api", choices=("pair", "batch"), default="pair", help="send_pair (the daemon's) or batch")
    args = parser.parse_args()

    from firmware_link.link import SerialLink
    from service.io.pty_relay import PtyRelay

    objects = [[1, 1, 1234, -500, 80], [2, 2, 2234, 500, 70], [3, 0, 800, 1500, 60]]
    best = float("inf")
    for run in range(args.runs):
        relay = PtyRelay()
        link = SerialLink(relay.service_path)
        link.start()
        time.sleep(0.3)
        start_s, cpu0 = time.monotonic(), _cpu_s()
        for k in range(args.pairs):
            if args.api == "pair":
                link.send_pair(objects, (-4000, 500, [1000 + k % 7] * 16), k)
            else:
                with link.batch():
                    link.send_objects(objects, k)
                    link.send_sectors(-4000, 500, [1000 + k % 7] * 16, k)
            time.sleep(max(0.0, start_s + (k + 1) / 30.0 - time.monotonic()))
        ms = 1e3 * (_cpu_s() - cpu0) / args.pairs
        sent = link.stats()["frames_sent"]
        link.close()
        relay.close()
        best = min(best, ms)
        print(f"run {run}: {ms:.3f} ms of process CPU a pair ({sent} frames sent)")
    print(f"best {best:.3f} ms a pair")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
