"""firmware_link.mavlink against the ecosystem's own decoder (pymavlink) and the receivers' rules.

pymavlink is the oracle: it parses every frame (CRC, CRC_EXTRA, length, truncation) and its own
encoder packs the same fields into the same bytes.  The ArduPilot and PX4 rules the encoding is
chosen for are transcribed (``ardupilot_view``, ``px4_index``) from their sources (MAVLINK.md).
"""

from __future__ import annotations

import ast
import math
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m2

from firmware_link import mavlink as ml

ROOT = Path(__file__).resolve().parents[3]
INF, NAN = math.inf, math.nan


def parse(data: bytes, *, chunks: int | None = None) -> list:
    """Every message pymavlink finds in ``data`` (fed whole, or in random chunks); fails on any error."""
    mav = m2.MAVLink(None)
    mav.robust_parsing = True  # bad bytes come back as MAVLink_bad_data instead of raising
    out = []
    if chunks is None:
        out += mav.parse_buffer(data) or []
    else:
        rng = random.Random(chunks)
        i = 0
        while i < len(data):
            n = rng.randint(1, 40)
            msg = mav.parse_char(data[i : i + n])
            i += n
            while msg is not None:  # parse_char returns one message; drain what it buffered
                out.append(msg)
                msg = mav.parse_char(b"")
    bad = [m for m in out if isinstance(m, m2.MAVLink_bad_data)]
    assert not bad and mav.total_receive_errors == 0, (bad, mav.total_receive_errors)
    return out


def fields(**kw):
    base = dict(time_usec=1_000_000, first_bearing_rad=-0.36, step_rad=0.09, min_distance_cm=20, max_distance_cm=500)
    base.update(kw)
    return ml.obstacle_distance_fields(**base)


def pymavlink_pack(message, seq, sysid, compid) -> bytes:
    ref = m2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    ref.seq = seq
    return message.pack(ref)


def ardupilot_view(f: dict) -> list[tuple[float, float]]:
    """(mid_angle_deg, distance_m) ArduPilot keeps from one OBSTACLE_DISTANCE: the loop of
    AP_Proximity_MAV::handle_obstacle_distance_msg (range_check; mid_angle = j·increment + offset)."""
    increment = f["increment_f"] if f["increment_f"] != 0 else f["increment"]
    total = min(int(360.0 / abs(increment) + 0.5), 72)
    kept = []
    for j in range(total):
        cm = f["distances"][j]
        if cm == 0 or cm == 65535 or cm < f["min_distance"] or cm > f["max_distance"]:
            continue
        kept.append(((j * increment + f["angle_offset"]) % 360.0, cm * 0.01))
    return kept


def px4_index(bin_deg: float, f: dict) -> int:
    """PX4 CollisionPrevention::_addObstacleSensorData (BODY_FRD): the element a 5° map bin reads."""
    return math.ceil(((bin_deg - f["angle_offset"]) % 360.0) / f["increment_f"])


# ----------------------------------------------------------------------------- the definitions


def test_crc_check_value_and_pymavlink():
    assert ml.crc16_mcrf4xx(b"123456789") == 0x6F91  # CRC-16/MCRF4XX's catalogue check value
    assert ml.crc16_mcrf4xx(b"6789", ml.crc16_mcrf4xx(b"12345")) == 0x6F91
    data = bytes(range(256)) * 3
    assert ml.crc16_mcrf4xx(data) == m2.x25crc(data).crc


