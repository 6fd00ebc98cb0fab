"""``serial.protocol = "mavlink"`` end to end: the real ``ranging serve`` on the sim writing to a
real pseudo-terminal, read on the controller's side with pymavlink's parser (not our encoder).

pymavlink parses every byte the service wrote (no bad data, no receive error), OBSTACLE_DISTANCE
comes at ≥ 10 Hz with the values of the msgpack sectors of the same frame (matched by the capture
time, ``time_usec``), HEARTBEAT at 1 Hz with the configured ids; HEARTBEATs the test sends as an
autopilot show up in the service's status.
"""

from __future__ import annotations

import math
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as m2

from tests.support import faultkit as fk
from tests.support.link_pty import PtyPort

pytestmark = [pytest.mark.system, pytest.mark.slow]

ROBOT = "mavbot"
SYSID, COMPID = 7, 196
UINT16_MAX = 65535


class RawBytes:
    """Stands in for the pty's frame decoder: keeps every chunk read with its arrival time."""

    def __init__(self):
        self.chunks: list[tuple[float, bytes]] = []
        self.packets: list = []
        self._lock = threading.Lock()

    def feed(self, data: bytes, t: float) -> None:
        with self._lock:
            self.chunks.append((t, bytes(data)))

    def get(self) -> list[tuple[float, bytes]]:
        with self._lock:
            return list(self.chunks)


def parse(chunks) -> tuple[list[tuple[float, object]], m2.MAVLink]:
    mav = m2.MAVLink(None)
    mav.robust_parsing = True  # bad bytes come back as MAVLink_bad_data instead of raising
    out = []
    for t, data in chunks:
        out += [(t, m) for m in mav.parse_buffer(data) or []]
    return out, mav


def expected_element(value_m, lo: int, hi: int) -> set[int]:
    """The OBSTACLE_DISTANCE values a msgpack sector value allows (MAVLINK.md's table)."""
    if value_m is None:  # unknown (no texture)
        return {UINT16_MAX}
    if value_m == math.inf:  # clear to the scan's range
        return {hi + 1}
    if value_m == -math.inf:
        return {lo}
    cm = value_m * 100.0
    candidates = {math.floor(cm + 0.5 + e) for e in (-0.01, 0.0, 0.01)}  # msgpack rounds to 0.1 mm
    return {hi + 1 if c > hi else max(c, lo) for c in candidates}


@pytest.fixture
def rig(tmp_path):
    port = fk.free_port()
    router = fk.router(port)
    collector = fk.Collector(router, ROBOT)
    pty = PtyPort(tmp_path)
    raw = pty.decoder = RawBytes()
    settings = fk.sim_settings(
        ROBOT,
        port,
        **{
            "serial.url": pty.path,
            "serial.protocol": "mavlink",
            "serial.mavlink_sysid": SYSID,
            "serial.mavlink_compid": COMPID,
        },
    )
    serve = fk.Serve(tmp_path, settings)
    try:
        serve.wait_serving()
        yield serve, pty, raw, collector
    finally:
        serve.stop()
        collector.close()
        pty.close()
        router.close()


