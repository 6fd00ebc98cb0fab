"""Rendered floors with upright textured boxes for the floor and obstacle tests (issue 11).

Upright boxes on a floor, rendered with the ray-caster (`service.sim.render`, exact geometry; each
render kept between runs, tests/support/scene_cache.py),
degraded like webcams (`service.sim.degrade`), matched with the CBMA matcher
(`service.stereo.matcher.disparity`, the daemon's settings: no per-pixel refinement; its block
centres are the points, as the daemon's block grid), over 24 rigs and six frames each (one to
three boxes at 0.6–2 m, side by side and one behind another, and an empty floor).

Used by tests/unit/fusion/test_floor.py, tests/unit/detect/test_obstacles.py,
tests/unit/daemon/test_floor_obstacles.py and bench/bench_floor.py.

The test set's rigs span f 250–600 px, baselines 6–16 cm, heights 11–60 cm, pitch 0–35°, roll
−5..5°, less two kinds of rig that cannot do the job whatever the algorithm: a floor whose
disparity changes by more than 0.5 px per row (B·cos(pitch)/h > 0.5: the 13-px block matcher
finds almost no floor, a camera 10 cm high needs a baseline under 5 cm; the fit then says *no
floor*, `test_a_floor_too_slanted_for_the_matcher_is_reported_hidden_not_wrong`) and rigs that
do not see the floor from nearer than 80 cm to beyond 2.5 m (boxes at 0.6–2 m out of view).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from service.core.geometry import RigGeometry
from service.fusion import depth
from service.fusion import floor as fl
from service.fusion import floor_track as ft
from service.sim import render
from service.sim.degrade import degrade_webcam
from service.stereo import matcher
from tests.support import scene_cache

W, H = 320, 240
STEP, HALF = 13, 6  # the matcher's block step (= window) and block-centre offset: the daemon's grid
MIN_RANGE_CM = 30.0  # stereo.min_range_m's default: the search range

# f_px, baseline_cm, camera_height_cm, pitch_deg, roll_deg: 20 drawn (seeded, five in each of the
# height bands 10–20, 20–30, 30–45, 45–60 cm) from the ranges above, four corners of the ranges
# added by hand; each sees the floor from nearer than 80 cm to beyond 2.5 m.
RIGS = (
    (264, 7.2, 15.6, 22.3, -1.8),
    (431, 8.6, 19.8, 3.4, -1.8),
    (380, 6.9, 16.2, 15.9, -0.7),
    (548, 7.4, 16.2, 14.5, 0.3),
    (378, 7.5, 15.8, 3.0, 1.6),
    (314, 8.9, 27.2, 11.4, 1.9),
    (426, 10.5, 29.7, 5.8, -0.1),
    (458, 10.0, 21.3, 1.1, -1.1),
    (530, 10.8, 25.2, 13.9, -1.0),
    (254, 11.9, 25.3, 30.3, -0.8),
    (274, 7.3, 35.6, 11.8, 0.6),
    (405, 8.2, 43.3, 26.1, 4.4),
    (394, 12.9, 36.6, 18.0, 2.6),
    (275, 12.8, 30.7, 8.7, 2.2),
    (261, 8.5, 30.3, 28.4, -3.8),
    (591, 8.1, 49.6, 20.5, -1.9),
    (354, 9.8, 55.7, 27.7, 1.1),
    (313, 7.8, 56.4, 24.7, 4.0),
    (380, 15.3, 50.9, 28.0, -4.1),
    (463, 11.1, 49.9, 17.6, -1.3),
    (250, 6.0, 12.5, 0.0, -5.0),
    (250, 16.0, 60.0, 35.0, 5.0),
    (600, 6.0, 14.0, 2.0, 3.0),
    (600, 16.0, 35.0, 20.0, -4.0),
)
KINDS = ("single", "side", "behind", "three", "empty", "side")  # the frames of each rig, in order


def rig_params(index: int) -> dict:
    f, b, h, p, r = RIGS[index]
    return dict(f_px=float(f), baseline_cm=b, camera_height_cm=h, pitch_deg=p, roll_deg=r)


def truth_geometry(params: dict) -> RigGeometry:
    return RigGeometry(
        params["f_px"],
        (W - 1) / 2.0,
        (H - 1) / 2.0,
        params["baseline_cm"],
        params["camera_height_cm"],
        params["pitch_deg"],
        params["roll_deg"],
    )


def nearest_floor_cm(camera) -> float:
    """Ground distance of the floor at the bottom row's centre (inf: no floor there)."""
    ray = camera.pixel_rays(np.array([camera.cx]), np.array([camera.height - 1.0]))[0]
    if ray[2] >= 0:
        return math.inf
    return float(camera.position_cm[2] / -ray[2] * math.hypot(ray[0], ray[1]))