def test_wire_layout_and_crc_extra_are_the_generated_dialects():
    hb, od = m2.MAVLink_heartbeat_message, m2.MAVLink_obstacle_distance_message
    ds = m2.MAVLink_distance_sensor_message
    assert ml.HEARTBEAT_STRUCT.format == hb.unpacker.format
    assert ml.OBSTACLE_DISTANCE_STRUCT.format == od.unpacker.format
    assert ml.DISTANCE_SENSOR_STRUCT.format == ds.unpacker.format
    assert ml.OBSTACLE_DISTANCE_STRUCT.size == 167
    assert ml.CRC_EXTRA == {hb.id: hb.crc_extra, od.id: od.crc_extra, ds.id: ds.crc_extra}
    assert ml.MSG_ID_DISTANCE_SENSOR == m2.MAVLINK_MSG_ID_DISTANCE_SENSOR
    assert (ml.MSG_ID_HEARTBEAT, ml.MSG_ID_OBSTACLE_DISTANCE) == (m2.MAVLINK_MSG_ID_HEARTBEAT, 330)
    assert od.ordered_fieldnames == [
        "time_usec", "distances", "min_distance", "max_distance", "sensor_type", "increment",
        "increment_f", "angle_offset", "frame",
    ]  # fmt: skip
    for name in (
        "MAV_TYPE_ONBOARD_CONTROLLER", "MAV_AUTOPILOT_INVALID", "MAV_STATE_ACTIVE", "MAV_STATE_BOOT",
        "MAV_STATE_CRITICAL", "MAV_COMP_ID_OBSTACLE_AVOIDANCE", "MAV_FRAME_BODY_FRD",
        "MAV_DISTANCE_SENSOR_UNKNOWN", "MAV_DISTANCE_SENSOR_LASER",
    ):  # fmt: skip
        assert getattr(ml, name) == getattr(m2, name), name


def test_firmware_link_mavlink_imports_only_the_standard_library():
    tree = ast.parse((ROOT / "firmware_link" / "mavlink.py").read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert names <= {"__future__", "math", "numbers", "struct", "typing"}, names


def test_the_oracle_rejects_a_damaged_frame():
    frame = bytearray(ml.heartbeat(1, 1, 196))
    frame[12] ^= 0x01  # one payload bit
    with pytest.raises(AssertionError):
        parse(bytes(frame))
    wrong_extra = ml.encode_frame(0, ml.heartbeat_payload(), seq=1, sysid=1, compid=196, crc_extra=51)
    with pytest.raises(AssertionError):
        parse(wrong_extra)


# ----------------------------------------------------------------------------- HEARTBEAT


def test_heartbeat_parses_with_its_fields_and_matches_pymavlinks_bytes():
    frame = ml.heartbeat(7, 42, 196)
    (msg,) = parse(frame)
    assert msg.get_type() == "HEARTBEAT"
    assert (msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent()) == (7, 42, 196)
    assert (msg.type, msg.autopilot, msg.base_mode, msg.custom_mode) == (18, 8, 0, 0)
    assert (msg.system_status, msg.mavlink_version) == (4, 3)
    assert frame[0] == 0xFD and frame[2] == frame[3] == 0  # MAVLink 2, no flags (unsigned)
    assert frame == pymavlink_pack(m2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), 7, 42, 196)
    (boot,) = parse(ml.heartbeat(0, 1, 1, system_status=ml.MAV_STATE_BOOT))
    assert boot.system_status == m2.MAV_STATE_BOOT


def test_trailing_zeros_are_cut_as_pymavlink_does():
    f = fields(distances_cm=[100.0] * 4)
    f.update(frame=0, angle_offset=0.0, increment_f=0.0, increment=5)  # a payload ending in zeros
    payload = ml.obstacle_distance_payload(f)
    frame = ml.encode_frame(330, payload, seq=3, sysid=1, compid=196, crc_extra=23)
    assert frame[1] == len(payload.rstrip(b"\x00")) < len(payload)
    assert frame == pymavlink_pack(m2.MAVLink_obstacle_distance_message(**f), 3, 1, 196)
    (msg,) = parse(frame)
    assert (msg.frame, msg.angle_offset, msg.increment_f, msg.increment) == (0, 0.0, 0.0, 5)
    zeros = ml.encode_frame(0, bytes(9), seq=0, sysid=1, compid=1, crc_extra=50)
    assert zeros[1] == 1  # the first payload byte is always sent
    (msg,) = parse(zeros)
    assert msg.mavlink_version == 0


# ----------------------------------------------------------------------------- OBSTACLE_DISTANCE