def test_pymavlink_reads_obstacle_distance_at_frame_rate_and_heartbeats_at_1_hz(rig):
    serve, pty, raw, collector = rig
    autopilot = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    t_end = time.monotonic() + 8.0
    while time.monotonic() < t_end:  # an autopilot's heartbeats into the service meanwhile
        pty.write(
            autopilot.heartbeat_encode(m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4).pack(autopilot)
        )
        time.sleep(0.5)
    messages, mav = parse(raw.get())
    bad = [m for _, m in messages if isinstance(m, m2.MAVLink_bad_data)]
    assert not bad and mav.total_receive_errors == 0, (bad[:3], mav.total_receive_errors)
    assert messages, serve.logs()
    kinds = {m.get_type() for _, m in messages}
    assert kinds == {"HEARTBEAT", "OBSTACLE_DISTANCE", "DISTANCE_SENSOR"}, kinds
    for _, m in messages:
        assert (m.get_srcSystem(), m.get_srcComponent()) == (SYSID, COMPID)
    # rates over the last 6 s (past the start)
    t1 = messages[-1][0]
    t0 = t1 - 6.0
    window = [(t, m) for t, m in messages if t >= t0]
    obstacle = [m for _, m in window if m.get_type() == "OBSTACLE_DISTANCE"]
    beats = [(t, m) for t, m in window if m.get_type() == "HEARTBEAT"]
    ahead = [m for _, m in window if m.get_type() == "DISTANCE_SENSOR"]
    obstacle_hz, heartbeat_hz = len(obstacle) / 6.0, len(beats) / 6.0
    assert obstacle_hz >= 10.0, obstacle_hz
    assert len(ahead) / 6.0 >= 10.0, len(ahead)  # the nearest thing straight ahead, with every scan
    first_ahead, first_scan = ahead[0], obstacle[0]
    assert first_ahead.orientation == 0  # MAV_SENSOR_ROTATION_NONE: facing forward
    assert (first_ahead.min_distance, first_ahead.max_distance) == (first_scan.min_distance, 500)
    assert 0.8 <= heartbeat_hz <= 1.2, heartbeat_hz
    gaps = [b[0] - a[0] for a, b in zip(beats, beats[1:])]
    assert all(0.7 <= g <= 1.3 for g in gaps), gaps
    for _, hb in beats:
        assert (hb.type, hb.autopilot) == (m2.MAV_TYPE_ONBOARD_CONTROLLER, m2.MAV_AUTOPILOT_INVALID)
        assert hb.system_status == m2.MAV_STATE_ACTIVE and hb.mavlink_version == 3

    # the values are the sectors' of the same frame (time_usec = capture time, UNIX µs)
    sectors = {m["stamp_ns"] // 1000: m for m in collector.messages("sectors")}
    matched = measured = 0
    for od in (m for _, m in messages if m.get_type() == "OBSTACLE_DISTANCE"):
        packed = sectors.get(od.time_usec)
        if packed is None:
            continue
        matched += 1
        assert od.frame == m2.MAV_FRAME_BODY_FRD
        assert od.increment_f == pytest.approx(math.degrees(packed["step_rad"]), abs=1e-3)
        assert od.angle_offset == pytest.approx(math.degrees(packed["first_bearing_rad"]), abs=1e-3)
        lo, hi = od.min_distance, od.max_distance
        assert hi == 500 and 1 <= lo < hi  # sectors.max_distance_m = 5
        values = packed["distances_m"]
        for i, value in enumerate(values):
            assert od.distances[i] in expected_element(value, lo, hi), (i, value, od.distances[i])
            measured += value is not None and value != -math.inf
        assert all(d == UINT16_MAX for d in od.distances[len(values) :])
    assert matched >= 100 and measured > 0, (matched, measured)

    # the autopilot's heartbeats reached the status
    # (the first status that saw the peer may predate its second heartbeat: wait for one that counts two)
    seen_twice = lambda s: s["serial"].get("peer") == "seen" and s["serial"]["peer_heartbeats"] >= 2  # noqa: E731
    got = collector.wait_status(seen_twice, 5.0)
    assert got, collector.last_status()
    serial = got[1]["serial"]
    assert serial["protocol"] == "mavlink" and serial["peer_heartbeats"] >= 2
    assert serial["peer_last"]["autopilot"] == m2.MAV_AUTOPILOT_ARDUPILOTMEGA and serial["peer_last"]["sysid"] == 1
    assert got[1]["counters"]["bad_serial_frames"] == 0
    print(
        f"mavlink: {len(messages)} messages, OBSTACLE_DISTANCE {obstacle_hz:.1f} Hz, HEARTBEAT {heartbeat_hz:.2f} Hz "
        f"(gaps {min(gaps):.2f}-{max(gaps):.2f} s), {matched} scans matched to the msgpack sectors"
    )
