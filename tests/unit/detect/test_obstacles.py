"""service.detect.obstacles: obstacle points above the floor, clustered into separate objects (issue 11).

- exact geometry: boxes ray-cast at the matcher's block centres (exact disparities) — side by side,
  one behind another, left and right of the axis, an empty floor, scattered wild matches;
- the id tracker;
- rendered scenes (slow): the test set of tests/support/floor_scenes.py (24 rigs, six frames each, one to
  three upright textured boxes at 0.6–2 m, side by side and one behind another, an empty floor
  per rig), CBMA disparities of webcam-degraded pairs, with the true floor (what a table gives)
  and with the floor estimated from the frames themselves (`FloorTracker`, no table).

A box counts as *found* when an obstacle lies within 15 % of its nearest visible face's ground
distance and within its visible bearings (±2°); boxes the block grid cannot see (visible part
under two blocks high or wide, `tests.support.floor_scenes.detectable`) are not counted. A *phantom* is an
obstacle farther than max(20 cm, 10 %) from every box's footprint; a *duplicate* an extra obstacle
on a box.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from service.core.geometry import RigGeometry
from service.detect import obstacles as ob
from service.fusion import sectors
from service.sim import render
from tests.support.floor_scenes import (
    HALF,
    RIGS,
    STEP,
    Box,
    H,
    W,
    box_faces,
    detectable,
    rig_frames,
    rig_params,
    stereo_points,
    tracked_floors,
    truth_geometry,
)

# The scenes of tests/support/floor_scenes.py are rendered and matched once per process (its caches):
# under pytest-xdist (`make test`, `--dist loadgroup`) the modules using them share one worker.
pytestmark = pytest.mark.xdist_group("floor_scenes")

# --------------------------------------------------------------------------------------------
# exact scenes: ray-cast disparities at the block centres

RIG = dict(f_px=400.0, baseline_cm=8.0, camera_height_cm=30.0, pitch_deg=15.0, roll_deg=0.0)


def exact_points(params: dict, boxes, *, step: int = STEP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block-centre pixels and their exact disparities (NaN where the ray meets nothing)."""
    left, _ = render.stereo_rig(width=W, height=H, **params)
    vv, uu = np.mgrid[HALF:H:step, HALF:W:step].astype(np.float64)
    u, v = uu.ravel(), vv.ravel()
    dirs = left.pixel_rays(u, v)
    nearest = np.full(u.size, np.inf)
    for prim in [render.Floor(seed=1), *(f for b in boxes for f in box_faces(b))]:
        nearest = np.minimum(nearest, prim.intersect(left.position_cm, dirs))
    z = (dirs @ left.world_to_camera.T)[:, 2] * nearest
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(np.isfinite(z) & (z > 0), params["f_px"] * params["baseline_cm"] / z, np.nan)
    return u, v, d


def geometry(params: dict = RIG) -> RigGeometry:
    return truth_geometry(params)


def front_distance(box: Box) -> float:
    return box.nearest_face_cm()


def test_two_boxes_side_by_side_are_two_objects_with_their_distances_and_bearings():
    boxes = [Box(-35.0, 120.0, 30.0, 25.0, 30.0, 1), Box(25.0, 130.0, 30.0, 25.0, 35.0, 2)]
    found = ob.find_obstacles(*exact_points(RIG, boxes), geometry(), (H, W))
    assert len(found) == 2
    near, far = found  # nearest first
    assert near.distance_cm == pytest.approx(front_distance(boxes[0]), rel=0.02)
    assert far.distance_cm == pytest.approx(front_distance(boxes[1]), rel=0.02)
    # bearings: positive to the right (+X), as sectors.py and the objects message
    assert near.bearing_deg < 0 < far.bearing_deg
    assert near.bearing_rad == pytest.approx(math.radians(near.bearing_deg))
    assert near.bearing_deg == pytest.approx(math.degrees(math.atan2(-35.0, 120.0)), abs=2.0)
    assert far.width_cm == pytest.approx(30.0, rel=0.3) and far.height_cm == pytest.approx(35.0, rel=0.15)
    assert near.points >= 4 and near.forward_cm > 0 and near.lateral_cm < 0
    x0, y0, x1, y1 = near.bbox
    assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H and x0 <= near.u <= x1


