"""Rendered rigs turning in place, their two cameras a skew apart (issue 18): tests and bench_motion.

A robot turns about the vertical through its origin (the floor point below the left camera) at a
yaw rate ω (rad/s, positive counter-clockwise seen from above); the left camera takes its views at
t = 0 and t = −1/30 s (the previous pair), the right camera ``skew`` later (signed) than each: its
views are rendered from the rig turned by ω·(t + skew). The truth is the left camera's at t = 0
(the world frame), so a distance measured from the pair is right only when the turn over the skew
has been removed. Scenes: upright textured boxes at 0.6–1.9 m on a carpet
(tests/support/floor_scenes.py's boxes and truth), or orange balls (tests/support/daemon_scenes.py's
colour) on it; exact ray casts (`service.sim.render`), webcam degradation, optionally a second
webcam's exposure on the right view (`service.sim.degrade.random_exposure`).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from service.calib.calibration import ideal_calibration
from service.core.geometry import RigGeometry
from service.core.model import StereoPair
from service.daemon.motion import MotionSettings
from service.daemon.processor import FrameProcessor
from service.sim import render
from service.sim.degrade import apply_exposure, degrade_webcam, random_exposure
from tests.support import daemon_scenes as ds
from tests.support import floor_scenes as fs
from tests.support import scene_cache

W, H = fs.W, fs.H
FRAME_S = 1.0 / 30.0
# f_px, baseline_cm, camera_height_cm, pitch_deg: the rig first, then others
RIGS = (
    (293.0, 12.0, 38.0, 14.0),
    (420.0, 10.0, 50.0, 20.0),
    (264.0, 7.2, 25.0, 10.0),
    (380.0, 15.0, 55.0, 24.0),
)
BALL_RADIUS_CM = ds.RADIUS_CM


def rig_params(index: int) -> dict:
    f, b, h, p = RIGS[index]
    return dict(f_px=f, baseline_cm=b, camera_height_cm=h, pitch_deg=p, roll_deg=0.0)


@functools.lru_cache(maxsize=None)
def background(index: int) -> tuple:
    return (render.Floor(style="carpet", seed=40 + index),)


@functools.lru_cache(maxsize=None)
def base_setup(index: int) -> dict:
    """The rig at yaw 0 over its carpet (floor_scenes' setup form: cameras, background, views)."""
    params = rig_params(index)
    left, right = render.stereo_rig(width=W, height=H, **params)
    bg = list(background(index))
    views = tuple(scene_cache.render(cam, bg) for cam in (left, right))
    return dict(index=index, params=params, left=left, right=right, background=bg, views=views)


def camera(index: int, which: str, yaw_rad: float):
    """Rig ``index``'s ``which`` camera with the rig turned by ``yaw_rad`` about the left camera's vertical."""
    left, right = render.stereo_rig(width=W, height=H, yaw_deg=math.degrees(yaw_rad), **rig_params(index))
    return left if which == "left" else right


def view(index: int, which: str, yaw_rad: float, objects) -> np.ndarray:
    """The clean view of the rig turned by ``yaw_rad`` with ``objects`` (primitives) on its carpet
    (rendered once: tests/support/scene_cache.py)."""
    return scene_cache.render(camera(index, which, yaw_rad), [*background(index), *objects])


def box_layout(index: int, seed: int, kind: str = "side") -> tuple[list, list[dict]] | None:
    """Boxes (nearest faces 0.6–1.9 m, the feet in both views at yaw 0) and their truth, or None."""
    setup = base_setup(index)
    boxes = fs.layout(setup, np.random.default_rng(seed), kind, seed=seed, r_range=(60.0, 190.0))
    if boxes is None:
        return None
    return boxes, fs.box_truth(setup, boxes)


def box_primitives(boxes) -> list:
    return [f for b in boxes for f in fs.box_faces(b)]


def ball_layout(index: int, seed: int, n: int = 2) -> list[np.ndarray]:
    """``n`` ball centres (world cm) at 0.6–2.5 m, inside both views at yaw 0."""
    setup = base_setup(index)
    return ds.ball_positions(
        setup["left"],
        np.random.default_rng(seed),
        n,
        d_range_cm=(60.0, 250.0),
        radius_cm=BALL_RADIUS_CM,
        right=setup["right"],
    )


def ball_primitives(centres) -> list:
    return [render.Sphere(c, BALL_RADIUS_CM, colour_bgr=ds.BALL_BGR) for c in centres]


def pairs(
    index: int,
    objects,
    *,
    yaw_rate_rad_s: float,
    skew_s: float,
    seed: int,
    exposure: bool = False,
    frames: int = 2,
) -> list[StereoPair]:
    """``frames`` consecutive pairs (30 fps) ending with the one at t = 0: left views at t, right views
    at t + ``skew_s``, the rig turning at ``yaw_rate_rad_s``; webcam-degraded (and the right view
    through a second webcam's exposure when ``exposure``). Stamps: UNIX-like ns, left and right apart."""
    rng = np.random.default_rng(seed)
    second = random_exposure(rng) if exposure else None
    out = []
    t0_ns = 1_700_000_000_000_000_000
    for k in range(frames - 1, -1, -1):
        t = -k * FRAME_S
        left = degrade_webcam(view(index, "left", yaw_rate_rad_s * t, objects), rng=rng)
        right = view(index, "right", yaw_rate_rad_s * (t + skew_s), objects)
        if second is not None:
            right = apply_exposure(right, second)
        right = degrade_webcam(right, rng=rng)
        left_ns = t0_ns + round(t * 1e9)
        right_ns = left_ns + round(skew_s * 1e9)
        out.append(
            StereoPair(
                left,
                right,
                left_ns,
                left_ns,
                frames - 1 - k,
                skew_ns=right_ns - left_ns,
                left_ns=left_ns,
                right_ns=right_ns,
            )
        )
    return out


def processor(index: int, *, motion: bool = True, classes=()) -> FrameProcessor:
    """The daemon's processor for rig ``index``: ideal calibration, the known mount, [motion] on or off."""
    p = rig_params(index)
    calibration = ideal_calibration(f_px=p["f_px"], baseline_cm=p["baseline_cm"], width=W, height=H)
    geometry = RigGeometry.from_rectification(
        calibration.rectification(), height_cm=p["camera_height_cm"], pitch_deg=p["pitch_deg"], roll_deg=0.0
    )
    return FrameProcessor(
        calibration,
        classes=classes,
        geometry=geometry,
        floor_source="mount",
        max_disparity=fs.search_range(p),
        motion=MotionSettings() if motion else None,
    )


def box_errors(estimates, truth) -> tuple[int, int, list[float]]:
    """(expected, found, relative distance errors) of the detectable boxes (floor_scenes' matching)."""
    found = [e for e in estimates if e.label == "obstacle" and not e.too_close]
    used, errors, expected = set(), [], 0
    for t in truth:
        if not fs.detectable(t):
            continue
        expected += 1
        cands = [
            (abs(100.0 * e.distance_m / t["distance_cm"] - 1), j)
            for j, e in enumerate(found)
            if j not in used and fs.object_matches(e, t)
        ]
        if cands:
            err, j = min(cands)
            used.add(j)
            errors.append(err)
    return expected, len(errors), errors


def ball_errors(estimates, centres) -> tuple[int, int, list[float]]:
    """(expected, found, relative distance errors) of the balls: each the nearest ball estimate
    within 15 % and 3° of it."""
    balls = [e for e in estimates if e.label == "ball" and not e.too_close]
    used, errors = set(), []
    for c in centres:
        d = math.hypot(c[0], c[1]) / 100.0
        bearing = math.atan2(c[0], c[1])
        cands = [
            (abs(e.distance_m / d - 1), j)
            for j, e in enumerate(balls)
            if j not in used and abs(e.distance_m / d - 1) < 0.15 and abs(e.bearing_rad - bearing) < math.radians(3)
        ]
        if cands:
            err, j = min(cands)
            used.add(j)
            errors.append(err)
    return len(centres), len(errors), errors
