"""service.fusion.floor: the ground plane from the disparity alone (issue 11).

Two kinds of tests:

- exact geometry: `RigGeometry.floor_disparity` of many poses fits back to the pose exactly, with
  and without a rectification rotation, with obstacles and outliers painted in;
- rendered scenes (slow): upright textured boxes on a floor, rendered with the ray-caster
  (`service.sim.render`, exact geometry), degraded like webcams (`service.sim.degrade`), matched
  with the CBMA matcher (`service.stereo.matcher.disparity`, the daemon's settings: no per-pixel
  refinement; its block centres are the points, as the daemon's block grid), over 24 rigs and
  six frames each (one to three boxes at 0.6–2 m, side by side and one behind another, and an
  empty floor).

The scene helpers here are shared with tests/test_obstacles.py and bench/bench_floor.py.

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
import pytest

from service.core.geometry import RigGeometry, rig_orientation
from service.fusion import depth
from service.fusion import floor as fl
from service.sim import render
from service.sim.degrade import degrade_webcam
from service.stereo import matcher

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
    params = rig_params(index)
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
    views = tuple(render.render(cam, background) for cam in (left, right))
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
            image[v0:v1, u0:u1] = render.render(cam.crop(u0, v0, u1 - u0, v1 - v0), prims)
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
def tracked_floors(index: int) -> tuple[tuple[fl.FloorEstimate, fl.FloorTrack], ...]:
    """Per frame of `rig_frames`: the frame's own fit and the tracker's state after it."""
    params = rig_params(index)
    tracker = fl.FloorTracker()
    track = None
    out = []
    for frame in rig_frames(index):
        fit = fit_frame(params, frame["disparity"], prior=None if track is None else track.estimate)
        track = tracker.update(track, fit)
        out.append((fit, track))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# exact geometry


POSES = [
    (f, b, h, p, r)
    for f in (250.0, 600.0)
    for b in (6.0, 16.0)
    for h in (10.0, 35.0, 60.0)
    for p in (0.0, 17.0, 35.0)
    for r in (-5.0, 5.0)
]


@pytest.mark.parametrize("f, b, h, p, r", POSES)
def test_the_floor_disparity_of_a_pose_fits_back_to_that_pose(f, b, h, p, r):
    g = RigGeometry(f, 159.5, 119.5, b, h, p, r)
    est = fl.fit_floor_map(g.floor_disparity((H, W)), focal_px=f, cx=159.5, cy=119.5, baseline_cm=b)
    assert est.ok and est.inlier_fraction > 0.99
    assert est.height_cm == pytest.approx(h, abs=1e-4)
    assert est.pitch_deg == pytest.approx(p, abs=1e-4)
    assert est.roll_deg == pytest.approx(r, abs=1e-4)
    assert est.residual_px < 1e-3
    # and the plane is RigGeometry's: its geometry gives back the same floor
    np.testing.assert_allclose(est.geometry().floor_disparity((H, W)), g.floor_disparity((H, W)), atol=1e-3)


def test_a_rectification_rotation_is_undone_like_rig_geometry_does():
    # a small rotation of the camera frame (R1 of a real rectification is a degree or two)
    r1 = rig_orientation(pitch_deg=1.7, yaw_deg=-1.1, roll_deg=0.4) @ rig_orientation(pitch_deg=0.0).T
    g = RigGeometry(410.0, 150.0, 112.0, 9.0, 27.0, 21.0, -3.0, r1)
    est = fl.fit_floor_map(
        g.floor_disparity((H, W)), focal_px=410.0, cx=150.0, cy=112.0, baseline_cm=9.0, rect_rotation=r1
    )
    assert (est.height_cm, est.pitch_deg, est.roll_deg) == pytest.approx((27.0, 21.0, -3.0), abs=1e-4)
    np.testing.assert_allclose(est.geometry().floor_disparity((H, W)), g.floor_disparity((H, W)), atol=1e-3)
    # ignoring R1 gives another (wrong) pose for the same plane
    wrong = fl.fit_floor_map(g.floor_disparity((H, W)), focal_px=410.0, cx=150.0, cy=112.0, baseline_cm=9.0)
    assert abs(wrong.pitch_deg - 21.0) > 1.0


def test_plane_and_pose_are_inverse():
    for h, p, r in ((12.0, 0.0, -5.0), (45.0, 33.0, 4.0), (60.0, -8.0, 0.0)):
        plane = fl.floor_plane(h, p, r, focal_px=333.0, baseline_cm=7.5)
        assert fl.pose_from_plane(plane, focal_px=333.0, baseline_cm=7.5) == pytest.approx((h, p, r), abs=1e-9)
    assert all(math.isnan(x) for x in fl.pose_from_plane((0.0, 0.0, 0.0), focal_px=300.0, baseline_cm=6.0))


def _painted(g: RigGeometry, rng: np.random.Generator) -> np.ndarray:
    """The floor disparity with boxes (fronto-parallel: their base's disparity), a wall across the
    top, 15 % of random matches and noise painted in."""
    disp = g.floor_disparity((H, W)).astype(np.float64).copy()
    disp[disp <= 0] = np.nan
    for _ in range(4):
        u0, v0 = int(rng.integers(0, W - 80)), int(rng.integers(60, H - 60))
        w, h = int(rng.integers(30, 80)), int(rng.integers(30, 60))
        base = g.floor_disparity((H, W))[min(H - 1, v0 + h), u0 + w // 2]
        disp[v0 : v0 + h, u0 : u0 + w] = base
    disp[:50] = np.where(np.isnan(disp[:50]), 4.0, disp[:50] + 2.0)  # a far wall over the floor's top
    disp += rng.normal(0.0, 0.15, disp.shape)
    wild = rng.random(disp.shape) < 0.15
    disp[wild] = rng.uniform(0.5, 60.0, wild.sum())
    return disp.astype(np.float32)


@pytest.mark.parametrize("seed", range(6))
def test_boxes_a_wall_and_wild_matches_do_not_pull_the_floor(seed):
    rng = np.random.default_rng(seed)
    f, b, h, p, r = rng.uniform(250, 600), rng.uniform(6, 16), rng.uniform(25, 60), rng.uniform(0, 35), 0.0
    r = rng.uniform(-5, 5)
    g = RigGeometry(f, 159.5, 119.5, b, h, p, r)
    est = fl.fit_floor_map(_painted(g, rng), focal_px=f, cx=159.5, cy=119.5, baseline_cm=b)
    assert est.ok
    assert abs(est.height_cm - h) < 0.5 and abs(est.pitch_deg - p) < 0.2 and abs(est.roll_deg - r) < 0.2
    assert 0.3 < est.inlier_fraction < 0.95


def test_no_floor_in_view_is_reported_hidden():
    rng = np.random.default_rng(0)
    wall = np.full((H, W), 12.0, np.float32) + rng.normal(0, 0.2, (H, W)).astype(np.float32)  # a wall filling the view
    est = fl.fit_floor_map(wall, focal_px=400.0, cx=159.5, cy=119.5, baseline_cm=8.0)
    assert not est.ok
    empty = fl.fit_floor_map(np.full((H, W), np.nan, np.float32), focal_px=400.0, cx=159.5, cy=119.5, baseline_cm=8.0)
    assert not empty.ok and empty.points == 0 and math.isnan(empty.height_cm)
    few = fl.fit_floor([10.0, 20.0], [200.0, 210.0], [5.0, 6.0], focal_px=400.0, cx=159.5, cy=119.5, baseline_cm=8.0)
    assert not few.ok


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="focal_px"):
        fl.fit_floor([1.0], [1.0], [1.0], focal_px=0.0, cx=0.0, cy=0.0, baseline_cm=1.0)
    with pytest.raises(ValueError, match="one size"):
        fl.fit_floor([1.0, 2.0], [1.0], [1.0], focal_px=300.0, cx=0.0, cy=0.0, baseline_cm=1.0)
    with pytest.raises(ValueError, match="H×W"):
        fl.fit_floor_map(np.zeros(5), focal_px=300.0, cx=0.0, cy=0.0, baseline_cm=1.0)
    with pytest.raises(ValueError, match="min_gain"):
        fl.FloorTracker(min_gain=0.0)


def test_points_from_disparity_keeps_valid_samples_on_the_grid():
    disp = np.full((40, 50), 3.0, np.float32)
    disp[6, 6] = np.nan
    disp[6, 19] = np.inf
    disp[19, 6] = -1.0
    u, v, d = fl.points_from_disparity(disp, stride_px=13, offset_px=6)
    assert set(zip(u.tolist(), v.tolist())) == {(32.0, 6.0), (45.0, 6.0), (19.0, 19.0), (32.0, 19.0), (45.0, 19.0)} | {
        (6.0, 32.0),
        (19.0, 32.0),
        (32.0, 32.0),
        (45.0, 32.0),
    }
    u, v, _ = fl.points_from_disparity(disp, stride_px=13, offset_px=6, min_row_px=20.0)
    assert v.min() == 32.0


# --------------------------------------------------------------------------------------------
# the tracker and the comparison


def _fit(h: float, p: float, r: float = 0.0, ok: bool = True) -> fl.FloorEstimate:
    plane = fl.floor_plane(h, p, r, focal_px=400.0, baseline_cm=8.0)
    return fl.FloorEstimate(h, p, r, plane, 0.2, 0.6, 120, 200, ok, 400.0, 159.5, 119.5, 8.0)


def test_tracker_settles_on_the_median_then_refines_slowly_and_holds_when_the_floor_is_hidden():
    tracker = fl.FloorTracker()
    rng = np.random.default_rng(4)
    track = tracker.update(None, None)
    assert track.estimate is None and track.state == "none"
    fits = [_fit(30.0 + rng.normal(0, 0.3), 20.0 + rng.normal(0, 0.1), rng.normal(0, 0.1)) for _ in range(12)]
    fits[1] = _fit(45.0, 28.0)  # one wrong fit among the first: the median ignores it
    for k, fit in enumerate(fits):
        track = tracker.update(track, fit)
        if k == 1:
            assert track.estimate.height_cm < 38.0
    assert track.converged and track.state == "converged"
    assert abs(track.estimate.height_cm - 30.0) < 0.4 and abs(track.estimate.pitch_deg - 20.0) < 0.15
    # the estimate's plane is its pose's
    assert track.estimate.plane == pytest.approx(
        fl.floor_plane(
            track.estimate.height_cm, track.estimate.pitch_deg, track.estimate.roll_deg, focal_px=400.0, baseline_cm=8.0
        )
    )
    # a wild fit after convergence is refused; the floor hidden: held
    before = track.estimate
    track = tracker.update(track, _fit(50.0, 5.0))
    assert track.estimate is before and track.rejected_frames == 1
    for _ in range(3):
        track = tracker.update(track, _fit(30.0, 20.0, ok=False))
    assert track.state == "held" and track.held_frames == 3 and track.estimate is before
    track = tracker.update(track, _fit(30.1, 20.05))
    assert track.state != "held" and track.held_frames == 0


def test_tracker_asks_for_a_fit_every_frame_until_converged_then_every_tenth():
    tracker = fl.FloorTracker()
    assert tracker.due(None, 0)
    track = None
    for _ in range(6):
        track = tracker.update(track, _fit(30.0, 20.0))
    assert track.converged and not tracker.due(track, 3) and tracker.due(track, 10)
    hidden = tracker.update(track, _fit(30.0, 20.0, ok=False))
    assert tracker.due(hidden, 1)


def test_tracker_starts_again_when_the_camera_moved():
    tracker = fl.FloorTracker(restart_frames=5)
    track = None
    for _ in range(10):
        track = tracker.update(track, _fit(30.0, 20.0))
    for k in range(5):
        track = tracker.update(track, _fit(24.0, 26.0))  # knocked: 6 cm lower, 6° more pitch
        if k < 4:
            assert track.estimate.height_cm == pytest.approx(30.0)
    assert track.estimate.height_cm == pytest.approx(24.0) and track.estimate.pitch_deg == pytest.approx(26.0)


def test_floors_disagree_beyond_the_tolerances():
    a = _fit(30.0, 20.0, 1.0)
    assert not fl.floors_disagree(a, _fit(32.0, 20.8, 1.5), 3.0, 1.0)
    assert fl.floors_disagree(a, _fit(34.0, 20.0, 1.0), 3.0, 1.0)
    assert fl.floors_disagree(a, _fit(30.0, 21.5, 1.0), 3.0, 1.0)
    assert fl.floors_disagree(a, _fit(30.0, 20.0, 3.0), 3.0, 1.0)
    assert not fl.floors_disagree(a, _fit(30.0, 20.0, 3.0), 3.0, 1.0, roll_tol_deg=5.0)
    # a RigGeometry (a table's floor) compares the same way; an unknown floor never disagrees
    assert fl.floors_disagree(a, RigGeometry(400.0, 159.5, 119.5, 8.0, 36.0, 20.0, 1.0), 3.0, 1.0)
    assert not fl.floors_disagree(a, _nan_fit(), 3.0, 1.0)


def _nan_fit() -> fl.FloorEstimate:
    nan = math.nan
    return fl.FloorEstimate(nan, nan, nan, (nan, nan, nan), nan, 0.0, 0, 0, False, 400.0, 159.5, 119.5, 8.0)


def test_the_status_fields_are_plain_and_rounded():
    d = _fit(30.123456, 20.0).to_dict()
    assert d == {
        "height_cm": 30.12,
        "pitch_deg": 20.0,
        "roll_deg": 0.0,
        "residual_px": 0.2,
        "inlier_fraction": 0.6,
        "ok": True,
    }


# --------------------------------------------------------------------------------------------
# rendered scenes, the CBMA matcher's disparity


def floor_errors() -> dict:
    """Over the test set (cm, degrees: |height|, |pitch|, |roll| errors): every frame's own fit
    that found a floor, the tracker after the rig's frames on the rigs where it converged and on
    the others, the frames with no floor found."""
    single, converged, settling, hidden, none = [], [], [], 0, []
    for index in range(len(RIGS)):
        p = rig_params(index)
        truth = np.array([p["camera_height_cm"], p["pitch_deg"], p["roll_deg"]])
        results = tracked_floors(index)
        for fit, _ in results:
            if fit.ok:
                single.append(np.abs([fit.height_cm, fit.pitch_deg, fit.roll_deg] - truth))
            else:
                hidden += 1
        track = results[-1][1]
        if track.estimate is None:
            none.append(index)
            continue
        e = track.estimate
        (converged if track.converged else settling).append(np.abs([e.height_cm, e.pitch_deg, e.roll_deg] - truth))
    return dict(
        single=np.array(single),
        converged=np.array(converged),
        settling=np.array(settling).reshape(-1, 3),
        hidden=hidden,
        none=none,
    )


@pytest.mark.slow
def test_the_floor_of_every_rig_from_a_few_frames_with_boxes_on_it():
    """Issue 11's target: camera height within 2 cm, pitch within 0.5° once settled (here after the
    rig's six frames, boxes in five of them). A floor the matcher cannot see is reported hidden,
    never wrong: every frame's fit that says it found the floor is within 2 cm and 1°."""
    errors = floor_errors()
    converged, settling, single = errors["converged"], errors["settling"], errors["single"]
    assert len(converged) >= len(RIGS) - 2, (len(converged), errors["none"])
    assert converged[:, 0].max() <= 2.0, converged[:, 0]
    assert converged[:, 1].max() <= 0.5, converged[:, 1]
    assert converged[:, 2].max() <= 1.0, converged[:, 2]
    # rigs whose floor was seen in one or two frames only: not settled, already near
    assert np.all(settling[:, 0] <= 2.0) and np.all(settling[:, 1] <= 1.0), settling
    assert single[:, 0].max() <= 2.0 and single[:, 1].max() <= 1.0, single.max(axis=0)
    # one frame alone: nearly always as good
    assert np.mean(single[:, 1] <= 0.5) >= 0.95 and np.median(single[:, 1]) <= 0.2
    assert np.median(single[:, 0]) <= 0.5
    assert errors["hidden"] <= 0.1 * (len(single) + errors["hidden"])


@pytest.mark.slow
def test_the_tracker_settles_and_reports_its_residual():
    states = [tracked_floors(index)[-1][1] for index in range(len(RIGS))]
    assert sum(t.converged for t in states) >= len(RIGS) - 2
    for track in states:
        if track.estimate is not None:
            assert track.estimate.ok and 0.0 < track.estimate.residual_px < 1.5
            assert 0.05 <= track.estimate.inlier_fraction <= 1.0


@pytest.mark.slow
def test_a_floor_too_slanted_for_the_matcher_is_reported_hidden_not_wrong():
    """A camera 10 cm up with a 12 cm baseline: the floor's disparity changes by 1.2 px per row, more
    than a 13-px block can match; the fit must say so rather than return another plane."""
    params = dict(f_px=420.0, baseline_cm=12.0, camera_height_cm=10.0, pitch_deg=15.0, roll_deg=0.0)
    left, right = render.stereo_rig(width=W, height=H, **params)
    floor = [render.Floor(style="carpet", seed=3)]
    rng = np.random.default_rng(2)
    views = [degrade_webcam(render.render(cam, floor), rng=rng) for cam in (left, right)]
    disp = matcher.disparity(views[0], views[1], max_disparity=search_range(params), refine=False, fill=False)
    fit = fit_frame(params, disp)
    assert not fit.ok or (abs(fit.height_cm - 10.0) <= 2.0 and abs(fit.pitch_deg - 15.0) <= 0.5), fit
