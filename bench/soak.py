"""Soak: the demo (simulated rig) at its maximum rate for a while; RSS and latency over time.

Runs the real ``python -m service serve --demo`` process with ``cameras.fps=0`` (pairs as fast as
the pipeline takes them), Zenoh listening on a free loopback port, its serial pty drained as a
controller would. Every ``--every`` seconds it samples the process's RSS (/proc/<pid>/status
VmRSS), its CPU time, the pairs published, and the latency: the service's own capture→publish
median from its 1 Hz status, and capture→arrival here from each objects message's ``stamp_ns``.

Prints the samples, then the figures the reliability issue asks for:

- RSS growth after warm-up: RSS at the end minus RSS at the end of the warm-up (target ≤ 10 MB),
  with the peak and a least-squares slope (MB/min) over the post-warm-up samples;
- latency drift: the median latency of the last quarter of the run minus that of the first
  post-warm-up quarter, and its slope (ms/min).

Exit status 1 when the RSS target is missed or the latency drifts by more than
``--max-drift-ms``. Usage::

    .venv/bin/python -m bench.soak                    # 600 s, warm-up 60 s
    .venv/bin/python -m bench.soak --duration 180 --warmup 30 --json soak.json
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import zenoh

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as handle:
        fields = handle.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime + stime


def slope_per_min(xs: list[float], ys: list[float]) -> float:
    if len(xs) < 2:
        return float("nan")
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    return 60.0 * sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx else float("nan")


class Listener:
    """A Zenoh client of the service: objects arrival latencies and statuses, per sample window."""

    def __init__(self, port: int, robot: str):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.arrival_ms: list[float] = []
        self.status_latency: list[float] = []
        self.status_fps: list[float] = []
        self.objects = 0
        self.last_status: dict = {}
        self.subs = [
            self.session.declare_subscriber(f"ranging/{robot}/objects", self._objects),
            self.session.declare_subscriber(f"ranging/{robot}/status", self._status),
        ]

    def _objects(self, sample) -> None:
        now = time.time_ns()
        message = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        with self.lock:
            self.objects += 1
            self.arrival_ms.append((now - message["stamp_ns"]) / 1e6)

    def _status(self, sample) -> None:
        message = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        with self.lock:
            self.last_status = message
            if message.get("latency_ms") is not None:
                self.status_latency.append(message["latency_ms"])
            self.status_fps.append(message.get("fps") or 0.0)

    def take(self) -> tuple[list[float], list[float], list[float], int]:
        with self.lock:
            out = (self.arrival_ms, self.status_latency, self.status_fps, self.objects)
            self.arrival_ms, self.status_latency, self.status_fps = [], [], []
        return out

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


def drain(path: str, stop: threading.Event, counter: list[int]) -> None:
    """Read the demo's serial pty like a controller (else its relay discards the stale output)."""
    import serial

    try:
        port = serial.Serial(path, 115200, timeout=0.1)
    except serial.SerialException as exc:
        print(f"soak: cannot open the serial pty {path}: {exc}", file=sys.stderr)
        return
    with port:
        while not stop.is_set():
            try:
                counter[0] += len(port.read(4096))
            except (serial.SerialException, OSError):  # the service closed its end (shutting down)
                return


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=600.0, help="seconds of soak after start-up (default 600)")
    parser.add_argument(
        "--warmup", type=float, default=None, help="seconds ignored for growth (default 10%% of the duration, 30..60)"
    )
    parser.add_argument("--every", type=float, default=5.0, help="sample period, s (default 5)")
    parser.add_argument("--fps", type=float, default=0.0, help="cameras.fps (default 0: as fast as the pipeline goes)")
    parser.add_argument("--max-rss-growth-mb", type=float, default=10.0)
    parser.add_argument("--max-drift-ms", type=float, default=2.0, help="allowed change of the median latency (ms)")
    parser.add_argument("--json", metavar="FILE", help="also write the samples and the summary as JSON")
    args = parser.parse_args(argv)
    warmup = args.warmup if args.warmup is not None else min(60.0, max(30.0, 0.1 * args.duration))
    if not (args.duration > warmup > 0):
        parser.error("need --duration > --warmup > 0")

    robot = "soak"
    port = free_port()
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CACHE_HOME=str(cache))
    cmd = [
        sys.executable,
        "-m",
        "service",
        "serve",
        "--demo",
        "--set",
        f"robot_id={robot}",
        "--set",
        f"cameras.fps={args.fps:g}",
        "--set",
        f'zenoh.listen=["tcp/127.0.0.1:{port}"]',
    ]
    log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"soak-{os.getpid()}.log"
    log = open(log_path, "wb")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL)
    stop = threading.Event()
    serial_bytes = [0]
    listener = None
    samples = []
    try:
        pty_path = None
        deadline = time.monotonic() + 120
        for raw in proc.stdout:  # the demo prints its pty, then "serving"
            line = raw.decode(errors="replace").strip()
            if line.startswith("serial: "):
                pty_path = line.split()[1]
            if line.startswith("ranging: serving") or time.monotonic() > deadline:
                break
        if proc.poll() is not None:
            raise SystemExit(f"soak: the service exited ({proc.returncode}); log {log_path}")
        threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()  # keep stdout drained
        if pty_path:
            threading.Thread(target=drain, args=(pty_path, stop, serial_bytes), daemon=True).start()
        listener = Listener(port, robot)
        t0 = time.monotonic()
        cpu0 = cpu_s(proc.pid)
        print(
            f"soak: pid {proc.pid}, {args.duration:g} s at cameras.fps={args.fps:g}, warm-up {warmup:g} s, "
            f"sample every {args.every:g} s; log {log_path}"
        )
        print(
            f"{'t_s':>6} {'rss_MB':>7} {'cpu_%':>6} {'pairs/s':>7} {'lat_med':>7} "
            f"{'lat_p95':>7} {'arr_med':>7} {'state':>9} {'load1':>6}"
        )
        last_t, last_cpu, last_objects = t0, cpu0, 0
        while time.monotonic() - t0 < args.duration:
            time.sleep(args.every - ((time.monotonic() - t0) % args.every))
            if proc.poll() is not None:
                raise SystemExit(f"soak: the service died (exit {proc.returncode}); log {log_path}")
            now, cpu = time.monotonic(), cpu_s(proc.pid)
            arrival, status_lat, fps, objects = listener.take()
            sample = {
                "t_s": round(now - t0, 2),
                "rss_mb": round(rss_mb(proc.pid), 2),
                "cpu_pct": round(100.0 * (cpu - last_cpu) / (now - last_t), 1),
                "pairs_per_s": round((objects - last_objects) / (now - last_t), 1),
                "latency_ms": round(statistics.median(status_lat), 3) if status_lat else None,
                "latency_p95_ms": round(sorted(arrival)[int(0.95 * (len(arrival) - 1))], 3) if arrival else None,
                "arrival_ms": round(statistics.median(arrival), 3) if arrival else None,
                "state": listener.last_status.get("state", "?"),
                "dropped": (listener.last_status.get("counters") or {}).get("dropped"),
                "load1": round(os.getloadavg()[0], 2),  # the machine's load: latency follows it on a shared box
            }
            samples.append(sample)
            last_t, last_cpu, last_objects = now, cpu, objects
            print(
                f"{sample['t_s']:6.0f} {sample['rss_mb']:7.1f} {sample['cpu_pct']:6.1f} {sample['pairs_per_s']:7.1f} "
                f"{sample['latency_ms'] if sample['latency_ms'] is not None else float('nan'):7.2f} "
                f"{sample['latency_p95_ms'] if sample['latency_p95_ms'] is not None else float('nan'):7.2f} "
                f"{sample['arrival_ms'] if sample['arrival_ms'] is not None else float('nan'):7.2f} "
                f"{sample['state']:>9} {sample['load1']:6.2f}",
                flush=True,
            )
    finally:
        stop.set()
        if listener is not None:
            listener.close()
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()

    after = [s for s in samples if s["t_s"] >= warmup]
    if len(after) < 4:
        print("soak: too few samples after the warm-up for figures")
        return 1
    base = next(s for s in samples if s["t_s"] >= warmup)
    growth = samples[-1]["rss_mb"] - base["rss_mb"]
    peak = max(s["rss_mb"] for s in after) - base["rss_mb"]
    rss_slope = slope_per_min([s["t_s"] for s in after], [s["rss_mb"] for s in after])
    quarter = max(1, len(after) // 4)

    def med(rows, key):
        values = [r[key] for r in rows if r[key] is not None]
        return statistics.median(values) if values else float("nan")

    lat_first, lat_last = med(after[:quarter], "latency_ms"), med(after[-quarter:], "latency_ms")
    arr_first, arr_last = med(after[:quarter], "arrival_ms"), med(after[-quarter:], "arrival_ms")
    lat_rows = [s for s in after if s["latency_ms"] is not None]
    lat_slope = slope_per_min([s["t_s"] for s in lat_rows], [s["latency_ms"] for s in lat_rows])
    rate = statistics.median(s["pairs_per_s"] for s in after)
    summary = {
        "duration_s": args.duration,
        "warmup_s": warmup,
        "fps_setting": args.fps,
        "pairs_per_s_median": rate,
        "cpu_pct_median": statistics.median(s["cpu_pct"] for s in after),
        "rss_mb_at_warmup": base["rss_mb"],
        "rss_mb_end": samples[-1]["rss_mb"],
        "rss_growth_mb": round(growth, 2),
        "rss_peak_growth_mb": round(peak, 2),
        "rss_slope_mb_per_min": round(rss_slope, 3),
        "latency_ms_first_quarter": lat_first,
        "latency_ms_last_quarter": lat_last,
        "latency_drift_ms": round(lat_last - lat_first, 3),
        "latency_slope_ms_per_min": round(lat_slope, 4),
        "arrival_ms_first_quarter": arr_first,
        "arrival_ms_last_quarter": arr_last,
        "arrival_drift_ms": round(arr_last - arr_first, 3),
        "serial_bytes_read": serial_bytes[0],
        "final_dropped": samples[-1]["dropped"],
        "load1_first_quarter": med(after[:quarter], "load1"),
        "load1_last_quarter": med(after[-quarter:], "load1"),
    }
    ok_rss = growth <= args.max_rss_growth_mb
    ok_lat = abs(lat_last - lat_first) <= args.max_drift_ms
    print(
        f"\npairs/s (median) {rate:.1f}; CPU {summary['cpu_pct_median']:.0f} % of one core; "
        f"serial bytes read {serial_bytes[0]}"
    )
    print(
        f"RSS {base['rss_mb']:.1f} MB at the end of the warm-up ({warmup:g} s) → {samples[-1]['rss_mb']:.1f} MB at "
        f"{samples[-1]['t_s']:.0f} s: growth {growth:+.2f} MB (peak {peak:+.2f} MB, slope {rss_slope:+.3f} MB/min) "
        f"{'PASS' if ok_rss else 'FAIL'} (target <= {args.max_rss_growth_mb:g} MB)"
    )
    print(
        f"latency (service, capture→publish, median): {lat_first:.2f} ms in the first quarter after warm-up, "
        f"{lat_last:.2f} ms in the last: drift {lat_last - lat_first:+.2f} ms (slope {lat_slope:+.4f} ms/min) "
        f"{'PASS' if ok_lat else 'FAIL'} (|drift| <= {args.max_drift_ms:g} ms)"
    )
    print(
        f"latency (capture→arrival here, median): {arr_first:.2f} → {arr_last:.2f} ms "
        f"(drift {arr_last - arr_first:+.2f} ms); "
        f"machine load {summary['load1_first_quarter']:.1f} → {summary['load1_last_quarter']:.1f}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "samples": samples}, indent=1))
    return 0 if ok_rss and ok_lat else 1


if __name__ == "__main__":
    sys.exit(main())
