"""ROS 2 over rmw_zenoh, the pure half: CDR payloads, key expressions, attachments, graph tokens.

Pure functions on values and bytes; `service.io.ros2` puts them on a Zenoh session. The wire
contract is rmw_zenoh's (ros2/rmw_zenoh ``docs/design.md``, ``liveliness_utils.cpp``,
``attachment_helpers.cpp``), so that ``ros2 topic list/echo`` under
``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` see the service through the same router:

* data key: ``<domain_id>/<fully qualified topic without the leading slash>/<DDS type>/<RIHS01 hash>``,
  e.g. ``0/robot1/ranging/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1…d828``;
* attachment of every sample: int64 sequence number (from 1, +1 per sample), int64 source
  timestamp (UNIX ns at publication), then the 16-byte GID with its length (1 byte, 16) before it,
  little endian (zenoh-ext's serialization of ``(int64, int64, std::array<uint8_t, 16>)``);
* liveliness tokens: ``@ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node>``
  for the node and ``@ros2_lv/<domain>/<zid>/<node_id>/<entity_id>/MP/<enclave>/<namespace>/<node>/
  <topic>/<DDS type>/<hash>/<qos>`` for a publisher; names mangled (every ``/`` → ``%``);
* the GID: rmw_zenoh's, XXH3-128 of the entity's token key (low 64 bits then high, little endian);
* payloads: CDR (XCDR1, little endian, with its 4-byte encapsulation header) of ROS 2 Jazzy types,
  encoded by rosbags; ``vision_msgs`` (4.1.1, Jazzy's) is registered from its definitions below.

Frames and units (REP 103 / REP 117): the ranging frame (``default_frame_id``) is the floor point
below the left camera's centre with x forward, y left, z up (the project's world frame X right,
Y forward, Z up turned: x = Y, y = −X); angles counter-clockwise from x, radians; ranges metres;
too close −Inf, unknown NaN, clear +Inf.
"""

from __future__ import annotations

import functools
import math
import re
import struct
from typing import TYPE_CHECKING, Iterable, Mapping

import numpy as np

if TYPE_CHECKING:  # (sectors pulls in numba's kernels: not needed to encode)
    from service.core.model import ObjectEstimate
    from service.fusion.sectors import SectorScan

__all__ = [
    "DETECTION_3D_ARRAY",
    "LASER_SCAN",
    "POINT_CLOUD2",
    "QOS_RELIABLE",
    "QOS_SENSOR_DATA",
    "attachment",
    "check_ros_name",
    "dds_type_name",
    "default_frame_id",
    "entity_gid",
    "mangle",
    "node_token",
    "objects_message",
    "objects_topic",
    "optical_frame_id",
    "points_message",
    "points_topic",
    "publisher_token",
    "qos_string",
    "read_attachment",
    "scan_message",
    "scan_topic",
    "topic_key",
    "type_hash",
    "typestore",
    "xxh3_128",
]

LASER_SCAN = "sensor_msgs/msg/LaserScan"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
DETECTION_3D_ARRAY = "vision_msgs/msg/Detection3DArray"

ADMIN_SPACE = "@ros2_lv"  # rmw_zenoh's hermetic prefix of graph tokens
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE

# vision_msgs 4.1.1 (the Jazzy release, ros-perception/vision_msgs tag 4.1.1): the fields of the
# five types a Detection3DArray uses (comments left out: they are not part of the type hash).
VISION_MSGS = {
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
}


