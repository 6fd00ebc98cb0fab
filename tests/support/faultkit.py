"""Shared helpers of the fault-injection suite: the real ``python -m service serve`` process and
the real things around it (no mocks).

- `Serve`: starts ``python -m service serve --config <temp TOML> --set …`` with its own
  ``NOTIFY_SOCKET``, stdout/stderr captured to files, a per-session ``XDG_CACHE_HOME`` (the sim's
  floor table is built once and cached there); stop it with a signal, read its exit code.
- `router()`: a Zenoh session in router mode on ``tcp/127.0.0.1:<free port>``, multicast
  scouting off (the service connects to it as a client or a peer).
- `Collector`: a subscriber on ``ranging/<id>/**`` keeping every decoded msgpack message with
  its arrival time (monotonic s).
- `NotifySocket`: an AF_UNIX datagram socket standing in for systemd; keeps every notification
  (READY=1, WATCHDOG=1, STATUS=…) with its arrival time.
- `write_sim_recording()`: a ``file:`` recording (``NNNNNN_L.png``/``NNNNNN_R.png``) rendered
  by the simulated rig, with the rig's calibration, so file faults act on real rendered frames.

Timings in these tests are loose enough for a loaded 2-core machine; every bound the issue sets
is asserted as measured from the message arrival times, not from sleeps.
"""

from __future__ import annotations

import functools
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
from typing import Callable, Iterable

import msgpack
import tomli_w
import zenoh

ROOT = Path(__file__).resolve().parents[2]
PYTHON = sys.executable

_CACHE_DIR: str | None = None


def cache_dir() -> str:
    """The services' XDG cache: one folder under the temp dir, kept between runs (the sim's floor
    table, keyed by its inputs' hash, is built once and then loaded; a stale one is rebuilt)."""
    global _CACHE_DIR
    if _CACHE_DIR is None:
        path = Path(tempfile.gettempdir()) / f"ranging-faultkit-cache-{os.getuid()}"
        path.mkdir(mode=0o700, exist_ok=True)
        _CACHE_DIR = str(path)
    return _CACHE_DIR


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate: Callable[[], bool], timeout_s: float, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return bool(predicate())


# -- Zenoh ------------------------------------------------------------------------------------


def router(port: int) -> zenoh.Session:
    """A Zenoh router on tcp/127.0.0.1:``port`` (multicast scouting off)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")  # nothing to scout: open at once, not after 500 ms
    return zenoh.open(conf)


def client_session(port: int) -> zenoh.Session:
    """A Zenoh client of the router on ``port``."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class Collector:
    """Every message under ``ranging/<robot_id>/**``: ``(arrival_monotonic_s, kind, message)``."""

    def __init__(self, session: zenoh.Session, robot_id: str):
        self.robot_id = robot_id
        self.items: list[tuple[float, str, object]] = []
        self.undecodable = 0
        self._lock = threading.Lock()
        prefix = f"ranging/{robot_id}/"
        self._prefix = prefix
        self._sub = session.declare_subscriber(f"{prefix}**", self._on_sample)

    def _on_sample(self, sample) -> None:
        now = time.monotonic()
        kind = str(sample.key_expr)[len(self._prefix) :]
        try:
            message = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:
            self.undecodable += 1
            return
        with self._lock:
            self.items.append((now, kind, message))

    def of(self, kind: str, since: float = float("-inf"), until: float = float("inf")) -> list[tuple[float, object]]:
        with self._lock:
            return [(t, m) for t, k, m in self.items if k == kind and since <= t < until]

    def messages(self, kind: str, since: float = float("-inf")) -> list:
        return [m for _, m in self.of(kind, since)]

    def last_status(self) -> dict | None:
        statuses = self.of("status")
        return statuses[-1][1] if statuses else None

    def wait_status(
        self, predicate: Callable[[dict], bool], timeout_s: float, since: float = float("-inf")
    ) -> tuple[float, dict] | None:
        """The first status (arrival time, message) after ``since`` satisfying ``predicate``."""
        deadline = time.monotonic() + timeout_s
        while True:
            for t, m in self.of("status", since):
                if predicate(m):
                    return t, m
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def rate(self, kind: str, since: float, until: float) -> float:
        """Messages per second of ``kind`` that arrived in [since, until)."""
        return len(self.of(kind, since, until)) / max(1e-9, until - since)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass


# -- systemd ----------------------------------------------------------------------------------


class NotifySocket:
    """A real AF_UNIX datagram socket as ``NOTIFY_SOCKET``; ``items``: (arrival s, text)."""

    def __init__(self) -> None:
        self._dir = tempfile.mkdtemp(prefix="fk-notify-")  # short: sun_path holds 108 bytes
        self.path = os.path.join(self._dir, "notify.sock")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(self.path)
        self._sock.settimeout(0.1)
        self.items: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="notify-socket", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            now = time.monotonic()
            with self._lock:
                for line in data.decode("utf-8", "replace").split("\n"):
                    if line:
                        self.items.append((now, line))

    def times(self, text: str, since: float = float("-inf"), until: float = float("inf")) -> list[float]:
        """Arrival times of notifications equal to ``text`` (or starting with it when it ends in '=')."""
        with self._lock:
            return [
                t
                for t, line in self.items
                if since <= t < until and (line == text or (text.endswith("=") and line.startswith(text)))
            ]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sock.close()
        shutil.rmtree(self._dir, ignore_errors=True)


# -- the service process ----------------------------------------------------------------------


def toml_value(value) -> str:
    """``value`` as TOML has it after ``key = `` (written by tomli-w)."""
    return tomli_w.dumps({"v": value}).removeprefix("v = ").rstrip("\n")


def write_config(path: Path, settings: dict) -> Path:
    """A TOML file (written by tomli-w) from ``{"section.key": value}`` / ``{"key": value}`` settings."""
    document: dict = {}
    for key, value in settings.items():
        *sections, name = key.split(".")
        table = document
        for section in sections:
            table = table.setdefault(section, {})
        table[name] = value
    path.write_text(tomli_w.dumps(document))
    return path