def test_sector_states_on_the_wire():
    values = [123.4, INF, -INF, NAN, None, -5.0, 0.0, 10.0, 19.6, 500.4, 500.6, 7000.0, 20.0, 499.5]
    want = [123, 501, 20, 65535, 65535, 65535, 20, 20, 20, 500, 501, 501, 20, 500]
    assert [ml.sector_code(v, 20, 500) for v in values] == want
    frame = ml.obstacle_distance(9, 1, 196, 5_000_000, **_scan(values))
    (msg,) = parse(frame)
    assert msg.get_type() == "OBSTACLE_DISTANCE"
    assert msg.distances == want + [65535] * (72 - len(want))  # beyond the last sector: no sensor
    assert (msg.min_distance, msg.max_distance, msg.frame) == (20, 500, 12)
    assert (msg.time_usec, msg.sensor_type, msg.get_seq()) == (5_000_000, 4, 9)


def _scan(values, **kw):
    return dict(
        first_bearing_rad=-0.36, step_rad=0.72 / len(values), distances_cm=values, min_distance_cm=20,
        max_distance_cm=500, **kw,
    )  # fmt: skip


def test_too_close_reads_as_an_obstacle_to_ardupilot_and_clear_and_unknown_as_none():
    f = fields(distances_cm=[-INF, INF, NAN, 250.0], first_bearing_rad=0.0, step_rad=math.radians(10))
    kept = ardupilot_view(f)
    assert kept == [(0.0, pytest.approx(0.2)), (30.0, pytest.approx(2.5))]  # too close: min_distance, ahead
    # what the spec alone would allow (0 = "practically touching") ArduPilot drops: why min_distance
    assert ardupilot_view({**f, "distances": [0] + f["distances"][1:]}) == [(30.0, pytest.approx(2.5))]


def test_angles_follow_the_sector_layout_clockwise_as_body_frd():
    first, step = math.radians(-20.0), math.radians(2.5)
    values = [float(100 + i) for i in range(16)]
    scan = dict(first_bearing_rad=first, step_rad=step, distances_cm=values, min_distance_cm=20, max_distance_cm=500)
    (msg,) = parse(ml.obstacle_distance(0, 1, 196, 0, **scan))
    assert msg.increment_f == pytest.approx(2.5) and msg.angle_offset == pytest.approx(-20.0)
    assert msg.increment == 0  # 2.5° has no exact u8 form; increment_f rules
    for j, cm in enumerate(msg.distances[:16]):  # element j at offset + j·increment = sector j's bearing
        assert cm == 100 + j
    # REP 103 bearings (left positive) are mirrored: the rightmost sector comes first
    f = fields(distances_cm=values, first_bearing_rad=first, step_rad=step, clockwise=False)
    assert f["increment_f"] == pytest.approx(2.5) and f["angle_offset"] == pytest.approx(-17.5)
    assert f["distances"][:16] == [int(v) for v in reversed(values)]


def test_an_obstacle_on_the_right_is_at_a_positive_frd_angle():
    # the project's own sector scan (service.fusion.sectors): X right, Y forward, cm
    from service.fusion.sectors import sector_scan

    X, Y = np.array([60.0, 60.5]), np.array([200.0, 200.0])
    scan = sector_scan(X, Y, first_bearing_rad=-0.4, step_rad=0.1, count=8, max_distance_cm=500)
    f = fields(first_bearing_rad=scan.first_bearing_rad, step_rad=scan.step_rad, distances_cm=scan.distances_cm)
    ((angle, distance_m),) = ardupilot_view(f)
    # atan2(60, 200) = 16.7° to the right: clockwise, positive; within half a sector (2.9°)
    assert angle == pytest.approx(math.degrees(math.atan2(60.25, 200)), abs=math.degrees(0.05))
    assert distance_m == pytest.approx(math.hypot(60.25, 200) / 100, abs=0.02)


def test_fields_are_what_pymavlink_decodes_and_packs():
    values = [float(v) for v in np.linspace(30, 480, 24)] + [INF, -INF, NAN] * 3
    kw = _scan(values)
    f = fields(**{k: v for k, v in kw.items() if k not in ("min_distance_cm", "max_distance_cm")})
    frame = ml.obstacle_distance(200, 3, 196, 1_000_000, **kw)
    (msg,) = parse(frame)
    for name, value in f.items():
        assert getattr(msg, name) == value, name
    assert frame == pymavlink_pack(m2.MAVLink_obstacle_distance_message(**f), 200, 3, 196)


