"""ROS 2 over rmw_zenoh: keys, tokens, attachment and CDR payloads checked against the ecosystem.

Oracles, none of them the project's encoder: rmw_zenoh's own design doc (literal keys and
tokens), rosbags (CDR decoding and RIHS01 hashes, from a typestore this file builds itself),
zenoh-ext's serializer (the attachment), xxHash's test vectors and libxxhash (the GID hash) and
hashes that rosidl generated.
Real Zenoh sessions: a router on 127.0.0.1 inside the test, scouting off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import random
import threading
import time

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from zenoh.ext import Int64, z_deserialize, z_serialize

from service.core.config import ZenohConfig
from service.fusion.sectors import SectorScan
from service.io.ros2 import Ros2Output
from service.io.zenoh_io import open_session, wait_for
from service.wire import messages
from service.wire import ros2 as rm
from tests.support.estimates import estimate
from tests.support.faultkit import free_port

# The exact key of the issue (robot1, domain 0); its hash is Jazzy's sensor_msgs/msg/LaserScan.
SCAN_KEY = (
    "0/robot1/ranging/scan/sensor_msgs::msg::dds_::LaserScan_/"
    "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828"
)
# /robot1/ranging/points: Jazzy's sensor_msgs/msg/PointCloud2 hash (rosbags' Jazzy typestore).
POINTS_KEY = (
    "0/robot1/ranging/points/sensor_msgs::msg::dds_::PointCloud2_/"
    "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
)
# Published vision_msgs 4.1.1 (Jazzy) hashes. Detection3D and the types it uses: rosidl_generator_c's
# output for vision_msgs (github.com/borednuna/ipm-ws, build/vision_msgs/rosidl_generator_c/
# vision_msgs/msg/detail/detection3_d__description.c: its get_type_hash and the EXPECTED_HASH of
# each referenced type). Detection3DArray: the same value in two unrelated ROS 2 client
# libraries' type tables (an Elixir one's Ros2.VisionMsgs.Msg.Detection3DArray.type_hash, and a
# Python one's TYPE_HASHES), as rosbags computes it below.
VISION_HASHES = {
    "vision_msgs/msg/Detection3DArray": "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018",
    "vision_msgs/msg/Detection3D": "RIHS01_ddd703be132ab0b69d33121f1bb034132bfbb3b0ac5f9fb1516005ba1c8a265b",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "RIHS01_41c12344c0396c48b81df12467c192d99b2a0eb1463c5c37194e4223251c80bc"
    ),
    "vision_msgs/msg/ObjectHypothesis": "RIHS01_51da43cec11c01957a64d1e05a24acd18aae7745ec30b74348ad5f6d634f7f90",
    "vision_msgs/msg/BoundingBox3D": "RIHS01_bbb73a65c163d7f9bb29009c7bde9f7faa576bd2d23299c4511d19230dab4698",
}
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # design.md's

# vision_msgs 4.1.1 (ros-perception/vision_msgs tag 4.1.1, vision_msgs/msg/*.msg), as written there
# (comments kept for the first; the hash depends on fields only).
_VISION_MSG_FILES = {
    "vision_msgs/msg/Detection3DArray": (
        "# A list of 3D detections, for a multi-object 3D detector.\n\nstd_msgs/Header header\n\n"
        "# A list of the detected proposals.\nDetection3D[] detections\n"
    ),
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
}


@pytest.fixture(scope="module")
def ros():
    """A Jazzy typestore of this test's own, vision_msgs registered from the definitions above."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in _VISION_MSG_FILES.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


# -- keys, hashes, names ----------------------------------------------------------------------


def test_laser_scan_key_is_exact():
    assert rm.topic_key(0, rm.scan_topic("robot1"), rm.LASER_SCAN) == SCAN_KEY
    assert rm.topic_key(0, "/robot1/ranging/scan", "sensor_msgs/msg/LaserScan") == SCAN_KEY


