"""Sections of the configuration kept in their own module (`service.core.config` re-exports them):
``[motion]`` and ``[sim]``; `_opt`, the field with its checks, for both modules."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


def _opt(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, **checks: Any):
    """A field with validation metadata: ``min``, ``max`` (inclusive), ``choices``, ``check``."""
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata=checks)
    return field(default=default, metadata=checks)


@dataclass(frozen=True)
class MotionConfig:
    """The rig's motion over a pair's skew, removed from the right view (service/stereo/motion.py).

    ``source``: ``image`` (the left views' global velocity, phase correlation), ``zenoh`` (the
    robot's yaw rate on ``ranging/<robot_id>/motion/in``), ``off`` (no compensation).
    """

    source: str = _opt("image", choices=("image", "zenoh", "off"))
    scale: int = _opt(4, min=1, max=16)  # views reduced this many times for the correlation
    min_response: float = _opt(0.1, min=0.0, max=1.0)  # phase correlation's peak below this: not known
    max_shift_fraction: float = _opt(0.25, min=0.01, max=0.5)  # a shift between views beyond this: too fast
    max_gap_ms: float = _opt(250.0, min=1.0, max=10_000.0)  # views further apart give no velocity
    min_shift_px: float = _opt(0.25, min=0.0, max=10.0)  # a smaller compensation is not applied
    flag_skew_ms: float = _opt(1.0, min=0.0, max=1000.0)  # a pair this skewed whose motion is not known is flagged
    zenoh_timeout_ms: float = _opt(500.0, min=1.0, max=60_000.0)  # source "zenoh": a rate older than this is not known
    # source "zenoh" with [ros2] on: also geometry_msgs/msg/Twist (angular.z) on this ROS 2 topic ("" none)
    twist_topic: str = _opt(
        "", check=lambda v: None if v == "" or v.startswith("/") else 'an absolute ROS topic like "/cmd_vel"'
    )


@dataclass(frozen=True)
class SimConfig:
    """The simulated rig of ``sim:`` sources (service/sim/rig.py)."""

    seed: int = _opt(0, min=0, max=2**31 - 1)
    balls: int = _opt(2, min=0, max=16)  # moving balls (all must fit in the view)
    noise: bool = True  # webcam degradation (noise, blur, JPEG)
    # the simulated robot turns now and then (yaw rate up to turn_rate_rad_s; 0: it stands still),
    # its right camera taking each view skew_ms after the left (signed)
    turn_rate_rad_s: float = _opt(0.0, min=0.0, max=5.0)
    skew_ms: float = _opt(0.0, min=-50.0, max=50.0)