def sim_settings(robot_id: str, port: int | None, *, mode: str = "client", **extra) -> dict:
    """Config of a sim-camera service connecting to the test's router on ``port``."""
    settings = {
        "robot_id": robot_id,
        "cameras.left": "sim:",
        "cameras.right": "",
        "cameras.fps": 30.0,
        "zenoh.mode": mode,
        "zenoh.multicast_scouting": False,
        "zenoh.retry_min_ms": 100,
        "zenoh.retry_max_ms": 500,
    }
    if port is not None:
        settings["zenoh.connect"] = [f"tcp/127.0.0.1:{port}"]
    if mode != "client":  # a peer or router listens: on a free loopback port, not the default 0.0.0.0:7447
        settings["zenoh.listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    settings.update(extra)
    return settings


class Serve:
    """The real ``python -m service serve`` process (see the module docstring)."""

    def __init__(
        self,
        directory: Path,
        settings: dict | None = None,
        overrides: Iterable[str] = (),
        *,
        args: Iterable[str] = (),
        notify: NotifySocket | None = None,
        env: dict | None = None,
    ):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.stdout_path = self.directory / f"serve-{id(self)}.out"
        self.stderr_path = self.directory / f"serve-{id(self)}.err"
        cmd = [PYTHON, "-m", "service", "serve"]
        if settings is not None:
            config = write_config(self.directory / f"ranging-{id(self)}.toml", settings)
            cmd += ["--config", str(config)]
        for text in overrides:
            cmd += ["--set", text]
        cmd += list(args)
        full_env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CACHE_HOME=cache_dir(), PYTHONUNBUFFERED="1")
        full_env.pop("NOTIFY_SOCKET", None)
        full_env.pop("WATCHDOG_USEC", None)
        if notify is not None:
            full_env["NOTIFY_SOCKET"] = notify.path
        full_env.update(env or {})
        self.cmd = cmd
        self._out = open(self.stdout_path, "wb")
        self._err = open(self.stderr_path, "wb")
        self.started_s = time.monotonic()
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, env=full_env, stdout=self._out, stderr=self._err, stdin=subprocess.DEVNULL
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait_line(self, prefix: str, timeout_s: float = 60.0) -> str:
        """The first stdout line starting with ``prefix`` (AssertionError with the logs if none)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.stdout().splitlines():
                if line.startswith(prefix):
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(
            f"no {prefix!r} line (exit {self.proc.poll()}); stdout:\n{self.stdout()}\nstderr:\n{self.stderr()[-3000:]}"
        )

    def wait_serving(self, timeout_s: float = 60.0) -> float:
        """Wait for the 'serving' line; its time (monotonic s)."""
        self.wait_line("ranging: serving", timeout_s)
        return time.monotonic()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    def wait(self, timeout_s: float) -> int:
        return self.proc.wait(timeout=timeout_s)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL if it does not go; the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._out.close()
        self._err.close()
        return self.proc.returncode

    def logs(self) -> str:
        return f"cmd: {' '.join(self.cmd)}\nstdout:\n{self.stdout()[-2000:]}\nstderr:\n{self.stderr()[-4000:]}"


def run_cli(
    args: list[str], *, timeout_s: float = 60.0, env: dict | None = None, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """``python -m service ARGS`` to completion (text output)."""
    full_env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CACHE_HOME=cache_dir())
    full_env.pop("NOTIFY_SOCKET", None)
    full_env.update(env or {})
    return subprocess.run(
        [PYTHON, "-m", "service", *args],
        cwd=cwd or ROOT,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        stdin=subprocess.DEVNULL,
    )


def one_clear_error(result: subprocess.CompletedProcess, *, names: Iterable[str] = ()) -> str:
    """Assert exit 2, no traceback, exactly one ``ranging: error:`` line naming each of ``names``; that line."""
    err = result.stderr
    assert result.returncode == 2, f"exit {result.returncode}\nstdout:\n{result.stdout}\nstderr:\n{err}"
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("ranging: error:")]
    assert len(lines) == 1, err
    for name in names:
        assert str(name) in lines[0], f"{name!r} not named in {lines[0]!r}"
    return lines[0]


# -- recordings -------------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def sim_rig(seed: int = 3, balls: int = 2, width: int = 320, height: int = 240):
    """A simulated rig (built once per test session: set-up takes a couple of seconds)."""
    from service.sim.rig import SimRig

    return SimRig(seed=seed, balls=balls, degrade=True, width=width, height=height)


def write_sim_recording(directory: Path, n: int, *, seed: int = 3, start: int = 0, size=None) -> Path:
    """``n`` pairs of the simulated rig as a ``file:`` recording (``size``: resize to (w, h))."""
    import cv2

    directory.mkdir(parents=True, exist_ok=True)
    rig = sim_rig(seed)
    for k in range(n):
        left, right, _ = rig.pair(start + k)
        if size is not None:
            left, right = (cv2.resize(v, size, interpolation=cv2.INTER_AREA) for v in (left, right))
        cv2.imwrite(str(directory / f"{k:06d}_L.png"), left)
        cv2.imwrite(str(directory / f"{k:06d}_R.png"), right)
    return directory


def write_sim_calibration(path: Path, *, seed: int = 3) -> Path:
    """The simulated rig's calibration as a calibration file."""
    from service.calib.calibration import save_calibration

    save_calibration(sim_rig(seed).calibration(), path)
    return path


def file_settings(robot_id: str, port: int, recording: Path, calibration: Path, **extra) -> dict:
    settings = sim_settings(
        robot_id, port, **{"cameras.left": f"file:{recording}", "cameras.loop": True, "calibration": str(calibration)}
    )
    settings.update(extra)
    return settings


_ROUTER_SCRIPT = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%d"]' % int(sys.argv[1]))
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("scouting/delay", "0")
session = zenoh.open(conf)
print("router ready", flush=True)
while True:
    time.sleep(3600)
"""


class RouterProcess:
    """A Zenoh router in its own process (so that the test can SIGKILL it: no goodbye on the wire)."""

    def __init__(self, port: int, timeout_s: float = 20.0):
        self.port = port
        self.proc = subprocess.Popen(
            [PYTHON, "-c", _ROUTER_SCRIPT, str(port)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
        )
        line = b""
        deadline = time.monotonic() + timeout_s
        import select

        while b"router ready" not in line and time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if ready:
                line += os.read(self.proc.stdout.fileno(), 100)
            if self.proc.poll() is not None:
                break
        if b"router ready" not in line:
            self.kill()
            raise AssertionError(f"router on port {port} did not start")
        self.ready_s = time.monotonic()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        if self.proc.stdout:
            self.proc.stdout.close()