# --------------------------------------------------------------------------------------------
# scenes


@dataclass(frozen=True)
class Box:
    """An upright box on the floor: front face at forward ``y_cm``, centred on lateral ``x_cm`` (cm)."""

    x_cm: float
    y_cm: float
    width_cm: float
    depth_cm: float
    height_cm: float
    seed: int

    def corners(self) -> np.ndarray:
        xs = (self.x_cm - self.width_cm / 2, self.x_cm + self.width_cm / 2)
        ys = (self.y_cm, self.y_cm + self.depth_cm)
        return np.array([[x, y, z] for x in xs for y in ys for z in (0.0, self.height_cm)])

    def nearest_face_cm(self) -> float:
        x0, x1 = self.x_cm - self.width_cm / 2, self.x_cm + self.width_cm / 2
        lateral = 0.0 if x0 <= 0 <= x1 else min(abs(x0), abs(x1))
        return math.hypot(lateral, self.y_cm)


@functools.lru_cache(maxsize=256)
def box_faces(box: Box) -> tuple:
    """The faces a camera at the origin can see: the front, the side towards it, the top."""
    c = np.array([box.x_cm, box.y_cm + box.depth_cm / 2, box.height_cm / 2])
    w, dpt, h = box.width_cm, box.depth_cm, box.height_cm

    def face(centre, normal, axis_u, size, k):
        return render.TexturedPlane(
            centre_cm=centre, normal=normal, axis_u=axis_u, size_cm=size, seed=box.seed + k, texel_cm=0.5
        )

    faces = [face(c + [0, -dpt / 2, 0], [0, -1, 0], [1, 0, 0], (w, h), 0)]
    if box.x_cm - w / 2 > 0:
        faces.append(face(c + [-w / 2, 0, 0], [-1, 0, 0], [0, 1, 0], (dpt, h), 1))
    elif box.x_cm + w / 2 < 0:
        faces.append(face(c + [w / 2, 0, 0], [1, 0, 0], [0, 1, 0], (dpt, h), 2))
    faces.append(face(c + [0, 0, h / 2], [0, 0, 1], [1, 0, 0], (w, dpt), 3))
    return tuple(faces)


@functools.lru_cache(maxsize=None)
def rig_setup(index: int) -> dict:
    """Cameras, background (floor, a far wall on two rigs in three) and its rendered views."""
    return setup_for(rig_params(index), index)


def setup_for(params: dict, index: int) -> dict:
    """`rig_setup` of rig ``index``'s scene seen from a camera at ``params`` (e.g. one knocked)."""
    left, right = render.stereo_rig(width=W, height=H, **params)
    background = [render.Floor(style="carpet" if index % 2 == 0 else "wood", seed=index)]
    if index % 3:
        background.append(
            render.TexturedPlane(
                centre_cm=np.array([0.0, 450.0, 150.0]),
                normal=np.array([0.0, -1.0, 0.0]),
                axis_u=np.array([1.0, 0.0, 0.0]),
                size_cm=(1200.0, 300.0),
                seed=index + 99,
                texel_cm=1.0,
            )
        )
    views = tuple(scene_cache.render(cam, background) for cam in (left, right))
    return dict(index=index, params=params, left=left, right=right, background=background, views=views)


