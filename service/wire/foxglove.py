"""The daemon's outputs as foxglove schema messages (the live view and MCAP recordings): pure.

Frames: REP 103 (x forward, y left, z up, metres, angles counter-clockwise from x) in ``frame_id``
(the robot's floor frame: origin on the floor below the left camera). The project's bearings are
positive to the right, so a bearing b is the angle −b; an object at (forward_m, lateral_m) is at
x = forward, y = −lateral. Scans follow REP 117: NaN unknown, −inf too close.

Disparity colours (`disparity_image`): turbo from blue (far, 0 px) to red (``max_disparity``),
NaN (unknown) black, +inf (too close) magenta. `layout` is the Foxglove layout of
``deploy/foxglove/ranging-layout.json``.
"""

from __future__ import annotations

import json
import math
from typing import Any, Iterable

import cv2
import numpy as np
from foxglove.messages import (
    Color,
    CompressedImage,
    KeyValuePair,
    LaserScan,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

STATUS_SCHEMA = {"title": "ranging.Status", "type": "object"}
IMAGE_FORMATS = ("jpeg", "png")


def timestamp(stamp_ns: int) -> Timestamp:
    """A foxglove ``Timestamp`` of a UNIX time in ns."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Timestamp(sec, nsec)


def encode_image(image: np.ndarray, image_format: str = "jpeg", quality: int = 90) -> bytes:
    """JPEG or PNG bytes of an H×W or H×W×3 (BGR) uint8 image."""
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"expected an H×W or H×W×3 uint8 image, got {image.dtype} {image.shape}")
    if image_format == "jpeg":
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    else:
        ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} image as {image_format}")
    return data.tobytes()


def compressed_image(
    image: np.ndarray, *, stamp_ns: int, frame_id: str, image_format: str = "jpeg", quality: int = 90
) -> CompressedImage:
    """A foxglove.CompressedImage of ``image`` (encoded here), stamped ``stamp_ns``."""
    data = encode_image(image, image_format, quality)
    return CompressedImage(timestamp=timestamp(stamp_ns), frame_id=frame_id, data=data, format=image_format)


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


def json_payload(value: Any) -> bytes:
    """UTF-8 JSON of ``value``: non-finite floats become null, numpy values plain numbers."""
    return json.dumps(_json_safe(value), allow_nan=False, separators=(",", ":")).encode("utf-8")


INVALID_BGR = (0, 0, 0)
TOO_CLOSE_BGR = (255, 0, 255)
OBJECT_RGBA = (1.0, 0.55, 0.0, 0.85)  # orange; a too-close object red
TOO_CLOSE_RGBA = (1.0, 0.1, 0.1, 0.85)


def disparity_image(disparity: np.ndarray, max_disparity: float = 64.0) -> np.ndarray:
    """H×W×3 BGR uint8 view of a disparity map (px; NaN unknown, +inf too close)."""
    d = np.asarray(disparity, np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be H×W, got {d.shape}")
    if not max_disparity > 0:
        raise ValueError(f"max_disparity must be > 0, got {max_disparity!r}")
    scaled = np.clip(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), 0.0, max_disparity)
    out = cv2.applyColorMap(np.rint(scaled * (255.0 / max_disparity)).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[np.isnan(d)] = INVALID_BGR
    out[np.isposinf(d)] = TOO_CLOSE_BGR
    return out


def _identity_pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _range_m(value: Any, scale: float) -> float:
    if value is None:
        return math.nan
    value = float(value)
    if math.isnan(value) or value == -math.inf:
        return value
    return value * scale


def laser_scan(scan: Any, *, stamp_ns: int, frame_id: str = "base_link") -> LaserScan:
    """foxglove.LaserScan of a sector scan, ranges in m at increasing REP 103 angles.

    ``scan``: a `service.fusion.sectors.SectorScan` (cm) or the sectors message dict (m, None
    unknown). Sector i (bearing first + i·step) is range n−1−i (angle −bearing).
    """
    if isinstance(scan, dict):
        first, step, values, scale = scan["first_bearing_rad"], scan["step_rad"], scan["distances_m"], 1.0
    else:
        first, step, values, scale = scan.first_bearing_rad, scan.step_rad, list(scan.distances_cm), 0.01
    ranges = [_range_m(v, scale) for v in values][::-1]
    last = first + (len(ranges) - 1) * step
    return LaserScan(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        pose=_identity_pose(),
        start_angle=-float(last),
        end_angle=-float(first),
        ranges=ranges,
        intensities=[],
    )


def point_cloud(points: np.ndarray, *, stamp_ns: int, frame_id: str = "base_link") -> PointCloud:
    """foxglove.PointCloud of ``points`` ((N, 3) metres in ``frame_id``): x, y, z float32, 12 bytes
    a point, little endian."""
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {pts.shape}")
    f32 = PackedElementFieldNumericType.Float32
    return PointCloud(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        pose=_identity_pose(),
        point_stride=12,
        fields=[PackedElementField(name=n, offset=4 * k, type=f32) for k, n in enumerate("xyz")],
        data=pts.tobytes(),
    )


def _field(obj: Any, key: str, default: Any = None) -> Any:
    return obj.get(key, default) if isinstance(obj, dict) else getattr(obj, key, default)


MARKER_METADATA = ("marker_id", "range_m", "yaw_rad", "agree")  # a marker's further metadata


def object_label(obj: Any) -> str:
    """``"ball 1.23 m"``; a too-close object (its distance an upper bound) ``"ball <0.30 m"``; a
    marker ``"marker 7 1.23 m"``."""
    label, distance = _field(obj, "label", "object"), _field(obj, "distance_m")
    if label == "marker" and _field(obj, "marker_id") is not None:
        label = f"marker {_field(obj, 'marker_id')}"
    if distance is None or not math.isfinite(distance):
        return f"{label} ? m"
    return f"{label} {'<' if _field(obj, 'too_close', False) else ''}{distance:.2f} m"


def scene_update(
    objects: Iterable[Any], *, stamp_ns: int, frame_id: str = "base_link", size_m: float = 0.1
) -> SceneUpdate:
    """foxglove.SceneUpdate: all previous entities deleted, then one per object.

    ``objects``: `ObjectEstimate`s or the objects message's entries (dicts). Each entity (id = the
    object's id) has a sphere of diameter ``size_m`` resting on the floor at its position and a
    billboard text `object_label` above it (orange; red when too close); metadata: confidence,
    source, distance_m (a marker's also `MARKER_METADATA`).
    """
    stamp = timestamp(stamp_ns)
    entities = []
    for obj in objects:
        forward, lateral = _field(obj, "forward_m"), _field(obj, "lateral_m")
        if forward is None or lateral is None or not (math.isfinite(forward) and math.isfinite(lateral)):
            continue
        x, y, r = float(forward), -float(lateral), 0.5 * size_m
        red, green, blue, alpha = TOO_CLOSE_RGBA if _field(obj, "too_close", False) else OBJECT_RGBA
        metadata = [
            KeyValuePair(key=key, value=str(_field(obj, key)))
            for key in ("confidence", "source", "distance_m")
            + (MARKER_METADATA if _field(obj, "label") == "marker" else ())
            if _field(obj, key) is not None
        ]
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=frame_id,
                id=str(_field(obj, "id")),
                metadata=metadata,
                spheres=[
                    SpherePrimitive(
                        pose=_identity_pose(x, y, r),
                        size=Vector3(x=size_m, y=size_m, z=size_m),
                        color=Color(r=red, g=green, b=blue, a=alpha),
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=_identity_pose(x, y, 2 * r + 0.05),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                        text=object_label(obj),
                    )
                ],
            )
        )
    deletion = SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All)
    return SceneUpdate(deletions=[deletion], entities=entities)


def layout(robot_id: str = "robot1", frame_id: str = "base_link") -> dict:
    """The Foxglove layout (the app's "Import from file" format): images left, 3D and status right."""
    prefix = f"/{robot_id}"
    images = {
        f"Image!{name}": {"imageMode": {"imageTopic": f"{prefix}/{name}"}, "topics": {}, "layers": {}}
        for name in ("left", "disparity")
    }
    three_d = {
        "followTf": frame_id,
        "followMode": "follow-pose",
        "cameraState": {
            "distance": 4.0,
            "perspective": True,
            "phi": 50.0,
            "thetaOffset": 0.0,
            "targetOffset": [1.0, 0.0, 0.0],
            "target": [0, 0, 0],
            "targetOrientation": [0, 0, 0, 1],
            "fovy": 45,
            "near": 0.01,
            "far": 100,
        },
        "topics": {
            f"{prefix}/scan": {"visible": True, "pointSize": 6, "colorMode": "flat", "flatColor": "#ff3b30ff"},
            f"{prefix}/objects": {"visible": True},
            f"{prefix}/points": {"visible": True, "pointSize": 3, "colorMode": "flat", "flatColor": "#34c759ff"},
        },
        "layers": {
            "grid": {
                "visible": True,
                "layerId": "foxglove.Grid",
                "frameId": frame_id,
                "size": 4,
                "divisions": 8,
                "lineWidth": 1,
                "color": "#248eff",
                "position": [2, 0, 0],
                "rotation": [0, 0, 0],
                "order": 1,
            }
        },
    }
    return {
        "configById": {
            **images,
            "3D!scene": three_d,
            "RawMessages!status": {"topicPath": f"{prefix}/status", "diffEnabled": False, "expansion": "all"},
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row",
            "splitPercentage": 45,
            "first": {"direction": "column", "first": "Image!left", "second": "Image!disparity", "splitPercentage": 50},
            "second": {
                "direction": "column",
                "first": "3D!scene",
                "second": "RawMessages!status",
                "splitPercentage": 65,
            },
        },
    }
