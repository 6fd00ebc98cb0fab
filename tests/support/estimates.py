"""Object estimates made by hand for the output tests (ROS 2 messages, their decoding docs)."""

from __future__ import annotations

import math

from service.core.model import ObjectEstimate


def estimate(i, label, forward_m, lateral_m, confidence=0.9, too_close=False) -> ObjectEstimate:
    """Object ``i`` at (forward, lateral) m on the floor, seen at pixel (160, 200), fused."""
    return ObjectEstimate(
        id=i,
        label=label,
        distance_m=math.hypot(forward_m, lateral_m),
        bearing_rad=math.atan2(lateral_m, forward_m),
        forward_m=forward_m,
        lateral_m=lateral_m,
        u=160.0,
        v=200.0,
        confidence=confidence,
        source="fused",
        too_close=too_close,
    )