def test_a_box_behind_another_is_a_second_object():
    boxes = [Box(-5.0, 90.0, 30.0, 25.0, 25.0, 3), Box(15.0, 160.0, 35.0, 30.0, 45.0, 4)]
    found = ob.find_obstacles(*exact_points(RIG, boxes), geometry(), (H, W))
    assert [round(o.distance_cm / front_distance(b), 2) for o, b in zip(found, boxes)] == [1.0, 1.0]


def test_an_empty_floor_and_points_below_it_give_nothing():
    u, v, d = exact_points(RIG, [])
    assert ob.find_obstacles(u, v, d, geometry(), (H, W)) == []
    assert ob.obstacle_points(u, v, d, geometry(), (H, W)).count == 0
    # a hole in the floor (disparities below the floor's) is no obstacle either
    assert ob.find_obstacles(u, v, 0.8 * d, geometry(), (H, W)) == []


def test_scattered_wild_matches_on_the_floor_are_no_object():
    """Mismatches of a repeated texture (disparities 1.5–2.5× the floor's) fall above the floor and
    can sit close together in 3-D; spread over the image they are no surface."""
    rng = np.random.default_rng(7)
    phantoms = 0
    for _ in range(20):
        u, v, d = exact_points(RIG, [])
        wild = np.flatnonzero(np.isfinite(d))
        wild = rng.choice(wild, size=12, replace=False)
        d = d.copy()
        d[wild] *= rng.uniform(1.5, 2.5, wild.size)
        phantoms += len(ob.find_obstacles(u, v, d, geometry(), (H, W)))
    assert phantoms == 0


def test_a_line_of_edge_matches_is_no_object():
    """A row of blocks straddling a box's top edge against the sky takes a disparity between the
    two: one row of points in 3-D, not an area."""
    g = geometry()
    u, v, d = exact_points(RIG, [])
    row = (v == HALF + 4 * STEP) & (u > 100) & (u < 220)
    d = d.copy()
    d[row] = g.focal_px * g.baseline_cm / 150.0
    assert ob.find_obstacles(u, v, d, g, (H, W)) == []
    assert len(ob.find_obstacles(u, v, d, g, (H, W), min_cells=1)) == 1


def test_blocks_under_the_band_complete_a_faces_square():
    """A face two blocks tall whose top row the matcher half missed holds no square of points; the
    matched blocks at its foot, above the floor but under the height band, complete one (at
    least half the square must be the face's own points). Without them it is no surface."""
    g = geometry()
    fb = g.focal_px * g.baseline_cm
    d0 = fb / 150.0
    # a T of four points (cells: one on top, three below) and the foot row under them
    cells = [(10, 4), (9, 5), (10, 5), (11, 5)]
    foot = [(9, 6), (10, 6), (11, 6)]

    def pts(cs):
        u = np.array([HALF + c * STEP for c, _ in cs], float)
        v = np.array([HALF + r * STEP for _, r in cs], float)
        n = len(cs)
        z = np.full(n, 150.0)
        return ob.ObstaclePoints(np.arange(n), u * 0, z, z * 0 + 20, z, u, v)

    points, below = pts(cells), pts(foot)
    label = np.zeros(points.count, np.int64)
    assert not ob.surface_mask(points, label, g, spacing_px=float(STEP)).any()
    assert ob.surface_mask(points, label, g, spacing_px=float(STEP), below=below).all()
    # the foot must agree with the face: a floor-like foot at another disparity does not help
    far = ob.ObstaclePoints(below.index, below.X, below.Y, below.Z, below.z_cm * 2.0, below.u, below.v)
    assert not ob.surface_mask(points, label, g, spacing_px=float(STEP), below=far).any()
    # nor can the foot alone make a square of one point
    lone = pts([(10, 5), (2, 1), (3, 1), (4, 1)])
    spread_foot = pts([(9, 6), (10, 6), (11, 6), (9, 5), (11, 5)])
    assert not ob.surface_mask(lone, np.zeros(4, np.int64), g, spacing_px=float(STEP), below=spread_foot)[0]
    assert d0 > 0