def test_keys_as_in_the_design_doc():
    # docs/design.md, "Topic and Service name mapping to Zenoh key expressions": chatter, then
    # chatter in the /robot1 namespace
    assert rm.topic_key(0, "/chatter", "std_msgs/msg/String") == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert (
        rm.topic_key(0, "/robot1/chatter", "std_msgs/msg/String")
        == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert rm.topic_key(7, "/robot1/ranging/objects", rm.DETECTION_3D_ARRAY) == (
        "7/robot1/ranging/objects/vision_msgs::msg::dds_::Detection3DArray_/"
        + VISION_HASHES["vision_msgs/msg/Detection3DArray"]
    )


def test_type_hashes_match_the_published_ones(ros):
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    assert jazzy.hash_rihs01("sensor_msgs/msg/LaserScan") == SCAN_KEY.rsplit("/", 1)[1]
    assert rm.type_hash(rm.LASER_SCAN) == SCAN_KEY.rsplit("/", 1)[1]
    for name, expected in VISION_HASHES.items():
        assert ros.hash_rihs01(name) == expected, name  # rosbags on the vision_msgs sources
        assert rm.type_hash(name) == expected, name  # the module's registration


def test_dds_type_names_and_mangling():
    assert rm.dds_type_name("sensor_msgs/msg/LaserScan") == "sensor_msgs::msg::dds_::LaserScan_"
    assert rm.dds_type_name(rm.DETECTION_3D_ARRAY) == "vision_msgs::msg::dds_::Detection3DArray_"
    assert rm.mangle("/") == "%"
    assert rm.mangle("/robot1/ranging/scan") == "%robot1%ranging%scan"
    with pytest.raises(ValueError):
        rm.dds_type_name("LaserScan")


@pytest.mark.parametrize("robot_id", ["robot-1", "1robot", "r/2", ""])
def test_robot_ids_that_are_no_ros_name_token_are_refused(robot_id):
    with pytest.raises(ValueError, match="ROS name"):
        rm.scan_topic(robot_id)


def test_qos_strings_as_rmw_zenoh_writes_them():
    # the design doc's examples: a talker's publisher (KEEP_LAST 7), a listener's subscription (10)
    assert rm.qos_string(depth=7) == "::,7:,:,:,,"
    assert rm.qos_string(depth=10) == "::,10:,:,:,,"
    assert rm.qos_string(depth=42) == "::,:,:,:,,"  # all rmw_zenoh's defaults: every field empty
    assert rm.QOS_SENSOR_DATA == "2::,5:,:,:,,"  # BEST_EFFORT = 2 (rmw/types.h), depth 5
    with pytest.raises(ValueError):
        rm.qos_string(reliability="sometimes")
    with pytest.raises(ValueError):
        rm.qos_string(depth=0)


def test_tokens_as_in_the_design_doc():
    # docs/design.md, "Graph Cache": the listener node and the talker's publisher on chatter
    assert (
        rm.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener")
        == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    assert rm.publisher_token(
        2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "/", "talker", "/chatter", "std_msgs/msg/String", "::,7:,:,:,,"
    ) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
    )


def test_our_tokens():
    zid = "faa4f3a44b7e2628a291987e38635f7"  # zenoh prints ids without leading zeros
    assert rm.node_token(0, zid, 0, "/robot1", "ranging") == f"@ros2_lv/0/{zid}/0/0/NN/%/%robot1/ranging"
    token = rm.publisher_token(
        0, zid, 0, 1, "/robot1", "ranging", "/robot1/ranging/scan", rm.LASER_SCAN, "2::,5:,:,:,,"
    )
    assert token == (
        f"@ros2_lv/0/{zid}/0/1/MP/%/%robot1/ranging/%robot1%ranging%scan/sensor_msgs::msg::dds_::LaserScan_/"
        f"{SCAN_KEY.rsplit('/', 1)[1]}/2::,5:,:,:,,"
    )
    with pytest.raises(ValueError):
        rm.node_token(0, "not-hex", 0, "/", "ranging")
    with pytest.raises(ValueError):
        rm.node_token(-1, zid, 0, "/", "ranging")


# -- attachment and GID -----------------------------------------------------------------------


def test_attachment_layout():
    gid = bytes(range(16))
    data = rm.attachment(1, 2, gid)
    # int64 LE seq, int64 LE source timestamp, uint8 16, the 16 GID bytes (design.md, "Publishers")
    assert data.hex() == "0100000000000000020000000000000010000102030405060708090a0b0c0d0e0f"
    assert len(data) == 33
    big = rm.attachment(2**40 + 5, 1_700_000_000_123_456_789, gid)
    assert big[:8] == (2**40 + 5).to_bytes(8, "little")
    assert big[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert rm.read_attachment(big) == (2**40 + 5, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError):
        rm.attachment(1, 2, b"short")
    with pytest.raises(ValueError):
        rm.read_attachment(b"\x00" * 20)


@pytest.mark.parametrize("seq, stamp", [(1, 0), (42, 1_700_000_000_000_000_001), (-1, -5)])
def test_attachment_is_zenoh_ext_serialization(seq, stamp):
    # rmw_zenoh writes it with zenoh-ext's Serializer (int64, int64, std::array<uint8_t, 16>):
    # Python's zenoh.ext writes and reads the same bytes
    gid = bytes(random.Random(seq).randrange(256) for _ in range(16))
    ours = rm.attachment(seq, stamp, gid)
    assert z_serialize((Int64(seq), Int64(stamp), gid)).to_bytes() == ours
    assert z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(ours)) == (seq, stamp, gid)


def _libxxhash():
    name = ctypes.util.find_library("xxhash") or "libxxhash.so.0"
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        pytest.skip("needs libxxhash (Debian: libxxhash0) as the XXH3 oracle")

    class Hash128(ctypes.Structure):
        _fields_ = [("low64", ctypes.c_uint64), ("high64", ctypes.c_uint64)]

    lib.XXH3_128bits.restype = Hash128
    lib.XXH3_128bits.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    return lambda data: (lambda h: (h.low64, h.high64))(lib.XXH3_128bits(data, len(data)))


def test_xxh3_128_matches_libxxhash():
    oracle = _libxxhash()
    rng = random.Random(7)
    # every code path: 0, 1-3, 4-8, 9-16, 17-128, 129-240, long (one block and partial blocks)
    for n in [*range(0, 260), 511, 512, 1023, 1024, 1025, 2048, 2049, 4100]:
        data = bytes(rng.randrange(256) for _ in range(n))
        assert rm.xxh3_128(data) == oracle(data), n


def test_xxh3_128_known_vectors():
    # xxHash's own sanity vector (xsum_sanity_check.c, XXH128 of the empty input, seed 0) and the
    # `xxh128sum` of "abc": (low64, high64)
    assert rm.xxh3_128(b"") == (0x6001C324468D497F, 0x99AA06D3014798D8)
    assert rm.xxh3_128(b"abc") == (0x78AF5F94892F3950, 0x06B05AB6733A6185)


def test_gid_of_a_publisher_token_is_the_known_one():
    # the bytes libxxhash 0.8.1's XXH3_128bits gives for this token, low64 then high64 little endian
    token = rm.publisher_token(
        0,
        "8b20917502ee955ac4476e0266340d5c",
        0,
        1,
        "/robot1",
        "ranging",
        "/robot1/ranging/scan",
        rm.LASER_SCAN,
        "::,:,:,:,,",
    )
    assert rm.entity_gid(token).hex() == "518ffcfd6e6de0dc419b2ef402ed076c"


def test_gid_is_rmw_zenohs_hash_of_the_token():
    # rmw_zenoh (liveliness_utils.cpp, Entity::Entity): XXH3-128 of the token key, memcpy'd low64
    # then high64 (little endian)
    oracle = _libxxhash()
    token = rm.publisher_token(
        0,
        "8b20917502ee955ac4476e0266340d5c",
        0,
        1,
        "/robot1",
        "ranging",
        "/robot1/ranging/scan",
        rm.LASER_SCAN,
        "::,:,:,:,,",
    )
    low, high = oracle(token.encode())
    assert rm.entity_gid(token) == low.to_bytes(8, "little") + high.to_bytes(8, "little")
    assert len(rm.entity_gid("@ros2_lv/0/1/0/0/NN/%/%/n")) == 16


# -- payloads ---------------------------------------------------------------------------------


def test_scan_decodes_to_the_sectors_rep103_rep117(ros):
    first, step = -0.5, 0.25
    distances_cm = np.array([120.0, np.nan, -np.inf, np.inf, 250.0])
    scan = SectorScan(first, step, distances_cm)
    stamp = 1_700_000_123_456_789_012
    raw = rm.scan_message(scan, stamp, "robot1/ranging_floor", range_min_m=0.3, range_max_m=5.0, scan_time_s=1 / 30)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little endian encapsulation
    msg = ros.deserialize_cdr(raw, "sensor_msgs/msg/LaserScan")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_123, 456_789_012)
    assert msg.header.frame_id == "robot1/ranging_floor"
    assert msg.angle_increment == pytest.approx(step) and msg.angle_increment > 0
    assert msg.angle_min == pytest.approx(-(first + 4 * step))
    assert msg.angle_max == pytest.approx(-first)
    assert (msg.range_min, msg.range_max) == (pytest.approx(0.3), pytest.approx(5.0))
    assert msg.scan_time == pytest.approx(1 / 30)
    assert msg.intensities.size == 0
    assert msg.ranges.size == 5
    # ray j at angle_min + j·increment (counter-clockwise) is the sector at bearing −angle (clockwise)
    for j, r in enumerate(msg.ranges):
        angle = msg.angle_min + j * msg.angle_increment
        i = round((-angle - first) / step)
        d = distances_cm[i]
        if math.isnan(d):
            assert math.isnan(r)
        elif math.isinf(d):
            assert r == d  # −Inf too close, +Inf clear
        else:
            assert r == pytest.approx(d / 100.0, rel=1e-6)
    # the right-most sector (bearing +0.5, to the right) is the first ray (most negative angle)
    assert msg.ranges[0] == pytest.approx(2.5) and msg.angle_min == pytest.approx(-0.5)


