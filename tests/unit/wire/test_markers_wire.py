"""A marker on every wire: the objects message's keys, the serial row of class 254 (decoded by the
spec's own decoder), ROS 2's Detection3DArray (``class_id = "marker:<id>"``, decoded by rosbags),
Foxglove's scene entity."""

from __future__ import annotations

import math

import msgpack

from firmware_link import framing as fr
from service.core.model import MarkerEstimate, ObjectEstimate
from service.wire import foxglove as fm
from service.wire import messages
from service.wire import ros2 as rm
from tests.oracles import link_spec_decoder as spec
from tests.support.foxglove_client import decode, message_types

MARKER = MarkerEstimate(
    id=5,
    label="marker",
    distance_m=1.5,
    bearing_rad=math.radians(-4.2),
    forward_m=1.496,
    lateral_m=-0.11,
    u=150.0,
    v=110.0,
    confidence=0.97,
    source="both",
    range_m=1.52,
    stereo_m=1.519,
    marker_id=586,
    yaw_rad=math.radians(-31.5),
    size_range_m=1.522,
    agree=True,
    height_m=0.62,
    side_m=0.2,
)
BALL = ObjectEstimate(5 + 1, "ball", 0.9, 0.17, 0.88, 0.15, 200.0, 180.0, 0.8, "fused", range_m=1.0)


def test_the_objects_message_carries_the_markers_keys():
    entry, ball = messages.objects_message(seq=1, frame=2, stamp_ns=3, objects=[MARKER, BALL])["objects"][::-1]
    assert entry["label"] == "marker" and entry["marker_id"] == 586
    assert entry["yaw_rad"] == round(math.radians(-31.5), 5)
    assert (entry["stereo_m"], entry["size_range_m"], entry["agree"], entry["source"]) == (1.519, 1.522, True, "both")
    assert entry["range_m"] == 1.52 and entry["distance_m"] == 1.5
    assert not set(messages.MARKER_KEYS) & set(ball)  # other objects as before


def test_the_serial_row_of_a_marker_has_its_id_and_yaw():
    rows = messages.serial_objects([MARKER, BALL], {"ball": 1, "marker": 254})
    assert rows == [[6, 1, 900, 974, 80], [5, 254, 1500, -420, 97, 586, -3150]]
    payload = fr.pack_objects(rows)
    decoded = spec.object_rows(msgpack.unpackb(payload))
    assert decoded[1] == {
        "id": 5,
        "class_id": 254,
        "distance_mm": 1500,
        "bearing_cdeg": -420,
        "confidence_pct": 97,
        "marker_id": 586,
        "yaw_cdeg": -3150,
    }


def test_ros2_detection_of_a_marker():
    data = rm.objects_message([MARKER, BALL], 1_700_000_000_123_456_789, "robot1/ranging_floor", radius_m={"ball": 0.1})
    msg = rm.typestore().deserialize_cdr(data, rm.DETECTION_3D_ARRAY)
    ball, marker = msg.detections
    assert marker.results[0].hypothesis.class_id == "marker:586" and ball.results[0].hypothesis.class_id == "ball"
    p = marker.results[0].pose.pose
    assert (p.position.x, p.position.y, p.position.z) == (1.496, 0.11, 0.62)
    # a turn of −yaw about z (REP 103: counter-clockwise), the face's normal along −x at 0
    yaw = 2 * math.atan2(p.orientation.z, p.orientation.w)
    assert math.isclose(yaw, math.radians(31.5), abs_tol=1e-9)
    assert (marker.bbox.size.x, marker.bbox.size.y, marker.bbox.size.z) == (0.0, 0.2, 0.2)
    assert ball.results[0].pose.pose.orientation.w == 1.0 and ball.bbox.size.x == 0.2


def test_foxglove_entity_of_a_marker():
    update = fm.scene_update([MARKER, BALL], stamp_ns=5)
    schema = update.get_schema()
    decoded = decode(message_types(schema.data), schema.name, update.encode())
    marker, ball = decoded["entities"]
    assert marker["texts"][0]["text"] == "marker 586 1.50 m"
    meta = {kv["key"]: kv["value"] for kv in marker["metadata"]}
    assert meta["marker_id"] == "586" and meta["agree"] == "True" and "yaw_rad" in meta
    assert {kv["key"] for kv in ball["metadata"]} == {"confidence", "source", "distance_m"}
