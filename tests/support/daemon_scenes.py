"""Rendered rigs and ball scenes for the daemon's tests (service/sim/render.py; no recorded data needed).

Each rig gets what a real one has after set-up: its calibration (ideal, as `ranging calibrate`
would give for a distortion-free pair), a floor table built with the table builder from a
rendered view of the ribbon, and the floor geometry fitted to that table.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from calibration_tables.table import build_table
from service.calib.calibration import ideal_calibration
from service.detect.classes import ColourClass
from service.fusion import estimate as fusion
from service.sim import render
from service.sim.degrade import degrade_webcam
from service.sim.scene_renderer import sphere_bbox
from tests.support import scene_cache

# Several heights, pitches, baselines and focal lengths (the paper's 586 px / 16 cm among them).
RIGS = (
    dict(f_px=300.0, baseline_cm=6.0, camera_height_cm=30.0, pitch_deg=10.0),
    dict(f_px=420.0, baseline_cm=10.0, camera_height_cm=50.0, pitch_deg=18.0),
    dict(f_px=586.491, baseline_cm=16.0, camera_height_cm=75.0, pitch_deg=24.0),
)
RADIUS_CM = 8.0
BALL_BGR = (20.0, 105.0, 235.0)
WIDTH, HEIGHT = 320, 240
# An orange ball class with the detector's default colour ranges and the test balls' radius.
BALL_CLASS = ColourClass(label="ball", hsv_ranges=(((4, 140, 50), (24, 255, 255)),), radius_cm=RADIUS_CM)


class _Rig(dict):
    """A rig's parts; the table and the geometry fitted to it are built on first use."""

    def __missing__(self, key):
        if key in ("table", "geometry", "fit_rms", "ribbon_view"):  # built once, kept between runs
            ribbon = (PACKAGE_DIR / "scale2.toml").read_bytes()
            code = ("calibration_tables.table", "service.fusion.estimate", "service.calib.calibration")
            code += ("service.sim.render",)
            params = (self["index"], self["params"], WIDTH, HEIGHT, ribbon)
            self.update(scene_cache.cached("rig table", params, lambda: _table_parts(self), code=code))
            return self[key]
        raise KeyError(key)


def _table_parts(setup: dict) -> dict:
    left = setup["left"]
    spec = load_ribbon(PACKAGE_DIR / "scale2.toml")
    start = max(spec.start_cm, nearest_floor_cm(left) + 5.0)  # the near end must be in view
    ribbon = render.Ribbon.from_spec(spec.to_dict(), start_cm=start)
    # The table belongs to the camera's pose, not to the floor it later sees: it is built from the
    # ribbon on a carpet (the builder refuses a ribbon on high-contrast wood planks).
    ribbon_view = scene_cache.render(left, [render.Floor(style="carpet", seed=11, ribbon=ribbon)], supersample=3)
    table = build_table([ribbon_view], spec, starts_cm=[start], camera_id=f"rig{setup['index']}")
    rect = setup["calibration"].rectification()
    geometry, rms = fusion.geometry_from_table(
        table, focal_px=rect.focal_px, cx=rect.cx, cy=rect.cy, baseline_cm=rect.baseline_cm
    )
    return dict(table=table, geometry=geometry, fit_rms=rms, ribbon_view=ribbon_view)


@functools.lru_cache(maxsize=None)
def rig(index: int, floor_style: str = "carpet") -> dict:
    """Cameras, calibration, fast renderers of rig ``index``; ``table``, ``geometry`` (fitted to the
    table) and ``fit_rms`` on first use."""
    params = RIGS[index]
    left, right = render.stereo_rig(width=WIDTH, height=HEIGHT, **params)
    calibration = ideal_calibration(f_px=params["f_px"], baseline_cm=params["baseline_cm"], width=WIDTH, height=HEIGHT)
    floor = render.Floor(style=floor_style, seed=5 + index)
    renderers = tuple(scene_cache.scene_renderer(cam, [floor], supersample=2, blur_sigma=0.7) for cam in (left, right))
    return _Rig(
        index=index,
        floor_style=floor_style,
        params=params,
        left=left,
        right=right,
        calibration=calibration,
        renderers=renderers,
    )


def processor(setup: dict, **options):
    """A `FrameProcessor` for a `rig` setup: its calibration, floor and table, the ball class, a search
    reaching 60 cm (at most 160 disparities); ``options``: more of its keyword arguments."""
    from service.daemon.processor import FrameProcessor

    p = setup["params"]
    return FrameProcessor(
        setup["calibration"],
        classes=(BALL_CLASS,),
        geometry=setup["geometry"],
        table=setup["table"],
        max_disparity=min(160, int(p["f_px"] * p["baseline_cm"] / 60.0) + 2),
        **options,
    )


def nearest_floor_cm(camera) -> float:
    """Ground distance of the floor seen at the bottom row's centre."""
    ray = camera.pixel_rays(np.array([camera.cx]), np.array([camera.height - 1.0]))[0]
    return camera.position_cm[2] / -ray[2] * math.hypot(ray[0], ray[1])


def _inside(camera, centre, radius_cm, margin_px) -> bool:
    box = sphere_bbox(camera, centre, radius_cm)
    return (
        bool(box)
        and box[0] > margin_px
        and box[1] < camera.width - 1 - margin_px
        and box[2] > margin_px
        and box[3] < camera.height - 1 - margin_px
    )


def ball_positions(
    camera,
    rng: np.random.Generator,
    n: int,
    *,
    d_range_cm=(60.0, 400.0),
    radius_cm=RADIUS_CM,
    margin_px: float = 3.0,
    right=None,
) -> list[np.ndarray]:
    """``n`` ball centres (world cm, on the floor) entirely inside the view (and ``right``'s, when
    given: a stereo pair sees the ball in both), ground distance in range."""
    cameras = [camera] if right is None else [camera, right]
    out = []
    lo, hi = d_range_cm
    for _ in range(20000):
        if len(out) == n:
            break
        d = rng.uniform(lo, hi)
        bearing = rng.uniform(-0.45, 0.45)
        centre = np.array([d * math.sin(bearing), d * math.cos(bearing), radius_cm])
        if all(_inside(cam, centre, radius_cm, margin_px) for cam in cameras):
            out.append(centre)
    if len(out) < n:
        raise RuntimeError("could not place the balls in view")
    return out


def render_pair(
    setup: dict, centres, rng: np.random.Generator, *, radius_cm=RADIUS_CM
) -> tuple[np.ndarray, np.ndarray]:
    """Left and right webcam-like views of balls at ``centres`` (kept between runs: scene_cache)."""
    spheres = [render.Sphere(c, radius_cm, colour_bgr=BALL_BGR) for c in centres]
    renderers = setup["renderers"]

    def make():
        views = [r.render(spheres) for r in renderers]
        return tuple(degrade_webcam(v, rng=rng, blur_sigma=0.0) for v in views)

    scene = (spheres, [(r.camera, r.background, r.blur_sigma, r.contact_shadows) for r in renderers])
    return scene_cache.cached("ball pair", scene, make, code=("service.sim.scene_renderer",), rng=rng)


def ground_distance_cm(centre) -> float:
    return float(math.hypot(centre[0], centre[1]))