def _in_view(cameras, points, margin_px: float = 2.0) -> bool:
    for cam in cameras:
        u, v, z = cam.project(points)
        if np.any(z <= 1) or u.min() < margin_px or u.max() > cam.width - 1 - margin_px:
            return False
        if v.min() < margin_px or v.max() > cam.height - 1 - margin_px:
            return False
    return True


def layout(setup: dict, rng: np.random.Generator, kind: str, seed: int, r_range=(60.0, 200.0)) -> list[Box] | None:
    """Boxes of one frame: ``single``, ``side`` (two side by side, 18–40 cm apart), ``behind``
    (one 35–60 cm behind another, half hidden), ``three`` (both); nearest faces within
    ``r_range`` cm, the front faces' feet inside both views. None when the rig cannot see such a
    layout."""
    if kind == "empty":
        return []
    cameras = (setup["left"], setup["right"])
    half_fov = math.atan2(setup["left"].cx, setup["left"].f_px)
    near = max(r_range[0], nearest_floor_cm(setup["left"]) + 5.0)
    far = r_range[1] if kind in ("single", "side") else r_range[1] - 50.0
    if near >= far:
        return None
    for _ in range(4000):
        r = rng.uniform(near, far)
        th = rng.uniform(-half_fov, half_fov)
        w, dpt = rng.uniform(20.0, 40.0, 2)
        first = Box(r * math.sin(th), r * math.cos(th), w, dpt, rng.uniform(20.0, 45.0), seed)
        boxes = [first]
        if kind in ("side", "three"):
            w2 = rng.uniform(20.0, 40.0)
            sign = 1.0 if rng.random() < 0.5 else -1.0
            x2 = first.x_cm + sign * (w / 2 + rng.uniform(18.0, 40.0) + w2 / 2)
            y2 = first.y_cm + rng.uniform(-15.0, 15.0)
            boxes.append(Box(x2, y2, w2, rng.uniform(20.0, 40.0), rng.uniform(20.0, 45.0), seed + 10))
        if kind in ("behind", "three"):
            w3 = rng.uniform(25.0, 40.0)
            x3 = first.x_cm + (1.0 if rng.random() < 0.5 else -1.0) * rng.uniform(0.5, 0.9) * (w / 2 + w3 / 2)
            y3 = first.y_cm + dpt + rng.uniform(35.0, 60.0)
            boxes.append(Box(x3, y3, w3, rng.uniform(20.0, 40.0), rng.uniform(30.0, 50.0), seed + 20))
        if not all(r_range[0] <= b.nearest_face_cm() <= r_range[1] for b in boxes):
            continue
        if _in_view(cameras, np.concatenate([b.corners()[[0, 4]] for b in boxes])):  # front feet
            return boxes
    return None


def _crop(camera, boxes) -> tuple[int, int, int, int]:
    u, v, z = camera.project(np.concatenate([b.corners() for b in boxes]))
    if np.any(z <= 1):
        return 0, 0, camera.width, camera.height
    u0, u1 = max(0, int(math.floor(u.min())) - 2), min(camera.width, int(math.ceil(u.max())) + 3)
    v0, v1 = max(0, int(math.floor(v.min())) - 2), min(camera.height, int(math.ceil(v.max())) + 3)
    return u0, v0, u1, v1


def render_view(setup: dict, which: str, boxes) -> np.ndarray:
    """The clean view of ``which`` camera: the background rendered once, the boxes' window re-cast."""
    cam = setup[which]
    image = setup["views"][0 if which == "left" else 1].copy()
    if boxes:
        u0, v0, u1, v1 = _crop(cam, boxes)
        if u1 > u0 and v1 > v0:
            prims = [*setup["background"], *(f for b in boxes for f in box_faces(b))]
            image[v0:v1, u0:u1] = scene_cache.render(cam.crop(u0, v0, u1 - u0, v1 - v0), prims)
    return image