@functools.cache
def typestore():
    """rosbags' ROS 2 Jazzy typestore with vision_msgs registered (built once)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


# -- names and keys ---------------------------------------------------------------------------

_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def check_ros_name(name: str) -> str:
    """``name`` when it is a fully qualified ROS 2 name (``/a/b``), else ValueError.

    Each token: letters, digits, ``_``, not starting with a digit (rcl's topic name rules).
    """
    if not isinstance(name, str) or not name.startswith("/") or name == "/":
        raise ValueError(f"a ROS name must be absolute, like /robot1/ranging/scan, got {name!r}")
    for token in name[1:].split("/"):
        if not _TOKEN.match(token):
            raise ValueError(
                f"ROS name {name!r}: {token!r} is not a name token (letters, digits and _, not starting with a digit)"
            )
    return name


def scan_topic(robot_id: str) -> str:
    """``/<robot_id>/ranging/scan`` (ValueError when robot_id is no ROS name token, e.g. has ``-``)."""
    return check_ros_name(f"/{robot_id}/ranging/scan")


def objects_topic(robot_id: str) -> str:
    """``/<robot_id>/ranging/objects``."""
    return check_ros_name(f"/{robot_id}/ranging/objects")


def points_topic(robot_id: str) -> str:
    """``/<robot_id>/ranging/points``."""
    return check_ros_name(f"/{robot_id}/ranging/points")


def optical_frame_id(robot_id: str) -> str:
    """The left rectified camera's optical frame: ``<robot_id>/ranging_left_optical`` (REP 103's
    ``_optical`` axes: x right, y down, z forward; origin the left camera's optical centre)."""
    return f"{robot_id}/ranging_left_optical"


def default_frame_id(robot_id: str) -> str:
    """The ranging frame's id: ``<robot_id>/ranging_floor`` (floor below the left camera, REP 103 axes)."""
    return f"{robot_id}/ranging_floor"


def dds_type_name(type_name: str) -> str:
    """``pkg/msg/Name`` → ``pkg::msg::dds_::Name_`` (the DDS name rmw_zenoh puts in keys)."""
    package, kind, name = _split_type(type_name)
    return f"{package}::{kind}::dds_::{name}_"


def _split_type(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"a type name is pkg/msg/Name, got {type_name!r}")
    return parts[0], parts[1], parts[2]


@functools.cache
def type_hash(type_name: str) -> str:
    """RIHS01 type hash (REP 2011) of a Jazzy type, e.g. ``RIHS01_64c1…`` for LaserScan."""
    return typestore().hash_rihs01(type_name)


def topic_key(domain_id: int, topic: str, type_name: str) -> str:
    """rmw_zenoh's data key: ``<domain>/<topic without leading slash>/<DDS type>/<RIHS01 hash>``."""
    _check_domain(domain_id)
    check_ros_name(topic)
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(type_name)}/{type_hash(type_name)}"


def _check_domain(domain_id: int) -> None:
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or domain_id < 0:
        raise ValueError(f"domain_id must be an integer ≥ 0, got {domain_id!r}")


def mangle(name: str) -> str:
    """rmw_zenoh's name mangling in tokens: every ``/`` → ``%`` (``/`` alone → ``%``)."""
    return name.replace("/", "%")


# rmw's enum values (rmw/types.h) and rmw_zenoh's defaults, which a token leaves out.
_RELIABILITY = {"reliable": 1, "best_effort": 2}
_DEFAULT_RELIABILITY = 1  # rmw_zenoh: RELIABLE
_DEFAULT_DEPTH = 42  # rmw_zenoh: KEEP_LAST 42


def qos_string(*, reliability: str = "reliable", depth: int = _DEFAULT_DEPTH) -> str:
    """The QoS chunk of a token (rmw_zenoh's ``qos_to_keyexpr``) for a volatile, keep-last profile.

    ``reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:
    liveliness,lease_s,lease_ns``, each value left empty when it is rmw_zenoh's default
    (reliable, volatile, keep last 42, infinite durations, automatic liveliness).
    """
    if reliability not in _RELIABILITY:
        raise ValueError(f"reliability must be one of {', '.join(_RELIABILITY)}, got {reliability!r}")
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise ValueError(f"depth must be a positive integer, got {depth!r}")
    r = _RELIABILITY[reliability]
    rel = "" if r == _DEFAULT_RELIABILITY else str(r)
    dep = "" if depth == _DEFAULT_DEPTH else str(depth)
    return f"{rel}::,{dep}:,:,:,,"


QOS_SENSOR_DATA = qos_string(reliability="best_effort", depth=5)  # rmw_qos_profile_sensor_data
QOS_RELIABLE = qos_string(reliability="reliable", depth=10)  # rclcpp's default QoS(10)


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node_name: str, *, enclave: str = "/") -> str:
    """The node's liveliness key: ``@ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<ns>/<name>``.

    ``namespace`` ``/`` or ``/robot1`` (mangled: ``%``, ``%robot1``), ``zid`` the session's id as
    zenoh prints it.
    """
    _check_domain(domain_id)
    return "/".join(_node_parts(domain_id, zid, node_id, node_id, "NN", namespace, node_name, enclave))


def publisher_token(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    namespace: str,
    node_name: str,
    topic: str,
    type_name: str,
    qos: str,
    *,
    enclave: str = "/",
) -> str:
    """A publisher's liveliness key: the node's parts with ``MP`` and ``entity_id``, then
    ``<mangled topic>/<DDS type>/<RIHS01 hash>/<qos>`` (``qos`` from `qos_string`)."""
    _check_domain(domain_id)
    check_ros_name(topic)
    parts = _node_parts(domain_id, zid, node_id, entity_id, "MP", namespace, node_name, enclave)
    return "/".join([*parts, mangle(topic), dds_type_name(type_name), type_hash(type_name), qos])