def test_the_points_are_the_sector_scans_points():
    """The same rule as `sectors.obstacle_points` (the sector scan's points), so objects and sectors agree."""
    boxes = [Box(-35.0, 120.0, 30.0, 25.0, 30.0, 1), Box(25.0, 200.0, 30.0, 25.0, 35.0, 2)]
    u, v, d = exact_points(RIG, boxes)
    rng = np.random.default_rng(1)
    d = (d + rng.normal(0, 0.3, d.shape)).astype(np.float32)
    g = geometry()
    mine = ob.obstacle_points(u, v, d, g, (H, W), min_height_m=0.03, max_height_m=1.5, max_range_m=100.0)
    X, Y, Z = sectors.obstacle_points(u, v, d, g, (H, W), min_height_cm=3.0, max_height_cm=150.0)
    assert mine.count == X.size > 20
    np.testing.assert_allclose(mine.X, X, atol=1e-3)
    np.testing.assert_allclose(mine.Y, Y, atol=1e-3)
    np.testing.assert_allclose(mine.Z, Z, atol=1e-3)


def test_max_range_and_the_height_band_select_points():
    boxes = [Box(0.0, 100.0, 40.0, 25.0, 60.0, 5), Box(70.0, 240.0, 40.0, 25.0, 40.0, 6)]
    u, v, d = exact_points(RIG, boxes)
    g = geometry()
    near_only = ob.find_obstacles(u, v, d, g, (H, W), max_range_m=2.0)
    assert len(near_only) == 1 and near_only[0].distance_cm < 110
    both = ob.find_obstacles(u, v, d, g, (H, W), max_range_m=3.0)
    assert len(both) == 2 and both[1].distance_cm == pytest.approx(front_distance(boxes[1]), rel=0.02)
    low = ob.obstacle_points(u, v, d, g, (H, W), max_height_m=0.3)
    assert low.count and low.Z.max() <= 30.0
    assert ob.obstacle_points(u, v, d, g, (H, W), min_height_m=0.65).count == 0  # both boxes are lower


def test_bad_arguments_are_refused():
    g = geometry()
    with pytest.raises(ValueError, match="min_height_m"):
        ob.obstacle_points([1.0], [1.0], [1.0], g, (H, W), min_height_m=1.0, max_height_m=0.5)
    with pytest.raises(ValueError, match="one size"):
        ob.obstacle_points([1.0, 2.0], [1.0], [1.0], g, (H, W))
    with pytest.raises(ValueError, match="min_points"):
        ob.find_obstacles([1.0], [1.0], [1.0], g, (H, W), min_points=0)


# --------------------------------------------------------------------------------------------
# the compiled clustering against the numpy code it replaced (tests/oracles/obstacles_reference.py)


def _random_points(rng: np.random.Generator) -> ob.ObstaclePoints:
    """Clumps and scatter of obstacle points on a coarse pixel grid (ties in distance included)."""
    n = int(rng.integers(0, 120))
    u = HALF + STEP * rng.integers(0, 24, n).astype(np.float64)
    v = HALF + STEP * rng.integers(0, 18, n).astype(np.float64)
    X = np.round(rng.normal(0.0, 40.0, n), 0)
    Y = np.round(rng.uniform(40.0, 260.0, n), 0)
    z = np.round(Y * rng.uniform(0.9, 1.1, n), 1)
    return ob.ObstaclePoints(np.arange(n), X, Y, np.full(n, 20.0), z, u, v)


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_clustering_equals_the_reference(seed):
    from tests.oracles.obstacles_reference import cluster_labels_reference

    rng = np.random.default_rng(seed)
    g = geometry()
    compared = 0
    for _ in range(25):
        pts = _random_points(rng)
        for support in (0, 2, 3):
            kwargs = dict(spacing_px=float(STEP), min_support=support, gap_cm=float(rng.uniform(4.0, 12.0)))
            np.testing.assert_array_equal(
                ob.cluster_labels(pts, g, **kwargs), cluster_labels_reference(pts, g, **kwargs)
            )
            compared += pts.count
    # and on the exact scenes above
    for boxes in ([Box(-35.0, 120.0, 30.0, 25.0, 30.0, 1), Box(25.0, 130.0, 30.0, 25.0, 35.0, 2)], []):
        pts = ob.obstacle_points(*exact_points(RIG, boxes), g, (H, W))
        np.testing.assert_array_equal(ob.cluster_labels(pts, g), cluster_labels_reference(pts, g))
    assert compared > 1000


