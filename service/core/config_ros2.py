"""``[ros2]`` of the configuration (`service.core.config` builds and checks it)."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Ros2Config"]


@dataclass(frozen=True)
class Ros2Config:
    """ROS 2 topics over rmw_zenoh on the service's Zenoh session (service/io/ros2.py, docs/ros2.md)."""

    enabled: bool = False
    domain_id: int = field(default=0, metadata={"min": 0, "max": 232})  # ROS_DOMAIN_ID of the ROS side
    frame_id: str = ""  # header frame; "" = <robot_id>/ranging_floor
    # /<robot_id>/ranging/points: at most this many of the matched blocks' points a pair
    max_points: int = field(default=5000, metadata={"min": 1, "max": 1_000_000})