def test_grid_of_5_degrees_for_px4():
    values = [300.0] * 8 + [INF] * 8  # left half an obstacle at 3 m, right half clear
    f = fields(distances_cm=values, first_bearing_rad=math.radians(-20.625), step_rad=math.radians(2.75),
               increment_deg=5.0)  # fmt: skip
    assert (f["increment_f"], f["increment"], f["angle_offset"]) == (5.0, 5, -20.0)
    # elements centred -20..20°: the outer ones reach past the view (±22°), so never clear
    assert f["distances"][:9] == [300, 300, 300, 300, 300, 501, 501, 501, 65535]
    assert f["distances"][9:] == [65535] * 63
    assert all(px4_index(b, f) < 72 for b in range(0, 360, 5))  # PX4 reads inside the array
    (msg,) = parse(ml.obstacle_distance(1, 1, 196, 0, **_scan(values, increment_deg=5.0)))
    assert msg.increment_f == 5.0


def test_native_layout_narrower_than_5_degrees_would_overrun_px4():
    # why MAVLINK.md tells PX4 users to pass increment_deg=5.0: PX4 indexes past distances[71]
    f = fields(distances_cm=[100.0] * 16, step_rad=math.radians(2.5))
    assert max(px4_index(b, f) for b in range(0, 360, 5)) >= 72


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(min_distance_cm=0), "min_distance_cm"),
        (dict(min_distance_cm=500), "max_distance_cm"),
        (dict(max_distance_cm=65534), "max_distance_cm"),
        (dict(step_rad=0.0), "step_rad"),
        (dict(first_bearing_rad=NAN), "finite"),
        (dict(distances_cm=[]), "no sectors"),
        (dict(distances_cm=[1.0] * 73, step_rad=0.01), "increment_deg"),
        (dict(distances_cm=[1.0] * 10, step_rad=1.0), "360"),
        (dict(increment_deg=1.0), "increment_deg"),
        (dict(distances_cm=[1.0] * 72, step_rad=math.radians(5.0), increment_deg=5.0), "elements"),
        (dict(time_usec=-1), "time_usec"),
        (dict(time_usec=True), "int"),
    ],
)
def test_bad_arguments_raise(kw, match):
    base = dict(distances_cm=[100.0] * 8)
    with pytest.raises(ValueError, match=match):
        fields(**(base | kw))


@pytest.mark.parametrize("sysid, compid", [(0, 196), (1, 0), (256, 1)])
def test_source_ids_are_checked(sysid, compid):
    with pytest.raises(ValueError):
        ml.heartbeat(0, sysid, compid)


# ----------------------------------------------------------------------------- the sender


def _values(k: int) -> list[float]:
    return [150.0 + 10 * ((i + k) % 30) if (i + k) % 7 else INF for i in range(16)]


def test_sequence_rolls_over_at_255():
    sender = ml.MavlinkSender(1, 196, min_distance_cm=20, max_distance_cm=500)
    data = b"".join(sender.scan(0.01 * k, k, **_layout(_values(k))) for k in range(600))
    msgs = parse(data)
    assert [m.get_seq() for m in msgs] == [i % 256 for i in range(len(msgs))]
    assert len(msgs) == 2 * 600 + 6  # OBSTACLE_DISTANCE + DISTANCE_SENSOR per scan, a heartbeat at t = 0, 1, …, 5 s
    assert sender.seq == len(msgs) % 256


def _layout(values):
    return dict(first_bearing_rad=-0.36, step_rad=0.045, distances_cm=values)


