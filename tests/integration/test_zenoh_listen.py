"""``ranging listen`` (the real process, its bad arguments, its terminal view) and a second demo on a taken port."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.io.zenoh_io import (
    ZenohOutput,
    open_session,
)
from tests.support.faultkit import cache_dir, free_port
from tests.support.zenoh_sessions import zc

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.system
def test_ranging_listen_shows_objects_and_status_as_plain_lines(router, endpoint):
    """The real `ranging listen` process (not a TTY: one line per message)."""
    out = ZenohOutput(zc("peer", connect=[endpoint]), "r5")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service",
            "listen",
            "--robot",
            "r5",
            "--connect",
            endpoint,
            "--mode",
            "client",
            "--seconds",
            "60",
            "--count",
            "3",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        header = proc.stdout.readline()
        assert header.startswith(f"ranging listen: ranging/r5/… via {endpoint}")
        obj = {
            "id": 2,
            "label": "ball",
            "distance_m": 1.5,
            "bearing_rad": 0.1,
            "forward_m": 1.49,
            "lateral_m": 0.15,
            "u": 170.0,
            "v": 150.0,
            "confidence": 0.8,
            "source": "fused",
        }
        deadline = time.monotonic() + 45  # a loaded CI machine starts Python slowly
        seq = 0
        while proc.poll() is None and time.monotonic() < deadline:
            out.publish_status({"state": "ok", "fps": 30.0, "serial": {"state": "open"}})
            out.publish_objects({"seq": seq, "frame": seq, "stamp_ns": 1, "objects": [obj]})
            seq += 1
            time.sleep(0.1)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        out.close()
    assert proc.returncode == 0, (stdout, stderr)
    lines = stdout.splitlines()
    assert "r5 alive" in lines, stdout
    assert any(line.startswith("r5 status ok fps=30.0") and "serial=open" in line for line in lines), stdout
    objects = [line for line in lines if line.startswith("r5 objects")]
    assert len(objects) >= 3
    assert "[1] ball#2 1.50 m +5.7° fused conf 0.80" in objects[0]


def run_listen(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service", "listen", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


@pytest.mark.system
def test_ranging_listen_bad_arguments_exit_2():
    result = run_listen("--connect", "localhost:7447", "--seconds", "1")
    assert result.returncode == 2 and "--connect 'localhost:7447': must be a Zenoh endpoint" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.system
@pytest.mark.parametrize(
    "endpoint, says",
    [
        ("tcp/127.0.0.1:99999", "must be a port within 1-65535 (got 99999), like tcp/127.0.0.1:7447"),
        ("tcp/127.0.0.1:0", "must be a port within 1-65535 (got 0)"),
        ("tcp/127.0.0.1", "must be tcp/HOST:PORT, like tcp/127.0.0.1:7447"),
        ("tcp/robot.local:port", "must be tcp/HOST:PORT"),
    ],
)
def test_ranging_listen_refuses_a_bad_port_in_one_line(endpoint, says):
    result = run_listen("--connect", endpoint, "--seconds", "1")
    assert result.returncode == 2, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"ranging: error: --connect {endpoint!r}: {says}"), result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.system
def test_ranging_listen_says_nothing_was_received_and_exits_1():
    """Nobody at the endpoint: one line naming the robot, the endpoint and the wait; exit 1."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started = time.monotonic()
    result = run_listen("--robot", "robot1", "--connect", endpoint, "--wait", "2")
    took = time.monotonic() - started
    assert result.returncode == 1, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"ranging listen: nothing received from robot1 at {endpoint} in 2 s"
    ), result.stderr
    assert "Traceback" not in result.stderr and took < 30
    # --seconds shorter than --wait: the same, after those seconds
    result = run_listen("--connect", endpoint, "--seconds", "1")
    assert result.returncode == 1 and f"nothing received from any robot at {endpoint} in 1 s" in result.stderr


@pytest.mark.system
def test_a_second_demo_on_the_same_port_stops_with_one_line(tmp_path):
    """`make demo` twice: the second `ranging serve --demo` exits 2 naming the port."""
    port = free_port()
    holder = open_session(zc("peer", listen=[f"tcp/127.0.0.1:{port}"]))  # the first demo's session
    try:
        env = dict(os.environ, XDG_CACHE_HOME=cache_dir())  # the sim's loop and table: built once per run
        env.pop("NOTIFY_SOCKET", None)
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "service",
                "serve",
                "--demo",
                "--duration",
                "5",
                "--set",
                f'zenoh.listen=["tcp/127.0.0.1:{port}"]',
                "--set",
                "serial.url=loop://",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=240,
            env=env,
            stdin=subprocess.DEVNULL,
        )
    finally:
        holder.close()
    assert result.returncode == 2, result
    errors = [line for line in result.stderr.splitlines() if line.strip()]
    assert errors == [
        f"ranging: error: zenoh.listen: tcp/127.0.0.1:{port}: port {port} is already in use, probably by "
        f"another `ranging serve` (stop it, or give this one another port: "
        f"--set 'zenoh.listen=[\"tcp/0.0.0.0:7450\"]')"
    ], result.stderr


