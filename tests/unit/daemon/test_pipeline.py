"""The pipeline on rendered `file:` recordings of several rigs, and the daemon wired to a real Zenoh
router and a real pseudo-terminal."""

from __future__ import annotations

import math
import os
import socket
import threading
import time
import tty

import cv2
import msgpack
import numpy as np
import pytest

from calibration_tables.table import load_table, save_table
from firmware_link import framing as fr
from service.calib.calibration import load_calibration, save_calibration
from service.core.config import load_config
from service.core.model import StereoPair
from service.daemon.loop import STEP_ALLOWANCE_S, Daemon
from service.daemon.processor import FrameProcessor
from service.fusion import estimate as fusion
from service.io.cameras import FileSource
from tests.support import daemon_scenes as scenes
from tests.support.faultkit import free_port
from tests.support.faultkit import router as _router


def _write_recording(directory, setup: dict, rng, n: int) -> list[float]:
    """``n`` pairs of one ball rolling across the rig's floor (0.6–4 m where visible); true distances."""
    directory.mkdir(parents=True, exist_ok=True)
    truth = []
    centres = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=n)
    centres.sort(key=lambda c: c[1])  # a ball moving away, frame by frame
    for k, centre in enumerate(centres):
        left, right = scenes.render_pair(setup, [centre], rng)
        cv2.imwrite(str(directory / f"{k:06d}_L.png"), left)
        cv2.imwrite(str(directory / f"{k:06d}_R.png"), right)
        truth.append(scenes.ground_distance_cm(centre))
    return truth


def _processor(calibration, table) -> FrameProcessor:
    rect = calibration.rectification()
    geometry, _ = fusion.geometry_from_table(
        table, focal_px=rect.focal_px, cx=rect.cx, cy=rect.cy, baseline_cm=rect.baseline_cm
    )
    max_d = min(160, int(rect.focal_px * rect.baseline_cm / 60.0) + 2)
    return FrameProcessor(
        calibration, classes=(scenes.BALL_CLASS,), geometry=geometry, table=table, max_disparity=max_d
    )


@pytest.mark.slow
@pytest.mark.parametrize("rig_index, floor", [(i, "carpet") for i in range(len(scenes.RIGS))] + [(1, "wood")])
def test_recording_of_each_rig_meets_the_distance_targets(tmp_path, rig_index, floor):
    setup = scenes.rig(rig_index, floor)
    rng = np.random.default_rng(100 + rig_index)
    truth = _write_recording(tmp_path / "rec", setup, rng, 16)
    save_calibration(setup["calibration"], tmp_path / "calibration.yaml")
    save_table(setup["table"], tmp_path / "table.npz")
    calibration = load_calibration(tmp_path / "calibration.yaml")
    table = load_table(tmp_path / "table.npz", image_size=(scenes.WIDTH, scenes.HEIGHT))
    proc = _processor(calibration, table)
    source = FileSource(tmp_path / "rec", fps=0)
    errors, detected = [], 0
    while True:
        pair = source.read(0.5)
        if pair is None:
            break
        result = proc.process(pair)
        balls = [e for e in result.estimates if e.label == "ball"]
        if not balls:
            continue
        detected += 1
        d_true = truth[pair.frame]
        best = min(balls, key=lambda e: abs(100 * e.distance_m - d_true))
        errors.append(abs(100 * best.distance_m - d_true) / d_true)
        assert 0.0 <= best.confidence <= 1.0
        assert best.source in ("stereo", "table", "fused")
        assert math.isclose(math.hypot(best.forward_m, best.lateral_m), best.distance_m, rel_tol=1e-6)
    errors = np.array(errors)
    assert detected >= 0.95 * len(truth), f"ball found in {detected}/{len(truth)} pairs"
    assert np.median(errors) <= 0.02, f"median error {100 * np.median(errors):.2f} %"
    assert np.percentile(errors, 90) <= 0.05, f"90th percentile {100 * np.percentile(errors, 90):.2f} %"


@pytest.mark.system
def test_bad_pairs_are_counted_and_survived():
    setup = scenes.rig(1)
    proc = _processor(setup["calibration"], setup["table"])
    config = load_config(None, ["cameras.left=file:/nonexistent", "cameras.right="])
    daemon = Daemon(config)
    daemon.processor = proc
    small = np.zeros((100, 100, 3), np.uint8)
    daemon._handle(StereoPair(small, small, 0, time.monotonic_ns(), 0))  # wrong size: CalibrationError inside
    grey_vs_colour = StereoPair(
        np.zeros((240, 320), np.uint8), np.zeros((240, 320, 3), np.uint8), 0, time.monotonic_ns(), 1
    )
    daemon._handle(grey_vs_colour)
    assert daemon.counts["bad_frames"] == 2 and daemon.counts["dropped"] == 2 and daemon.counts["frames"] == 0