def box_truth(setup: dict, boxes, *, min_height_cm: float = 5.0) -> list[dict]:
    """Per box, what the left camera sees of it at ≥ ``min_height_cm`` (exact ray cast): its
    nearest visible point's ground distance, the middle and ends of its visible bearings
    (degrees, positive right), its highest visible point, the visible rows / columns, and the
    pixels the right camera sees of it."""
    out = [dict(pixels=0, rows=0, cols=0, pixels_right=0) for _ in boxes]
    if not boxes:
        return out
    prims = [*setup["background"], *(f for b in boxes for f in box_faces(b))]
    owner_box = [-1] * len(setup["background"]) + [i for i, b in enumerate(boxes) for _ in box_faces(b)]
    owner_box = np.array(owner_box)
    for which in ("right", "left"):
        cam = setup[which]
        u0, v0, u1, v1 = _crop(cam, boxes)
        vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
        dirs = cam.pixel_rays(uu, vv).reshape(-1, 3)
        nearest = np.full(len(dirs), np.inf)
        owner = np.full(len(dirs), -1)
        for k, prim in enumerate(prims):
            t = prim.intersect(cam.position_cm, dirs)
            closer = t < nearest
            nearest = np.where(closer, t, nearest)
            owner = np.where(closer, k, owner)
        hit = np.where(owner >= 0, owner_box[np.maximum(owner, 0)], -1)
        pts = cam.position_cm + dirs * np.where(np.isfinite(nearest), nearest, 0.0)[:, None]
        for i in range(len(boxes)):
            sel = (hit == i) & (pts[:, 2] >= min_height_cm)
            if which == "right":
                out[i]["pixels_right"] = int(sel.sum())
                continue
            if not sel.any():
                continue
            p = pts[sel]
            r = np.hypot(p[:, 0], p[:, 1])
            th = np.degrees(np.arctan2(p[:, 0], p[:, 1]))
            out[i].update(
                pixels=int(sel.sum()),
                rows=int(np.unique(vv.ravel()[sel]).size),
                cols=int(np.unique(uu.ravel()[sel]).size),
                distance_cm=float(r.min()),
                bearing_deg=float(0.5 * (th.min() + th.max())),
                bearing_lo=float(th.min()),
                bearing_hi=float(th.max()),
                height_cm=float(p[:, 2].max()),
                width_cm=float(r.min() * math.radians(th.max() - th.min())),
            )
    return out


def detectable(t: dict) -> bool:
    """Whether the daemon's block grid can see the box: its visible part (≥ 5 cm up) spans two
    blocks' rows and columns in the left view and the right camera sees it too."""
    return t["rows"] >= 2 * STEP and t["cols"] >= 2 * STEP and t["pixels_right"] >= 150


def search_range(params: dict) -> int:
    return depth.search_range_px(
        focal_px=params["f_px"], baseline_cm=params["baseline_cm"], min_range_cm=MIN_RANGE_CM, width=W
    )


def stereo_points(disparity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The matcher's block centres with a valid disparity (the daemon's grid): u, v, d."""
    return fl.points_from_disparity(disparity, stride_px=STEP, offset_px=HALF)


def frame_disparity(setup: dict, boxes, rng: np.random.Generator) -> np.ndarray:
    """CBMA disparity (daemon settings: fill off, refinement off) of the webcam-degraded pair."""
    left = degrade_webcam(render_view(setup, "left", boxes), rng=rng)
    right = degrade_webcam(render_view(setup, "right", boxes), rng=rng)
    return matcher.disparity(left, right, max_disparity=search_range(setup["params"]), refine=False, fill=False)


@functools.lru_cache(maxsize=None)
def rig_frames(index: int) -> tuple[dict, ...]:
    """The rig's six frames (`KINDS`): boxes, truth, CBMA disparity (seeded: the same every run)."""
    setup = rig_setup(index)
    rng = np.random.default_rng(1000 + index)
    frames = []
    for k, kind in enumerate(KINDS):
        boxes = layout(setup, rng, kind, seed=100 * index + 10 * k)
        if boxes is None:
            continue
        frames.append(
            dict(
                kind=kind,
                boxes=boxes,
                truth=box_truth(setup, boxes),
                disparity=frame_disparity(setup, boxes, rng),
            )
        )
    return tuple(frames)