def _node_parts(domain_id, zid, node_id, entity_id, kind, namespace, node_name, enclave) -> list[str]:
    if not re.fullmatch(r"[0-9a-f]{1,32}", str(zid)):
        raise ValueError(f"zid must be a zenoh session id (hex), got {zid!r}")
    if namespace != "/":
        check_ros_name(namespace)
    if not _TOKEN.match(node_name):
        raise ValueError(f"node name must be a ROS name token, got {node_name!r}")
    for value in (node_id, entity_id):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"node and entity ids must be integers ≥ 0, got {value!r}")
    return [
        ADMIN_SPACE,
        str(int(domain_id)),
        str(zid),
        str(node_id),
        str(entity_id),
        kind,
        mangle(enclave),
        mangle(namespace),
        node_name,
    ]


# -- attachment and GID -----------------------------------------------------------------------

_ATTACHMENT = struct.Struct("<qqB16s")


def attachment(seq: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The 33 bytes rmw_zenoh attaches to a sample: int64 seq, int64 source time (UNIX ns),
    uint8 16, the 16-byte GID (little endian)."""
    gid = bytes(gid)
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(int(seq), int(timestamp_ns), GID_SIZE, gid)


def read_attachment(data: bytes) -> tuple[int, int, bytes]:
    """``(seq, timestamp_ns, gid)`` from an rmw_zenoh attachment (ValueError when it is none)."""
    data = bytes(data)
    if len(data) != _ATTACHMENT.size or data[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes)")
    seq, stamp, _, gid = _ATTACHMENT.unpack(data)
    return seq, stamp, gid


def entity_gid(token: str) -> bytes:
    """The entity's GID as rmw_zenoh computes it: XXH3-128 of its token key, low then high 64 bits."""
    low, high = xxh3_128(token.encode("utf-8"))
    return struct.pack("<QQ", low, high)


def xxh3_128(data: bytes) -> tuple[int, int]:
    """XXH3-128 (xxHash 0.8, seed 0; rmw_zenoh's simplified_xxhash3.cpp) of ``data`` → ``(low64, high64)``."""
    import xxhash

    value = xxhash.xxh3_128_intdigest(bytes(data))
    return value & 0xFFFF_FFFF_FFFF_FFFF, value >> 64


# -- payloads ---------------------------------------------------------------------------------


def _header(stamp_ns: int, frame_id: str):
    store = typestore()
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f"stamp_ns must be ≥ 0, got {stamp_ns}")
    time = store.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    return store.types["std_msgs/msg/Header"](stamp=time, frame_id=str(frame_id))


def scan_message(
    scan: SectorScan,
    stamp_ns: int,
    frame_id: str,
    *,
    range_min_m: float,
    range_max_m: float,
    scan_time_s: float = 0.0,
) -> bytes:
    """``sensor_msgs/msg/LaserScan`` CDR bytes of a sector scan.

    Parameters
    ----------
    scan : SectorScan
        Bearings positive to the right (cm, NaN unknown, −inf too close, +inf clear).
    stamp_ns : int
        Capture time, UNIX ns (the header stamp).
    frame_id : str
        The ranging frame (REP 103 axes, origin on the floor below the left camera).
    range_min_m, range_max_m : float
        What the scan can measure (m): the stereo search range's nearest distance, the
        sectors' ``max_distance_m``.
    scan_time_s : float
        Time between scans (s), 0 when unknown.

    Returns
    -------
    bytes
        Angles counter-clockwise (REP 103): the sectors reversed, ``angle_min`` = −(last
        bearing), ``angle_increment`` = step > 0; ranges in metres, −Inf too close, NaN unknown,
        +Inf clear (REP 117); no intensities.
    """
    distances = np.asarray(scan.distances_cm, np.float64)[::-1]
    count = distances.size
    step = float(scan.step_rad)
    angle_min = -(float(scan.first_bearing_rad) + (count - 1) * step)
    store = typestore()
    message = store.types[LASER_SCAN](
        header=_header(stamp_ns, frame_id),
        angle_min=angle_min,
        angle_max=-float(scan.first_bearing_rad),
        angle_increment=step,
        time_increment=0.0,
        scan_time=float(scan_time_s),
        range_min=float(range_min_m),
        range_max=float(range_max_m),
        ranges=(distances / 100.0).astype(np.float32),  # NaN and ±inf stay as they are
        intensities=np.zeros(0, np.float32),
    )
    return bytes(store.serialize_cdr(message, LASER_SCAN))


