"""service.fusion.floor and floor_track: the ground plane from the disparity alone (issue 11).

Two kinds of tests:

- exact geometry: `RigGeometry.floor_disparity` of many poses fits back to the pose exactly, with
  and without a rectification rotation, with obstacles and outliers painted in;
- rendered scenes (slow): the 24 rigs of tests/support/floor_scenes.py (upright textured boxes
  on a floor, six frames each, CBMA disparities of webcam-degraded pairs).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.core.geometry import RigGeometry, rig_orientation
from service.fusion import floor as fl
from service.fusion import floor_track as ft
from service.sim import render
from service.sim.degrade import degrade_webcam
from service.stereo import matcher
from tests.support import scene_cache
from tests.support.floor_scenes import RIGS, H, W, fit_frame, rig_params, search_range, tracked_floors

# The scenes of tests/support/floor_scenes.py are rendered and matched once per process (its caches):
# under pytest-xdist (`make test`, `--dist loadgroup`) the modules using them share one worker.
pytestmark = pytest.mark.xdist_group("floor_scenes")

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
        ft.FloorTracker(min_gain=0.0)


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
    tracker = ft.FloorTracker()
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


def test_before_a_second_fit_confirms_it_the_first_is_used_provisionally():
    """With ``confirm_frames=2`` the first good fit is the floor at once, marked ``warming_up``
    (`FloorTrack.floor`), until a second one agreeing confirms it; a later fit elsewhere — even
    one too weak to be used — drops it (a wall and box tops taken for the floor, once)."""
    tracker = ft.FloorTracker(confirm_frames=2)
    first = _fit(30.0, 20.0)
    track = tracker.update(None, first)
    assert track.estimate is None and track.floor is first and track.state == "warming_up"
    held = tracker.update(track, _fit(30.2, 20.1, ok=False))  # too weak, but agrees: kept
    assert held.floor is first and held.state == "warming_up"
    hidden = tracker.update(track, None)  # nothing seen: kept
    assert hidden.floor is first
    confirmed = tracker.update(held, _fit(30.1, 20.05))
    assert confirmed.estimate is not None and confirmed.floor is confirmed.estimate
    assert confirmed.state == "settling" and confirmed.provisional is None
    # a fluke first: the next fit, weak as it is, puts the floor elsewhere: no floor until one agrees
    fluke = tracker.update(None, _fit(270.0, 36.5))
    dropped = tracker.update(fluke, _fit(21.0, 1.0, ok=False))
    assert dropped.floor is None and dropped.state == "none"
    # another fit that disagrees replaces the provisional one
    other = _fit(31.0, 14.0)
    replaced = tracker.update(fluke, other)
    assert replaced.floor is other and replaced.estimate is None


def test_tracker_asks_for_a_fit_every_frame_until_converged_then_every_tenth():
    tracker = ft.FloorTracker()
    assert tracker.due(None, 0)
    track = None
    for _ in range(6):
        track = tracker.update(track, _fit(30.0, 20.0))
    assert track.converged and not tracker.due(track, 3) and tracker.due(track, 10)
    hidden = tracker.update(track, _fit(30.0, 20.0, ok=False))
    assert tracker.due(hidden, 1)


def test_tracker_starts_again_when_the_camera_moved():
    tracker = ft.FloorTracker(restart_frames=5)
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
    assert not ft.floors_disagree(a, _fit(32.0, 20.8, 1.5), 3.0, 1.0)
    assert ft.floors_disagree(a, _fit(34.0, 20.0, 1.0), 3.0, 1.0)
    assert ft.floors_disagree(a, _fit(30.0, 21.5, 1.0), 3.0, 1.0)
    assert ft.floors_disagree(a, _fit(30.0, 20.0, 3.0), 3.0, 1.0)
    assert not ft.floors_disagree(a, _fit(30.0, 20.0, 3.0), 3.0, 1.0, roll_tol_deg=5.0)
    # a RigGeometry (a table's floor) compares the same way; an unknown floor never disagrees
    assert ft.floors_disagree(a, RigGeometry(400.0, 159.5, 119.5, 8.0, 36.0, 20.0, 1.0), 3.0, 1.0)
    assert not ft.floors_disagree(a, _nan_fit(), 3.0, 1.0)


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
    views = [degrade_webcam(scene_cache.render(cam, floor), rng=rng) for cam in (left, right)]
    disp = matcher.disparity(views[0], views[1], max_disparity=search_range(params), refine=False, fill=False)
    fit = fit_frame(params, disp)
    assert not fit.ok or (abs(fit.height_cm - 10.0) <= 2.0 and abs(fit.pitch_deg - 15.0) <= 0.5), fit
