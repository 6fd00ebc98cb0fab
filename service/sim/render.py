"""A small pinhole ray-caster for synthetic stereo scenes with exact geometry.

World frame: X right, Y forward, Z up, cm; the floor is Z = 0. Camera frame: OpenCV's
(x right, y down, z forward). Pixel centres sit at integer ``(u, v)``; a supersampled pixel
averages ``s × s`` rays at offsets ``(i + 0.5) / s - 0.5`` (a box filter over the pixel area).

Two paths:

* `render` casts one ray per sub-sample against every primitive (nearest hit wins). It is exact
  but slow (tens to hundreds of ms at 320×240).
* `SceneRenderer` renders the static part of a scene once and composites spheres analytically
  inside their (exact) bounding boxes with anti-aliased edges, and their contact shadows, in two
  small numba kernels (`service.sim.render_kernels`; one pass over the pixels each; a ball and its
  shadow cost ~0.05 ms per view).

`degrade_webcam` turns a clean rendering into something that looks like a cheap USB webcam's
MJPEG frame (soft optics, sensor noise, JPEG blocks, a residual vertical misalignment).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import cv2
import numpy as np

from service.core.geometry import PinholeCamera, _as_vec3, _check_supersample, rig_orientation
from service.sim.render_kernels import composite_kernel, shadow_kernel

__all__ = [
    "PinholeCamera",
    "stereo_rig",
    "TexturedPlane",
    "Ribbon",
    "Floor",
    "Sphere",
    "board_facing",
    "procedural_texture",
    "render",
    "SceneRenderer",
    "degrade_webcam",
    "sphere_bbox",
    "sphere_bboxes",
    "FastDegrader",
    "StreamDegrader",
    "rig_orientation",
    "render_float",
    "contact_shadow",
]

_INF = np.inf


# --------------------------------------------------------------------------------------------
# camera


def stereo_rig(
    *,
    f_px: float,
    baseline_cm: float,
    width: int = 320,
    height: int = 240,
    camera_height_cm: float = 50.0,
    pitch_deg: float = 20.0,
    yaw_deg: float = 0.0,
    roll_deg: float = 0.0,
    cx: float | None = None,
    cy: float | None = None,
) -> tuple[PinholeCamera, PinholeCamera]:
    """A rectified stereo pair above the world origin.

    Parameters
    ----------
    f_px : float
        Focal length, pixels.
    baseline_cm : float
        Distance between the optical centres along the camera x axis, cm (> 0).
    width, height : int
        Image size, pixels.
    camera_height_cm : float
        Height of the left optical centre above the floor, cm; the left camera sits at
        ``(0, 0, camera_height_cm)``.
    pitch_deg, yaw_deg, roll_deg : float
        Orientation shared by both cameras, degrees (see `rig_orientation`).
    cx, cy : float, optional
        Principal point, pixels; default ``((width - 1) / 2, (height - 1) / 2)``.

    Returns
    -------
    (left, right) : PinholeCamera
        The right camera is ``baseline_cm`` to the left camera's right along its x axis, so a
        point at depth ``z`` cm has disparity ``f_px * baseline_cm / z`` px on the same row.
    """
    if not (math.isfinite(baseline_cm) and baseline_cm > 0):
        raise ValueError(f"baseline_cm must be positive, got {baseline_cm!r}")
    if not (math.isfinite(camera_height_cm) and camera_height_cm > 0):
        raise ValueError(f"camera_height_cm must be positive, got {camera_height_cm!r}")
    rot = rig_orientation(pitch_deg=pitch_deg, yaw_deg=yaw_deg, roll_deg=roll_deg)
    cx = (width - 1) / 2.0 if cx is None else float(cx)
    cy = (height - 1) / 2.0 if cy is None else float(cy)
    left_pos = np.array([0.0, 0.0, float(camera_height_cm)])
    right_pos = left_pos + baseline_cm * rot[0]  # camera x axis in world = first row of w2c
    left = PinholeCamera(float(f_px), cx, cy, width, height, left_pos, rot)
    right = PinholeCamera(float(f_px), cx, cy, width, height, right_pos, rot.copy())
    return left, right


# --------------------------------------------------------------------------------------------
# textures


@functools.lru_cache(maxsize=32)
def _noise_field(shape: tuple[int, int], seed: int, kind: str) -> np.ndarray:
    """Zero-mean, unit-std periodic noise (float32) shaped by its spectrum (FFT filtering)."""
    rows, cols = shape
    rng = np.random.default_rng([seed, 0x7E47])
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(rows)[:, None]
    fx = np.fft.rfftfreq(cols)[None, :]
    if kind == "pink":  # 1/f amplitude between wavelengths 2 and 80 texels: texture at all scales
        f = np.hypot(fx, fy)
        amp = np.where((f > 1 / 80) & (f < 0.5), 1.0 / np.maximum(f, 1e-6) ** 0.8, 0.0)
    elif kind == "carpet":  # fine pile (2-6 texels) plus a faint mottling (~60 texels)
        f = np.hypot(fx, fy)
        amp = np.exp(-(((f - 0.22) / 0.12) ** 2)) + 1.2 * np.exp(-((f / 0.02) ** 2)) * (f > 0)
    elif kind == "wood":  # grain along the rows: slow along y (rows), fast across (columns)
        f = np.hypot(fx, fy * 12.0)
        amp = np.where(f > 0, 1.0 / np.maximum(f, 1e-3) ** 0.9, 0.0) * (np.abs(fx) < 0.25)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    field_ = np.fft.irfft2(np.fft.rfft2(white) * amp, s=shape)
    field_ -= field_.mean()
    field_ /= field_.std() + 1e-12
    return field_.astype(np.float32)


def procedural_texture(
    shape: tuple[int, int], *, seed: int, kind: str = "pink", colour_bgr=(128, 128, 128), contrast: float = 0.35
) -> np.ndarray:
    """A random periodic texture, ready to tile.

    Parameters
    ----------
    shape : (rows, cols)
        Texture size, texels.
    seed : int
        Random seed (the same seed gives the same texture).
    kind : {"pink", "carpet", "wood"}
        ``pink``: 1/f noise with detail from 2 to 80 texels (boards); ``carpet``: fine pile with
        faint mottling; ``wood``: planks 24 texels wide whose length runs down the texture's
        rows (on the `Floor`: along world Y, away from the camera), grain along them.
    colour_bgr : 3 numbers
        Mean colour, BGR 0-255.
    contrast : float
        Relative standard deviation of the brightness modulation.

    Returns
    -------
    (rows, cols, 3) uint8 BGR texture, read-only (cached and shared: copy it to edit it).
    """
    rows, cols = (int(shape[0]), int(shape[1]))
    if rows < 4 or cols < 4:
        raise ValueError(f"texture shape must be at least 4x4, got {shape!r}")
    return _procedural_texture((rows, cols), int(seed), kind, tuple(float(c) for c in colour_bgr), float(contrast))


@functools.lru_cache(maxsize=16)
def _procedural_texture(shape, seed, kind, colour_bgr, contrast) -> np.ndarray:
    """Cached body of `procedural_texture` (read-only result: textures are shared)."""
    rows, cols = shape
    g = _noise_field((rows, cols), int(seed), kind).astype(np.float64)
    if kind == "wood":  # planks 24 columns wide, each a brightness offset, dark joints between
        plank = np.arange(cols) // 24
        offsets = np.random.default_rng([seed, 1]).normal(0.0, 0.6, plank.max() + 1)
        g = 0.7 * g + offsets[plank][None, :]
        g[:, (np.arange(cols) % 24) == 0] -= 2.5
    mod = 1.0 + contrast * np.clip(g, -2.8, 2.8)
    tex = np.asarray(colour_bgr, dtype=np.float64)[None, None, :] * mod[:, :, None]
    tex = np.clip(np.rint(tex), 0, 255).astype(np.uint8)
    tex.setflags(write=False)
    return tex


def _bilinear(texture: np.ndarray, rows: np.ndarray, cols: np.ndarray, *, wrap: bool) -> np.ndarray:
    """Sample ``texture`` (R×C×3) at fractional texel coordinates (texel centres at integers).

    Bilinear (OpenCV's remap, 1/32-texel weights); ``wrap`` tiles the texture, otherwise the
    border texels extend. Returns (N, 3) float32.
    """
    n = rows.size
    if n == 0:
        return np.zeros((0, texture.shape[2]), np.float32)
    tr, tc = texture.shape[:2]
    if wrap:  # reduce in float64 first so that float32 keeps 1e-4 texel precision
        rows = np.mod(rows, tr)
        cols = np.mod(cols, tc)
    chunk = 1024  # remap maps must stay below SHRT_MAX per side: lay the points out in rows
    pad = (-n) % chunk
    map_x = np.pad(cols.astype(np.float32), (0, pad)).reshape(-1, chunk)
    map_y = np.pad(rows.astype(np.float32), (0, pad)).reshape(-1, chunk)
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    out = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(-1, texture.shape[2])[:n].astype(np.float32)


def _as_bgr_texture(image) -> np.ndarray:
    tex = np.asarray(image)
    if tex.dtype != np.uint8:
        raise ValueError(f"texture image must be uint8, got {tex.dtype}")
    if tex.ndim == 2:
        tex = np.repeat(tex[:, :, None], 3, axis=2)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.shape[0] < 2 or tex.shape[1] < 2:
        raise ValueError(f"texture image must be HxW or HxWx3 (at least 2x2), got {tex.shape}")
    return tex


# --------------------------------------------------------------------------------------------
# primitives


class Primitive(Protocol):
    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameters ``t`` (N,) of the nearest hit along unit ``dirs`` (N, 3); inf = miss."""

    def shade(self, points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Colours (N, 3) float BGR 0-255 of hit ``points`` (N, 3) seen along ``dirs``."""


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A flat textured rectangle (a board) or, with ``size_cm=None``, an infinite tiled plane.

    Parameters
    ----------
    centre_cm : (3,) array
        Centre of the rectangle, world cm.
    normal : (3,) array
        Plane normal (normalised here); the board is visible from both sides.
    axis_u : (3,) array
        In-plane direction of the texture columns (projected onto the plane and normalised).
        Texture rows run along ``-(normal × axis_u)``, so a board with ``normal`` towards the
        camera and ``axis_u`` to the camera's right shows its texture upright.
    size_cm : (width, height) or None
        Extent along ``axis_u`` and ``normal × axis_u``, cm. None: infinite (the texture tiles).
    texture : array or None
        An image (H×W or H×W×3 uint8) stretched over the rectangle (or tiled at ``texel_cm``
        per texel when infinite); None: a procedural 1/f random texture from ``seed``.
    seed : int
        Seed of the procedural texture.
    texel_cm : float
        Texel size of procedural (and tiled) textures, cm.
    colour_bgr : 3 numbers
        Mean colour of the procedural texture.
    contrast : float
        Relative brightness modulation of the procedural texture.
    """

    centre_cm: np.ndarray
    normal: np.ndarray
    axis_u: np.ndarray
    size_cm: tuple[float, float] | None
    texture: np.ndarray | None = None
    seed: int = 0
    texel_cm: float = 0.25
    colour_bgr: tuple[float, float, float] = (128.0, 128.0, 128.0)
    contrast: float = 0.45
    _tex: np.ndarray = field(init=False, repr=False)
    _axis_v: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        centre = _as_vec3(self.centre_cm, "centre_cm")
        normal = _as_vec3(self.normal, "normal")
        if np.linalg.norm(normal) < 1e-9:
            raise ValueError("normal must be non-zero")
        normal = normal / np.linalg.norm(normal)
        axis_u = _as_vec3(self.axis_u, "axis_u")
        axis_u = axis_u - normal * (axis_u @ normal)
        if np.linalg.norm(axis_u) < 1e-9:
            raise ValueError("axis_u must not be parallel to the normal")
        axis_u = axis_u / np.linalg.norm(axis_u)
        if not (math.isfinite(self.texel_cm) and self.texel_cm > 0):
            raise ValueError(f"texel_cm must be positive, got {self.texel_cm!r}")
        size = None
        if self.size_cm is not None:
            size = (float(self.size_cm[0]), float(self.size_cm[1]))
            if not all(math.isfinite(s) and s > 0 for s in size):
                raise ValueError(f"size_cm must be two positive numbers or None, got {self.size_cm!r}")
        if self.texture is not None:
            tex = _as_bgr_texture(self.texture)
        elif size is None:
            tex = procedural_texture((1024, 1024), seed=self.seed, colour_bgr=self.colour_bgr, contrast=self.contrast)
        else:
            shape = (max(4, math.ceil(size[1] / self.texel_cm)), max(4, math.ceil(size[0] / self.texel_cm)))
            tex = procedural_texture(shape, seed=self.seed, colour_bgr=self.colour_bgr, contrast=self.contrast)
        object.__setattr__(self, "centre_cm", centre)
        object.__setattr__(self, "normal", normal)
        object.__setattr__(self, "axis_u", axis_u)
        object.__setattr__(self, "size_cm", size)
        object.__setattr__(self, "_axis_v", np.cross(normal, axis_u))
        object.__setattr__(self, "_tex", tex)

    def corners_cm(self) -> np.ndarray:
        """(4, 3) world corners (top-left, top-right, bottom-right, bottom-left), cm."""
        if self.size_cm is None:
            raise ValueError("an infinite plane has no corners")
        hw, hh = self.size_cm[0] / 2, self.size_cm[1] / 2
        u, v, c = self.axis_u, self._axis_v, self.centre_cm
        return np.array([c - hw * u + hh * v, c + hw * u + hh * v, c + hw * u - hh * v, c - hw * u - hh * v])

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        denom = dirs @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.centre_cm - origin) @ self.normal) / denom
        t = np.where((np.abs(denom) > 1e-12) & (t > 0), t, _INF)
        if self.size_cm is not None:
            rel = origin[None, :] + np.where(np.isfinite(t), t, 0.0)[:, None] * dirs - self.centre_cm
            a = rel @ self.axis_u
            b = rel @ self._axis_v
            inside = (np.abs(a) <= self.size_cm[0] / 2) & (np.abs(b) <= self.size_cm[1] / 2)
            t = np.where(inside, t, _INF)
        return t

    def shade(self, points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        rel = points - self.centre_cm
        a = rel @ self.axis_u
        b = rel @ self._axis_v
        tr, tc = self._tex.shape[:2]
        if self.size_cm is None:
            cols = a / self.texel_cm
            rows = -b / self.texel_cm
            return _bilinear(self._tex, rows, cols, wrap=True)
        cols = (a / self.size_cm[0] + 0.5) * tc - 0.5
        rows = (0.5 - b / self.size_cm[1]) * tr - 0.5
        return _bilinear(self._tex, rows, cols, wrap=False)


def board_facing(
    camera: PinholeCamera,
    depth_cm: float,
    size_cm: tuple[float, float],
    *,
    offset_cm: tuple[float, float] = (0.0, 0.0),
    seed: int = 0,
    texture: np.ndarray | None = None,
    texel_cm: float = 0.25,
) -> TexturedPlane:
    """A fronto-parallel board at ``depth_cm`` along ``camera``'s optical axis.

    Parameters
    ----------
    camera : PinholeCamera
        The camera the board faces (for a rectified rig its disparity is ``f·B / depth_cm``).
    depth_cm : float
        Depth of the board plane in the camera frame, cm.
    size_cm : (width, height)
        Board size, cm; width along the camera x axis.
    offset_cm : (x, y)
        Shift of the board centre along the camera x (right) and y (down) axes, cm.
    seed, texture, texel_cm
        Passed to `TexturedPlane`.
    """
    if not (math.isfinite(depth_cm) and depth_cm > 0):
        raise ValueError(f"depth_cm must be positive, got {depth_cm!r}")
    c2w = camera.camera_to_world
    centre = camera.position_cm + depth_cm * c2w[:, 2] + offset_cm[0] * c2w[:, 0] + offset_cm[1] * c2w[:, 1]
    return TexturedPlane(
        centre_cm=centre,
        normal=-c2w[:, 2],
        axis_u=c2w[:, 0],
        size_cm=tuple(size_cm),
        texture=texture,
        seed=seed,
        texel_cm=texel_cm,
    )


_WHITE_BGR = (222.0, 224.0, 226.0)  # printed paper is not 255 under room light
_BLACK_BGR = (28.0, 28.0, 30.0)


@dataclass(frozen=True)
class Ribbon:
    """A black/white striped ribbon lying on the floor (the adapted-scale ruler).

    Parameters
    ----------
    start_cm : float
        Distance of the near end from the camera foot point, measured along +Y, cm.
    width_cm : float
        Ribbon width, cm.
    first : {"white", "black"}
        Colour of the nearest stripe; colours alternate.
    stripes_cm : sequence of float
        Stripe lengths from the near end outwards, cm.
    offset_cm : float
        Lateral (X) position of the ribbon's centre line at its near end, cm.
    yaw_deg : float
        Rotation of the ribbon about its near end (about +Z, positive to the left), degrees.
    """

    start_cm: float
    width_cm: float
    first: str
    stripes_cm: tuple[float, ...]
    offset_cm: float = 0.0
    yaw_deg: float = 0.0
    white_bgr: tuple[float, float, float] = _WHITE_BGR
    black_bgr: tuple[float, float, float] = _BLACK_BGR

    def __post_init__(self) -> None:
        stripes = tuple(float(s) for s in self.stripes_cm)
        if not stripes or not all(math.isfinite(s) and s > 0 for s in stripes):
            raise ValueError(f"stripes_cm must be a non-empty list of positive lengths, got {self.stripes_cm!r}")
        if self.first not in ("white", "black"):
            raise ValueError(f"first must be 'white' or 'black', got {self.first!r}")
        if not (math.isfinite(self.width_cm) and self.width_cm > 0):
            raise ValueError(f"width_cm must be positive, got {self.width_cm!r}")
        if not (math.isfinite(self.start_cm) and self.start_cm >= 0):
            raise ValueError(f"start_cm must be >= 0, got {self.start_cm!r}")
        object.__setattr__(self, "stripes_cm", stripes)

    @classmethod
    def from_spec(cls, spec: dict, **overrides) -> "Ribbon":
        """Build from a spec dict with ``start_cm, width_cm, first, stripes_cm`` (+ optional keys)."""
        missing = {"start_cm", "width_cm", "first", "stripes_cm"} - set(spec)
        if missing:
            raise ValueError(f"ribbon spec is missing {sorted(missing)}")
        keys = {"start_cm", "width_cm", "first", "stripes_cm", "offset_cm", "yaw_deg"}
        kwargs = {k: v for k, v in spec.items() if k in keys}
        kwargs.update(overrides)
        return cls(**kwargs)

    def spec(self) -> dict:
        """The spec dict (start_cm, width_cm, first, stripes_cm, offset_cm, yaw_deg)."""
        return {
            "start_cm": self.start_cm,
            "width_cm": self.width_cm,
            "first": self.first,
            "stripes_cm": list(self.stripes_cm),
            "offset_cm": self.offset_cm,
            "yaw_deg": self.yaw_deg,
        }

    def edges_along_cm(self) -> np.ndarray:
        """Distances of the stripe boundaries from the near end along the ribbon, cm (n+1 values)."""
        return np.concatenate([[0.0], np.cumsum(self.stripes_cm)])

    def _frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        yaw = math.radians(self.yaw_deg)
        along = np.array([-math.sin(yaw), math.cos(yaw)])
        across = np.array([math.cos(yaw), math.sin(yaw)])
        return np.array([self.offset_cm, self.start_cm]), along, across

    def edge_points_cm(self, *, across_cm: float = 0.0) -> np.ndarray:
        """(n+1, 3) world points of the stripe boundaries, ``across_cm`` right of the centre line."""
        origin, along, across = self._frame()
        e = self.edges_along_cm()
        xy = origin[None, :] + e[:, None] * along[None, :] + across_cm * across[None, :]
        return np.column_stack([xy, np.zeros(len(e))])

    def colour_at(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside mask, (N, 3) colours) of floor points ``x, y`` (cm)."""
        origin, along, across = self._frame()
        rx, ry = x - origin[0], y - origin[1]
        s = rx * along[0] + ry * along[1]
        c = rx * across[0] + ry * across[1]
        edges = self.edges_along_cm()
        inside = (s >= 0) & (s < edges[-1]) & (np.abs(c) <= self.width_cm / 2)
        idx = np.searchsorted(edges, s, side="right") - 1
        first_white = self.first == "white"
        white = ((idx % 2) == 0) == first_white
        colours = np.where(white[:, None], np.asarray(self.white_bgr), np.asarray(self.black_bgr))
        return inside, colours


@dataclass(frozen=True, eq=False)
class Floor:
    """The floor plane Z = 0 with a tiled random texture and an optional `Ribbon`.

    Parameters
    ----------
    style : {"carpet", "wood"}
        Texture kind (both have enough fine detail for stereo matching).
    seed : int
        Texture seed.
    colour_bgr : 3 numbers
        Mean colour (default: a green-grey carpet; wood defaults to a light oak).
    contrast : float
        Relative brightness modulation of the texture.
    texel_cm : float
        Texel size, cm (the texture tile is 1024 texels square).
    ribbon : Ribbon or None
        Stripes drawn over the texture.
    """

    style: str = "carpet"
    seed: int = 0
    colour_bgr: tuple[float, float, float] | None = None
    contrast: float = 0.3
    texel_cm: float = 0.5
    ribbon: Ribbon | None = None
    _tex: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.style not in ("carpet", "wood"):
            raise ValueError(f"floor style must be 'carpet' or 'wood', got {self.style!r}")
        if not (math.isfinite(self.texel_cm) and self.texel_cm > 0):
            raise ValueError(f"texel_cm must be positive, got {self.texel_cm!r}")
        colour = self.colour_bgr
        if colour is None:
            colour = (78.0, 118.0, 88.0) if self.style == "carpet" else (130.0, 158.0, 178.0)  # pale oak, S ~ 0.27
        object.__setattr__(self, "colour_bgr", tuple(float(c) for c in colour))
        tex = procedural_texture(
            (1024, 1024), seed=self.seed, kind=self.style, colour_bgr=self.colour_bgr, contrast=self.contrast
        )
        object.__setattr__(self, "_tex", tex)

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        if origin[2] <= 0:
            return np.full(len(dirs), _INF)
        dz = dirs[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[2] / dz
        return np.where(dz < -1e-12, t, _INF)

    def shade(self, points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        x, y = points[:, 0], points[:, 1]
        colours = _bilinear(self._tex, -y / self.texel_cm, x / self.texel_cm, wrap=True)
        if self.ribbon is not None:
            inside, ribbon_colours = self.ribbon.colour_at(x, y)
            colours = np.where(inside[:, None], ribbon_colours, colours)
        return colours


_LIGHT_WORLD = np.array([-0.35, -0.55, 1.0]) / np.linalg.norm([-0.35, -0.55, 1.0])  # above, behind-left


@dataclass(frozen=True, eq=False)
class Sphere:
    """A uniformly coloured Lambertian sphere (a ball).

    Parameters
    ----------
    centre_cm : (3,) array
        Centre, world cm (a ball resting on the floor has ``z = radius``).
    radius_cm : float
        Radius, cm.
    colour_bgr : 3 numbers
        Albedo colour, BGR 0-255 (default: a RoboCup-style orange).
    ambient : float
        Fraction of the colour seen on the unlit side.
    light : (3,) array
        Direction towards the light, world frame (normalised here).

    Notes
    -----
    Shading = ``colour * (ambient + (1 - ambient) * max(0, n·light))``: it scales all channels
    together, so the hue and saturation stay those of ``colour_bgr`` (an HSV threshold finds it).
    """

    centre_cm: np.ndarray
    radius_cm: float
    colour_bgr: tuple[float, float, float] = (20.0, 105.0, 235.0)
    ambient: float = 0.5
    light: np.ndarray = field(default_factory=lambda: _LIGHT_WORLD.copy())

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_cm", _as_vec3(self.centre_cm, "centre_cm"))
        if not (math.isfinite(self.radius_cm) and self.radius_cm > 0):
            raise ValueError(f"radius_cm must be positive, got {self.radius_cm!r}")
        if not 0 <= self.ambient <= 1:
            raise ValueError(f"ambient must be in [0, 1], got {self.ambient!r}")
        light = _as_vec3(self.light, "light")
        object.__setattr__(self, "light", light / np.linalg.norm(light))

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        oc = origin - self.centre_cm
        b = dirs @ oc
        c = oc @ oc - self.radius_cm**2
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        t = -b - root
        t = np.where(t > 0, t, -b + root)
        return np.where((disc >= 0) & (t > 0), t, _INF)

    def _lambert(self, normals: np.ndarray) -> np.ndarray:
        return self.ambient + (1.0 - self.ambient) * np.maximum(normals @ self.light, 0.0)

    def shade(self, points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        normals = (points - self.centre_cm) / self.radius_cm
        return self._lambert(normals)[:, None] * np.asarray(self.colour_bgr)[None, :]


def _sky(dirs: np.ndarray) -> np.ndarray:
    """Rays that hit nothing: a pale, slightly graded far background (zero disparity)."""
    elevation = np.clip(dirs[:, 2], -1.0, 1.0)
    base = np.array([200.0, 196.0, 190.0])
    return base[None, :] * (0.92 + 0.08 * elevation[:, None])


# --------------------------------------------------------------------------------------------
# rendering


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def contact_shadow(points_cm: np.ndarray, spheres: Sequence["Sphere"], *, strength: float) -> np.ndarray:
    """Brightness factor of floor points darkened by nearby spheres (ambient occlusion).

    Parameters
    ----------
    points_cm : (N, 3) array
        Points on the floor (Z = 0), world cm.
    spheres : sequence of Sphere
        Occluders above the floor.
    strength : float
        Fraction of the ambient light the floor gets from the sky (0: no shadows, 1: all of it).

    Returns
    -------
    (N,) float32 factors in (0, 1].

    Notes
    -----
    A sphere of radius ``r`` whose centre is ``D`` away from a floor point, at height ``h``,
    hides the fraction ``h r² / D³`` of that point's cosine-weighted sky (exact for a sphere
    wholly above the plane); the darkening is ``strength`` times that, less 0.03 (so it ends
    smoothly a few radii out); the factors of several spheres multiply.
    """
    factor = np.ones(len(points_cm), dtype=np.float32)
    for sphere in spheres:
        d = points_cm - sphere.centre_cm
        dist2 = np.einsum("ij,ij->i", d, d)
        h = max(float(sphere.centre_cm[2]), 0.0)
        occlusion = h * sphere.radius_cm**2 / np.maximum(dist2, sphere.radius_cm**2) ** 1.5
        factor *= (1.0 - _shadow_term(strength * np.clip(occlusion, 0.0, 1.0))).astype(np.float32)
    return factor


_SHADOW_FLOOR = 0.03  # shadow terms below this are dropped (smoothly): keeps the fast path's region small


def _shadow_term(darkening):
    """Darkening minus a small floor, clipped at 0 (continuous, so no visible rim)."""
    return np.maximum(darkening - _SHADOW_FLOOR, 0.0) / (1.0 - _SHADOW_FLOOR)


def render_float(
    camera: PinholeCamera, primitives: Sequence[Primitive], *, supersample: int = 2, contact_shadows: float = 0.0
) -> np.ndarray:
    """Like `render` but returns the H×W×3 float32 BGR image before quantisation."""
    s = _check_supersample(supersample)
    if not 0.0 <= contact_shadows <= 1.0:
        raise ValueError(f"contact_shadows must be in [0, 1], got {contact_shadows!r}")
    spheres = [p for p in primitives if isinstance(p, Sphere)]
    dirs = camera.rays(supersample=s).reshape(-1, 3)
    origin = camera.position_cm
    nearest = np.full(len(dirs), _INF)
    owner = np.full(len(dirs), -1, dtype=np.int64)
    for k, prim in enumerate(primitives):
        t = prim.intersect(origin, dirs)
        closer = t < nearest
        nearest = np.where(closer, t, nearest)
        owner = np.where(closer, k, owner)
    colours = np.empty((len(dirs), 3), dtype=np.float64)
    miss = owner < 0
    colours[miss] = _sky(dirs[miss])
    for k, prim in enumerate(primitives):
        sel = np.flatnonzero(owner == k)
        if sel.size:
            pts = origin[None, :] + nearest[sel, None] * dirs[sel]
            colours[sel] = prim.shade(pts, dirs[sel])
            if contact_shadows > 0 and spheres and isinstance(prim, Floor):
                colours[sel] *= contact_shadow(pts, spheres, strength=contact_shadows)[:, None]
    img = colours.reshape(camera.height, s, camera.width, s, 3).mean(axis=(1, 3))
    return img.astype(np.float32)


def render(
    camera: PinholeCamera, primitives: Sequence[Primitive], *, supersample: int = 2, contact_shadows: float = 0.0
) -> np.ndarray:
    """Ray-cast a scene.

    Parameters
    ----------
    camera : PinholeCamera
        The viewpoint.
    primitives : sequence
        `TexturedPlane`, `Floor`, `Sphere` (anything with ``intersect`` and ``shade``); the
        nearest hit along each ray wins; rays that hit nothing see a pale far background.
    supersample : int
        Rays per pixel along each axis (``s × s`` rays averaged: area anti-aliasing).
    contact_shadows : float
        Strength (0-1) of the soft shadow spheres cast on the `Floor` (see `contact_shadow`);
        0: none.

    Returns
    -------
    (H, W, 3) uint8 BGR image.
    """
    return _to_uint8(render_float(camera, primitives, supersample=supersample, contact_shadows=contact_shadows))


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


# --------------------------------------------------------------------------------------------
# webcam degradation


def _check_image(image, name: str = "image") -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {img.dtype}")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)) or img.shape[0] < 2 or img.shape[1] < 2:
        raise ValueError(f"{name} must be HxW or HxWx3, got shape {img.shape}")
    return img


def _degrade_params(noise_sigma, blur_sigma, jpeg_quality, row_shift_px) -> None:
    if not (math.isfinite(noise_sigma) and noise_sigma >= 0):
        raise ValueError(f"noise_sigma must be >= 0, got {noise_sigma!r}")
    if not (math.isfinite(blur_sigma) and blur_sigma >= 0):
        raise ValueError(f"blur_sigma must be >= 0, got {blur_sigma!r}")
    if jpeg_quality is not None and (int(jpeg_quality) != jpeg_quality or not 1 <= jpeg_quality <= 100):
        raise ValueError(f"jpeg_quality must be an integer in 1..100 or None, got {jpeg_quality!r}")
    if not math.isfinite(row_shift_px):
        raise ValueError(f"row_shift_px must be finite, got {row_shift_px!r}")


def _blur_shift(img: np.ndarray, blur_sigma: float, row_shift_px: float) -> np.ndarray:
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=blur_sigma, sigmaY=blur_sigma, borderType=cv2.BORDER_REFLECT)
    if row_shift_px != 0.0:
        warp = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, float(row_shift_px)]])
        # float32: OpenCV 5.1's uint8 warpAffine rounds a pure translation to whole pixels
        img = _to_uint8(
            cv2.warpAffine(
                img.astype(np.float32),
                warp,
                (img.shape[1], img.shape[0]),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
        )
    return img


def _jpeg(img: np.ndarray, jpeg_quality: int | None) -> np.ndarray:
    if jpeg_quality is None:
        return img
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise ValueError("JPEG encoding failed")
    flag = cv2.IMREAD_COLOR if img.ndim == 3 else cv2.IMREAD_GRAYSCALE
    return cv2.imdecode(buf, flag)


@dataclass(frozen=True)
class Exposure:
    """How a second camera sees the same light differently (applied to a view in [0, 255]).

    out = gain · white_balance[c] · vignette(r) · 255·(in/255)^gamma + offset, with
    vignette(r) = 1 - vignetting·r², r the distance from the image centre over the half-diagonal.
    ``white_balance``: per-channel gains (B, G, R); a grey view takes their mean.
    """

    gain: float = 1.0
    gamma: float = 1.0
    offset: float = 0.0  # grey levels
    vignetting: float = 0.0  # fall-off at the corners, fraction
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


def random_exposure(rng: np.random.Generator) -> Exposure:
    """A plausible second webcam: gain 0.7–1.4, gamma 0.8–1.25, offset ±20, vignetting 0–0.35,
    white balance 0.85–1.15 per channel (the ranges of the real-webcam issue)."""
    return Exposure(
        gain=float(rng.uniform(0.7, 1.4)),
        gamma=float(np.exp(rng.uniform(np.log(0.8), np.log(1.25)))),
        offset=float(rng.uniform(-20.0, 20.0)),
        vignetting=float(rng.uniform(0.0, 0.35)),
        white_balance=tuple(float(g) for g in rng.uniform(0.85, 1.15, 3)),
    )


def apply_exposure(image: np.ndarray, exposure: Exposure) -> np.ndarray:
    """``image`` (H×W grey or H×W×3 BGR uint8) as seen with ``exposure``; uint8, same shape."""
    img = _check_image(image)
    height, width = img.shape[:2]
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - (width - 1) / 2.0) ** 2 + (yy - (height - 1) / 2.0) ** 2) / (
        ((width - 1) / 2.0) ** 2 + ((height - 1) / 2.0) ** 2
    )
    scale = exposure.gain * (1.0 - exposure.vignetting * r2)
    linear = 255.0 * np.power(img.astype(np.float32) / 255.0, exposure.gamma)
    if img.ndim == 3:
        out = linear * scale[:, :, None] * np.asarray(exposure.white_balance, np.float32)[None, None, :]
    else:
        out = linear * scale * float(np.mean(exposure.white_balance))
    return _to_uint8(out + exposure.offset)


def degrade_webcam(
    image,
    *,
    rng: np.random.Generator,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.7,
    jpeg_quality: int | None = 75,
    row_shift_px: float = 0.0,
) -> np.ndarray:
    """Make a clean rendering look like a cheap USB webcam's MJPEG frame.

    Applied in the order light meets them: Gaussian blur (soft optics), a sub-pixel vertical
    shift (residual rectification error), additive Gaussian sensor noise, JPEG compression.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8
        Clean image.
    rng : numpy.random.Generator
        Source of the sensor noise (pass a seeded generator for reproducible frames).
    noise_sigma : float
        Standard deviation of the sensor noise, grey levels (0-255 scale).
    blur_sigma : float
        Standard deviation of the optical blur, pixels (0: none).
    jpeg_quality : int or None
        JPEG quality 1-100 of the MJPEG stream; None: no compression.
    row_shift_px : float
        Content moves down by this many rows (bilinear; negative moves up), pixels.

    Returns
    -------
    uint8 array of the input's shape.
    """
    img = _check_image(image)
    _degrade_params(noise_sigma, blur_sigma, jpeg_quality, row_shift_px)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    out = _blur_shift(np.ascontiguousarray(img), blur_sigma, row_shift_px)
    if noise_sigma > 0:
        noisy = out.astype(np.float32) + rng.normal(0.0, noise_sigma, out.shape).astype(np.float32)
        out = _to_uint8(noisy)
    return _jpeg(out, jpeg_quality)


class FastDegrader:
    """`degrade_webcam` for a frame stream: the sensor noise comes from a precomputed bank.

    Parameters
    ----------
    shape : tuple
        Image shape (H, W, 3) or (H, W).
    seed : int
        Seed of the noise bank.
    noise_sigma, blur_sigma, jpeg_quality
        As in `degrade_webcam`.
    bank : int
        Number of noise images in the bank; a frame takes a random bank image at a random
        offset, so consecutive frames do not repeat a pattern.

    Notes
    -----
    Noise is rounded to integer grey levels (a real sensor's noise after its ADC); sigma is
    matched within a few percent for sigma >= 1.
    """

    def __init__(
        self,
        shape,
        *,
        seed: int = 0,
        noise_sigma: float = 2.0,
        blur_sigma: float = 0.7,
        jpeg_quality: int | None = 75,
        bank: int = 4,
    ):
        _degrade_params(noise_sigma, blur_sigma, jpeg_quality, 0.0)
        self.shape = tuple(int(s) for s in shape)
        self.noise_sigma = float(noise_sigma)
        self.blur_sigma = float(blur_sigma)
        self.jpeg_quality = jpeg_quality
        self._pad = 64  # row offsets only: a block of whole rows is contiguous (no copy)
        rng = np.random.default_rng([seed, 0xD3])
        big = (bank, self.shape[0] + self._pad) + self.shape[1:]
        noise = np.rint(rng.normal(0.0, self.noise_sigma, big)) if noise_sigma > 0 else np.zeros(big)
        noise = np.clip(noise, -127, 127)
        self._pos = np.maximum(noise, 0).astype(np.uint8)
        self._neg = np.maximum(-noise, 0).astype(np.uint8)

    def __call__(self, image: np.ndarray, rng: np.random.Generator, *, row_shift_px: float = 0.0) -> np.ndarray:
        """Degrade one frame; ``rng`` picks the noise (bank image, offset)."""
        img = _check_image(image)
        if img.shape != self.shape:
            raise ValueError(f"image shape {img.shape} does not match the degrader's {self.shape}")
        out = _blur_shift(img, self.blur_sigma, row_shift_px)
        if self.noise_sigma > 0:
            k = int(rng.integers(len(self._pos)))
            dy = int(rng.integers(self._pad))
            h = self.shape[0]
            out = cv2.add(out, self._pos[k, dy : dy + h])
            out = cv2.subtract(out, self._neg[k, dy : dy + h])
        return _jpeg(out, self.jpeg_quality)


class StreamDegrader:
    """`degrade_webcam` for a stream over a static background: only what changed is re-encoded.

    A frame of a fixed camera is the static background except in a few blocks (the moving balls
    and their shadows, `SceneRenderer.render_regions`). This degrader holds a bank
    of fully degraded backgrounds (sensor noise + JPEG, each its own noise draw); a frame takes
    one of them and, in the changed blocks of JPEG's 16×16 macroblock grid (they coincide with
    those of a whole-frame encoding; blocks are quantised independently), the freshly rendered
    pixels with fresh noise, JPEG-encoded and decoded as patches.

    Parameters
    ----------
    background : (H, W, 3) uint8
        The clean static image (blur already applied, as `SceneRenderer.background`).
    seed : int
        Seed of the noise bank and of the degraded backgrounds.
    noise_sigma : float
        Sensor noise, grey levels.
    jpeg_quality : int or None
        JPEG quality 1-100; None: no compression.
    bank : int
        Number of degraded backgrounds (and noise images).

    Notes
    -----
    Against `degrade_webcam` on every whole frame: identical inside the changed blocks up to
    JPEG's chroma upsampling at a patch's border; the background's noise repeats among ``bank``
    draws instead of being new every frame (left and right views take independent draws).
    """

    _BLOCK = 16  # JPEG macroblock with 4:2:0 chroma subsampling, px

    def __init__(
        self,
        background: np.ndarray,
        *,
        seed: int = 0,
        noise_sigma: float = 2.0,
        jpeg_quality: int | None = 75,
        bank: int = 4,
        noise: "FastDegrader | None" = None,
    ):
        img = _check_image(background)
        _degrade_params(noise_sigma, 0.0, jpeg_quality, 0.0)
        if int(bank) != bank or bank < 1:
            raise ValueError(f"bank must be a positive integer, got {bank!r}")
        if noise is None:
            noise = FastDegrader(
                img.shape, seed=seed, noise_sigma=noise_sigma, blur_sigma=0.0, jpeg_quality=None, bank=int(bank)
            )
        elif noise.shape != img.shape or noise.noise_sigma != noise_sigma:
            raise ValueError(
                f"noise bank is for {noise.shape} at sigma {noise.noise_sigma}, "
                f"the background is {img.shape} at sigma {noise_sigma}"
            )
        self.shape = img.shape
        self.background = img
        self.jpeg_quality = jpeg_quality
        self._noise = noise  # its noise images only (shared, e.g. by both views of a rig)
        rng = np.random.default_rng([seed, 0x5D])
        self._bank = np.stack(
            [_jpeg(self._noisy(img, rng, 0, 0, img.shape[1], img.shape[0]), jpeg_quality) for _ in range(int(bank))]
        )
        self._bank.setflags(write=False)

    def _noisy(
        self,
        img: np.ndarray,
        rng: np.random.Generator,
        u0: int,
        v0: int,
        u1: int,
        v1: int,
        pick: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """``img`` (the rectangle u0..u1 × v0..v1 of a frame) plus sensor noise from the bank."""
        noise = self._noise
        if noise.noise_sigma <= 0:
            return img
        k, dy = pick if pick is not None else (int(rng.integers(len(noise._pos))), int(rng.integers(noise._pad)))
        img = cv2.add(img, noise._pos[k, dy + v0 : dy + v1, u0:u1])
        return cv2.subtract(img, noise._neg[k, dy + v0 : dy + v1, u0:u1])

    def _blocks(self, changed: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Rectangles ``(u0, v0, u1, v1)`` (px, end exclusive) covering the changed macroblocks:
        one per band of consecutive block rows with changes, over the columns changed in it.
        Fewer, larger patches: a JPEG call costs as much as ~6 blocks, the Python around it more."""
        b = self._BLOCK
        h, w = self.shape[:2]
        rows, cols = -(-h // b), -(-w // b)
        mask = np.asarray(changed, bool)
        if mask.shape != (rows, cols):
            raise ValueError(f"changed must be the {rows}x{cols} block mask of a {w}x{h} image, got {mask.shape}")
        marked = np.zeros(rows + 2, np.int8)
        marked[1:-1] = mask.any(axis=1)
        edges = np.flatnonzero(np.diff(marked))
        rects = []
        for r0, r1 in zip(edges[::2].tolist(), edges[1::2].tolist()):
            used = np.flatnonzero(mask[r0:r1].any(axis=0))
            rects.append((int(used[0]) * b, r0 * b, min(w, (int(used[-1]) + 1) * b), min(h, r1 * b)))
        return rects

    def __call__(self, image: np.ndarray, changed: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Degrade ``image``, which differs from the background only in the 16×16 blocks marked in
        ``changed`` (bool, ceil(H/16) × ceil(W/16), `SceneRenderer.render_regions`); ``rng``
        picks the background draw and the blocks' noise."""
        img = _check_image(image)
        if img.shape != self.shape:
            raise ValueError(f"image shape {img.shape} does not match the degrader's {self.shape}")
        out = self._bank[int(rng.integers(len(self._bank)))].copy()
        pick = (int(rng.integers(len(self._noise._pos))), int(rng.integers(self._noise._pad)))  # one draw per frame
        for u0, v0, u1, v1 in self._blocks(changed):
            patch = self._noisy(np.ascontiguousarray(img[v0:v1, u0:u1]), rng, u0, v0, u1, v1, pick)
            out[v0:v1, u0:u1] = _jpeg(patch, self.jpeg_quality)
        return out