def test_ten_seconds_at_10_hz_with_1_hz_heartbeats_parse_completely():
    sender = ml.MavlinkSender(1, ml.MAV_COMP_ID_OBSTACLE_AVOIDANCE, min_distance_cm=20, max_distance_cm=500)
    t0 = 1234.5  # a monotonic clock's reading
    stream, times = bytearray(), []
    for k in range(100):
        now = t0 + k * 0.1
        stream += sender.scan(now, int(now * 1e6), **_layout(_values(k)))
        times.append(now)
    msgs = parse(bytes(stream), chunks=1)  # fed in random slices, as a UART delivers it
    kinds = [m.get_type() for m in msgs]
    assert kinds.count("OBSTACLE_DISTANCE") == 100 and kinds.count("HEARTBEAT") == 10
    assert kinds.count("DISTANCE_SENSOR") == 100
    assert all(m.get_srcComponent() == 196 and m.get_srcSystem() == 1 for m in msgs)
    scans = [m for m in msgs if m.get_type() == "OBSTACLE_DISTANCE"]
    for k, m in enumerate(scans):
        assert m.time_usec == int(times[k] * 1e6)
        assert m.distances[:16] == [ml.sector_code(v, 20, 500) for v in _values(k)]
    # heartbeats come first in their scan's bytes, on the 1 s grid
    beats = [i for i, kind in enumerate(kinds) if kind == "HEARTBEAT"]
    assert [kinds[i + 1] for i in beats] == ["OBSTACLE_DISTANCE"] * 10
    assert sender.counts == {"heartbeats": 10, "obstacle_distance": 100, "distance_sensor": 100}


def test_heartbeat_schedule_without_scans_and_after_a_stall():
    sender = ml.MavlinkSender(min_distance_cm=20, max_distance_cm=500)
    sent = [t for t in np.arange(0.0, 3.05, 0.05) if sender.poll(float(t))]
    assert np.allclose(sent, [0.0, 1.0, 2.0, 3.0])
    assert not sender.heartbeat_due(3.5) and sender.heartbeat_due(4.0)
    assert sender.poll(9.7) and not sender.poll(9.8)  # a 6 s stall: one heartbeat, not six
    assert not sender.heartbeat_due(10.6) and sender.heartbeat_due(10.7)
    (msg,) = parse(ml.heartbeat(0, sender.sysid, sender.compid))
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 196)


def test_a_scan_that_cannot_be_encoded_sends_nothing():
    sender = ml.MavlinkSender(min_distance_cm=20, max_distance_cm=500)
    with pytest.raises(ValueError):
        sender.scan(0.0, 0, first_bearing_rad=0.0, step_rad=-1.0, distances_cm=[1.0])
    assert sender.seq == 0 and sender.heartbeat_due(0.0)
    with pytest.raises(TypeError):
        ml.MavlinkSender(min_distance_cm=20, max_distance_cm=500, clokwise=False)
    with pytest.raises(ValueError, match="now_s"):
        sender.poll(math.nan)


# ----------------------------------------------------------------------------- properties

