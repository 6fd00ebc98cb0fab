"""The daemon's output parts on their own: the ``mcap:`` source (pacing, loop, end, sizes), the
autopilot's heartbeats read from MAVLink bytes (pymavlink writes them), the SerialLink's raw path,
and what the config refuses. Recordings are written by McapRecorder on synthetic pairs.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from firmware_link.link import SerialLink
from service.core.config import CamerasConfig, load_config
from service.core.errors import CameraError, ConfigError
from service.daemon.outputs import InboundMavlink
from service.io.cameras import open_pair_source
from service.io.cameras.mcap import McapSource, recorded_calibration, recorded_table
from service.io.mcap_files import McapRecorder

ROOT = Path(__file__).resolve().parents[2]
RIG = ROOT / "calibration_tables" / "examples" / "rig.yaml"
T0 = 1_700_000_000_000_000_000


def record(path: Path, count: int, *, period_ns: int = 50_000_000, size=(320, 240), **options) -> list[int]:
    rng = np.random.default_rng(1)
    stamps = []
    with McapRecorder(path, "robot1", image_format="png", **options) as recorder:
        for k in range(count):
            left = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
            stamps.append(T0 + k * period_ns)
            recorder.write_pair(left, left, stamps[-1])
    return stamps


def read_all(source, n: int, timeout_s: float = 5.0) -> list:
    out, end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        pair = source.read(0.2)
        if pair is not None:
            out.append(pair)
    return out


def test_mcap_source_replays_at_the_recorded_rate_then_ends(tmp_path):
    path = tmp_path / "r.mcap"
    stamps = record(path, 8, period_ns=50_000_000)  # 20 fps
    source = open_pair_source(CamerasConfig(left=f"mcap:{path}", right=""))
    try:
        assert isinstance(source, McapSource)
        t0 = time.monotonic()
        pairs = read_all(source, 8)
        elapsed = time.monotonic() - t0
        assert [p.stamp_ns for p in pairs] == stamps and [p.frame for p in pairs] == list(range(8))
        assert 0.3 <= elapsed <= 1.0, elapsed  # 7 intervals of 50 ms
        assert source.read(0.1) is None and source.status()["state"] == "ended"
    finally:
        source.close()
    assert source.status()["state"] == "closed"


def test_mcap_source_fps_and_loop(tmp_path):
    path = tmp_path / "r.mcap"
    stamps = record(path, 4, period_ns=100_000_000)
    source = McapSource(path, fps=0, loop=True)
    try:
        pairs = read_all(source, 10, timeout_s=3.0)
        assert len(pairs) == 10
        got = [p.stamp_ns for p in pairs]
        assert got[:4] == stamps and all(b > a for a, b in zip(got, got[1:]))  # later loops move on
        assert source.status()["loops"] == 2
    finally:
        source.close()


def test_mcap_source_counts_pairs_of_another_size(tmp_path):
    path = tmp_path / "r.mcap"
    record(path, 3, size=(160, 120))
    source = McapSource(path, fps=0)
    try:
        assert source.read(0.5) is None
        status = source.status()
        assert status["wrong_size"] == 3 and status["frames"] == 0
    finally:
        source.close()


def test_the_attachments_reach_the_daemon_and_bad_recordings_are_camera_errors(tmp_path):
    path = tmp_path / "r.mcap"
    record(path, 2, calibration=RIG)
    cameras = CamerasConfig(left=f"mcap:{path}", right="")
    assert recorded_calibration(cameras).image_size == (320, 240)
    assert recorded_table(cameras) is None  # none attached
    assert recorded_calibration(CamerasConfig(left="sim:", right="")) is None
    with pytest.raises(CameraError, match="cannot open"):
        McapSource(tmp_path / "missing.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not mcap at all")
    with pytest.raises(CameraError):
        McapSource(tmp_path / "junk.mcap")


def test_autopilot_heartbeats_are_read_from_any_chunking_and_noise():
    ardupilot = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    beat = ardupilot.heartbeat_encode(m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4).pack(ardupilot)
    other = ardupilot.system_time_encode(123, 456).pack(ardupilot)
    ours = m2.MAVLink(None, srcSystem=7, srcComponent=196)
    own = ours.heartbeat_encode(18, 8, 0, 0, 4).pack(ours)
    damaged = bytearray(beat)
    damaged[-1] ^= 0xFF
    stream = b"\x00\xfd\x01junk" + beat + other + bytes(damaged) + own + beat
    inbound = InboundMavlink(own=(7, 196))
    for i in range(0, len(stream), 3):
        inbound.feed(stream[i : i + 3])
    summary = inbound.summary()
    assert summary["peer"] == "seen" and summary["peer_heartbeats"] == 2
    assert summary["peer_last"]["autopilot"] == m2.MAV_AUTOPILOT_ARDUPILOTMEGA and summary["peer_last"]["type"] == 2
    assert InboundMavlink().summary()["peer"] == "none"
    assert inbound.summary(time.monotonic() + 10)["peer"] == "lost"


def test_serial_link_raw_path_sends_bytes_as_they_are():
    received = []
    link = SerialLink("loop://", preamble=b"", on_receive=received.append)
    link.start()
    try:
        link.send_raw(b"\xfdabc")
        end = time.monotonic() + 2.0
        while b"".join(received) != b"\xfdabc" and time.monotonic() < end:
            time.sleep(0.01)
        assert b"".join(received) == b"\xfdabc"  # no COBS preamble, no framing
        assert link.stats()["bad_frames"] == 0
    finally:
        link.close()


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["ros2.enabled=true", "robot_id=robot-1"], "robot_id"),
        (["foxglove.listen=8765"], "foxglove.listen"),
        (["serial.protocol=nmea"], "serial.protocol"),
        (["record.image_format=bmp"], "record.image_format"),
        (["cameras.left=mcap2:/x"], "cameras.left"),
    ],
)
def test_the_config_refuses(overrides, key):
    with pytest.raises(ConfigError, match=key):
        load_config(None, overrides)


def test_outputs_are_off_by_default():
    config = load_config()
    assert not (config.ros2.enabled or config.foxglove.enabled or config.record.mcap)
    assert config.serial.protocol == "ranging"