def test_scan_matches_the_msgpack_sectors_of_the_same_frame(ros):
    scan = SectorScan(
        -0.6, 0.1, np.array([80.0, np.nan, 95.5, -np.inf, 301.25, np.nan, 150.0, 42.0, 44.0, 46.0, 48.0, 50.0])
    )
    packed = messages.sectors_message(
        seq=1,
        frame=1,
        stamp_ns=5,
        first_bearing_rad=scan.first_bearing_rad,
        step_rad=scan.step_rad,
        distances_cm=scan.distances_cm,
    )
    msg = ros.deserialize_cdr(
        rm.scan_message(scan, 5, "f", range_min_m=0.3, range_max_m=5.0), "sensor_msgs/msg/LaserScan"
    )
    for expected, got in zip(packed["distances_m"], msg.ranges[::-1]):
        if expected is None:
            assert math.isnan(got)
        else:
            assert got == pytest.approx(expected, abs=1e-4)


def test_objects_decode_to_the_estimates(ros):
    objects = [
        estimate(3, "ball", 1.5, 0.2, confidence=0.8),
        estimate(1, "post", 0.9, -0.3, confidence=1.7),  # confidence clamped to 1
        estimate(2, "ball", 0.25, 0.0, too_close=True),
    ]
    raw = rm.objects_message(objects, 1_700_000_000_000_000_042, "robot1/ranging_floor", radius_m={"ball": 0.06})
    msg = ros.deserialize_cdr(raw, "vision_msgs/msg/Detection3DArray")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 42)
    assert msg.header.frame_id == "robot1/ranging_floor"
    assert [d.id for d in msg.detections] == ["2", "1", "3"]  # nearest first, as the msgpack message
    packed = messages.objects_message(seq=1, frame=1, stamp_ns=0, objects=objects)["objects"]
    for det, entry in zip(msg.detections, packed):
        assert det.header.stamp == msg.header.stamp and det.header.frame_id == msg.header.frame_id
        (result,) = det.results
        assert result.hypothesis.class_id == entry["label"]
        assert result.hypothesis.score == pytest.approx(entry["confidence"], abs=1e-3)
        p = det.bbox.center.position
        # REP 103: x forward, y left; the project's lateral is positive to the right
        assert p.x == pytest.approx(entry["forward_m"], abs=1e-4)
        assert p.y == pytest.approx(-entry["lateral_m"], abs=1e-4)
        assert result.pose.pose.position == p
        q = det.bbox.center.orientation
        assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
        r = 0.06 if entry["label"] == "ball" else 0.0
        assert p.z == pytest.approx(r)
        assert (det.bbox.size.x, det.bbox.size.y, det.bbox.size.z) == (pytest.approx(2 * r),) * 3
        assert result.pose.covariance.shape == (36,) and not result.pose.covariance.any()
    empty = ros.deserialize_cdr(rm.objects_message([], 1, "f"), "vision_msgs/msg/Detection3DArray")
    assert empty.detections == []