def test_listen_view_block_for_a_terminal():
    import io

    from service.cli.tools import ListenView

    stream = io.StringIO()
    view = ListenView(stream, tty=True)
    assert "waiting for" in view.render("hdr")
    view.on_message("alive", "r1", {"alive": True})
    view.on_message("status", "r1", {"state": "degraded", "fps": 12.5})
    view.on_message(
        "objects",
        "r1",
        {
            "seq": 4,
            "frame": 9,
            "objects": [
                {
                    "id": 1,
                    "label": "ball",
                    "distance_m": 2.0,
                    "bearing_rad": -0.2,
                    "source": "stereo",
                    "confidence": 0.5,
                }
            ],
        },
    )
    view.on_message("sectors", "r1", {"distances_m": [1.0, None, 2.5]})
    block = view.render("hdr").splitlines()
    assert block == [
        "hdr",
        "robot r1 (alive)  degraded",
        "  12.5 fps  latency ? ms  skew ? ms  pairs ?  dropped ?",
        "  objects seq 4: 1",
        "    ball#1 2.00 m -11.5° stereo conf 0.50",
        "  sectors m 1.00 -- 2.50",
    ]
    assert stream.getvalue() == ""  # a terminal gets the block, not lines
    # garbage messages do not break the view
    view.on_message("objects", "r2", ["not", "a", "map"])
    view.on_message("status", "r2", 7)
    assert "robot r2" in view.render("hdr")


def test_listen_block_fits_80_columns_and_marks_old_messages():
    import io

    from service.cli.tools import ListenView

    status = {
        "stamp_ns": 1797522386973835433,
        "state": "ok",
        "detail": "running",
        "fps": 30.0,
        "latency_ms": 6.76,
        "latency_p95_ms": 14.91,
        "skew_ms": 0.0,
        "serial": {"state": "connected", "url": "/dev/pts/0", "frames_sent": 1406, "frames_dropped": 0},
        "cameras": {"state": "ok", "detail": "sim: at 30 fps", "source": "sim:", "frames": 691, "cached": 691},
        "counters": {"frames": 691, "dropped": 0, "bad_frames": 0, "errors": 0, "bad_serial_frames": 0},
        "zenoh": {"published": 2097, "dropped": 0, "peers": 1, "state": "connected"},
    }
    view = ListenView(io.StringIO(), tty=True, width=80)
    view.on_message("alive", "robot1", {"alive": True})
    view.on_message("status", "robot1", status)
    view.on_message(
        "objects",
        "robot1",
        {
            "seq": 691,
            "frame": 691,
            "objects": [
                {
                    "id": 1,
                    "label": "ball",
                    "distance_m": 1.04,
                    "bearing_rad": 0.054,
                    "source": "fused",
                    "confidence": 0.99,
                },
                {
                    "id": 2,
                    "label": "ball",
                    "distance_m": 1.75,
                    "bearing_rad": 0.026,
                    "source": "fused",
                    "confidence": 0.98,
                },
            ],
        },
    )
    view.on_message("sectors", "robot1", {"distances_m": [1.0, None] * 8})
    now = time.monotonic()
    block = view.render("ranging listen: ranging/*/… via tcp/127.0.0.1:7448 (peer); Ctrl-C quits", now=now).splitlines()
    assert all(len(line) <= 80 for line in block), block
    assert len(block) <= 9
    assert block[1] == "robot robot1 (alive)  ok: running"
    assert block[2] == "  30.0 fps  latency 6.8 ms (p95 14.9)  skew 0.0 ms  pairs 691  dropped 0"
    assert block[3] == "  cameras ok  serial connected  zenoh connected"
    assert "    ball#1 1.04 m +3.1° fused conf 0.99" in block
    assert not any("old" in line for line in block)
    # the service stopped (Ctrl-C): its token goes, the last status and objects are shown as old
    view.on_message("alive", "robot1", {"alive": False})
    later = view.render("hdr", now=now + 12).splitlines()
    assert later[1].startswith("robot robot1 (gone)  ok: running  [status 12 s old]")
    assert any(line.startswith("  objects seq 691: 2  [12 s old]") for line in later)