@pytest.mark.parametrize("seed", range(3))
def test_the_compiled_points_and_surfaces_equal_the_reference(seed):
    from tests.oracles.obstacles_reference import obstacle_points_reference, surface_groups_reference

    rng = np.random.default_rng(100 + seed)
    boxes = [Box(-35.0, 120.0, 30.0, 25.0, 30.0, 1), Box(25.0, 200.0, 30.0, 25.0, 35.0, 2)]
    u, v, d = exact_points(RIG, boxes)
    g = RigGeometry(400.0, 159.5, 119.5, 8.0, 30.0, 15.0, float(rng.uniform(-3, 3)))
    for _ in range(10):
        noisy = (d + rng.normal(0, 0.4, d.shape)).astype(np.float32)
        noisy[rng.random(d.shape) < 0.05] = np.nan
        mine = ob.obstacle_points(u, v, noisy, g, (H, W), max_range_m=5.0)
        ref = obstacle_points_reference(u, v, noisy, g, (H, W), max_range_m=5.0)
        np.testing.assert_array_equal(mine.index, ref.index)
        for name in ("X", "Y", "Z", "z_cm", "u", "v"):
            np.testing.assert_allclose(getattr(mine, name), getattr(ref, name), rtol=1e-12, atol=1e-9)
        valid = np.isfinite(noisy) & (noisy > 0)
        rays = g.rays(u[valid], v[valid])
        np.testing.assert_allclose(mine.seen_bearings, np.arctan2(rays[:, 0], rays[:, 1]), atol=1e-12)
        label = ob.cluster_labels(mine, g, spacing_px=float(STEP))
        groups = {tuple(x) for x in ob.surface_groups(mine, label, g, spacing_px=float(STEP))}
        assert groups == {tuple(x) for x in surface_groups_reference(mine, label, g, spacing_px=float(STEP))}
        assert groups  # the boxes


# --------------------------------------------------------------------------------------------
# ids


def _obstacle(x: float, y: float) -> ob.Obstacle:
    dist = math.hypot(x, y)
    return ob.Obstacle(dist, math.degrees(math.atan2(x, y)), y, x, 30.0, 30.0, 20, (0, 0, 10, 10), 160.0, 120.0)


def test_ids_follow_objects_and_new_objects_get_new_ids():
    tracker = ob.ObstacleTracker()
    state, first = tracker.update(None, [_obstacle(-30, 100), _obstacle(40, 150)])
    assert [o.id for o in first] == [1, 2]
    state, second = tracker.update(state, [_obstacle(42, 146), _obstacle(-28, 97), _obstacle(0, 190)])
    assert [o.id for o in second] == [2, 1, 3]
    # unseen for a while: kept up to max_missed frames, then a return is a new object
    for _ in range(tracker.max_missed):
        state, _ = tracker.update(state, [_obstacle(0, 190)])
    state, back = tracker.update(state, [_obstacle(0, 190), _obstacle(-28, 97)])
    assert back[0].id == 3 and back[1].id == 1
    for _ in range(tracker.max_missed + 1):
        state, _ = tracker.update(state, [])
    state, again = tracker.update(state, [_obstacle(-28, 97)])
    assert again[0].id not in (1, 2, 3)


def test_two_objects_never_share_an_id_and_ids_wrap():
    tracker = ob.ObstacleTracker()
    state, out = tracker.update(ob.ObstacleTracks((), 0xFFFF), [_obstacle(0, 100), _obstacle(5, 102)])
    assert [o.id for o in out] == [0xFFFF, 1]
    state, out = tracker.update(state, [_obstacle(2, 101), _obstacle(3, 101)])
    assert len({o.id for o in out}) == 2


# --------------------------------------------------------------------------------------------
# rendered scenes, the CBMA matcher's disparity


def _near_box(o: ob.Obstacle, boxes) -> bool:
    for b in boxes:
        dx = max(b.x_cm - b.width_cm / 2 - o.lateral_cm, 0.0, o.lateral_cm - b.x_cm - b.width_cm / 2)
        dy = max(b.y_cm - o.forward_cm, 0.0, o.forward_cm - b.y_cm - b.depth_cm)
        if math.hypot(dx, dy) <= max(20.0, 0.1 * o.distance_cm):
            return True
    return False


def _matches(o: ob.Obstacle, t: dict) -> bool:
    return (
        abs(o.distance_cm / t["distance_cm"] - 1) < 0.15 and t["bearing_lo"] - 2 <= o.bearing_deg <= t["bearing_hi"] + 2
    )


