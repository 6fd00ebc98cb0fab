"""Geometry, rim disparity and stereo/table fusion on rendered rigs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from calibration_tables.table import build_table
from service.core.model import Detection
from service.detect import colour as detect
from service.detect.classes import ColourClass
from service.fusion import estimate as fusion
from service.sim import render
from tests.support import daemon_scenes as scenes
from tests.support import scene_cache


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
    inputs = fusion.ObjectInputs(
        det, kind="ball", radius_cm=scenes.RADIUS_CM, disparity_px=d, sigma_d_px=max(0.12, 1.2 / math.sqrt(2 * rows))
    )
    p = setup["params"]
    return fusion.estimate_object(
        inputs,
        object_id=1,
        geometry=setup["geometry"] if geometry else None,
        focal_px=p["f_px"],
        baseline_cm=p["baseline_cm"],
        cx=setup["left"].cx,
        cy=setup["left"].cy,
        table=setup["table"] if table else None,
    )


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
    view = scene_cache.render(
        moved, [render.Floor(seed=11, ribbon=render.Ribbon.from_spec(spec.to_dict(), start_cm=start))], supersample=2
    )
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


# --------------------------------------------------------------------------------------------
# The fast paths against the computations they replaced (tests/oracles/fusion_reference.py)

# Classes for the membership tables: the default orange, a hue range that wraps through 0
# (red), two boxes (orange or yellow), a narrow one.
_CLASSES = (
    scenes.BALL_CLASS,
    ColourClass(label="red", hsv_ranges=(((170, 100, 60), (8, 255, 255)),), kind="ball"),
    ColourClass(label="duo", hsv_ranges=(((4, 140, 50), (14, 255, 255)), ((22, 90, 80), (34, 220, 255))), kind="ball"),
    ColourClass(label="narrow", hsv_ranges=(((100, 200, 200), (101, 210, 210)),), kind="post"),
)


def _random_hsv(rng, shape=(240, 320)):
    """HSV images with every value represented: uniform noise, and values near the class boxes."""
    hsv = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    near = rng.random(shape) < 0.5
    hsv[..., 0][near] = rng.integers(0, 40, int(near.sum()))  # hues around orange/red/yellow
    hsv[..., 0] %= 180  # OpenCV's 8-bit hue range
    return hsv


@pytest.mark.parametrize("klass", _CLASSES, ids=lambda c: c.label)
def test_membership_kernel_equals_colour_membership(klass):
    from service.fusion import kernels as fusion_kernels

    rng = np.random.default_rng(7)
    luts = fusion._lut_array(klass)
    for _ in range(20):
        hsv = _random_hsv(rng)
        y0, x0 = int(rng.integers(0, 200)), int(rng.integers(0, 280))
        y1, x1 = y0 + int(rng.integers(1, 240 - y0 + 1)), x0 + int(rng.integers(1, 320 - x0 + 1))
        out = np.empty((y1 - y0, x1 - x0), np.float32)
        fusion_kernels._membership(hsv, luts, y0, y1, x0, x1, out)
        np.testing.assert_array_equal(out, fusion.colour_membership(hsv[y0:y1, x0:x1], klass))


def test_rim_costs_equal_match_template():
    # the kernel's SSD is exact; matchTemplate's float32 result agrees to its rounding
    from service.fusion import kernels as fusion_kernels

    rng = np.random.default_rng(8)
    for trial in range(40):
        klass = _CLASSES[trial % len(_CLASSES)]
        hsv_l, hsv_r = _random_hsv(rng), _random_hsv(rng)
        h, w = int(rng.integers(3, 120)), int(rng.integers(3, 150))
        d_lo = int(rng.integers(0, 40))
        d_hi = d_lo + int(rng.integers(3, 60))
        x0 = int(rng.integers(d_hi - 1, 320 - w + 1)) if d_hi - 1 <= 320 - w else None
        if x0 is None:
            continue
        y0 = int(rng.integers(0, 240 - h + 1))
        costs = fusion_kernels.rim_costs(hsv_l, hsv_r, fusion._lut_array(klass), y0, y0 + h, x0, x0 + w, d_lo, d_hi)
        left_m = fusion.colour_membership(hsv_l[y0 : y0 + h, x0 : x0 + w], klass)
        strip = fusion.colour_membership(hsv_r[y0 : y0 + h, x0 - d_hi + 1 : x0 + w - d_lo], klass)
        exact = np.array(
            [
                np.sum((strip[:, d_hi - 1 - d : d_hi - 1 - d + w].astype(np.int64) - left_m) ** 2)
                for d in range(d_lo, d_hi)
            ],
            np.float64,
        )
        np.testing.assert_array_equal(costs, exact)
        ref = cv2.matchTemplate(strip, left_m, cv2.TM_SQDIFF)[0, ::-1].astype(np.float64)
        np.testing.assert_allclose(costs, ref, rtol=1e-5, atol=1e-5 * max(1.0, float(ref.max())))


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_rim_disparity_equals_the_reference(rig_index):
    # rendered balls across the view, searched over the full range and over narrow windows around
    # the truth (the daemon's floor prediction): same disparity to 1e-4 px, same quality to 1e-4
    from tests.oracles.fusion_reference import rim_disparity_reference

    setup = scenes.rig(rig_index)
    rng = np.random.default_rng(40 + rig_index)
    f, b = setup["params"]["f_px"], setup["params"]["baseline_cm"]
    compared = 0
    for centre in scenes.ball_positions(setup["left"], rng, right=setup["right"], n=10):
        left, right = scenes.render_pair(setup, [centre], rng)
        dets = detect.detect_colour(left, [scenes.BALL_CLASS])
        assert dets
        hsv_l, hsv_r = cv2.cvtColor(left, cv2.COLOR_BGR2HSV), cv2.cvtColor(right, cv2.COLOR_BGR2HSV)
        true_d = f * b / setup["left"].to_camera(centre)[2]
        ranges = [
            (0, 160),
            (int(true_d / 1.35) - 1, int(math.ceil(true_d * 1.35)) + 2),
            (int(true_d) - 2, int(true_d) + 3),
            (int(true_d) + 2, int(true_d) + 9),
        ]  # the last misses
        for lo, hi in ranges:
            for margin in (3, 0, 6):
                kwargs = dict(min_disparity=max(0, lo), max_disparity=hi, margin_px=margin)
                fast = fusion.rim_disparity(hsv_l, hsv_r, dets[0], scenes.BALL_CLASS, **kwargs)
                ref = rim_disparity_reference(hsv_l, hsv_r, dets[0], scenes.BALL_CLASS, **kwargs)
                assert math.isnan(fast[0]) == math.isnan(ref[0]), (kwargs, fast, ref)
                if not math.isnan(ref[0]):
                    assert fast[0] == pytest.approx(ref[0], abs=1e-4)
                    compared += 1
                assert fast[1] == pytest.approx(ref[1], abs=1e-4)
    assert compared >= 60


def test_rim_disparity_checks_its_images():
    det = Detection(label="ball", bbox=(100, 100, 120, 120), u=110.0, v=110.0, contact_v=120.0)
    hsv = np.zeros((240, 320, 3), np.uint8)
    with pytest.raises(ValueError, match="right_hsv must be an H×W×3 uint8"):
        fusion.rim_disparity(hsv, hsv[..., 0], det, scenes.BALL_CLASS, max_disparity=40)
    with pytest.raises(ValueError, match="one shape"):
        fusion.rim_disparity(hsv, hsv[:200], det, scenes.BALL_CLASS, max_disparity=40)
    with pytest.raises(ValueError, match="left_hsv must be an H×W×3 uint8"):
        fusion.rim_disparity(hsv.astype(np.float32), hsv, det, scenes.BALL_CLASS, max_disparity=40)


def _geometries():
    rect_rotation = cv2.Rodrigues(np.array([0.01, -0.02, 0.015]))[0]
    return [
        fusion.RigGeometry(300.0, 160.0, 120.0, 6.0, 30.0, 10.0),
        fusion.RigGeometry(420.0, 158.3, 121.7, 10.0, 50.0, 18.0, 3.0),
        fusion.RigGeometry(586.491, 161.2, 118.9, 16.0, 75.0, 24.0, -5.0, rect_rotation),
        fusion.RigGeometry(350.0, 160.0, 120.0, 8.0, 40.0, -4.0),
    ]  # looking up a little


@pytest.mark.parametrize("g", _geometries(), ids=lambda g: f"pitch{g.pitch_deg:g}")
def test_one_point_geometry_equals_the_array_methods(g):
    rng = np.random.default_rng(9)
    u = rng.uniform(-50, 370, 400)
    v = rng.uniform(-50, 290, 400)
    rays = g.rays(u, v)
    for z_world in (0.0, 8.0, 45.0):
        planes = g.plane_point(u, v, z_world)
        for i in range(u.size):
            np.testing.assert_allclose(g.ray_point(u[i], v[i]), rays[i], rtol=1e-12, atol=1e-12)
            p = g.plane_point_at(float(u[i]), float(v[i]), z_world)
            if np.all(np.isfinite(planes[i])):
                np.testing.assert_allclose(p, planes[i], rtol=1e-10, atol=1e-9)
            else:
                assert p is None
    cam = np.c_[rng.uniform(-100, 100, 200), rng.uniform(-50, 80, 200), rng.uniform(1, 500, 200)]
    world = g.camera_to_world(cam)
    pu, pv, pz = g.world_to_pixel(world)
    for i in range(len(cam)):
        np.testing.assert_allclose(g.camera_to_world_point(*cam[i]), world[i], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(g.world_to_pixel_point(*world[i]), (pu[i], pv[i], pz[i]), rtol=1e-10, atol=1e-9)


def test_table_point_lookup_equals_lookup_many():
    table = scenes.rig(1)["table"]
    rng = np.random.default_rng(10)
    w, h = table.image_size
    u = np.r_[rng.uniform(-2, w + 1, 3000), np.arange(w, dtype=float), np.full(5, np.nan), [0.0, w - 1.0, 0.5, w - 1.5]]
    v = np.r_[rng.uniform(-2, h + 1, 3000), np.full(w, h - 1.0), np.arange(5.0), [0.0, h - 1.0, h - 0.5, 2.5]]
    u[:300] = np.round(u[:300] * 2) / 2  # half pixels: rounding to the nearest valid pixel
    v[:300] = np.round(v[:300] * 2) / 2
    _, _, ref = table.lookup_many(u, v)
    fast = fusion.table_distances(table, u, v)
    ref = [float(d) if np.isfinite(d) and d > 0 else math.nan for d in ref]
    assert sum(math.isfinite(d) for d in ref) > 1000
    np.testing.assert_allclose(fast, ref, rtol=1e-12, equal_nan=True)


def _random_inputs(rng, setup):
    """ObjectInputs across the view: balls with and without a known radius, posts, obstacles,
    unmeasured disparities, objects off the floor."""
    p = setup["params"]
    f, b = p["f_px"], p["baseline_cm"]
    kind = ["ball", "ball", "post", "obstacle", "blob"][int(rng.integers(0, 5))]
    u, v = rng.uniform(-10, 330), rng.uniform(-10, 250)
    r = rng.uniform(3, 60)
    bbox = (int(u - r), int(v - r), int(u + r) + 1, int(v + r) + 1)
    det = Detection(
        label=kind, bbox=bbox, u=float(u), v=float(v), contact_v=float(v + r), score=float(rng.uniform(0, 1.2))
    )
    z = rng.uniform(40, 600)
    d = f * b / z if rng.random() > 0.15 else (math.nan if rng.random() > 0.5 else -1.0)
    radius = [None, scenes.RADIUS_CM, 0.0][int(rng.integers(0, 3))] if kind == "ball" else None
    return fusion.ObjectInputs(
        det,
        kind=kind,
        radius_cm=radius,
        on_floor=bool(rng.random() > 0.1),
        disparity_px=d,
        sigma_d_px=float(rng.uniform(0.1, 1.0)),
        detection_quality=det.score,
    )


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_estimate_object_equals_the_reference(rig_index):
    from tests.oracles.fusion_reference import estimate_object_reference

    setup = scenes.rig(rig_index)
    p = setup["params"]
    rng = np.random.default_rng(50 + rig_index)
    sources = set()
    for trial in range(600):
        inputs = _random_inputs(rng, setup)
        geometry = setup["geometry"] if trial % 7 else None
        table = setup["table"] if trial % 5 else None
        kwargs = dict(
            object_id=trial,
            geometry=geometry,
            focal_px=p["f_px"],
            baseline_cm=p["baseline_cm"],
            cx=setup["left"].cx,
            cy=setup["left"].cy,
            table=table,
        )
        fast = fusion.estimate_object(inputs, **kwargs)
        ref = estimate_object_reference(inputs, **kwargs)
        assert (fast is None) == (ref is None)
        if ref is None:
            continue
        sources.add(ref.source)
        assert (fast.id, fast.label, fast.source) == (ref.id, ref.label, ref.source)
        for name in (
            "distance_m",
            "bearing_rad",
            "forward_m",
            "lateral_m",
            "u",
            "v",
            "confidence",
            "range_m",
            "stereo_m",
            "table_m",
        ):
            a, b = getattr(fast, name), getattr(ref, name)
            assert (a is None) == (b is None), name
            if b is not None:
                assert a == pytest.approx(b, rel=1e-9, abs=1e-12), name
    assert sources == {"stereo", "table", "fused"}