SECTOR_VALUE = st.one_of(
    st.floats(min_value=-50.0, max_value=70000.0, allow_nan=False),
    st.sampled_from([INF, -INF, NAN, None, 0.0]),
)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    values=st.lists(SECTOR_VALUE, min_size=1, max_size=72),
    first_deg=st.floats(-180.0, 180.0),
    step_deg=st.floats(0.2, 5.0),
    lo=st.integers(1, 200),
    span=st.integers(1, 5000),
    clockwise=st.booleans(),
    grid=st.sampled_from([None, 5.0, 10.0]),
    seq=st.integers(0, 255),
    time_usec=st.integers(0, (1 << 64) - 1),
)
def test_property_every_scan_parses_to_its_fields(values, first_deg, step_deg, lo, span, clockwise, grid, seq,
                                                  time_usec):  # fmt: skip
    hi = lo + span
    kw = dict(first_bearing_rad=math.radians(first_deg), step_rad=math.radians(step_deg), distances_cm=values,
              min_distance_cm=lo, max_distance_cm=hi, clockwise=clockwise, increment_deg=grid)  # fmt: skip
    try:
        f = ml.obstacle_distance_fields(time_usec=time_usec, **kw)
    except ValueError as exc:  # only a view a grid of 72 cannot hold
        assert grid is not None and "elements" in str(exc)
        return
    frame = ml.obstacle_distance(seq, 1, 196, time_usec, **kw)
    (msg,) = parse(frame)
    for name, value in f.items():
        assert getattr(msg, name) == value, name
    assert msg.get_seq() == seq
    codes = [ml.sector_code(v, lo, hi) for v in values]
    assert all(c == 65535 or lo <= c <= hi + 1 for c in f["distances"])
    for v, c in zip(values, codes):  # a near obstacle never reads as clear or unknown
        if v is not None and (v == -INF or 0 <= v < lo):
            assert c == lo
    if grid is None:
        assert f["distances"][: len(codes)] == (codes if clockwise else codes[::-1])
        return
    # on a grid: the element holding a sector's centre is at least as near as that sector
    first = first_deg if clockwise else -(first_deg + (len(values) - 1) * step_deg)
    ordered = codes if clockwise else codes[::-1]
    for i, c in enumerate(ordered):
        centre = first + i * step_deg
        rel = (centre - f["angle_offset"] + 0.5 * grid) % 360.0 - 0.5 * grid  # from element 0's centre
        j = round(rel / grid)
        if abs(rel - j * grid) > 0.49 * grid:
            continue  # on an element boundary: either side may hold it
        element = f["distances"][j % 72]
        if c <= hi:  # an obstacle: never hidden, never clear
            assert element <= c
        if element == hi + 1:
            assert c == hi + 1


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(st.tuples(st.booleans(), st.lists(SECTOR_VALUE, min_size=1, max_size=30)), max_size=20))
def test_property_any_mix_of_frames_parses_as_a_stream(frames):
    sender = ml.MavlinkSender(9, 196, min_distance_cm=10, max_distance_cm=1000)
    data, want = b"", []
    for k, (beat, values) in enumerate(frames):
        if beat:
            data += sender.heartbeat(float(k))
            want.append("HEARTBEAT")
        data += sender.scan(float(k), k, first_bearing_rad=-0.5, step_rad=1.0 / len(values), distances_cm=values)
        want.append("OBSTACLE_DISTANCE")
    got = [m.get_type() for m in parse(data, chunks=len(data))]
    assert [w for w in got if w == "OBSTACLE_DISTANCE"] == [w for w in want if w == "OBSTACLE_DISTANCE"]
    assert sender.seq == len(got) % 256


@pytest.mark.parametrize(
    "ahead, expected",
    [
        ((130.0, 95.4), 95),  # both sectors meeting at bearing 0: the nearer
        ((INF, INF), 501),  # clear ahead: max + 1
        ((-INF, 80.0), 20),  # too close ahead: min_distance, never clear
        ((NAN, NAN), 65535),  # nothing known ahead: UINT16_MAX
        ((NAN, 240.0), 240),  # one of the two measured
    ],
)
def test_distance_sensor_reports_the_nearest_thing_straight_ahead(ahead, expected):
    # 8 sectors of 0.1 rad from -0.4 rad: sectors 3 and 4 meet at bearing 0 (centres -0.05, +0.05)
    distances = [300.0, 310.0, 320.0, ahead[0], ahead[1], 330.0, 340.0, 350.0]
    sender = ml.MavlinkSender(1, 196, min_distance_cm=20, max_distance_cm=500)
    data = sender.scan(12.5, 99, first_bearing_rad=-0.35, step_rad=0.1, distances_cm=distances)
    msgs = parse(data)
    (ds,) = [m for m in msgs if m.get_type() == "DISTANCE_SENSOR"]
    assert ds.current_distance == expected
    assert (ds.min_distance, ds.max_distance, ds.orientation, ds.covariance) == (20, 500, 0, 255)
    assert ds.time_boot_ms == 12500
    assert ds.horizontal_fov == pytest.approx(0.1, rel=1e-6)


def test_distance_sensor_frame_is_pymavlinks_own():
    frame = ml.distance_sensor(
        7, 1, 196, time_boot_ms=4242, min_distance_cm=20, max_distance_cm=500, current_cm=123, horizontal_fov_rad=0.1
    )
    msg = m2.MAVLink_distance_sensor_message(4242, 20, 500, 123, 4, 0, 0, 255, ml._f32(0.1), 0.0, [0.0] * 4, 0)
    assert frame == pymavlink_pack(msg, 7, 1, 196)