@functools.lru_cache(maxsize=None)
def evaluate(floor: str) -> dict:
    """Found / phantoms / errors over the test set with the true floor (``"table"``) or the tracked
    estimate (``"estimated"``; a frame before the first floor finds nothing)."""
    r = dict(
        frames=0,
        expected=0,
        found=0,
        undetectable=0,
        phantoms=0,
        duplicates=0,
        empty_frames=0,
        empty_found=0,
        no_floor=0,
    )
    errors = dict(distance=[], bearing=[], width=[], height=[])
    for index in range(len(RIGS)):
        params = rig_params(index)
        for frame, (_, track) in zip(rig_frames(index), tracked_floors(index)):
            r["frames"] += 1
            truth = frame["truth"]
            if floor == "table":
                geo = truth_geometry(params)
            elif track.estimate is not None:
                geo = track.estimate.geometry()
            else:  # no floor yet (or ever): no obstacles; the boxes are not counted (see `_check`)
                r["no_floor"] += sum(detectable(t) for t in truth)
                continue
            found = ob.find_obstacles(*stereo_points(frame["disparity"]), geo, (H, W), spacing_px=STEP)
            used = set()
            for t in truth:
                if not detectable(t):
                    r["undetectable"] += 1
                    continue
                r["expected"] += 1
                cands = [(abs(o.distance_cm / t["distance_cm"] - 1), j) for j, o in enumerate(found) if j not in used]
                cands = [c for c in cands if _matches(found[c[1]], t)]
                if cands:
                    err, j = min(cands)
                    used.add(j)
                    o = found[j]
                    r["found"] += 1
                    errors["distance"].append(err)
                    errors["bearing"].append(abs(o.bearing_deg - t["bearing_deg"]))
                    errors["width"].append(o.width_cm / t["width_cm"] - 1)
                    errors["height"].append(o.height_cm / t["height_cm"] - 1)
            rest = [o for j, o in enumerate(found) if j not in used]
            r["phantoms"] += sum(not _near_box(o, frame["boxes"]) for o in rest)
            r["duplicates"] += sum(
                _near_box(o, frame["boxes"])
                and not any("distance_cm" in t and not detectable(t) and _matches(o, t) for t in truth)
                for o in rest
            )
            if frame["kind"] == "empty":
                r["empty_frames"] += 1
                r["empty_found"] += len(found)
    r.update({k: np.array(v) for k, v in errors.items()})
    return r


def _summary(r: dict) -> str:
    return (
        f"{r['found']}/{r['expected']} found ({r['undetectable']} not detectable, {r['no_floor']} in frames "
        f"without a floor), {r['phantoms']} phantoms, "
        f"{r['duplicates']} duplicates in {r['frames']} frames; distance median {np.median(r['distance']):.4f} "
        f"p90 {np.percentile(r['distance'], 90):.4f}, bearing median {np.median(r['bearing']):.2f}°"
    )


def _check(r: dict, *, median_rel: float) -> None:
    assert r["expected"] >= 100, _summary(r)  # the set holds what it is meant to
    assert r["found"] >= 0.95 * r["expected"], _summary(r)
    assert np.median(r["distance"]) <= median_rel and np.percentile(r["distance"], 90) <= 0.05, _summary(r)
    assert np.median(r["bearing"]) <= 1.5, _summary(r)
    assert r["phantoms"] <= r["frames"] / 40 and r["duplicates"] <= r["frames"] / 40, _summary(r)
    assert r["empty_frames"] >= 10 and r["empty_found"] == 0, _summary(r)
    # sizes: to a block
    assert abs(np.median(r["width"])) <= 0.25 and abs(np.median(r["height"])) <= 0.15, _summary(r)


@pytest.mark.slow
def test_boxes_are_found_apart_with_the_tables_floor():
    """Issue 11's targets with a known floor: ≥ 95 % found, distance median ≤ 2 %, p90 ≤ 5 %,
    bearing median ≤ 1.5°, at most one phantom per 40 frames, nothing on an empty floor."""
    _check(evaluate("table"), median_rel=0.02)


@pytest.mark.slow
def test_boxes_are_found_apart_with_the_floor_estimated_from_the_frames():
    """No table: the floor tracked from the same frames. The issue asks ≥ 95 % and median ≤ 3 %;
    the table's 2 % / 5 % hold too. Frames before the first floor (a rig whose floor the matcher
    cannot see never has one) give no obstacles: their boxes are counted apart, and few."""
    r = evaluate("estimated")
    _check(r, median_rel=0.02)
    assert r["no_floor"] <= 0.1 * (r["expected"] + r["no_floor"]), _summary(r)
