"""Geometry, rim disparity and stereo/table fusion on rendered rigs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from calibration_tables.table import build_table
from service import detect, fusion, render
from tests import daemon_scenes as scenes


@pytest.mark.parametrize("pitch, roll", [(0.0, 0.0), (20.0, 0.0), (35.0, 4.0), (12.0, -6.0)])
def test_geometry_projects_like_the_renderer(pitch, roll):
    left, _ = render.stereo_rig(f_px=400, baseline_cm=8, camera_height_cm=42, pitch_deg=pitch, roll_deg=roll)
    g = fusion.RigGeometry(400, left.cx, left.cy, 8, 42, pitch, roll)
    points = np.array([[0.0, 150.0, 0.0], [-40.0, 220.0, 10.0], [25.0, 90.0, 5.0]])
    u_r, v_r, z_r = left.project(points)
    u, v, z = g.world_to_pixel(points)
    np.testing.assert_allclose(np.c_[u, v, z], np.c_[u_r, v_r, z_r], atol=1e-6)
    floor = g.plane_point(u_r, v_r, 0.0)
    hits = points[:, 2] == 0.0
    np.testing.assert_allclose(floor[hits], points[hits], atol=1e-6)


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_floor_geometry_is_recovered_from_the_table(rig_index):
    setup = scenes.rig(rig_index)
    g, p = setup["geometry"], setup["params"]
    assert setup["fit_rms"] < 0.005
    assert g.height_cm == pytest.approx(p["camera_height_cm"], abs=0.5)
    assert g.pitch_deg == pytest.approx(p["pitch_deg"], abs=0.2)
    assert abs(g.roll_deg) < 0.2


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_rim_disparity_is_sub_pixel(rig_index):
    setup = scenes.rig(rig_index)
    rng = np.random.default_rng(20 + rig_index)
    f, b = setup["params"]["f_px"], setup["params"]["baseline_cm"]
    errors = []
    for centre in scenes.ball_positions(setup["left"], rng, right=setup["right"], n=12):
        left, right = scenes.render_pair(setup, [centre], rng)
        det = detect.detect_colour(left, [scenes.BALL_CLASS])[0]
        hsv_l, hsv_r = cv2.cvtColor(left, cv2.COLOR_BGR2HSV), cv2.cvtColor(right, cv2.COLOR_BGR2HSV)
        d, quality = fusion.rim_disparity(hsv_l, hsv_r, det, scenes.BALL_CLASS, max_disparity=160)
        true_d = f * b / setup["left"].to_camera(centre)[2]
        errors.append(abs(d - true_d))
        assert 0.0 < quality <= 1.0
    assert np.median(errors) < 0.25 and max(errors) < 0.8


def _estimate(setup, centre, rng, *, table=True, geometry=True):
    left, right = scenes.render_pair(setup, [centre], rng)
    det = detect.detect_colour(left, [scenes.BALL_CLASS])[0]
    hsv_l, hsv_r = cv2.cvtColor(left, cv2.COLOR_BGR2HSV), cv2.cvtColor(right, cv2.COLOR_BGR2HSV)
    d, _ = fusion.rim_disparity(hsv_l, hsv_r, det, scenes.BALL_CLASS, max_disparity=160)
    rows = det.bbox[3] - det.bbox[1]
    inputs = fusion.ObjectInputs(det, kind="ball", radius_cm=scenes.RADIUS_CM, disparity_px=d,
                                 sigma_d_px=max(0.12, 1.2 / math.sqrt(2 * rows)))
    p = setup["params"]
    return fusion.estimate_object(inputs, object_id=1, geometry=setup["geometry"] if geometry else None,
                                  focal_px=p["f_px"], baseline_cm=p["baseline_cm"], cx=setup["left"].cx,
                                  cy=setup["left"].cy, table=setup["table"] if table else None)


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_fused_distance_beats_either_alone(rig_index):
    setup = scenes.rig(rig_index)
    rng = np.random.default_rng(30 + rig_index)
    fused, stereo_only, sources = [], [], []
    for centre in scenes.ball_positions(setup["left"], rng, right=setup["right"], n=14):
        true = scenes.ground_distance_cm(centre)
        est = _estimate(setup, centre, np.random.default_rng(int(true)))
        alone = _estimate(setup, centre, np.random.default_rng(int(true)), table=False)
        fused.append(abs(100 * est.distance_m - true) / true)
        stereo_only.append(abs(100 * alone.distance_m - true) / true)
        sources.append(est.source)
        assert alone.source == "stereo" and alone.table_m is None
        assert math.isclose(math.hypot(est.forward_m, est.lateral_m), est.distance_m, rel_tol=1e-9)
        assert est.bearing_rad == pytest.approx(math.atan2(centre[0], centre[1]), abs=0.01)
        assert 0.0 <= est.confidence <= 1.0
    assert "fused" in sources
    assert np.median(fused) <= 0.01, f"fused median {100 * np.median(fused):.2f} %"
    assert np.median(fused) <= np.median(stereo_only) + 1e-4


def test_confidence_falls_with_distance_and_without_a_floor():
    setup = scenes.rig(2)
    rng = np.random.default_rng(1)
    near = _estimate(setup, np.array([0.0, 130.0, scenes.RADIUS_CM]), rng, table=False)
    far = _estimate(setup, np.array([0.0, 300.0, scenes.RADIUS_CM]), rng, table=False)
    assert near.confidence > far.confidence
    no_floor = _estimate(setup, np.array([0.0, 130.0, scenes.RADIUS_CM]), rng, table=False, geometry=False)
    assert no_floor.confidence < near.confidence and no_floor.source == "stereo"


def test_a_table_that_disagrees_is_outvoted():
    # a table built before the camera was remounted 12 cm higher: it no longer fits, stereo must win
    base = scenes.rig(1)
    setup = dict(base, table=base["table"], geometry=base["geometry"])
    p = dict(setup["params"], camera_height_cm=setup["params"]["camera_height_cm"] + 12.0)
    moved, _ = render.stereo_rig(width=scenes.WIDTH, height=scenes.HEIGHT, **p)
    spec = load_ribbon(PACKAGE_DIR / "scale2.toml")
    start = max(spec.start_cm, scenes.nearest_floor_cm(moved) + 5.0)
    view = render.render(moved, [render.Floor(seed=11, ribbon=render.Ribbon.from_spec(spec.to_dict(), start_cm=start))],
                         supersample=2)
    stale = dict(setup, table=build_table([view], spec, starts_cm=[start]))
    centre = np.array([5.0, 180.0, scenes.RADIUS_CM])
    good = _estimate(setup, centre, np.random.default_rng(2))
    bad = _estimate(stale, centre, np.random.default_rng(2))
    true = scenes.ground_distance_cm(centre)
    assert good.source == "fused"
    assert bad.table_m is not None and abs(100 * bad.table_m - true) / true > 0.1
    assert bad.source == "stereo" and bad.confidence < good.confidence
    assert abs(100 * bad.distance_m - true) / true < 0.03


def test_fit_floor_geometry_refuses_too_few_samples():
    with pytest.raises(ValueError, match="at least 6"):
        fusion.fit_floor_geometry(np.zeros((3, 3)), focal_px=300, cx=160, cy=120, baseline_cm=6)
    with pytest.raises(ValueError, match="N×3"):
        fusion.fit_floor_geometry(np.zeros((3, 2)), focal_px=300, cx=160, cy=120, baseline_cm=6)
    with pytest.raises(ValueError, match="height_cm"):
        fusion.RigGeometry(300, 160, 120, 6, -1.0, 10)
