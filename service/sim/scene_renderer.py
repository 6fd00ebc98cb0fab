"""The renderer's fast path for streams: a static background rendered once, spheres per frame.

`SceneRenderer` renders the static part of a scene once (`service.sim.render.render`) and
composites spheres analytically inside their exact bounding boxes (`sphere_bbox`) with
anti-aliased edges, and their contact shadows, in two small numba kernels
(`service.sim.render_kernels`; one pass over the pixels each).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from service.core.geometry import PinholeCamera, _as_vec3
from service.sim.degrade import _blur_shift
from service.sim.render import _SHADOW_FLOOR, Primitive, Sphere, render
from service.sim.render_kernels import composite_kernel, shadow_kernel

__all__ = ["SceneRenderer", "sphere_bbox", "sphere_bboxes"]


def sphere_bboxes(camera: PinholeCamera, centres_cm, radius_cm: float) -> np.ndarray:
    """Exact image bounding boxes of spheres' silhouettes (vectorised `sphere_bbox`).

    Parameters
    ----------
    camera : PinholeCamera
    centres_cm : (N, 3) array
        Sphere centres, world cm.
    radius_cm : float
        Common radius, cm.

    Returns
    -------
    (N, 4) float array of ``(u_min, u_max, v_min, v_max)`` pixels; rows of NaN where a sphere
    is not entirely in front of the camera.
    """
    pc = camera.to_camera(np.atleast_2d(np.asarray(centres_cm, dtype=np.float64)))
    z = pc[:, 2]
    out = np.empty((len(pc), 4))
    ok = z > radius_cm
    for k, lateral in enumerate((pc[:, 0], pc[:, 1])):
        # image lines u = const are planes through the optical centre containing the camera y
        # axis; the tangent ones make angles phi +- alpha with the optical axis in the x-z plane
        rho = np.hypot(lateral, z)
        with np.errstate(invalid="ignore", divide="ignore"):
            phi = np.arctan2(lateral, z)
            alpha = np.arcsin(np.clip(radius_cm / rho, -1.0, 1.0))
        ok &= (rho > radius_cm) & (np.abs(phi) + alpha < math.pi / 2 - 1e-6)
        centre = camera.cx if k == 0 else camera.cy
        out[:, 2 * k] = centre + camera.f_px * np.tan(phi - alpha)
        out[:, 2 * k + 1] = centre + camera.f_px * np.tan(phi + alpha)
    out[~ok] = np.nan
    return out


def sphere_bbox(camera: PinholeCamera, centre_cm, radius_cm: float) -> tuple[float, float, float, float] | None:
    """Exact image bounding box of a sphere's silhouette.

    Parameters
    ----------
    camera : PinholeCamera
    centre_cm : (3,) array
        Sphere centre, world cm.
    radius_cm : float
        Radius, cm.

    Returns
    -------
    (u_min, u_max, v_min, v_max) in pixels (continuous coordinates of the tangent lines), or
    None when the sphere is not entirely in front of the camera.
    """
    box = sphere_bboxes(camera, _as_vec3(centre_cm, "centre_cm")[None, :], radius_cm)[0]
    if np.isnan(box[0]):
        return None
    return tuple(float(b) for b in box)


class SceneRenderer:
    """Fast path: a static background rendered once, spheres composited per frame.

    Parameters
    ----------
    camera : PinholeCamera
    static_primitives : sequence
        Everything that does not move (floor, ribbon, walls, boards).
    supersample : int
        Supersampling of the one-off background rendering (default 4).
    blur_sigma : float
        Optical blur baked into the frame, pixels: the background is Gaussian-blurred once and
        sphere edges get the matching wider ramp, so a stream needs no per-frame blur.
    contact_shadows : float
        Strength (0-1) of the soft shadows spheres cast on the floor (Z = 0) behind them, as in
        `render`; 0: none.

    Notes
    -----
    A sphere is drawn inside its exact bounding box: per pixel, the silhouette's implicit
    function ``g = (d·c)² - |d|²(|c|² - r²)`` (``d`` the pixel's camera ray, ``c`` the centre)
    divided by its gradient gives the signed distance to the silhouette in pixels, and the
    coverage ``clip(0.5 + distance, 0, 1)`` blends the shaded sphere over the background
    (exact 50 % crossing on the true silhouette; area-like anti-aliasing). Spheres are drawn far
    to near, so nearer ones occlude farther ones.
    """

    def __init__(
        self,
        camera: PinholeCamera,
        static_primitives: Sequence[Primitive],
        *,
        supersample: int = 4,
        blur_sigma: float = 0.0,
        contact_shadows: float = 0.0,
        background: np.ndarray | None = None,
    ):
        if not (math.isfinite(blur_sigma) and blur_sigma >= 0):
            raise ValueError(f"blur_sigma must be >= 0, got {blur_sigma!r}")
        if not 0.0 <= contact_shadows <= 1.0:
            raise ValueError(f"contact_shadows must be in [0, 1], got {contact_shadows!r}")
        self.contact_shadows = float(contact_shadows)
        self._floor_cache = None
        self.camera = camera
        self.blur_sigma = float(blur_sigma)
        if background is None:
            self.background = _blur_shift(render(camera, static_primitives, supersample=supersample), blur_sigma, 0.0)
        else:  # rendered before (e.g. cached on disk): the blurred static scene, as made above
            background = np.asarray(background)
            if background.dtype != np.uint8 or background.shape != (camera.height, camera.width, 3):
                raise ValueError(
                    f"background must be a {camera.height}x{camera.width}x3 uint8 image, "
                    f"got {background.dtype} {background.shape}"
                )
            self.background = background.copy()
        # edge ramp width, px: the pixel box (1) widened by the blur (slope of a Gaussian edge)
        self._ramp = math.sqrt(1.0 + 2.0 * math.pi * blur_sigma**2)
        self._margin = 1 + math.ceil(3.0 * blur_sigma)
        self.background.setflags(write=False)
        f = camera.f_px
        self._du = (np.arange(camera.width) - camera.cx) / f  # pixel ray (du, dv, 1), camera frame
        self._dv = (np.arange(camera.height) - camera.cy) / f

    def render(self, spheres: Sequence[Sphere] = ()) -> np.ndarray:
        """H×W×3 uint8 BGR: the background with ``spheres`` composited."""
        return self.render_regions(spheres)[0]

    def render_regions(self, spheres: Sequence[Sphere] = (), *, block: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """`render`, plus which ``block``×``block`` tiles of the image differ from the background
        (bool, ceil(H/block) × ceil(W/block); `StreamDegrader` re-encodes only those)."""
        out = self.background.copy()
        cam = self.camera
        changed = np.zeros((-(-cam.height // block), -(-cam.width // block)), np.uint8)
        if spheres:
            if self.contact_shadows > 0:
                for sphere in spheres:
                    self._shadow(out, sphere, changed, block)
            order = sorted(spheres, key=lambda s: -float(np.linalg.norm(s.centre_cm - self.camera.position_cm)))
            for sphere in order:
                self._composite(out, sphere, changed, block)
        return out, changed.view(bool)

    def _shadow(self, out: np.ndarray, sphere: Sphere, changed: np.ndarray, block: int) -> None:
        """Darken the floor around ``sphere``'s foot (where it changes by more than ~1 level)."""
        cam = self.camera
        h = float(sphere.centre_cm[2])
        if h <= 0:
            return
        # the darkening strength h r^2 / D^3 ends at _SHADOW_FLOOR: D_max, then the disc around the foot
        d_max = (self.contact_shadows * h * sphere.radius_cm**2 / _SHADOW_FLOOR) ** (1.0 / 3.0)
        rho = math.sqrt(max(d_max**2 - h**2, 0.0))
        if rho <= 0:
            return
        x0, y0 = float(sphere.centre_cm[0]), float(sphere.centre_cm[1])
        # the disc of radius rho around the foot, bounded by a circumscribed 24-gon
        angles = np.arange(24) * (2.0 * math.pi / 24)
        r_out = rho / math.cos(math.pi / 24)
        polygon = np.stack([x0 + r_out * np.cos(angles), y0 + r_out * np.sin(angles), np.zeros(24)], axis=1)
        u, v, z = cam.project(polygon)
        if np.any(z <= 1.0):  # part of the disc behind the camera: the whole image
            u0, u1, v0, v1 = 0, cam.width - 1, 0, cam.height - 1
        else:
            u0, u1 = max(0, math.floor(u.min())), min(cam.width - 1, math.ceil(u.max()))
            v0, v1 = max(0, math.floor(v.min())), min(cam.height - 1, math.ceil(v.max()))
        if u0 > u1 or v0 > v1:
            return
        fx, fy = self._floor_xy()
        shadow_kernel(
            out,
            fx,
            fy,
            u0,
            v0,
            u1,
            v1,
            x0,
            y0,
            h * h,
            self.contact_shadows * h * sphere.radius_cm**2,
            self.contact_shadows,
            _SHADOW_FLOOR,
            sphere.radius_cm**3,
            changed,
            block,
        )

    def _floor_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel: the floor point (X, Y) its centre ray hits, cm (far away where it misses)."""
        if self._floor_cache is None:
            cam = self.camera
            uu, vv = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
            rays = cam.pixel_rays(uu, vv)
            down = rays[..., 2] < -1e-9
            t = np.where(down, -cam.position_cm[2] / np.where(down, rays[..., 2], -1.0), 0.0)
            far = 1e6  # no floor: a point so far away that no shadow reaches it
            fx = np.where(down, cam.position_cm[0] + t * rays[..., 0], far).astype(np.float32)
            fy = np.where(down, cam.position_cm[1] + t * rays[..., 1], far).astype(np.float32)
            self._floor_cache = (fx, fy)
        return self._floor_cache

    def _composite(self, out: np.ndarray, sphere: Sphere, changed: np.ndarray, block: int) -> None:
        cam = self.camera
        c = cam.to_camera(sphere.centre_cm)
        box = _bbox_camera_frame(cam, c, sphere.radius_cm)
        if box is None:
            return
        m = self._margin
        u0 = max(0, math.floor(box[0]) - m)
        u1 = min(cam.width - 1, math.ceil(box[1]) + m)
        v0 = max(0, math.floor(box[2]) - m)
        v1 = min(cam.height - 1, math.ceil(box[3]) + m)
        if u0 > u1 or v0 > v1:
            return
        cx_, cy_, cz_ = (float(x) for x in c)
        k = cx_ * cx_ + cy_ * cy_ + cz_ * cz_ - sphere.radius_cm**2
        light = cam.world_to_camera @ sphere.light
        b, g, r = (float(a) for a in sphere.colour_bgr)
        composite_kernel(
            out,
            u0,
            v0,
            u1,
            v1,
            self._du,
            self._dv,
            cx_,
            cy_,
            cz_,
            k,
            self._ramp * 2.0 / cam.f_px,
            float(light[0]),
            float(light[1]),
            float(light[2]),
            float(c @ light),
            float(sphere.radius_cm),
            float(sphere.ambient),
            b,
            g,
            r,
            changed,
            block,
        )


def _bbox_camera_frame(camera: PinholeCamera, c: np.ndarray, radius_cm: float):
    """Scalar `sphere_bbox` from the camera-frame centre ``c`` (cm); None when not in front."""
    out = []
    z = float(c[2])
    for lateral in (float(c[0]), float(c[1])):
        rho = math.hypot(lateral, z)
        if z <= radius_cm or rho <= radius_cm:
            return None
        phi = math.atan2(lateral, z)
        alpha = math.asin(radius_cm / rho)
        if abs(phi) + alpha >= math.pi / 2 - 1e-6:
            return None
        out.append((math.tan(phi - alpha), math.tan(phi + alpha)))
    (a0, a1), (b0, b1) = out
    f = camera.f_px
    return camera.cx + f * a0, camera.cx + f * a1, camera.cy + f * b0, camera.cy + f * b1