def test_stamps_must_be_unix_ns():
    with pytest.raises(ValueError):
        rm.objects_message([], -1, "f")


# -- real Zenoh: router, our peer, a subscriber -----------------------------------------------


def zc(mode: str, connect=(), listen=()) -> ZenohConfig:
    return ZenohConfig(mode=mode, connect=tuple(connect), listen=tuple(listen), multicast_scouting=False)


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router(endpoint):
    session = open_session(zc("router", listen=[endpoint]))
    yield session
    session.close()


@pytest.fixture
def peer(router, endpoint):
    session = open_session(zc("peer", connect=[endpoint], listen=["tcp/127.0.0.1:0"]))
    yield session
    session.close()


@pytest.fixture
def listener(router, endpoint):
    session = open_session(zc("client", connect=[endpoint]))
    yield session
    session.close()


class Samples:
    """Raw samples (payload, attachment) on one key, from a plain subscriber (not ours)."""

    def __init__(self, session, key):
        self.items: list[tuple[str, bytes, bytes | None]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes(), att))

    def get(self):
        with self.lock:
            return list(self.items)


def publish_until_received(publish, samples: Samples, count: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(samples.get()) < count and time.monotonic() < deadline:
        publish()
        time.sleep(0.03)
    assert len(samples.get()) >= count


def test_scan_and_objects_reach_a_subscriber_on_the_exact_keys(peer, listener, ros):
    out = Ros2Output(peer, "robot1", range_min_m=0.3, range_max_m=5.0, radius_m={"ball": 0.06})
    try:
        assert out.keys["scan"] == SCAN_KEY
        scan = SectorScan(-0.5, 0.25, np.array([120.0, np.nan, -np.inf, np.inf, 250.0]))
        # nobody listens yet: nothing is encoded or sent
        assert out.publish_scan(scan, 1) is False
        assert out.stats()["unmatched"] == 1 and out.stats()["published"] == 0
        scans = Samples(listener, SCAN_KEY)
        objs = Samples(listener, out.keys["objects"])
        stamp = time.time_ns()
        publish_until_received(lambda: out.publish_scan(scan, stamp), scans, 4)
        objects = [estimate(1, "ball", 1.2, -0.1)]
        publish_until_received(lambda: out.publish_objects(objects, stamp), objs, 3)
        expected_gid = {name: rm.entity_gid(tok) for name, tok in zip(("scan", "objects"), out.tokens[1:])}
        for name, got in (("scan", scans.get()), ("objects", objs.get())):
            seqs = []
            for key, payload, att in got:
                assert key == out.keys[name]
                assert att is not None and len(att) == 33
                seq, source_ns, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(att))
                assert gid == expected_gid[name]
                assert abs(source_ns - time.time_ns()) < 60e9  # publication time, UNIX ns
                seqs.append(seq)
            # every sample sent was received (loopback, reliable TCP): 1, 2, 3, … per publisher
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[0] >= 1
        msg = ros.deserialize_cdr(scans.get()[-1][1], "sensor_msgs/msg/LaserScan")
        assert msg.header.stamp.sec == stamp // 10**9 and msg.header.stamp.nanosec == stamp % 10**9
        assert msg.header.frame_id == "robot1/ranging_floor"
        ranges = msg.ranges[::-1]  # back to the sectors' order
        assert ranges[0] == pytest.approx(1.2) and math.isnan(ranges[1])
        assert ranges[2] == -math.inf and ranges[3] == math.inf and ranges[4] == pytest.approx(2.5)
        det = ros.deserialize_cdr(objs.get()[-1][1], "vision_msgs/msg/Detection3DArray").detections
        assert len(det) == 1 and det[0].results[0].hypothesis.class_id == "ball"
        assert det[0].bbox.center.position.x == pytest.approx(1.2)
        assert det[0].bbox.center.position.y == pytest.approx(0.1)
    finally:
        out.close()


