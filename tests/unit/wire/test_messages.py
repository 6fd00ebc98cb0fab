"""Message dicts (exact keys, units) and serial rows, checked through the real framing encoder."""

from __future__ import annotations

import math

import msgpack
import pytest

from firmware_link import framing as fr
from service.core.model import ObjectEstimate, TruthObject
from service.wire import messages


def _est(i, d, bearing=0.1, conf=0.8, label="ball"):
    return ObjectEstimate(
        id=i,
        label=label,
        distance_m=d,
        bearing_rad=bearing,
        forward_m=d * math.cos(bearing),
        lateral_m=d * math.sin(bearing),
        u=100.0,
        v=50.0,
        confidence=conf,
        source="fused",
        range_m=d * 1.05,
    )


def test_objects_message_has_exactly_the_documented_keys_nearest_first():
    m = messages.objects_message(
        seq=3, frame=12, stamp_ns=1_700_000_000_000_000_000, objects=[_est(1, 2.0), _est(2, 0.7)]
    )
    assert set(m) == {"seq", "frame", "stamp_ns", "objects"}
    assert [o["id"] for o in m["objects"]] == [2, 1]
    assert set(m["objects"][0]) == set(messages.OBJECT_KEYS)
    assert m["objects"][0]["distance_m"] == 0.7 and m["objects"][0]["source"] == "fused"
    assert msgpack.unpackb(msgpack.packb(m)) == m  # plain msgpack types only


def test_sectors_truth_and_status_messages():
    s = messages.sectors_message(
        seq=1, frame=2, stamp_ns=3, first_bearing_rad=-0.5, step_rad=0.0625, distances_cm=[120.0, float("nan"), 80.0]
    )
    assert s["distances_m"] == [1.2, None, 0.8]
    t = messages.truth_message(seq=9, truth=[TruthObject(1, "ball", 1.5, 30.0, 147.0, 10.0)])
    assert t["seq"] == 9 and t["objects"][0]["id"] == 1 and t["objects"][0]["distance_m"] == 1.5
    assert t["objects"][0]["bearing_rad"] == pytest.approx(math.atan2(30.0, 147.0), abs=1e-5)
    st = messages.status_message(
        stamp_ns=1,
        state="degraded",
        detail="x",
        fps=29.9,
        latency_ms=4.2,
        latency_p95_ms=6.0,
        skew_ms=0.0,
        serial={"state": "connected"},
        cameras={"state": "ok"},
        counters={"frames": 10, "dropped": 1, "bad_serial_frames": 2},
    )
    assert st["state"] == "degraded" and st["counters"]["bad_serial_frames"] == 2 and st["fps"] == 29.9
    with pytest.raises(ValueError):
        messages.status_message(
            stamp_ns=1,
            state="fine",
            detail="",
            fps=0,
            latency_ms=None,
            latency_p95_ms=None,
            skew_ms=None,
            serial={},
            cameras={},
            counters={"frames": 0, "dropped": 0, "bad_serial_frames": 0},
        )
    with pytest.raises(ValueError):
        messages.status_message(
            stamp_ns=1,
            state="ok",
            detail="",
            fps=0,
            latency_ms=None,
            latency_p95_ms=None,
            skew_ms=None,
            serial={},
            cameras={},
            counters={"frames": 0},
        )


def test_serial_rows_are_in_range_and_nearest_first():
    ests = [_est(70000, 70.0, bearing=3.2, conf=1.4), _est(2, 0.5, bearing=-0.2, conf=-0.1, label="post"), _est(3, 1.2)]
    rows = messages.serial_objects(ests, {"ball": 1, "post": 2})
    assert [r[2] for r in rows] == [500, 1200, 65535]  # mm, saturated
    assert rows[0] == [2, 2, 500, -1146, 0]
    assert rows[2][0] == 70000 & 0xFFFF and rows[2][4] == 100
    assert -18000 <= rows[2][3] <= 18000  # 3.2 rad wraps to about -176.6°
    assert rows[2][3] == messages.bearing_cdeg(3.2) == round(math.degrees(3.2 - 2 * math.pi) * 100)
    payload = fr.pack_objects(rows)  # the real encoder accepts them
    assert msgpack.unpackb(payload) == rows


def test_serial_objects_are_truncated_to_one_packet_by_the_encoder():
    ests = [_est(i, 0.5 + 0.1 * i) for i in range(60)]
    rows = messages.serial_objects(ests, {"ball": 1})
    assert len(rows) == 40
    payload = fr.pack_objects(rows)
    assert len(payload) <= fr.MAX_PAYLOAD
    kept = msgpack.unpackb(payload)
    assert kept == rows[: len(kept)]  # the nearest survive


def test_serial_heartbeat_and_sectors():
    assert messages.serial_heartbeat(fr.STATE_OK, 29.94, fr.HEALTH_SIMULATED) == (1, 299, fr.HEALTH_SIMULATED)
    assert messages.serial_heartbeat(fr.STATE_OK, float("nan"), 0)[1] == 0
    first, step, mm = messages.serial_sectors(-0.5, 0.0625, [120.0, float("nan"), 0.0, 1e6])
    assert (first, step) == (round(math.degrees(-0.5) * 100), round(math.degrees(0.0625) * 100))
    assert mm == [1200, 0, 0, 65535]
    fr.pack_sectors(first, step, mm)
    fr.pack_heartbeat(*messages.serial_heartbeat(fr.STATE_DEGRADED, 12.0, 0x1FF))


def test_range_reply_converts_to_metres():
    r = messages.range_reply(
        frame=4,
        stamp_ns=5,
        query="u=1;v=2",
        u=1.0,
        v=2.0,
        distance={
            "depth_cm": 150.0,
            "range_cm": 155.0,
            "ground_cm": float("nan"),
            "disparity_px": 10.0,
            "confidence": 0.5,
        },
    )
    assert r["depth_m"] == 1.5 and r["range_m"] == 1.55 and r["distance_m"] is None and r["frame"] == 4