def objects_message(
    objects: Iterable[ObjectEstimate],
    stamp_ns: int,
    frame_id: str,
    *,
    radius_m: Mapping[str, float] | None = None,
) -> bytes:
    """``vision_msgs/msg/Detection3DArray`` CDR bytes of the objects, nearest first.

    One Detection3D per object: ``id`` the object's id, one hypothesis (``class_id`` = label,
    ``score`` = confidence in [0, 1]), its pose = the bbox centre in the ranging frame (m,
    REP 103): x = forward_m, y = −lateral_m, z = the label's radius (a ball's centre; 0 when
    unknown), identity orientation, covariance all 0 (not estimated). ``bbox.size``: a cube of
    the label's diameter (``radius_m[label]``), 0 when unknown. A too-close object is sent at its
    distance as estimated (an upper bound). Header stamps = ``stamp_ns`` (capture time, UNIX ns).
    """
    store = typestore()
    t = store.types
    header = _header(stamp_ns, frame_id)
    quaternion = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    detections = []
    for estimate in sorted(objects, key=lambda o: o.distance_m):
        r = float((radius_m or {}).get(estimate.label, 0.0) or 0.0)
        r = r if math.isfinite(r) and r > 0 else 0.0
        size = t["geometry_msgs/msg/Vector3"](x=2 * r, y=2 * r, z=2 * r)
        class_id, z, orientation = str(estimate.label), r, quaternion
        if estimate.label == "marker" and hasattr(estimate, "marker_id"):
            class_id, z, orientation, size = _marker_pose(estimate, t)
        position = t["geometry_msgs/msg/Point"](x=float(estimate.forward_m), y=-float(estimate.lateral_m), z=z)
        pose = t["geometry_msgs/msg/Pose"](position=position, orientation=orientation)
        hypothesis = t["vision_msgs/msg/ObjectHypothesis"](
            class_id=class_id, score=min(1.0, max(0.0, float(estimate.confidence)))
        )
        result = t["vision_msgs/msg/ObjectHypothesisWithPose"](
            hypothesis=hypothesis,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36, np.float64)),
        )
        detections.append(
            t["vision_msgs/msg/Detection3D"](
                header=header,
                results=[result],
                bbox=t["vision_msgs/msg/BoundingBox3D"](center=pose, size=size),
                id=str(int(estimate.id)),
            )
        )
    message = t[DETECTION_3D_ARRAY](header=header, detections=detections)
    return bytes(store.serialize_cdr(message, DETECTION_3D_ARRAY))


def _marker_pose(estimate, t):
    """A marker's ``class_id`` (``marker:<id>``), centre height (m; 0 without a floor), orientation
    (a turn of −yaw_rad about z, REP 103's counter-clockwise: identity when it faces the robot
    squarely, its face's normal along −x) and bbox size (0 thick, its printed side square; 0 unknown)."""
    half = -0.5 * float(estimate.yaw_rad)
    orientation = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
    side = float(estimate.side_m or 0.0)
    size = t["geometry_msgs/msg/Vector3"](x=0.0, y=side, z=side)
    return f"marker:{int(estimate.marker_id)}", float(estimate.height_m or 0.0), orientation, size


_POINT_FIELDS = (("x", 0), ("y", 4), ("z", 8))
_FLOAT32 = 7  # sensor_msgs/msg/PointField FLOAT32


def points_message(points: np.ndarray, stamp_ns: int, frame_id: str) -> bytes:
    """``sensor_msgs/msg/PointCloud2`` CDR bytes of ``points`` ((N, 3) metres in ``frame_id``).

    One row (``height`` 1, ``width`` N), fields x, y, z float32 at offsets 0, 4, 8 (``point_step``
    12), little endian, ``is_dense`` (no NaN: only measured points are sent). Header stamp =
    ``stamp_ns`` (capture time, UNIX ns).
    """
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {pts.shape}")
    store = typestore()
    t = store.types
    fields = [t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=_FLOAT32, count=1) for n, o in _POINT_FIELDS]
    n = int(pts.shape[0])
    message = t[POINT_CLOUD2](
        header=_header(stamp_ns, frame_id),
        height=1,
        width=n,
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=12 * n,
        data=pts.view(np.uint8).reshape(-1),
        is_dense=True,
    )
    return bytes(store.serialize_cdr(message, POINT_CLOUD2))
