"""Measure the demo's targets: run ``ranging serve --demo`` and watch it over Zenoh and /proc.

    .venv/bin/python -m bench.bench_daemon [--seconds 20] [--warmup 5] [--skip-first-pass]

Prints: objects messages/s received on Zenoh, pairs dropped (the status counters), the daemon's
capture→publish latency (median / p95, from its status messages: monotonic capture stamp to after
the publish calls), the distance error of the balls against the sim's truth (matched by seq),
CPU of the daemon process (% of one core, from /proc/PID/stat) and its RSS (from
/proc/PID/status). Targets (issue 4, tightened by issue 20): ≥ 25 msg/s at 30 fps with no dropped
pair, latency median ≤ 5 ms, error median ≤ 0.6 %, CPU ≤ 12 % of one core, RSS ≤ 130 MB. The CPU
figure includes the simulator serving the frames in the same process. Timings depend on the
machine's load, so the budget is also printed in a form that travels: "StereoBM calls a pair",
the daemon's CPU per pair (its /proc CPU over the window / the pairs its status counted) divided
by one OpenCV StereoBM(13) 320×240/64 call on a rendered textured floor pair, timed in this
process by thread CPU time, warm, best of batches taken every second during the same window.

Start-up: the demo is started twice, first with an empty cache folder (``XDG_CACHE_HOME``: the
sim's floor table and backgrounds are built, and its 20 s loop is rendered once in worker
processes and stored; CPU and RSS of 10 s of that run are printed as "first run"), then with that
cache (the measured run; a restart of an installed service, which renders nothing). For each:
seconds from the process's spawn to ``READY=1`` (a real
AF_UNIX datagram socket as ``NOTIFY_SOCKET``), to the first objects message received on Zenoh
(this script's peer session, which the demo connects to), and to the first status saying
``ok`` with frames processed (what the restart-after-SIGKILL test waits for), plus the set-up
phases the daemon logs. numba's on-disk cache of the matcher is warm in both runs (compiling it
takes ~30 s once after every change of service/stereo/matcher.py).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from bench.timing import interpreter

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def floor_pair() -> tuple[np.ndarray, np.ndarray]:
    """The reference pair of "StereoBM calls a pair": a textured floor rendered at 320×240 (grey)."""
    import cv2

    from service.sim.render import Floor, render, stereo_rig

    cams = stereo_rig(f_px=293.0, baseline_cm=16.0, camera_height_cm=30.0, pitch_deg=20.0)
    views = [render(cam, [Floor(seed=1)], supersample=2) for cam in cams]
    return tuple(cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) for v in views)


class StereoBMClock:
    """One OpenCV StereoBM(13) 320×240/64 call, CPU time of this thread (`time.thread_time`),
    warm, best of batches taken while the daemon is measured (``start``/``stop``: one batch every
    ``period_s``, so the batches see the load the daemon sees)."""

    def __init__(self, pair, *, batch: int = 10, period_s: float = 1.0) -> None:
        import cv2

        cv2.setNumThreads(1)  # one core, like the daemon's figures
        self.left, self.right = pair
        self.bm = cv2.StereoBM_create(numDisparities=64, blockSize=13)
        for _ in range(3):  # warm: buffers allocated, code paged in
            self.bm.compute(self.left, self.right)
        self.batch, self.period_s = batch, period_s
        self.batches: list[float] = []  # s per call of each batch
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def measure_batch(self) -> float:
        t = time.thread_time()
        for _ in range(self.batch):
            self.bm.compute(self.left, self.right)
        per_call = (time.thread_time() - t) / self.batch
        self.batches.append(per_call)
        return per_call

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.measure_batch()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        if not self.batches:
            self.measure_batch()

    @property
    def best_ms(self) -> float:
        return 1e3 * min(self.batches)


def _cpu_breakdown(n: int = 60) -> dict:
    """CPU ms per frame (process time, this process) of the demo's parts, with StereoBM for scale.

    The pipeline: the daemon's loop (`Daemon.run`) on ``n`` prepared sim pairs (`bench.timing.ReplaySource`).
    """
    import cv2

    from bench.timing import ReplaySource
    from service.core.config import load_config
    from service.core.model import StereoPair
    from service.daemon.loop import Daemon

    cv2.setNumThreads(1)  # one core, like the per-core figures
    config = load_config(None, ['zenoh.listen=["tcp/127.0.0.1:%d"]' % _free_port(), "serial.url=loop://"], demo=True)
    daemon = Daemon(config, announce=lambda line: None)
    daemon.setup()
    sim, proc = daemon.sim, daemon.processor
    pairs = []
    t = time.process_time()
    for i in range(n):
        pairs.append(sim.pair(i))
    sim_ms = (time.process_time() - t) / n * 1000
    done = {}
    daemon.source.close()  # the prepared pairs replace the sim source
    daemon.source = ReplaySource(
        pairs, stop=daemon.request_stop, on_pass=lambda _: done.setdefault("t", time.process_time())
    )
    t = time.process_time()
    daemon.run(install_signals=False)  # closes the daemon's parts when the pairs are through
    handle_ms = (done["t"] - t) / n * 1000
    clock = StereoBMClock(floor_pair())
    bm_ms = 1e3 * min(clock.measure_batch() for _ in range(5))
    stages = {}
    for i, (left, right, _) in enumerate(pairs[:20]):
        for k, v in proc.process(StereoPair(left, right, 0, 0, i)).timings_ms.items():
            stages.setdefault(k, []).append(v)
    return {
        "sim": sim_ms,
        "pipeline": handle_ms,
        "bm": bm_ms,
        "stages": {k: float(np.median(v)) for k, v in stages.items()},
    }


class _Notify:
    """``NOTIFY_SOCKET`` for the demo, drained by a thread (a full socket would block the
    daemon's sd_notify): arrival times of its lines."""

    def __init__(self, directory: str) -> None:
        self.path = os.path.join(directory, "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.1)
        self.items: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            now = time.monotonic()
            self.items.extend((now, line) for line in data.decode(errors="replace").split("\n") if line)

    def first(self, text: str) -> float | None:
        return next((t for t, line in list(self.items) if line == text), None)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()
        shutil.rmtree(os.path.dirname(self.path), ignore_errors=True)


def _start(cmd, env, received, robot: str) -> tuple[subprocess.Popen, dict]:
    """Spawn the demo, wait for READY=1, the first objects message and the first healthy status."""
    scratch = tempfile.mkdtemp(prefix="ranging-bench-notify-")
    notify = _Notify(scratch)
    log = open(Path(env["XDG_CACHE_HOME"]) / f"stderr-{robot}.txt", "wb")
    received["objects"].clear()
    received["status"].clear()
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd + ["--set", f"robot_id={robot}"],
        cwd=ROOT,
        env=dict(env, NOTIFY_SOCKET=notify.path),
        stdout=subprocess.DEVNULL,
        stderr=log,
    )
    times = {"ready": None, "objects": None, "healthy": None}
    deadline = t0 + 120.0
    while time.monotonic() < deadline and proc.poll() is None and None in times.values():
        time.sleep(0.005)
        if times["ready"] is None and (t := notify.first("READY=1")) is not None:
            times["ready"] = t - t0
        if times["objects"] is None and received["objects"]:
            times["objects"] = received["objects"][0][0] - t0
        if times["healthy"] is None:
            ok = [t for t, m in list(received["status"]) if m["state"] == "ok" and m["counters"]["frames"] > 0]
            if ok:
                times["healthy"] = ok[0] - t0
    log.close()
    proc.notify = notify  # drained until the process ends (closed by the caller)
    if None in times.values():
        proc.kill()
        notify.close()
        raise SystemExit(
            f"the demo did not start: {times}, exit {proc.poll()}; "
            f"statuses {[(m['state'], m['detail']) for _, m in received['status']][:3]}; "
            f"{Path(log.name).read_text(errors='replace')[-2000:]}"
        )
    phases = ""
    for line in Path(log.name).read_text(errors="replace").splitlines():
        if "set-up:" in line:
            phases = line.split("set-up:", 1)[1].strip()
    times["phases"] = phases
    return proc, times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window after warm-up (s)")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds ignored after the demo is serving")
    parser.add_argument(
        "--skip-first-pass",
        action="store_true",
        help="do not measure CPU and RSS of the run on an empty cache (saves ~12 s)",
    )
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="extra --set for the demo")
    args = parser.parse_args()

    port, peer_port = _free_port(), _free_port()
    cache = tempfile.mkdtemp(prefix="ranging-bench-")
    env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CACHE_HOME=cache, PYTHONUNBUFFERED="1")
    cmd = [
        sys.executable,
        "-m",
        "service",
        "-v",
        "serve",
        "--demo",
        "--set",
        f'zenoh.listen=["tcp/127.0.0.1:{port}"]',
        "--set",
        f'zenoh.connect=["tcp/127.0.0.1:{peer_port}"]',
    ]
    for o in args.overrides:
        cmd += ["--set", o]
    received = {"objects": [], "truth": {}, "status": []}
    recording = {"on": True}
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{peer_port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)

    def on_objects(sample):
        if recording["on"]:
            received["objects"].append((time.monotonic(), msgpack.unpackb(sample.payload.to_bytes())))

    def on_truth(sample):
        m = msgpack.unpackb(sample.payload.to_bytes())
        received["truth"][m["seq"]] = m

    def on_status(sample):
        if recording["on"]:
            received["status"].append((time.monotonic(), msgpack.unpackb(sample.payload.to_bytes())))

    subs = [
        session.declare_subscriber("ranging/*/objects", on_objects),
        session.declare_subscriber("ranging/bench/sim/truth", on_truth),
        session.declare_subscriber("ranging/*/status", on_status),
    ]
    import inspect

    from service.sim.rig import SimRig

    loop_s = inspect.signature(SimRig).parameters["loop_s"].default or 0.0
    loop_frames = round(loop_s * 30)  # at the demo's 30 fps
    tick = os.sysconf("SC_CLK_TCK")

    def window(p_, seconds):
        """(CPU % of one core, RSS samples MB, elapsed s) of process ``p_`` over ``seconds``."""
        cpu0, t0 = _cpu_ticks(p_.pid), time.monotonic()
        rss_ = []
        while time.monotonic() - t0 < seconds:
            time.sleep(min(1.0, max(0.01, seconds - (time.monotonic() - t0))))
            rss_.append(_rss_mb(p_.pid))
        elapsed_ = time.monotonic() - t0
        return 100.0 * (_cpu_ticks(p_.pid) - cpu0) / tick / elapsed_, rss_, elapsed_

    bm_clock = StereoBMClock(floor_pair())
    proc = cold_proc = None
    first_pass = None
    try:
        # empty cache: table and backgrounds built at start, every loop frame rendered once
        cold_proc, cold = _start(cmd, env, received, "benchcold")
        if not args.skip_first_pass:
            time.sleep(2.0)
            first_pass, cold_rss, _ = window(cold_proc, 10.0)
            cold_cams = list(received["status"])[-1][1].get("cameras", {}) if received["status"] else {}
        cold_proc.send_signal(signal.SIGTERM)
        cold_proc.wait(timeout=10)
        cold_proc.notify.close()
        proc, warm = _start(cmd, env, received, "bench")  # with the first run's cache: a restart
        recording["on"] = False
        time.sleep(args.warmup)
        received["objects"].clear()
        received["status"].clear()
        recording["on"] = True
        bm_clock.start()
        cpu_pct, rss, elapsed = window(proc, args.seconds)
        bm_clock.stop()
        recording["on"] = False
        proc.send_signal(signal.SIGTERM)
        t_stop = time.monotonic()
        code = proc.wait(timeout=10)
        stop_s = time.monotonic() - t_stop
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        for p_ in (cold_proc, proc):
            if p_ is not None and p_.poll() is None:
                p_.kill()
            if p_ is not None and hasattr(p_, "notify"):
                p_.notify.close()
        for s_ in subs:
            s_.undeclare()
        session.close()
    timed = received["status"]
    fps = None
    if len(timed) > 1 and timed[-1][0] > timed[0][0]:
        fps = (timed[-1][1]["counters"]["frames"] - timed[0][1]["counters"]["frames"]) / (timed[-1][0] - timed[0][0])
    received["status"] = [m for _, m in received["status"]]

    objects = received["objects"]
    rate = len(objects) / elapsed
    errors, found, total = [], 0, 0
    for _, m in objects:
        truth = received["truth"].get(m["seq"])
        if truth is None:
            continue
        balls = [o for o in m["objects"] if o["label"] == "ball"]
        for t in truth["objects"]:
            total += 1
            if not balls:
                continue
            best = min(balls, key=lambda o: abs(o["distance_m"] - t["distance_m"]))
            if abs(best["distance_m"] - t["distance_m"]) / t["distance_m"] < 0.2:
                found += 1
            errors.append(abs(best["distance_m"] - t["distance_m"]) / t["distance_m"] * 100)
    statuses = received["status"]
    lat = [s["latency_ms"] for s in statuses if s.get("latency_ms") is not None]
    p95 = [s["latency_p95_ms"] for s in statuses if s.get("latency_p95_ms") is not None]
    dropped = (statuses[-1]["counters"]["dropped"] - statuses[0]["counters"]["dropped"]) if len(statuses) > 1 else None
    seqs = [m["seq"] for _, m in objects]
    gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1)
    sources = {}
    for _, m in objects:
        for o in m["objects"]:
            if o["label"] == "ball":
                sources[o["source"]] = sources.get(o["source"], 0) + 1
    print(f"window            {elapsed:.1f} s after {args.warmup:.0f} s warm-up")
    print(f"objects msg/s     {rate:.1f}   (target >= 25 at 30 fps)")
    print(f"dropped pairs     {dropped}   (status counters over the window); seq gaps seen {gaps}")
    if lat:
        print(
            f"latency ms        median {np.median(lat):.2f}, p95 {np.median(p95):.2f}   "
            "(per-second status values, median over the window; target median <= 5)"
        )
    if errors:
        print(
            f"distance error %  median {np.median(errors):.2f}, p90 {np.percentile(errors, 90):.2f}   "
            f"over {len(errors)} ball sightings; "
            f"found {found}/{total} ({100.0 * found / max(1, total):.1f} %) (target median <= 0.6)"
        )
    print(f"ball sources      {sources}")
    print(f"CPU               {cpu_pct:.1f} % of one core (daemon + in-process sim; target <= 12)")
    if fps:
        per_pair_ms = 10.0 * cpu_pct / fps
        print(
            f"StereoBM calls a pair  {per_pair_ms / bm_clock.best_ms:.2f}   (the daemon's CPU per pair "
            f"{per_pair_ms:.2f} ms at {fps:.1f} pairs/s / one StereoBM(13) 320x240/64 call on a floor pair, "
            f"{bm_clock.best_ms:.2f} ms thread CPU, best of {len(bm_clock.batches)} batches of "
            f"{bm_clock.batch} during the window; median batch "
            f"{1e3 * float(np.median(bm_clock.batches)):.2f} ms; target <= 1.0)"
        )
    if first_pass is not None:
        print(
            f"first run         CPU {first_pass:.1f} % of one core, RSS {max(cold_rss):.0f} MB max "
            "(10 s window of the run on an "
            f"empty cache; frames prerendered at its start {cold_cams.get('prerendered', '?')}, rendered while serving "
            f"{cold_cams.get('rendered', '?')})"
        )
    if len(statuses) > 1 and loop_frames:
        cams0, cams1 = statuses[0].get("cameras", {}), statuses[-1].get("cameras", {})
        rendered = cams1.get("rendered", 0) - cams0.get("rendered", 0)
        print(
            f"sim loop          {loop_frames} frames ({loop_s:g} s); "
            f"{cams1.get('stored', 0)} read from the store at start; "
            f"frames rendered in the window: {rendered} (0: every frame decoded from the loop's JPEG)"
        )
    print(f"RSS               {max(rss):.0f} MB max   (target <= 130)")
    print(f"SIGTERM → exit    {stop_s:.2f} s, code {code}")
    for name, t in (("cold", cold), ("warm", warm)):
        print(
            f"start-up ({name})    READY=1 {t['ready']:.2f} s, first objects {t['objects']:.2f} s, "
            "first ok status with "
            f"frames {t['healthy']:.2f} s after spawn   (restart test: healthy <= 3 s); set-up: {t['phases']}"
        )
    cpu = _cpu_breakdown()
    print(
        f"CPU per frame     pipeline (process + publish) {cpu['pipeline']:.2f} ms = "
        f"{3 * cpu['pipeline']:.0f} % of a core "
        f"at 30 fps; OpenCV StereoBM 320x240/64 {cpu['bm']:.2f} ms in the same run (pipeline/BM = "
        f"{cpu['pipeline'] / cpu['bm']:.2f}: thread CPU, best of 5 batches on the floor pair); "
        f"rendering a sim pair {cpu['sim']:.2f} ms (done once per loop frame, in "
        f"worker processes at a first start, never while serving)"
    )
    print("pipeline stages   " + ", ".join(f"{k} {v:.2f} ms" for k, v in cpu["stages"].items()) + " (wall, median)")
    print(f"load average      {os.getloadavg()[0]:.2f} (2-core machine shared with others: timings inflate with load)")
    print(f"interpreter       {interpreter()} (the daemon's too)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
