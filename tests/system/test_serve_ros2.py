"""``[ros2] enabled = true`` end to end: the real ``ranging serve`` on the sim, a real Zenoh router.

A plain Zenoh subscriber (not the project's) on rmw_zenoh's exact key of ``/robot1/ranging/scan``
and on the objects' key receives every sample with rmw_zenoh's attachment; the graph's liveliness
tokens are present while the service runs and gone after it; rosbags (a typestore built here, with
vision_msgs from its own definitions) decodes the payloads to the same sectors and objects as the
service's msgpack messages of the same frame (matched by the capture stamp).
"""

from __future__ import annotations

import math
import struct
import threading

import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from tests.support import faultkit as fk

pytestmark = [pytest.mark.system, pytest.mark.slow]

ROBOT = "robot1"
SCAN_KEY = (
    "0/robot1/ranging/scan/sensor_msgs::msg::dds_::LaserScan_/"
    "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828"
)
OBJECTS_KEY = (
    "0/robot1/ranging/objects/vision_msgs::msg::dds_::Detection3DArray_/"
    "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018"
)
VISION_MSGS = {  # vision_msgs 4.1.1 (Jazzy), msg/*.msg fields
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
}


def typestore():
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


class Raw:
    """Every sample on one key: (payload, attachment bytes or None), from zenoh's own subscriber."""

    def __init__(self, session, key):
        self.items: list[tuple[bytes, bytes | None]] = []
        self.keys: set[str] = set()
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.items.append((sample.payload.to_bytes(), att))
            self.keys.add(str(sample.key_expr))

    def get(self):
        with self._lock:
            return list(self.items)


def tokens(session) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/**", timeout=3.0) if r.ok is not None}


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@pytest.fixture
def running(tmp_path):
    port = fk.free_port()
    router = fk.router(port)
    listener = fk.client_session(port)
    collector = fk.Collector(listener, ROBOT)
    scans, objects = Raw(listener, SCAN_KEY), Raw(listener, OBJECTS_KEY)
    serve = fk.Serve(tmp_path, fk.sim_settings(ROBOT, port, **{"ros2.enabled": True}))
    try:
        serve.wait_serving()
        yield serve, listener, collector, scans, objects
    finally:
        serve.stop()
        collector.close()
        listener.close()
        router.close()


def test_scan_and_objects_on_rmw_zenohs_keys_decode_to_the_msgpack_messages(running):
    serve, listener, collector, scans, objects = running
    assert fk.wait_until(lambda: len(scans.get()) >= 90 and len(objects.get()) >= 90, 30.0), serve.logs()

    # the graph: the node and its two publishers, as rmw_zenoh declares them
    live = tokens(listener)
    node = [t for t in live if "/NN/" in t]
    pubs = [t for t in live if "/MP/" in t]
    assert len(node) == 1 and node[0].startswith("@ros2_lv/0/") and node[0].endswith("/NN/%/%robot1/ranging"), live
    assert len(pubs) == 3, live
    assert any("/%robot1%ranging%scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1913980" in t for t in pubs)
    assert any("/%robot1%ranging%objects/vision_msgs::msg::dds_::Detection3DArray_/RIHS01_793f5eab" in t for t in pubs)
    assert any("/%robot1%ranging%points/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_9198cabf7da3" in t for t in pubs)

    # every sample carries the attachment; sequence numbers count up by one per publisher
    for raw in (scans, objects):
        items = raw.get()
        seqs, gids = [], set()
        for _, att in items:
            assert att is not None and len(att) == 33 and att[16] == 16
            seq, _source_ns = struct.unpack_from("<qq", att)
            seqs.append(seq)
            gids.add(att[17:])
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[0] >= 1, seqs[:20]
        assert len(gids) == 1
    assert scans.keys == {SCAN_KEY} and objects.keys == {OBJECTS_KEY}

    ros = typestore()
    sectors = {m["stamp_ns"]: m for m in collector.messages("sectors")}
    packed_objects = {m["stamp_ns"]: m for m in collector.messages("objects")}
    matched = 0
    for payload, _ in scans.get():
        scan = ros.deserialize_cdr(payload, "sensor_msgs/msg/LaserScan")
        assert scan.header.frame_id == "robot1/ranging_floor"
        packed = sectors.get(stamp_ns(scan.header))
        if packed is None:
            continue
        matched += 1
        values = packed["distances_m"]
        assert len(scan.ranges) == len(values)
        assert scan.angle_increment == pytest.approx(packed["step_rad"], abs=1e-4)
        assert scan.angle_max == pytest.approx(-packed["first_bearing_rad"], abs=1e-4)
        for expected, got in zip(values, scan.ranges[::-1]):  # REP 103: counter-clockwise
            if expected is None:  # unknown (NaN) or clear (+Inf) in the msgpack message
                assert math.isnan(got) or got == math.inf
            elif expected == -math.inf:
                assert got == -math.inf  # too close (REP 117)
            else:
                assert got == pytest.approx(expected, abs=2e-4)
    assert matched >= 60, (matched, len(scans.get()), len(sectors))

    matched = seen = 0
    for payload, _ in objects.get():
        msg = ros.deserialize_cdr(payload, "vision_msgs/msg/Detection3DArray")
        packed = packed_objects.get(stamp_ns(msg.header))
        if packed is None:
            continue
        matched += 1
        assert len(msg.detections) == len(packed["objects"])
        for det, entry in zip(msg.detections, packed["objects"]):
            seen += 1
            assert det.id == str(entry["id"])
            assert det.results[0].hypothesis.class_id == entry["label"]
            assert det.results[0].hypothesis.score == pytest.approx(entry["confidence"], abs=1e-3)
            position = det.bbox.center.position
            assert position.x == pytest.approx(entry["forward_m"], abs=1e-4)
            assert position.y == pytest.approx(-entry["lateral_m"], abs=1e-4)  # REP 103: y left
            if entry["label"] == "ball":  # the sim's balls: 10 cm radius
                assert det.bbox.size.x == pytest.approx(0.2) and position.z == pytest.approx(0.1)
    assert matched >= 60 and seen >= 30, (matched, seen)
    print(f"ros2: {len(scans.get())} scans, {len(objects.get())} arrays, {matched} matched by stamp, {seen} objects")

    serve.stop()
    assert fk.wait_until(lambda: not tokens(listener), 10.0)  # the node leaves the graph
