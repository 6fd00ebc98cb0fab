"""ROS 2 without a bridge: the service as an rmw_zenoh node on an open Zenoh session.

On the caller's session (``service.io.zenoh_io.open_session``) `Ros2Output` declares what an
rmw_zenoh_cpp node publishing three topics would (see `service.wire.ros2` for the
contract): a node ``/<robot_id>/ranging`` with its ``NN`` liveliness token, and for each of
``/<robot_id>/ranging/scan`` (sensor_msgs/msg/LaserScan), ``/<robot_id>/ranging/objects``
(vision_msgs/msg/Detection3DArray) and ``/<robot_id>/ranging/points`` (sensor_msgs/msg/PointCloud2,
the matched blocks' points in the left optical frame) a Zenoh publisher on rmw_zenoh's key and
an ``MP`` token.
Each sample carries rmw_zenoh's attachment, sequence numbers counting from 1 per publisher.

Nobody listening costs one matching-status read per frame: a topic without a subscriber anywhere
is neither encoded nor sent (counted as ``unmatched``). Puts drop rather than block
(``CongestionControl.DROP``); a failed put is counted, never raised.

On the ROS side (Jazzy, same router)::

    RMW_IMPLEMENTATION=rmw_zenoh_cpp ros2 topic echo /robot1/ranging/scan
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Iterable, Mapping

import zenoh

from service.wire import ros2 as rm

if TYPE_CHECKING:
    from service.core.model import ObjectEstimate
    from service.fusion.sectors import SectorScan

log = logging.getLogger(__name__)

__all__ = ["Ros2Output"]

NODE_NAME = "ranging"
_RELIABILITY = {"reliable": zenoh.Reliability.RELIABLE, "best_effort": zenoh.Reliability.BEST_EFFORT}


class _Topic:
    """One ROS publisher: its Zenoh publisher, token, GID and sequence counter."""

    def __init__(self, session: zenoh.Session, key: str, token: str, reliability: str):
        self.key = key
        self.token = token
        self.gid = rm.entity_gid(token)
        self.seq = 0  # last sequence number sent; the first sample carries 1
        self.publisher = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.DROP, reliability=_RELIABILITY[reliability]
        )
        try:
            self.liveliness = session.liveliness().declare_token(token)
        except Exception:
            self.publisher.undeclare()
            raise

    def matched(self) -> bool:
        status = self.publisher.matching_status
        return bool(getattr(status, "matching", status))

    def undeclare(self) -> None:
        for entity in (self.liveliness, self.publisher):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass


class Ros2Output:
    """The service's ROS 2 topics on ``session`` (which stays the caller's: `close` leaves it open).

    Parameters
    ----------
    session : zenoh.Session
        An open session (peer or client of the router ROS uses).
    robot_id : str
        Names the node's namespace and the topics (a ROS name token: letters, digits, ``_``).
    domain_id : int
        ``ROS_DOMAIN_ID`` of the ROS side (0 default).
    frame_id : str, optional
        Header frame of the scan and the objects; default ``<robot_id>/ranging_floor`` (the points
        are in ``<robot_id>/ranging_left_optical``).
    range_min_m, range_max_m : float
        The scan's LaserScan ``range_min``/``range_max`` (m).
    radius_m : mapping of str to float, optional
        Object size per label (m): a ball's radius; bbox of an unknown label is 0.
    scan_time_s : float
        The scan period (s) for LaserScan ``scan_time``, 0 unknown.
    reliability : {"best_effort", "reliable"}
        QoS announced in the tokens and used for the Zenoh publishers (sensor data: best effort,
        depth 5, as ``rclcpp::SensorDataQoS``).
    depth : int
        KEEP_LAST depth announced.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        *,
        domain_id: int = 0,
        frame_id: str | None = None,
        range_min_m: float,
        range_max_m: float,
        radius_m: Mapping[str, float] | None = None,
        scan_time_s: float = 0.0,
        reliability: str = "best_effort",
        depth: int = 5,
    ):
        namespace = f"/{robot_id}"
        topics = {  # ValueError first
            "scan": rm.scan_topic(robot_id),
            "objects": rm.objects_topic(robot_id),
            "points": rm.points_topic(robot_id),
        }
        types = {"scan": rm.LASER_SCAN, "objects": rm.DETECTION_3D_ARRAY, "points": rm.POINT_CLOUD2}
        qos = rm.qos_string(reliability=reliability, depth=depth)
        self.frame_id = frame_id or rm.default_frame_id(robot_id)
        self.optical_frame_id = rm.optical_frame_id(robot_id)
        self.topics = topics
        self._range = (float(range_min_m), float(range_max_m))
        self._radius = dict(radius_m or {})
        self._scan_time = float(scan_time_s)
        self._lock = threading.Lock()
        self._counts = {"published": 0, "unmatched": 0, "dropped": 0}
        self._last_error = ""
        zid = str(session.zid())
        node_id = 0  # ids count per session as rmw_zenoh's per context: the node, then its entities
        self.node_token = rm.node_token(domain_id, zid, node_id, namespace, NODE_NAME)
        self._topics: dict[str, _Topic] = {}
        self._node = session.liveliness().declare_token(self.node_token)
        try:
            for entity_id, name in enumerate(("scan", "objects", "points"), start=1):
                key = rm.topic_key(domain_id, topics[name], types[name])
                token = rm.publisher_token(
                    domain_id, zid, node_id, entity_id, namespace, NODE_NAME, topics[name], types[name], qos
                )
                self._topics[name] = _Topic(session, key, token, reliability)
        except Exception:
            self.close()
            raise
        log.info("ROS 2 (rmw_zenoh, domain %d): node %s/%s, topics %s", domain_id, namespace, NODE_NAME, topics)

    @property
    def keys(self) -> dict[str, str]:
        """The data keys by topic kind ("scan", "objects", "points")."""
        return {name: topic.key for name, topic in self._topics.items()}

    @property
    def tokens(self) -> list[str]:
        """The liveliness keys: the node's, then each publisher's."""
        return [self.node_token, *(topic.token for topic in self._topics.values())]

    def publish_scan(self, scan: SectorScan, stamp_ns: int) -> bool:
        """Send the sector scan as LaserScan (``stamp_ns`` capture time, UNIX ns); False when not sent."""
        return self._publish(
            "scan",
            lambda: rm.scan_message(
                scan,
                stamp_ns,
                self.frame_id,
                range_min_m=self._range[0],
                range_max_m=self._range[1],
                scan_time_s=self._scan_time,
            ),
        )

    def publish_objects(self, objects: Iterable[ObjectEstimate], stamp_ns: int) -> bool:
        """Send the objects as Detection3DArray (``stamp_ns`` capture time, UNIX ns); False when not sent."""
        return self._publish(
            "objects", lambda: rm.objects_message(objects, stamp_ns, self.frame_id, radius_m=self._radius)
        )

    def publish_points(self, points, stamp_ns: int) -> bool:
        """Send the measured points as PointCloud2 in the left optical frame; ``points``: (N, 3) m,
        or a zero-argument callable giving them (called only when a subscriber matches)."""
        return self._publish(
            "points",
            lambda: rm.points_message(points() if callable(points) else points, stamp_ns, self.optical_frame_id),
        )

    def _publish(self, name: str, encode) -> bool:
        # under the lock: a put must not race close()'s undeclare (zenoh objects are not re-entrant)
        with self._lock:
            topic = self._topics.get(name)
            if topic is None:
                self._counts["dropped"] += 1
                return False
            try:
                if not topic.matched():
                    self._counts["unmatched"] += 1
                    return False
            except (zenoh.ZError, RuntimeError) as exc:
                self._counts["dropped"] += 1
                self._last_error = str(exc)
                return False
            payload = encode()  # encoding errors are programming errors: raise
            seq = topic.seq + 1
            try:
                topic.publisher.put(payload, attachment=rm.attachment(seq, time.time_ns(), topic.gid))
            except (zenoh.ZError, RuntimeError) as exc:
                self._counts["dropped"] += 1
                self._last_error = str(exc)
                return False
            topic.seq = seq
            self._counts["published"] += 1
            return True

    def stats(self) -> dict[str, Any]:
        """Counters: ``published``, ``unmatched`` (no subscriber: not encoded), ``dropped``; ``error``."""
        with self._lock:
            out: dict[str, Any] = dict(self._counts)
        if self._last_error:
            out["error"] = self._last_error
        return out

    def close(self) -> None:
        """Undeclare the publishers and tokens (idempotent); the session stays open."""
        with self._lock:
            topics, self._topics = self._topics, {}
            node, self._node = getattr(self, "_node", None), None
        for topic in topics.values():
            topic.undeclare()
        if node is not None:
            try:
                node.undeclare()
            except zenoh.ZError:
                pass

    def __enter__(self) -> "Ros2Output":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