def _tokens(session) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/**", timeout=3.0) if r.ok is not None}


def test_graph_tokens_are_present_then_gone(peer, listener):
    out = Ros2Output(peer, "robot1", domain_id=3, range_min_m=0.3, range_max_m=5.0)
    zid = str(peer.zid())
    node = f"@ros2_lv/3/{zid}/0/0/NN/%/%robot1/ranging"
    scan = (
        f"@ros2_lv/3/{zid}/0/1/MP/%/%robot1/ranging/%robot1%ranging%scan/sensor_msgs::msg::dds_::LaserScan_/"
        f"{SCAN_KEY.rsplit('/', 1)[1]}/2::,5:,:,:,,"
    )
    objects = (
        f"@ros2_lv/3/{zid}/0/2/MP/%/%robot1/ranging/%robot1%ranging%objects/"
        f"vision_msgs::msg::dds_::Detection3DArray_/{VISION_HASHES['vision_msgs/msg/Detection3DArray']}/2::,5:,:,:,,"
    )
    points = (
        f"@ros2_lv/3/{zid}/0/3/MP/%/%robot1/ranging/%robot1%ranging%points/sensor_msgs::msg::dds_::PointCloud2_/"
        f"{POINTS_KEY.rsplit('/', 1)[1]}/2::,5:,:,:,,"
    )
    try:
        assert out.tokens == [node, scan, objects, points]
        assert out.keys["scan"] == SCAN_KEY.replace("0/", "3/", 1)
        assert wait_for(lambda: _tokens(listener) == {node, scan, objects, points}, 5.0), _tokens(listener)
    finally:
        out.close()
    assert wait_for(lambda: not _tokens(listener), 5.0)
    out.close()  # idempotent
    assert out.publish_scan(SectorScan(0.0, 0.1, np.array([1.0])), 1) is False
    assert not peer.is_closed()  # the session stays the caller's


def test_nobody_listening_costs_no_encoding(peer, monkeypatch):
    out = Ros2Output(peer, "robot1", range_min_m=0.3, range_max_m=5.0)
    try:

        def boom(*a, **k):
            raise AssertionError("encoded with nobody listening")

        monkeypatch.setattr(rm, "scan_message", boom)
        monkeypatch.setattr(rm, "objects_message", boom)
        monkeypatch.setattr(rm, "points_message", boom)
        for _ in range(50):
            assert out.publish_scan(SectorScan(0.0, 0.1, np.array([1.0])), 1) is False
            assert out.publish_objects([], 1) is False
            assert out.publish_points(boom, 1) is False  # the points not even built
        assert out.stats() == {"published": 0, "unmatched": 150, "dropped": 0}
    finally:
        out.close()


def test_bad_robot_id_declares_nothing(peer, listener):
    with pytest.raises(ValueError, match="ROS name"):
        Ros2Output(peer, "robot-1", range_min_m=0.3, range_max_m=5.0)
    time.sleep(0.2)
    assert not _tokens(listener)


def test_points_reach_a_subscriber_on_the_exact_key_as_pointcloud2(peer, listener, ros):
    out = Ros2Output(peer, "robot1", range_min_m=0.3, range_max_m=5.0)
    try:
        assert out.keys["points"] == POINTS_KEY
        got = Samples(listener, POINTS_KEY)
        pts = np.array([[0.1, -0.2, 1.5], [-0.3, 0.25, 2.0], [0.0, 0.0, 0.8]], np.float32)
        stamp = time.time_ns()
        publish_until_received(lambda: out.publish_points(lambda: pts, stamp), got, 2)
        key, payload, att = got.get()[-1]
        assert key == POINTS_KEY and att is not None and len(att) == 33
        msg = ros.deserialize_cdr(payload, "sensor_msgs/msg/PointCloud2")
        assert msg.header.frame_id == "robot1/ranging_left_optical"
        assert msg.header.stamp.sec == stamp // 10**9 and msg.header.stamp.nanosec == stamp % 10**9
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields][:3] == [
            ("x", 0, 7, 1),
            ("y", 4, 7, 1),
            ("z", 8, 7, 1),
        ]
        assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 3, 12, 36)
        assert not msg.is_bigendian and msg.is_dense
        assert np.array_equal(np.frombuffer(bytes(msg.data), "<f4").reshape(-1, 3), pts)
    finally:
        out.close()