def fit_frame(params: dict, disparity: np.ndarray, prior=None) -> fl.FloorEstimate:
    u, v, d = stereo_points(disparity)
    return fl.fit_floor(
        u,
        v,
        d,
        focal_px=params["f_px"],
        cx=(W - 1) / 2.0,
        cy=(H - 1) / 2.0,
        baseline_cm=params["baseline_cm"],
        min_row_px=0.4 * H,
        prior=prior,
    )


@functools.lru_cache(maxsize=None)
def tracked_floors(index: int) -> tuple[tuple[fl.FloorEstimate, ft.FloorTrack], ...]:
    """Per frame of `rig_frames`: the frame's own fit and the tracker's state after it."""
    params = rig_params(index)
    tracker = ft.FloorTracker()
    track = None
    out = []
    for frame in rig_frames(index):
        fit = fit_frame(params, frame["disparity"], prior=None if track is None else track.estimate)
        track = tracker.update(track, fit)
        out.append((fit, track))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# the daemon's view: published objects and sectors against the truth (tests/unit/daemon/test_floor_obstacles.py)


def object_matches(e, t: dict) -> bool:
    """An object estimate (m, rad) is box truth ``t``'s: within 15 % of its nearest visible face and
    within its visible bearings ±2° (as tests/unit/detect/test_obstacles.py counts a box found)."""
    bearing = math.degrees(e.bearing_rad)
    return (
        abs(100.0 * e.distance_m / t["distance_cm"] - 1) < 0.15
        and t["bearing_lo"] - 2 <= bearing <= t["bearing_hi"] + 2
    )


def object_near_a_box(e, boxes) -> bool:
    """An object estimate lies within max(20 cm, 10 %) of a box's footprint (else: a phantom)."""
    x, y = 100.0 * e.lateral_m, 100.0 * e.forward_m
    for b in boxes:
        dx = max(b.x_cm - b.width_cm / 2 - x, 0.0, x - b.x_cm - b.width_cm / 2)
        dy = max(b.y_cm - y, 0.0, y - b.y_cm - b.depth_cm)
        if math.hypot(dx, dy) <= max(20.0, 10.0 * e.distance_m):
            return True
    return False


def holds_a_box(truth: dict) -> np.ndarray:
    """Sectors that hold a box (`sector_truth`): one box fills the sector across, two blocks high,
    and is its nearest obstacle (no nearer sliver of another at its edge)."""
    return (
        (truth["box_cover"] >= 1.0)
        & (truth["box_rows"] >= 2 * STEP)
        & (truth["box_nearest_cm"] <= truth["nearest_cm"] * 1.001)
    )


def ray_cast(
    setup: dict, boxes, *, min_height_cm: float = 5.0, max_height_cm: float = 150.0, max_distance_cm: float = 500.0
) -> dict:
    """The exact ray cast of the whole left view that `sector_truth` bins: per pixel (row-major)
    its point ``pts`` (cm, world), ground distance ``r``, whether it is an obstacle point the right
    camera sees too (``obstacle``), a box's (``is_box``, ``box_of``: which box, -1 none), seen by the
    right camera (``in_right``) and its image row (``rows``)."""
    cam = setup["left"]
    prims = [*setup["background"], *(f for b in boxes for f in box_faces(b))]
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    dirs = cam.pixel_rays(uu, vv).reshape(-1, 3)
    nearest = np.full(len(dirs), np.inf)
    owner = np.full(len(dirs), -1)
    for k, prim in enumerate(prims):
        t = prim.intersect(cam.position_cm, dirs)
        closer = t < nearest
        nearest = np.where(closer, t, nearest)
        owner = np.where(closer, k, owner)
    pts = cam.position_cm + dirs * np.where(np.isfinite(nearest), nearest, 0.0)[:, None]
    r = np.hypot(pts[:, 0], pts[:, 1])
    obstacle = (owner >= 1) & (pts[:, 2] >= min_height_cm) & (pts[:, 2] <= max_height_cm) & (r <= max_distance_cm)
    is_box = obstacle & (owner >= len(setup["background"]))
    rows = vv.ravel()
    right = setup["right"]
    ur, vr, zr = right.project(np.where(np.isfinite(nearest)[:, None], pts, np.nan))
    in_right = np.isfinite(nearest) & (zr > 0) & (ur >= 0) & (ur <= cam.width - 1) & (vr >= 0) & (vr <= cam.height - 1)
    # the obstacle points the right camera sees: its ray to the point meets nothing nearer
    check = np.flatnonzero(obstacle & in_right)
    to = pts[check] - right.position_cm
    length = np.linalg.norm(to, axis=1)
    first = np.full(check.size, np.inf)
    for prim in prims:
        first = np.minimum(first, prim.intersect(right.position_cm, to / length[:, None]))
    obstacle &= in_right
    obstacle[check[first < length - 0.5]] = False
    is_box &= obstacle
    box_of = np.array([-1] * len(setup["background"]) + [i for i, b in enumerate(boxes) for _ in box_faces(b)])[
        np.maximum(owner, 0)
    ]
    return dict(pts=pts, r=r, obstacle=obstacle, is_box=is_box, box_of=box_of, in_right=in_right, rows=rows)


