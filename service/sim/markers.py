"""A printed fiducial marker in a rendered scene, with its truth (the markers' accuracy figures).

The marker is a `TexturedPlane` carrying `service.detect.markers.marker_image` (its black square
``size_cm`` wide in a white margin), placed in the left camera's frame: its centre ``range_cm``
from the left optical centre at ``bearing_deg`` (positive to the right) on the optical axis'
row, turned ``yaw_deg`` about the camera's vertical axis (positive clockwise seen from above,
as bearings; 0: facing the camera squarely), the texture upright.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.core.geometry import PinholeCamera
from service.detect.markers import marker_image
from service.sim.render import TexturedPlane

__all__ = ["MarkerTruth", "marker_plane", "yaw_of_normal"]


@dataclass(frozen=True)
class MarkerTruth:
    """The marker as placed: id, range (cm), yaw (rad, camera frame), centre (camera frame, cm)."""

    marker_id: int
    range_cm: float
    yaw_rad: float
    centre_cam_cm: tuple[float, float, float]
    size_cm: float


def yaw_of_normal(normal: tuple[float, float, float]) -> float:
    """The yaw (rad) of a face's normal in a frame with x right, z forward (camera: y down is
    ignored): 0 when it faces back along −z, positive when the face is turned clockwise seen
    from above."""
    nx, _, nz = normal
    return math.atan2(-nx, -nz)


def marker_plane(
    camera: PinholeCamera,
    *,
    range_cm: float,
    bearing_deg: float = 0.0,
    yaw_deg: float = 0.0,
    marker_id: int = 0,
    size_cm: float = 20.0,
    dictionary: str = "apriltag_36h11",
) -> tuple[TexturedPlane, MarkerTruth]:
    """The marker board (a `TexturedPlane`, white margin included) and its truth."""
    if not (math.isfinite(range_cm) and range_cm > 0):
        raise ValueError(f"range_cm must be positive, got {range_cm!r}")
    image = marker_image(dictionary, marker_id, pixels_per_bit=16, border_bits=2)
    cells = image.shape[0] // 16 - 4  # the black square's cells
    side = size_cm * image.shape[0] / (cells * 16.0)
    b, t = math.radians(bearing_deg), math.radians(yaw_deg)
    centre_cam = np.array([range_cm * math.sin(b), 0.0, range_cm * math.cos(b)])
    normal_cam = np.array([-math.sin(t), 0.0, -math.cos(t)])
    axis_u_cam = np.array([math.cos(t), 0.0, -math.sin(t)])
    c2w = camera.camera_to_world
    plane = TexturedPlane(
        centre_cm=camera.position_cm + c2w @ centre_cam,
        normal=c2w @ normal_cam,
        axis_u=c2w @ axis_u_cam,
        size_cm=(side, side),
        texture=image,
    )
    truth = MarkerTruth(int(marker_id), float(range_cm), t, tuple(float(x) for x in centre_cam), float(size_cm))
    return plane, truth
