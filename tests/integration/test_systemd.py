"""sd_notify against a real AF_UNIX datagram socket bound in a temp dir (and an abstract one)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from service.io import systemd


@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    yield str(path), sock
    sock.close()


def receive_all(sock) -> list[str]:
    out = []
    sock.settimeout(0.2)
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except (socket.timeout, BlockingIOError):
        return out


def test_unset_socket_does_nothing(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert systemd.notify("READY=1") is False
    assert systemd.ready() is False and systemd.watchdog() is False
    assert systemd.status("x") is False and systemd.stopping() is False
    assert systemd.notify("READY=1", env={"NOTIFY_SOCKET": ""}) is False


def test_messages_arrive_on_a_real_socket(notify_socket):
    path, sock = notify_socket
    env = {"NOTIFY_SOCKET": path}
    assert systemd.ready(env=env)
    assert systemd.status("ok: 30.0 fps,\n2 objects", env=env)
    assert systemd.watchdog(env=env)
    assert systemd.stopping(env=env)
    assert systemd.notify("READY=1\nSTATUS=both", env=env)
    assert receive_all(sock) == [
        "READY=1",
        "STATUS=ok: 30.0 fps, 2 objects",
        "WATCHDOG=1",
        "STOPPING=1",
        "READY=1\nSTATUS=both",
    ]


def test_starting_extends_the_start_timeout_and_says_the_step(notify_socket):
    path, sock = notify_socket
    env = {"NOTIFY_SOCKET": path}
    assert systemd.starting("loading the\nkernels", allow_s=90.5, env=env)
    assert receive_all(sock) == ["EXTEND_TIMEOUT_USEC=90500000\nSTATUS=starting: loading the kernels"]
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="allow_s"):
            systemd.starting("x", allow_s=bad, env=env)


def test_environment_is_read_when_no_env_given(notify_socket, monkeypatch):
    path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    assert systemd.ready()
    assert sock.recv(64) == b"READY=1"


def test_abstract_socket():
    name = f"ranging-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    try:
        assert systemd.watchdog(env={"NOTIFY_SOCKET": f"@{name}"})
        assert sock.recv(64) == b"WATCHDOG=1"
    finally:
        sock.close()


def test_a_dead_socket_returns_false_without_raising(tmp_path):
    assert systemd.notify("READY=1", env={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")}) is False
    assert systemd.notify("READY=1", env={"NOTIFY_SOCKET": "relative/not/supported"}) is False


def test_from_a_child_process_like_systemd_runs_us(notify_socket):
    """The real service process: its environment carries NOTIFY_SOCKET, as under systemd."""
    path, sock = notify_socket
    code = "from service.io import systemd; import sys; sys.exit(0 if systemd.ready() and systemd.status('up') else 1)"
    env = dict(os.environ, NOTIFY_SOCKET=path, PYTHONPATH=os.getcwd())
    result = subprocess.run([sys.executable, "-c", code], env=env, cwd=str(Path(__file__).resolve().parents[2]))
    assert result.returncode == 0
    assert receive_all(sock) == ["READY=1", "STATUS=up"]


@pytest.mark.parametrize(
    "env, expected",
    [
        ({"WATCHDOG_USEC": "5000000"}, 5.0),
        ({"WATCHDOG_USEC": "250000", "WATCHDOG_PID": str(os.getpid())}, 0.25),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(env, expected):
    assert systemd.watchdog_interval_s(env=env) == expected


def test_notifier_rate_limits_watchdog_pings(notify_socket):
    path, sock = notify_socket
    now = [100.0]
    notifier = systemd.Notifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, clock=lambda: now[0])
    assert notifier.period_s == 0.5
    sent = []
    for _ in range(60):  # 2 s of frames at 30 fps
        sent.append(notifier.ping())
        now[0] += 1 / 30
    assert sum(sent) == notifier.sent == 4  # every 0.5 s, not every frame
    assert receive_all(sock) == ["WATCHDOG=1"] * 4
    # no watchdog asked for: nothing sent
    assert systemd.Notifier(env={"NOTIFY_SOCKET": path}).ping() is False