@pytest.mark.parametrize(
    "query",
    [
        "",
        "u=5",
        "u=a;v=3",
        "u=400;v=10",
        "u=-1;v=10",
        "roi=1,2,3",
        "roi=10,10,5,20",
        "roi=0,0,321,10",
        "x=1;v=2",
        "u=nan;v=2",
    ],
)
def test_range_query_refuses_malformed_or_out_of_range_parameters(query):
    setup = scenes.rig(1)
    proc = _processor(setup["calibration"], setup["table"])
    rng = np.random.default_rng(3)
    left, right = scenes.render_pair(setup, scenes.ball_positions(setup["left"], rng, right=setup["right"], n=1), rng)
    proc.process(StereoPair(left, right, 0, 0, 0))
    with pytest.raises(ValueError):
        proc.range_query(query)


def test_range_query_measures_the_ball():
    setup = scenes.rig(2)
    proc = _processor(setup["calibration"], setup["table"])
    rng = np.random.default_rng(4)
    centre = np.array([10.0, 200.0, scenes.RADIUS_CM])
    left, right = scenes.render_pair(setup, [centre], rng)
    result = proc.process(StereoPair(left, right, 0, 0, 7))
    ball = next(e for e in result.estimates if e.label == "ball")
    x0, y0 = int(ball.u) - 3, int(ball.v) - 3
    reply = proc.range_query(f"roi={x0},{y0},{x0 + 7},{y0 + 7}")
    assert reply["frame"] == 7
    # the dense CBMA map inside the ball is interpolated from its rim: within 10 % of the 3-D range
    true_range = float(np.linalg.norm(centre - setup["left"].position_cm)) / 100.0
    assert reply["range_m"] == pytest.approx(true_range, rel=0.10)
    pixel = proc.range_query(f"u={ball.u:.1f};v={ball.v:.1f}")
    assert pixel["u"] == pytest.approx(ball.u, abs=0.1) and pixel["depth_m"] is not None


# -- integration: real router, real pty, the real daemon loop --------------------------------


@pytest.mark.system
@pytest.mark.slow
def test_daemon_publishes_on_a_router_and_a_pty(tmp_path):
    setup = scenes.rig(1)
    rng = np.random.default_rng(8)
    _write_recording(tmp_path / "rec", setup, rng, 12)
    save_calibration(setup["calibration"], tmp_path / "cal.yaml")
    save_table(setup["table"], tmp_path / "table.npz")
    master, slave = os.openpty()
    tty.setraw(slave)
    port = free_port()
    router = _router(port)
    got: dict[str, list] = {"objects": [], "status": [], "sectors": []}
    subs = [
        router.declare_subscriber(
            f"ranging/r7/{name}", lambda s, n=name: got[n].append(msgpack.unpackb(s.payload.to_bytes()))
        )
        for name in got
    ]
    config = load_config(
        None,
        [
            "robot_id=r7",
            f"cameras.left=file:{tmp_path / 'rec'}",
            "cameras.right=",
            "cameras.fps=30",
            "cameras.loop=true",
            f"calibration={tmp_path / 'cal.yaml'}",
            f"table={tmp_path / 'table.npz'}",
            "zenoh.mode=client",
            f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
            "zenoh.multicast_scouting=false",
            f"serial.url={os.ttyname(slave)}",
            "stereo.max_disparity=96",
        ],
    )
    daemon = Daemon(config)
    daemon.setup()
    thread = threading.Thread(target=daemon.run, kwargs={"install_signals": False}, daemon=True)
    thread.start()
    serial_bytes = bytearray()
    try:
        deadline = time.monotonic() + 4.0
        while time.monotonic() < deadline:
            import select

            ready, _, _ = select.select([master], [], [], 0.1)
            if ready:
                serial_bytes += os.read(master, 4096)
        replies = list(router.get("ranging/r7/range?u=160;v=200", timeout=2.0))
        bad = list(router.get("ranging/r7/range?u=999;v=1", timeout=2.0))
    finally:
        t0 = time.monotonic()
        daemon.request_stop()
        thread.join(timeout=5.0)
        stop_s = time.monotonic() - t0
        for s in subs:
            s.undeclare()
        router.close()
        os.close(master)
        os.close(slave)
    assert not thread.is_alive() and stop_s < 2.0
    # 30 fps replay for 4 s; the rate target itself is measured by bench/bench_daemon.py (timings on a
    # shared machine are noisy), here the messages must flow
    assert len(got["objects"]) >= 40, f"{len(got['objects'])} objects messages in 4 s at 30 fps"
    seqs = [m["seq"] for m in got["objects"]]
    assert seqs == sorted(seqs)
    with_ball = [m for m in got["objects"] if any(o["label"] == "ball" for o in m["objects"])]
    assert len(with_ball) >= 0.9 * len(got["objects"])
    obj = with_ball[0]["objects"][0]
    assert set(obj) == {
        "id",
        "label",
        "distance_m",
        "bearing_rad",
        "forward_m",
        "lateral_m",
        "u",
        "v",
        "confidence",
        "source",
        "range_m",
        "too_close",
    }
    # 1 Hz over ~4 s, one more right after the first pair (frames == 1), and the final one
    assert 4 <= len(got["status"]) <= 7
    assert [m["counters"]["frames"] for m in got["status"][:2]] == [0, 1]
    status = got["status"][-1]
    assert status["state"] in ("ok", "degraded", "failed")
    assert {"frames", "dropped", "bad_serial_frames"} <= set(status["counters"])
    assert status["latency_ms"] is not None and status["fps"] > 5
    assert got["sectors"] and len(got["sectors"][0]["distances_m"]) == config.sectors.count
    assert replies and replies[0].ok is not None and msgpack.unpackb(replies[0].ok.payload.to_bytes())["frame"] >= 0
    assert bad and bad[0].err is not None
    decoder = fr.FrameDecoder(accept=fr.SERVICE_TYPES)
    packets = decoder.feed(bytes(serial_bytes))
    kinds = {p.type for p in packets}
    assert {fr.TYPE_OBJECTS, fr.TYPE_HEARTBEAT, fr.TYPE_SECTORS} <= kinds
    assert decoder.bad_frames == 0
    nearest = next(p for p in packets if p.type == fr.TYPE_OBJECTS and p.payload)
    assert nearest.payload[0][1] == 1  # class id of the first colour class


