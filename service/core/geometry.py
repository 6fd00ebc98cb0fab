"""The one camera and rig model of the project: frames, rotation convention, projection.

World frame (ARCHITECTURE.md): X right, Y forward, Z up, cm; the floor is Z = 0; the origin is
the floor point below the left camera's centre; heading +Y. Camera frame: OpenCV's (x right,
y down, z forward). Pixel centres sit at integer ``(u, v)``.

- `rig_orientation`: world → camera rotation from pitch (down-tilt), yaw and roll — the one
  formula both the simulator and the estimator use.
- `PinholeCamera`: an ideal camera placed anywhere in the world (the simulator's camera).
- `RigGeometry`: the left *rectified* camera of a rig on the floor (height, pitch, roll, the
  baseline): what the estimator turns disparities and floor pixels into world points with.
  `RigGeometry.camera` gives its `PinholeCamera`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _as_vec3(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """An ideal (distortion-free) pinhole camera placed in the world.

    Parameters
    ----------
    f_px : float
        Focal length, pixels (square pixels).
    cx, cy : float
        Principal point, pixels (pixel centres at integers).
    width, height : int
        Image size, pixels.
    position_cm : (3,) array
        Optical centre in the world frame, cm.
    world_to_camera : (3, 3) array
        Rotation taking world vectors to the OpenCV camera frame:
        ``p_cam = world_to_camera @ (p_world - position_cm)``.
    """

    f_px: float
    cx: float
    cy: float
    width: int
    height: int
    position_cm: np.ndarray
    world_to_camera: np.ndarray

    def __post_init__(self) -> None:
        if not (math.isfinite(self.f_px) and self.f_px > 0):
            raise ValueError(f"f_px must be a positive number, got {self.f_px!r}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 1 or self.height < 1:
            raise ValueError(f"width and height must be positive integers, got {self.width}x{self.height}")
        rot = np.asarray(self.world_to_camera, dtype=np.float64)
        if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9) or np.linalg.det(rot) < 0:
            raise ValueError("world_to_camera must be a 3x3 rotation matrix")
        object.__setattr__(self, "position_cm", _as_vec3(self.position_cm, "position_cm"))
        object.__setattr__(self, "world_to_camera", rot)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    def crop(self, u0: int, v0: int, width: int, height: int) -> "PinholeCamera":
        """The same camera restricted to the window starting at column ``u0``, row ``v0`` (pixels).

        Pixel ``(u, v)`` of the crop is pixel ``(u + u0, v + v0)`` of this camera (useful to
        render only a strip at a high supersampling).
        """
        return PinholeCamera(
            self.f_px, self.cx - u0, self.cy - v0, width, height, self.position_cm, self.world_to_camera
        )

    @property
    def camera_to_world(self) -> np.ndarray:
        """(3, 3) rotation, camera frame → world (columns: the camera's x, y, z axes in world)."""
        return self.world_to_camera.T

    def to_camera(self, points_world) -> np.ndarray:
        """World points (…, 3) cm → camera-frame points (…, 3) cm."""
        pts = np.asarray(points_world, dtype=np.float64)
        if pts.shape[-1:] != (3,):
            raise ValueError(f"points must have shape (..., 3), got {pts.shape}")
        return (pts - self.position_cm) @ self.world_to_camera.T

    def project(self, points_world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project world points to pixels.

        Parameters
        ----------
        points_world : (..., 3) array_like
            Points in the world frame, cm.

        Returns
        -------
        u, v : (...) arrays
            Column and row, pixels (NaN-free; meaningless where ``z_cam <= 0``).
        z_cam : (...) array
            Depth along the optical axis, cm (positive in front of the camera).
        """
        pc = self.to_camera(points_world)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.f_px * pc[..., 0] / z + self.cx
            v = self.f_px * pc[..., 1] / z + self.cy
        return u, v, z

    def pixel_rays(self, u, v) -> np.ndarray:
        """Unit world-frame ray directions (…, 3) through pixel coordinates ``u``, ``v`` (pixels)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        d = np.stack(np.broadcast_arrays((u - self.cx) / self.f_px, (v - self.cy) / self.f_px, np.ones_like(u)), -1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d @ self.world_to_camera  # row-vector form of camera_to_world @ d

    def rays(self, *, supersample: int = 1) -> np.ndarray:
        """Unit ray directions in the world frame, one per (sub-)pixel.

        Parameters
        ----------
        supersample : int
            Rays per pixel along each axis; sub-pixel offsets ``(i + 0.5) / s - 0.5``.

        Returns
        -------
        (H·s, W·s, 3) float64 array of unit vectors (world frame).
        """
        s = _check_supersample(supersample)
        offs = (np.arange(s) + 0.5) / s - 0.5
        u = (np.arange(self.width)[:, None] + offs[None, :]).ravel()
        v = (np.arange(self.height)[:, None] + offs[None, :]).ravel()
        uu, vv = np.meshgrid(u, v)
        return self.pixel_rays(uu, vv)


def _check_supersample(supersample) -> int:
    if int(supersample) != supersample or supersample < 1 or supersample > 16:
        raise ValueError(f"supersample must be an integer in 1..16, got {supersample!r}")
    return int(supersample)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rig_orientation(*, pitch_deg: float = 20.0, yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """World → camera rotation of a forward-looking camera.

    Parameters
    ----------
    pitch_deg : float
        Down-tilt of the optical axis below the horizontal, degrees.
    yaw_deg : float
        Heading rotation about world +Z, degrees; positive turns the view to the left (towards −X).
    roll_deg : float
        Rotation about the optical axis (right-hand rule about camera +z), degrees; positive
        turns the camera's x axis towards its y axis (the image content appears to rotate
        counter-clockwise).

    Returns
    -------
    (3, 3) rotation matrix, world → OpenCV camera frame.
    """
    for name, value in (("pitch_deg", pitch_deg), ("yaw_deg", yaw_deg), ("roll_deg", roll_deg)):
        if not math.isfinite(value) or abs(value) >= 90:
            raise ValueError(f"{name} must be finite and within (-90, 90) degrees, got {value!r}")
    return _world_to_camera(pitch_deg, yaw_deg, roll_deg)


def _world_to_camera(pitch_deg: float, yaw_deg: float, roll_deg: float) -> np.ndarray:
    """`rig_orientation` without the range check (the one formula of the project)."""
    # Columns: camera x, y, z in world for a level camera looking along +Y.
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    c2w = _rot_z(math.radians(yaw_deg)) @ _rot_x(-math.radians(pitch_deg)) @ base @ _rot_z(math.radians(roll_deg))
    return c2w.T


@dataclass(frozen=True, eq=False)
class RigGeometry:
    """The left rectified camera in the world frame.

    Parameters
    ----------
    focal_px, cx, cy : float
        Rectified left camera (P1), px.
    baseline_cm : float
        Stereo baseline, cm.
    height_cm : float
        Height of the left camera's centre above the floor, cm.
    pitch_deg, roll_deg : float
        Down-tilt and roll of the (unrectified) left camera, degrees.
    rect_rotation : numpy.ndarray, optional
        R1 of the rectification (x_rect = R1·x_cam); None = identity.
    """

    focal_px: float
    cx: float
    cy: float
    baseline_cm: float
    height_cm: float
    pitch_deg: float
    roll_deg: float = 0.0
    rect_rotation: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("focal_px", "baseline_cm", "height_cm"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)!r}")
        for name in ("cx", "cy", "pitch_deg", "roll_deg"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        w2c = _world_to_camera(self.pitch_deg, 0.0, self.roll_deg)
        if self.rect_rotation is not None:
            w2c = np.asarray(self.rect_rotation, np.float64) @ w2c
        object.__setattr__(self, "_w2c", w2c)
        object.__setattr__(self, "_c2w", w2c.T.copy())
        # the same matrices as plain floats, row-major: the one-point methods below work on
        # Python floats (a 3-element numpy operation costs microseconds, a float one nanoseconds)
        object.__setattr__(self, "_w2c_f", tuple(float(x) for x in w2c.ravel()))
        object.__setattr__(self, "_c2w_f", tuple(float(x) for x in w2c.T.ravel()))
        object.__setattr__(
            self, "_scalars", (float(self.focal_px), float(self.cx), float(self.cy), float(self.height_cm))
        )

    @classmethod
    def from_rectification(cls, rect, *, height_cm: float, pitch_deg: float, roll_deg: float = 0.0) -> "RigGeometry":
        """From a `service.calib.calibration.Rectification` and the rig's pose."""
        r1 = None if getattr(rect, "identity", False) else np.asarray(rect.R1, np.float64)
        return cls(rect.focal_px, rect.cx, rect.cy, rect.baseline_cm, height_cm, pitch_deg, roll_deg, r1)

    def camera(self, width: int, height: int) -> PinholeCamera:
        """This rectified left camera as a `PinholeCamera` of ``width`` × ``height`` px."""
        return PinholeCamera(
            float(self.focal_px), float(self.cx), float(self.cy), width, height, self.origin, self._w2c
        )

    @property
    def camera_to_world_rotation(self) -> np.ndarray:
        return self._c2w

    @property
    def origin(self) -> np.ndarray:
        """The left camera's centre in the world, cm."""
        return np.array([0.0, 0.0, float(self.height_cm)])

    def rays(self, u, v) -> np.ndarray:
        """World directions (…×3, not normalised: camera z component 1) through pixels (u, v)."""
        u = np.asarray(u, np.float64)
        v = np.asarray(v, np.float64)
        cam = np.stack([(u - self.cx) / self.focal_px, (v - self.cy) / self.focal_px, np.ones_like(u)], axis=-1)
        return cam @ self._c2w.T

    def camera_to_world(self, points_cam) -> np.ndarray:
        """Rectified-camera points (…×3, cm) → world points (…×3, cm)."""
        return np.asarray(points_cam, np.float64) @ self._c2w.T + self.origin

    def world_to_pixel(self, points_world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project world points (…×3, cm): (u, v, z_cam)."""
        cam = (np.asarray(points_world, np.float64) - self.origin) @ self._w2c.T
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.focal_px * cam[..., 0] / z + self.cx
            v = self.focal_px * cam[..., 1] / z + self.cy
        return u, v, z

    def plane_point(self, u, v, z_world: float = 0.0) -> np.ndarray:
        """Where the rays through (u, v) meet the plane Z = ``z_world`` (…×3, cm; NaN: no hit ahead)."""
        d = self.rays(u, v)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z_world - self.height_cm) / d[..., 2]
        t = np.where(t > 0, t, np.nan)
        return self.origin + d * t[..., None]

    # -- one point, plain floats (the per-object hot path; same results as the array methods
    #    above up to float rounding, see tests/unit/fusion/test_fusion.py)

    def ray_point(self, u: float, v: float) -> tuple[float, float, float]:
        """World direction (camera z component 1) through one pixel: `rays` for one point."""
        f, cx, cy, _ = self._scalars
        a = (u - cx) / f
        b = (v - cy) / f
        m = self._c2w_f
        return (m[0] * a + m[1] * b + m[2], m[3] * a + m[4] * b + m[5], m[6] * a + m[7] * b + m[8])

    def camera_to_world_point(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """One rectified-camera point (cm) → world (cm): `camera_to_world` for one point."""
        m = self._c2w_f
        return (
            m[0] * x + m[1] * y + m[2] * z,
            m[3] * x + m[4] * y + m[5] * z,
            m[6] * x + m[7] * y + m[8] * z + self._scalars[3],
        )

    def world_to_pixel_point(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """Project one world point (cm): (u, v, z_cam); u, v NaN when z_cam is 0."""
        f, cx, cy, height = self._scalars
        m = self._w2c_f
        z -= height
        xc = m[0] * x + m[1] * y + m[2] * z
        yc = m[3] * x + m[4] * y + m[5] * z
        zc = m[6] * x + m[7] * y + m[8] * z
        if zc == 0.0:
            return math.nan, math.nan, zc
        return f * xc / zc + cx, f * yc / zc + cy, zc

    def plane_point_at(self, u: float, v: float, z_world: float = 0.0) -> tuple[float, float, float] | None:
        """Where the ray through one pixel meets the plane Z = ``z_world`` (cm); None: no hit ahead.

        `plane_point` for one point (whose NaN result is None here).
        """
        dx, dy, dz = self.ray_point(u, v)
        if dz == 0.0:
            return None
        height = self._scalars[3]
        t = (z_world - height) / dz
        if not t > 0:
            return None
        p = (dx * t, dy * t, height + dz * t)
        if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            return None
        return p

    def floor_disparity(self, shape: tuple[int, int]) -> np.ndarray:
        """Per-pixel disparity the bare floor would have (float32 H×W, px; 0 above the horizon). Cached."""
        key = ("floor_disparity", tuple(shape))
        if key not in self._cache:
            height, width = shape
            vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
            d = self.rays(uu, vv)
            # floor depth along the camera's z: t with camera-z component 1 → z_cam = t
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -self.height_cm / d[..., 2]
                disp = np.where(t > 0, self.focal_px * self.baseline_cm / t, 0.0)
            out = disp.astype(np.float32)
            out.setflags(write=False)
            self._cache[key] = out
        return self._cache[key]

    def pixel_tables(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-pixel world ray components (dx, dy, dz) with camera z = 1 (float32 H×W each). Cached."""
        key = ("rays", tuple(shape))
        if key not in self._cache:
            height, width = shape
            vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
            d = self.rays(uu, vv).astype(np.float32)
            tables = (d[..., 0].copy(), d[..., 1].copy(), d[..., 2].copy())
            for t in tables:
                t.setflags(write=False)
            self._cache[key] = tables
        return self._cache[key]
