"""The robot's yaw rate from ROS 2: ``geometry_msgs/msg/Twist`` on ``motion.twist_topic`` over
rmw_zenoh (``[ros2]`` on, ``[motion] source = "zenoh"``), on the daemon's Zenoh session.

rmw_zenoh puts each message on ``<domain>/<topic>/geometry_msgs::msg::dds_::Twist_/<RIHS01 hash>``
(`service.wire.ros2.topic_key`) whether or not anyone subscribes; the CDR payload's
``angular.z`` (rad/s, REP 103: positive counter-clockwise seen from above) is the yaw rate. A
payload that does not decode is counted, never raised.
"""

from __future__ import annotations

import logging
import math
from typing import Callable

import zenoh

from service.wire import ros2 as ros2_wire

log = logging.getLogger(__name__)

TWIST = "geometry_msgs/msg/Twist"

__all__ = ["TWIST", "TwistInput", "twist_yaw_rate"]


def twist_yaw_rate(payload: bytes) -> float:
    """``angular.z`` of a CDR-encoded Twist (ValueError when it is not one, or not finite)."""
    try:
        message = ros2_wire.typestore().deserialize_cdr(bytes(payload), TWIST)
        rate = float(message.angular.z)
    except Exception as exc:  # rosbags raises several kinds on a short or foreign payload
        raise ValueError(f"not a CDR {TWIST}: {exc}") from None
    if not math.isfinite(rate):
        raise ValueError(f"angular.z must be finite, got {rate!r}")
    return rate


class TwistInput:
    """A subscriber on a Twist topic handing each message's yaw rate to ``handler``."""

    def __init__(self, session: zenoh.Session, *, domain_id: int, topic: str, handler: Callable[[float], None]):
        self.key = ros2_wire.topic_key(domain_id, ros2_wire.check_ros_name(topic), TWIST)
        self._handler = handler
        self.counts = {"twists": 0, "bad_twists": 0}
        self._subscriber = session.declare_subscriber(self.key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            rate = twist_yaw_rate(sample.payload.to_bytes())
        except ValueError as exc:
            self.counts["bad_twists"] += 1
            if self.counts["bad_twists"] in (1, 10, 100) or self.counts["bad_twists"] % 1000 == 0:
                log.warning("bad message on %s (%d so far): %s", self.key, self.counts["bad_twists"], exc)
            return
        self._handler(rate)
        self.counts["twists"] += 1

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:
            pass
