"""A small pinhole ray-caster for synthetic stereo scenes with exact geometry.

World frame: X right, Y forward, Z up, cm; the floor is Z = 0. Camera frame: OpenCV's
(x right, y down, z forward); the camera is `service.core.geometry.PinholeCamera`. Pixel centres
sit at integer ``(u, v)``; a supersampled pixel averages ``s × s`` rays at offsets
``(i + 0.5) / s - 0.5`` (a box filter over the pixel area).

`render` casts one ray per sub-sample against every primitive (`TexturedPlane`, `Floor` with its
`Ribbon`, `Sphere`; nearest hit wins): exact but slow. The fast path for streams is
`service.sim.scene_renderer.SceneRenderer`; webcam degradation is `service.sim.degrade`;
textures are `service.sim.textures`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from service.core.geometry import PinholeCamera, _as_vec3, _check_supersample, rig_orientation
from service.sim.textures import _as_bgr_texture, _bilinear, procedural_texture

__all__ = [
    "stereo_rig",
    "Primitive",
    "TexturedPlane",
    "Ribbon",
    "Floor",
    "Sphere",
    "board_facing",
    "render",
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
        if self.texture is not None:  # checked now; a procedural texture is made when first shaded
            object.__setattr__(self, "_tex", _as_bgr_texture(self.texture))
        object.__setattr__(self, "centre_cm", centre)
        object.__setattr__(self, "normal", normal)
        object.__setattr__(self, "axis_u", axis_u)
        object.__setattr__(self, "size_cm", size)
        object.__setattr__(self, "_axis_v", np.cross(normal, axis_u))

    @functools.cached_property
    def _tex(self) -> np.ndarray:
        """The procedural texture (cached and shared: read-only), made at the first use."""
        size = self.size_cm
        shape = (1024, 1024)
        if size is not None:
            shape = (max(4, math.ceil(size[1] / self.texel_cm)), max(4, math.ceil(size[0] / self.texel_cm)))
        return procedural_texture(shape, seed=self.seed, colour_bgr=self.colour_bgr, contrast=self.contrast)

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

    def __post_init__(self) -> None:
        if self.style not in ("carpet", "wood"):
            raise ValueError(f"floor style must be 'carpet' or 'wood', got {self.style!r}")
        if not (math.isfinite(self.texel_cm) and self.texel_cm > 0):
            raise ValueError(f"texel_cm must be positive, got {self.texel_cm!r}")
        colour = self.colour_bgr
        if colour is None:
            colour = (78.0, 118.0, 88.0) if self.style == "carpet" else (130.0, 158.0, 178.0)  # pale oak, S ~ 0.27
        object.__setattr__(self, "colour_bgr", tuple(float(c) for c in colour))

    @functools.cached_property
    def _tex(self) -> np.ndarray:
        """The tiled texture (cached and shared: read-only), made when the floor is first shaded."""
        return procedural_texture(
            (1024, 1024), seed=self.seed, kind=self.style, colour_bgr=self.colour_bgr, contrast=self.contrast
        )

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