def sector_truth(
    setup: dict,
    boxes,
    *,
    first_rad: float,
    step_rad: float,
    count: int,
    bins: int = 8,
    cast: dict | None = None,
) -> dict:
    """What each sector holds, from an exact ray cast of the whole left view (obstacle points: the
    boxes' and the far wall's within the height band and the range, seen by the right camera too
    — not hidden from it behind a nearer box, nor outside its view: what stereo can measure):

    - ``nearest_cm``: the ground distance of the sector's nearest obstacle point (inf: none);
    - ``box``: that point is a box's; ``box_cover``: the largest fraction of the sector's ``bins``
      bearing bins in which one box shows; ``box_rows``: the image rows that box spans in the sector,
      ``box_nearest_cm``: its nearest point there;
    - ``clear``: no obstacle point in the sector nor within one block (`STEP` px) of its edges
      (a block straddling an edge takes the nearer side's disparity);
    - ``stereo``: the fraction of the sector's pixels whose point the right camera sees too (the
      left view's first columns near the floor it does not: nothing to match there, unknown).

    ``cast``: `ray_cast` of the same scene (its height band and range are the obstacle points'),
    when the caller keeps it: one scene's cast serves every sector layout.
    """
    if cast is None:
        cast = ray_cast(setup, boxes)
    pts, r, obstacle, is_box, box_of, in_right, rows = (
        cast[k] for k in ("pts", "r", "obstacle", "is_box", "box_of", "in_right", "rows")
    )
    cam = setup["left"]
    pos = (np.arctan2(pts[:, 0], pts[:, 1]) - (first_rad - 0.5 * step_rad)) / step_rad
    sector = np.floor(pos).astype(np.int64)
    sub = np.floor((pos - sector) * bins).astype(np.int64)
    margin = (STEP / cam.f_px) / step_rad  # one block, in sectors
    out = dict(
        stereo=np.zeros(count),
        nearest_cm=np.full(count, np.inf),
        box=np.zeros(count, bool),
        box_cover=np.zeros(count),
        box_rows=np.zeros(count, int),
        box_nearest_cm=np.full(count, np.inf),
        clear=np.ones(count, bool),
    )
    for k in range(count):
        out["clear"][k] = not np.any(obstacle & (pos >= k - margin) & (pos < k + 1 + margin))
        here = sector == k
        out["stereo"][k] = float(np.mean(in_right[here])) if here.any() else 0.0
        sel = obstacle & here
        if not sel.any():
            continue
        j = int(np.argmin(np.where(sel, r, np.inf)))
        out["nearest_cm"][k] = r[j]
        out["box"][k] = bool(is_box[j])
        for b in np.unique(box_of[sel & is_box]):
            mine = sel & is_box & (box_of == b)
            cover = np.unique(sub[mine]).size / bins
            if cover > out["box_cover"][k]:
                out["box_cover"][k] = cover
                out["box_rows"][k] = np.unique(rows[mine]).size
                out["box_nearest_cm"][k] = float(r[mine].min())
    return out
