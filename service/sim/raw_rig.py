"""A rendered stereo rig of two *distorting* webcams: frames as grabbed, its true calibration, and the
rectified rig that calibration gives.

The daemon measures on rectified frames, so a floor table must be in the rectified left camera's
pixel frame. This module renders what a user actually has — raw frames through lenses with strong
barrel distortion (k1 ≈ −0.27), two cameras not quite parallel — so that the raw-photo path
(``ranging table build PHOTO --calibration CALIB``, then the daemon on raw frames) can be measured
against the fully rectified one. Used by `service.cli.raw_rig_example` (the sample photo in
``calibration_tables/examples``), `service.cli.table_accuracy_raw` and the tests; nothing in the daemon
imports it.

`DistortedCamera` is `service.core.geometry.PinholeCamera` with OpenCV's (k1, k2, p1, p2, k3) lens model:
``pixel_rays`` undistorts (iterated to convergence, not OpenCV's default 5 steps) before casting, ``project``
distorts, so `service.sim.render.render` draws a raw frame unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from service.calib.calibration import StereoCalibration, ideal_calibration
from service.core.geometry import PinholeCamera, rig_orientation
from service.sim import render
from service.sim.degrade import degrade_webcam

# The held-out rig: 320x240 webcams of ~70° HFOV, strong barrel distortion, slightly different
# lenses, the right camera turned by a fraction of a degree (as two webcams on a bracket are).
RAW_RIG = dict(
    width=320,
    height=240,
    camera_height_cm=42.0,
    pitch_deg=18.0,
    baseline_cm=8.0,
    left=dict(f_px=230.0, cx=163.2, cy=117.6, distortion=(-0.27, 0.075, 0.0008, -0.0006, 0.0)),
    right=dict(f_px=233.5, cx=157.9, cy=121.9, distortion=(-0.262, 0.068, -0.0005, 0.0004, 0.0)),
    right_rotation_deg=(0.35, -0.6, 0.25),  # Rodrigues vector, degrees: right camera relative to the left
)
BALL_RADIUS_CM = 8.0
BALL_BGR = (20.0, 105.0, 235.0)


@dataclass(frozen=True, eq=False)
class DistortedCamera(PinholeCamera):
    """A pinhole camera behind a lens with OpenCV's distortion ``(k1, k2, p1, p2, k3)`` (square pixels)."""

    distortion: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.f_px, 0.0, self.cx], [0.0, self.f_px, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        return np.array(self.distortion, dtype=np.float64).reshape(1, -1)

    def crop(self, u0: int, v0: int, width: int, height: int) -> "DistortedCamera":
        return DistortedCamera(
            self.f_px,
            self.cx - u0,
            self.cy - v0,
            width,
            height,
            self.position_cm,
            self.world_to_camera,
            self.distortion,
        )

    def pixel_rays(self, u, v) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        u, v = np.broadcast_arrays(u, v)
        pts = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
        norm = cv2.undistortPoints(
            pts, self.K, self.D, None, None, None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        ).reshape(-1, 2)
        d = np.column_stack([norm, np.ones(len(norm))]).reshape(*u.shape, 3)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d @ self.world_to_camera

    def project(self, points_world):
        pc = self.to_camera(points_world)
        shape = pc.shape[:-1]
        flat = pc.reshape(-1, 3)
        z = flat[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv, _ = cv2.projectPoints(flat.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.D)
        uv = uv.reshape(-1, 2)
        return uv[:, 0].reshape(shape), uv[:, 1].reshape(shape), z.reshape(shape)


@dataclass(frozen=True, eq=False)
class RawRig:
    """The raw cameras, their true calibration, and the rectified cameras it defines."""

    left: DistortedCamera
    right: DistortedCamera
    calibration: StereoCalibration  # true M, D, R, T (what a perfect chessboard calibration gives)
    rectified_left: PinholeCamera  # the rectified views the daemon measures on
    rectified_right: PinholeCamera
    rectified_calibration: StereoCalibration  # ideal calibration of the rectified rig
    params: dict = field(default_factory=dict)


def raw_rig(params: dict | None = None) -> RawRig:
    """Build the rig (`RAW_RIG` unless ``params`` is given)."""
    p = dict(RAW_RIG if params is None else params)
    width, height = p["width"], p["height"]
    w_left = rig_orientation(pitch_deg=p["pitch_deg"])
    c_left = np.array([0.0, 0.0, p["camera_height_cm"]])
    c_right = c_left + p["baseline_cm"] * w_left[0]
    delta, _ = cv2.Rodrigues(np.radians(np.array(p["right_rotation_deg"], dtype=np.float64)))
    w_right = delta @ w_left
    left = DistortedCamera(
        width=width,
        height=height,
        position_cm=c_left,
        world_to_camera=w_left,
        **{k: p["left"][k] for k in ("f_px", "cx", "cy")},
        distortion=tuple(p["left"]["distortion"]),
    )
    right = DistortedCamera(
        width=width,
        height=height,
        position_cm=c_right,
        world_to_camera=w_right,
        **{k: p["right"][k] for k in ("f_px", "cx", "cy")},
        distortion=tuple(p["right"]["distortion"]),
    )
    # X_right = R X_left + T  with  X = W (p - c)
    R = w_right @ w_left.T
    T = w_right @ (c_left - c_right)
    calibration = StereoCalibration(
        image_size=(width, height), M1=left.K, D1=left.D, M2=right.K, D2=right.D, R=R, T=T.reshape(3, 1), units="cm"
    )
    rect = calibration.rectification()
    rect_left = PinholeCamera(
        float(rect.P1[0, 0]), float(rect.P1[0, 2]), float(rect.P1[1, 2]), width, height, c_left, rect.R1 @ w_left
    )
    w_rect_right = rect.R2 @ w_right
    rect_right = PinholeCamera(
        float(rect.P2[0, 0]), float(rect.P2[0, 2]), float(rect.P2[1, 2]), width, height, c_right, w_rect_right
    )
    ideal = ideal_calibration(
        f_px=rect.focal_px, baseline_cm=rect.baseline_cm, width=width, height=height, cx=rect.cx, cy=rect.cy
    )
    return RawRig(left, right, calibration, rect_left, rect_right, ideal, p)


def nearest_floor_cm(camera: PinholeCamera) -> float:
    """Ground distance of the floor seen at the bottom row's centre (largest over the bottom row)."""
    u = np.linspace(0, camera.width - 1, 9)
    rays = camera.pixel_rays(u, np.full_like(u, camera.height - 1.0))
    return float(max(camera.position_cm[2] / -r[2] * math.hypot(r[0], r[1]) for r in rays))


def ribbon_photo(
    camera: PinholeCamera,
    spec: dict,
    *,
    start_cm: float,
    rng: np.random.Generator,
    floor_seed: int = 11,
    supersample: int = 3,
) -> np.ndarray:
    """The ribbon (a ribbon spec dict, near end ``start_cm`` ahead) on a carpet, as a webcam grabs it."""
    ribbon = render.Ribbon.from_spec(spec, start_cm=start_cm)
    clean = render.render(
        camera, [render.Floor(style="carpet", seed=floor_seed, ribbon=ribbon)], supersample=supersample
    )
    return degrade_webcam(clean, rng=rng)


def sphere_points(centre: np.ndarray, radius_cm: float) -> np.ndarray:
    """Points on a ball's surface (9 latitudes × 16 longitudes), for silhouettes and crop boxes, cm."""
    g = np.linspace(0, math.pi, 9)
    a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
    th, ph = np.meshgrid(g, a)
    return centre + radius_cm * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(
        -1, 3
    )


def in_view(camera: PinholeCamera, centre, radius_cm: float = BALL_RADIUS_CM, margin_px: float = 4.0) -> bool:
    """The whole ball is inside the image with a margin (sampled silhouette; any camera model)."""
    u, v, z = camera.project(sphere_points(np.asarray(centre, float), radius_cm))
    return bool(
        np.all(z > 0)
        and u.min() > margin_px
        and u.max() < camera.width - 1 - margin_px
        and v.min() > margin_px
        and v.max() < camera.height - 1 - margin_px
    )


def ball_positions(
    cameras, rng: np.random.Generator, n: int, *, d_range_cm=(60.0, 400.0), radius_cm: float = BALL_RADIUS_CM
) -> list[np.ndarray]:
    """``n`` ball centres on the floor, wholly in view of every camera in ``cameras``, sorted by distance."""
    out = []
    lo, hi = d_range_cm
    for _ in range(20000):
        if len(out) == n:
            break
        d = rng.uniform(lo, hi)
        bearing = rng.uniform(-0.45, 0.45)
        centre = np.array([d * math.sin(bearing), d * math.cos(bearing), radius_cm])
        if all(in_view(cam, centre, radius_cm) for cam in cameras):
            out.append(centre)
    if len(out) < n:
        raise RuntimeError("could not place the balls in view")
    out.sort(key=lambda c: math.hypot(c[0], c[1]))
    return out


def ball_pair(
    left: PinholeCamera,
    right: PinholeCamera,
    centres,
    rng: np.random.Generator,
    *,
    floor_seed: int = 6,
    radius_cm: float = BALL_RADIUS_CM,
    supersample: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Left and right webcam frames of balls at ``centres`` on a carpet (any camera model)."""
    floor = render.Floor(style="carpet", seed=floor_seed)
    spheres = [render.Sphere(np.asarray(c, float), radius_cm, colour_bgr=BALL_BGR) for c in centres]
    views = [
        render.render(cam, [floor, *spheres], supersample=supersample, contact_shadows=0.5) for cam in (left, right)
    ]
    return tuple(degrade_webcam(v, rng=rng) for v in views)


def ground_distance_cm(centre) -> float:
    """Ground distance of a ball centre from the origin (the floor point below the left camera), cm."""
    return float(math.hypot(centre[0], centre[1]))