@pytest.mark.system
def test_a_stalled_source_is_reported_degraded_and_starves_the_watchdog(tmp_path):
    setup = scenes.rig(1)
    rng = np.random.default_rng(9)
    _write_recording(tmp_path / "rec", setup, rng, 6)
    save_calibration(setup["calibration"], tmp_path / "cal.yaml")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.settimeout(0.05)
    port = free_port()
    router = _router(port)
    statuses = []
    sub = router.declare_subscriber(
        "ranging/r8/status", lambda s: statuses.append((time.monotonic(), msgpack.unpackb(s.payload.to_bytes())))
    )
    config = load_config(
        None,
        [
            "robot_id=r8",
            f"cameras.left=file:{tmp_path / 'rec'}",
            "cameras.right=",
            "cameras.fps=30",
            "cameras.loop=false",
            f"calibration={tmp_path / 'cal.yaml'}",
            "zenoh.mode=client",
            f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
            "zenoh.multicast_scouting=false",
            "stereo.max_disparity=96",
        ],
    )
    daemon = Daemon(config, env={"NOTIFY_SOCKET": str(tmp_path / "notify.sock")})
    daemon.setup()
    thread = threading.Thread(target=daemon.run, kwargs={"install_signals": False}, daemon=True)
    thread.start()
    datagrams = []
    deadline = time.monotonic() + 3.5
    while time.monotonic() < deadline:
        try:
            datagrams.append((time.monotonic(), notify.recv(4096).decode()))
        except socket.timeout:
            pass
    daemon.request_stop()
    thread.join(timeout=3.0)
    while True:  # what was sent while stopping
        try:
            datagrams.append((time.monotonic(), notify.recv(4096).decode()))
        except socket.timeout:
            break
    sub.undeclare()
    router.close()
    notify.close()
    texts = [d for _, d in datagrams]
    assert "READY=1" in texts
    # each set-up step first asked systemd for time (a first start compiles kernels) and said what it does
    steps = [d.split("\n") for d in texts[: texts.index("READY=1")] if d.startswith("EXTEND_TIMEOUT_USEC=")]
    assert len(steps) >= 4, texts
    assert all(
        head == f"EXTEND_TIMEOUT_USEC={int(STEP_ALLOWANCE_S * 1e6)}" and body.startswith("STATUS=starting: ")
        for head, body in steps
    )
    assert any("kernels" in body for _, body in steps)
    watchdogs = [t for t, d in datagrams if d == "WATCHDOG=1"]
    assert len(watchdogs) == 6, (
        texts,
        daemon.counts,
        daemon._last_error,
    )  # one per processed pair, none while the source has nothing
    assert any(d.startswith("STATUS=") for d in texts) and "STOPPING=1" in texts
    last_pair = watchdogs[-1]
    degraded = [t for t, m in statuses if m["state"] == "degraded" and t > last_pair]
    assert degraded and degraded[0] - last_pair <= 1.0 + 0.2  # within a second (+ delivery)
    assert daemon.counts["frames"] == 6
