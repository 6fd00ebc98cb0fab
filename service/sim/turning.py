"""The simulated robot turning now and then, its right camera a skew after the left (issue 18).

`TurnSchedule`: the rig's yaw over the scene's time: still, then every ``every_s`` a wiggle of
``episode_s`` (whole periods of ``period_s``: turning left and right at up to ``rate_rad_s``,
ψ(τ) = rate·period/2π · sin(2πτ/period), back at 0 after each period), so the balls stay in view.
`TurnedViews`: the views of the rig turned by ψ about the vertical through the left camera (the
robot's origin): the static scene is rendered once on a wider canvas; the left view at any yaw is
its exact homography (a rotation about the camera's centre), the right view its floor-plane
homography (its centre moves on a circle: exact on the floor, which is all the sim's default pose
sees; a far wall, seen only at pitches under ~17°, comes out approximate); the balls and their
shadows are composited from the turned cameras (`service.sim.scene_renderer.SceneRenderer`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from service.core.geometry import PinholeCamera
from service.core.model import TruthObject
from service.sim.render import render
from service.sim.scene_renderer import SceneRenderer

__all__ = ["TurnSchedule", "TurnedViews", "turned_truth"]


class TurnSchedule:
    """The rig's yaw (rad, positive counter-clockwise seen from above) at scene time ``t`` (s)."""

    def __init__(
        self,
        rate_rad_s: float,
        *,
        period_s: float = 0.5,
        episode_s: float = 2.0,
        every_s: float = 6.0,
        start_s: float = 2.0,
    ) -> None:
        if not (math.isfinite(rate_rad_s) and rate_rad_s >= 0):
            raise ValueError(f"rate_rad_s must be >= 0, got {rate_rad_s!r}")
        if not (0 < period_s and 0 < episode_s <= every_s):
            raise ValueError("need 0 < period_s, 0 < episode_s <= every_s")
        self.rate_rad_s = float(rate_rad_s)
        self.period_s = float(period_s)
        self.episode_s = period_s * max(1, round(episode_s / period_s))  # whole periods: back at 0
        self.every_s = float(every_s)
        self.start_s = float(start_s)

    @property
    def max_yaw_rad(self) -> float:
        return self.rate_rad_s * self.period_s / (2.0 * math.pi)

    def _phase(self, t: float) -> float | None:
        tau = (t - self.start_s) % self.every_s
        return None if t < self.start_s or tau >= self.episode_s else 2.0 * math.pi * tau / self.period_s

    def yaw(self, t: float) -> float:
        phase = self._phase(t)
        return 0.0 if phase is None else self.max_yaw_rad * math.sin(phase)

    def rate(self, t: float) -> float:
        """The yaw rate at ``t``, rad/s."""
        phase = self._phase(t)
        return 0.0 if phase is None else self.rate_rad_s * math.cos(phase)


def turned_truth(truth, yaw_rad: float) -> tuple[TruthObject, ...]:
    """World-frame truth in the frame of the rig turned by ``yaw_rad`` (same ground distances)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return tuple(
        TruthObject(o.id, o.label, o.distance_m, o.x_cm * c + o.y_cm * s, -o.x_cm * s + o.y_cm * c, o.radius_cm)
        for o in truth
    )


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _k(cam: PinholeCamera) -> np.ndarray:
    return np.array([[cam.f_px, 0.0, cam.cx], [0.0, cam.f_px, cam.cy], [0.0, 0.0, 1.0]])


class TurnedViews:
    """Views of the rig turned about the left camera's vertical (see the module docstring).

    Parameters
    ----------
    cameras : (left, right) PinholeCamera
        The rig at yaw 0 (the left camera above the world origin).
    static_primitives : sequence
        The static scene (the floor with its ribbon, the wall).
    max_yaw_rad : float
        The largest yaw asked for (the wide canvas's margin).
    supersample, blur_sigma, contact_shadows : as `SceneRenderer`'s.
    """

    def __init__(self, cameras, static_primitives, *, max_yaw_rad, supersample, blur_sigma, contact_shadows):
        self.cameras = tuple(cameras)
        self.blur_sigma = float(blur_sigma)
        self.contact_shadows = float(contact_shadows)
        self._wide = []
        for cam in self.cameras:
            mu = math.ceil(cam.f_px * math.tan(abs(max_yaw_rad)) * 1.1) + 8
            mv = math.ceil(0.5 * mu) + 8
            wide = PinholeCamera(
                cam.f_px, cam.cx + mu, cam.cy + mv, cam.width + 2 * mu, cam.height + 2 * mv,
                cam.position_cm, cam.world_to_camera,
            )  # fmt: skip
            image = render(wide, static_primitives, supersample=supersample)
            if blur_sigma > 0:
                image = cv2.GaussianBlur(image, (0, 0), blur_sigma)
            self._wide.append((wide, image))

    def camera(self, which: int, yaw_rad: float) -> PinholeCamera:
        """View ``which`` (0 left, 1 right) of the rig turned by ``yaw_rad``."""
        cam = self.cameras[which]
        rot = _rot_z(yaw_rad)
        return PinholeCamera(
            cam.f_px, cam.cx, cam.cy, cam.width, cam.height, rot @ cam.position_cm, cam.world_to_camera @ rot.T
        )

    def render(self, which: int, yaw_rad: float, spheres) -> np.ndarray:
        """H×W×3 uint8: view ``which`` of the rig turned by ``yaw_rad``, with ``spheres``."""
        cam = self.camera(which, yaw_rad)
        wide, image = self._wide[which]
        # target pixel → world ray → (the floor, from a moved centre) → the wide camera's pixel
        ray = cam.camera_to_world @ np.linalg.inv(_k(cam))
        n = np.array([0.0, 0.0, 1.0])
        moved = cam.position_cm - wide.position_cm
        plane = np.eye(3) - np.outer(moved, n) / float(n @ cam.position_cm) if np.any(moved) else np.eye(3)
        h = _k(wide) @ wide.world_to_camera @ plane @ ray
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        background = cv2.warpPerspective(
            image, h, (cam.width, cam.height), flags=flags, borderMode=cv2.BORDER_REPLICATE
        )
        renderer = SceneRenderer(
            cam, (), blur_sigma=self.blur_sigma, contact_shadows=self.contact_shadows, background=background
        )
        return renderer.render(spheres)
