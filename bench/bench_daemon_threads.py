"""Where the demo daemon's CPU goes: per thread, and the main thread's loop split up.

    .venv/bin/python -m bench.bench_daemon_threads [--warmup 22] [--seconds 12] [--set key=value ...]

Runs the `ranging serve --demo` daemon in this process (`Daemon.setup` + `Daemon.run`, the
demo's pseudo-terminal serial link, Zenoh peer on a free loopback port) with a Zenoh subscriber
to ``ranging/**`` in a child process (so the daemon's Zenoh threads do the work they do when
someone listens). After ``--warmup`` s it measures ``--seconds`` s: CPU of every thread from
``/proc/self/task/*/schedstat`` (ns on CPU, kernel time included) in ms per processed pair, named
by Python's thread names (native threads by their ``comm``: Zenoh's ``tx-0``/``net-0``; an
unnamed ``python`` one is a library's pool), and in the main thread the CPU of
``FrameProcessor.process``, the source's ``read`` (the sim's JPEG decode) and the loop's work on
each pair between two reads (the processor, messages, Zenoh puts and serial frames, the 1 Hz
status: `bench.timing.CpuTimers.time_loop`). Each figure also as a ratio to one OpenCV StereoBM(13)
320×240/64 call timed in the same run, after the window.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from bench.timing import CpuTimers, interpreter

SUBSCRIBER = """
import os, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("connect/endpoints", '["tcp/127.0.0.1:%s"]' % sys.argv[1])
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
n = [0]
sub = s.declare_subscriber("ranging/**", lambda sample: n.__setitem__(0, n[0] + 1))
time.sleep(float(sys.argv[2]))
print("subscriber received", n[0], "samples", flush=True)
os._exit(0)  # zenoh's runtime can take seconds to tear down
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_ns() -> dict[int, int]:
    out = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            out[int(task.name)] = int((task / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--warmup", type=float, default=22.0, help="seconds before the window (past the sim's first loop pass)"
    )
    parser.add_argument("--seconds", type=float, default=12.0, help="measurement window")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="extra --set for the daemon")
    args = parser.parse_args()

    from service.core.config import load_config
    from service.daemon.loop import Daemon

    port = _free_port()
    config = load_config(None, [f'zenoh.listen=["tcp/127.0.0.1:{port}"]'] + args.overrides, demo=True)
    daemon = Daemon(config, announce=lambda line: None)
    daemon.setup()
    timers = CpuTimers()
    timers.enabled = False  # on in the measurement window only
    timers.wrap(daemon.processor, "process")
    timers.time_loop(daemon.source)
    result: dict = {}

    def controller() -> None:
        time.sleep(args.warmup)
        result.update(a=_cpu_ns(), t0=time.monotonic(), f0=daemon.counts["frames"])
        timers.enabled = True
        time.sleep(args.seconds)
        timers.enabled = False
        result.update(
            b=_cpu_ns(),
            t1=time.monotonic(),
            f1=daemon.counts["frames"],
            names={t.native_id: t.name for t in threading.enumerate()},
        )
        daemon.request_stop()

    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(port), str(args.warmup + args.seconds + 2)])
    threading.Thread(target=controller, name="bench-controller", daemon=True).start()
    main_tid = threading.get_native_id()
    daemon.run(install_signals=False)
    frames = result["f1"] - result["f0"]
    elapsed = result["t1"] - result["t0"]
    from bench.bench_daemon import StereoBMClock, floor_pair

    bm_ms = 1e3 * min(StereoBMClock(floor_pair()).measure_batch() for _ in range(5))  # the scale, same run
    print(f"window {elapsed:.1f} s, {frames} pairs ({frames / elapsed:.1f} per s)")
    rows, total = [], 0.0
    for tid, ns in result["b"].items():
        ms = (ns - result["a"].get(tid, 0)) / 1e6 / max(frames, 1)
        total += ms
        try:
            comm = (Path("/proc/self/task") / str(tid) / "comm").read_text().strip()
        except OSError:
            comm = "?"
        name = "main" if tid == main_tid else result["names"].get(tid, f"native:{comm}")
        if name != "bench-controller" and ms >= 0.005:
            rows.append((ms, name))
    for ms, name in sorted(rows, reverse=True):
        print(f"  {name:30s} {ms:6.3f} ms/pair ({ms / bm_ms:.3f} StereoBM)")
    print(
        f"  all threads                    {total:6.3f} ms/pair = "
        f"{100 * total * frames / elapsed / 1e3:.1f} % of a core ({total / bm_ms:.3f} StereoBM calls a pair)"
    )
    acc, calls = timers.seconds, timers.calls
    for key in ("loop", "process", "source.read"):
        ms = 1e3 * acc[key] / max(frames, 1)
        print(f"  main: {key:12s} {ms:6.3f} ms/pair ({calls[key]} calls; {ms / bm_ms:.3f} StereoBM)")
    ms = 1e3 * (acc["loop"] - acc["process"]) / max(frames, 1)
    print(f"  main: loop - process {ms:6.3f} ms/pair ({ms / bm_ms:.3f} StereoBM)")
    print(f"StereoBM(13) 320x240/64 {bm_ms:.2f} ms (thread CPU, best of 5 batches of 10, after the window)")
    print(f"interpreter {interpreter()}")
    sys.stdout.flush()
    sub.wait(timeout=30)
    os._exit(0)  # Zenoh's and numba's teardown is slow; everything is closed


if __name__ == "__main__":
    main()
