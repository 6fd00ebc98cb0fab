"""Sector scan: obstacles standing on a rendered floor, the floor itself never an obstacle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.calib.calibration import ideal_calibration
from service.core.model import StereoPair
from service.daemon.processor import FrameProcessor
from service.fusion import sectors
from service.sim import render
from service.sim.degrade import degrade_webcam
from tests.support import daemon_scenes as scenes
from tests.support import scene_cache


def _processor(setup, count=16):
    p = setup["params"]
    return FrameProcessor(
        setup["calibration"],
        classes=(),
        geometry=setup["geometry"],
        table=setup["table"],
        max_disparity=min(160, int(p["f_px"] * p["baseline_cm"] / 60.0) + 2),
        sector_count=count,
    )


def _board(x_cm, y_cm, width_cm=40.0, height_cm=40.0, seed=3):
    """A textured box face standing on the floor, facing the camera."""
    return render.TexturedPlane(
        centre_cm=[x_cm, y_cm, height_cm / 2],
        normal=[0.0, -1.0, 0.0],
        axis_u=[1.0, 0.0, 0.0],
        size_cm=(width_cm, height_cm),
        seed=seed,
        texel_cm=0.4,
        contrast=0.45,
    )


def _scan(setup, primitives, rng):
    cams = (setup["left"], setup["right"])

    def make():  # the views, kept between runs (tests/support/scene_cache.py)
        return [degrade_webcam(render.render(cam, primitives, supersample=2), rng=rng) for cam in cams]

    views = scene_cache.cached("sector views", (cams, primitives), make, code=("service.sim.degrade",), rng=rng)
    return _processor(setup).process(StereoPair(views[0], views[1], 0, 0, 0)).scan


@pytest.mark.parametrize("rig_index", [1, 2])
def test_the_bare_floor_is_not_an_obstacle(rig_index):
    setup = scenes.rig(rig_index)
    scan = _scan(setup, [render.Floor(style="carpet", seed=8)], np.random.default_rng(1))
    assert scan.count == 16
    # the textured floor seen, nothing on it: clear (+inf; NaN was "nothing seen" before issue 11)
    assert np.isposinf(scan.distances_cm).mean() >= 14 / 16  # at most a stray sector


@pytest.mark.parametrize("rig_index, x, y", [(1, 0.0, 150.0), (1, 40.0, 200.0), (2, -30.0, 180.0)])
def test_a_box_shows_in_the_sectors_it_covers(rig_index, x, y):
    setup = scenes.rig(rig_index)
    scan = _scan(setup, [render.Floor(style="carpet", seed=8), _board(x, y)], np.random.default_rng(2))
    centre = math.atan2(x, y)
    k = int(math.floor((centre - (scan.first_bearing_rad - 0.5 * scan.step_rad)) / scan.step_rad))
    nearest = np.nanmin(scan.distances_cm[max(0, k - 1) : k + 2])
    true = math.hypot(x, y)
    assert nearest == pytest.approx(true, rel=0.08)
    # far from the box the sectors see the bare floor: clear
    away = [i for i in range(scan.count) if abs(i - k) > 3]
    assert np.isposinf(scan.distances_cm[away]).mean() >= 0.8


def test_layout_spans_the_field_of_view():
    setup = scenes.rig(1)
    g = setup["geometry"]
    first, step = sectors.sector_layout(g, (240, 320), 16)
    lo, hi = sectors.field_of_view(g, (240, 320))
    assert first - step / 2 == pytest.approx(lo) and first + 15.5 * step == pytest.approx(hi)
    assert lo == pytest.approx(-math.atan(160 / g.focal_px), abs=0.02)  # level-ish rig: the lens's half angle


def test_sector_scan_takes_the_kth_nearest_and_the_detected_objects():
    X = np.array([0.0, 0.0, 0.0, 50.0])
    Y = np.array([100.0, 120.0, 400.0, 100.0])
    scan = sectors.sector_scan(
        X,
        Y,
        first_bearing_rad=-0.3,
        step_rad=0.2,
        count=4,
        max_distance_cm=300.0,
        min_points=2,
        extra=[(90.0, 0.3), (500.0, 0.0), (80.0, 0.5)],
    )
    # sectors: [-0.4, -0.2), [-0.2, 0), [0, 0.2), [0.2, 0.4) rad
    assert scan.distances_cm[2] == pytest.approx(120.0)  # second nearest of 100, 120 (400 is too far)
    assert math.isnan(scan.distances_cm[0]) and math.isnan(scan.distances_cm[1])
    assert scan.distances_cm[3] == pytest.approx(
        90.0
    )  # a detected object counts alone; beyond the view (0.46, 0.5 rad) nothing
    with pytest.raises(ValueError):
        sectors.sector_scan(X, Y, first_bearing_rad=0, step_rad=0, count=4, max_distance_cm=1)
    with pytest.raises(ValueError):
        sectors.sector_layout(setup_geometry(), (240, 320), 0)


def test_a_block_straddling_two_sectors_of_its_object_counts_in_both():
    """With ``spans_rad`` a point also counts in a neighbouring sector its measured window overlaps
    when that sector shows its object (its group) too: a box's nearest corner at a sector's edge
    is in both; a sector that shows nothing of it stays as it was (issue 11)."""
    # sectors: [-0.4, -0.2), [-0.2, 0), [0, 0.2), [0.2, 0.4) rad
    X = np.array([1.0, 2.0, -10.0, -12.0, 50.0])  # bearings 0.01, 0.02 (sector 2), -0.1, -0.1 (1), 0.46
    Y = np.array([100.0, 100.0, 100.0, 120.0, 100.0])
    kw = dict(first_bearing_rad=-0.3, step_rad=0.2, count=4, max_distance_cm=300.0, min_points=2)
    own = sectors.sector_scan(X, Y, **kw)
    assert own.distances_cm[1] == pytest.approx(math.hypot(12.0, 120.0))
    spans = (np.arctan2(X, Y) - 0.015, np.arctan2(X, Y) + 0.015)
    one = sectors.sector_scan(X, Y, spans_rad=spans, groups=np.array([0, 0, 0, 0, 1]), **kw)
    # the first point's window reaches sector 1, which shows its object: it counts there too
    assert one.distances_cm[1] == pytest.approx(math.hypot(10.0, 100.0))
    assert one.distances_cm[2] == pytest.approx(math.hypot(2.0, 100.0))
    assert math.isnan(one.distances_cm[0]) and math.isnan(one.distances_cm[3])
    # another object in sector 1: nothing lent across
    two = sectors.sector_scan(X, Y, spans_rad=spans, groups=np.array([0, 0, 1, 1, 2]), **kw)
    np.testing.assert_array_equal(two.distances_cm, own.distances_cm)
    with pytest.raises(ValueError):
        sectors.sector_scan(X, Y, spans_rad=spans, **kw)  # needs the groups
    with pytest.raises(ValueError):
        sectors.sector_scan(X, Y, spans_rad=(spans[0][:2], spans[1]), groups=np.zeros(5, int), **kw)


def setup_geometry():
    cal = ideal_calibration(f_px=300, baseline_cm=6, width=320, height=240)
    from service.core.geometry import RigGeometry

    return RigGeometry.from_rectification(cal.rectification(), height_cm=30, pitch_deg=10)


# --------------------------------------------------------------------------------------------
# The compiled kernels against the numpy code they replaced (tests/oracles/sectors_reference.py)


def _geometries():
    from service.core.geometry import RigGeometry

    return [scenes.rig(i)["geometry"] for i in range(len(scenes.RIGS))] + [
        RigGeometry(350.0, 161.0, 118.5, 8.0, 40.0, 5.0, 3.0)
    ]


@pytest.mark.parametrize("gi", range(4))
def test_obstacle_points_equal_the_reference(gi):
    from tests.oracles.sectors_reference import obstacle_points_reference

    g = _geometries()[gi]
    shape = (240, 320)
    floor = g.floor_disparity(shape)
    rng = np.random.default_rng(60 + gi)
    kept = 0
    for trial in range(30):
        n = int(rng.integers(0, 600))
        u = rng.uniform(-5, 325, n)
        v = rng.uniform(-5, 245, n)
        if trial % 3 == 0:  # the pipeline's grid: float32 pixel centres
            u, v = np.rint(u).astype(np.float32), np.rint(v).astype(np.float32)
        ui = np.clip(np.rint(u).astype(int), 0, 319)
        vi = np.clip(np.rint(v).astype(int), 0, 239)
        # around the floor's disparity (the margin's edge), well above it, and invalid values
        d = (floor[vi, ui] * rng.uniform(0.8, 1.6, n) + rng.uniform(-1, 3, n)).astype(np.float32)
        d[rng.random(n) < 0.05] = np.nan
        d[rng.random(n) < 0.03] = 0.0
        kwargs = (
            {} if trial % 2 else dict(floor_margin_px=0.5, floor_margin_rel=0.1, min_height_cm=1.0, max_height_cm=60.0)
        )
        fast = sectors.obstacle_points(u, v, d, g, shape, **kwargs)
        ref = obstacle_points_reference(u, v, d, g, shape, **kwargs)
        for a, b in zip(fast, ref):
            assert a.dtype == b.dtype == np.float64
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
        kept += ref[0].size
    assert kept > 500


def test_sector_scan_equals_the_reference():
    from tests.oracles.sectors_reference import sector_scan_reference

    rng = np.random.default_rng(61)
    known = 0
    for trial in range(200):
        n = int(rng.integers(0, 400))
        X = rng.uniform(-300, 300, n)
        Y = rng.uniform(-50, 500, n)
        count = int(rng.integers(1, 40))
        step = float(rng.uniform(0.01, 0.2))
        first = float(rng.uniform(-1.2, 0.2))
        extra = [(float(rng.uniform(20, 700)), float(rng.uniform(-1.5, 1.5))) for _ in range(int(rng.integers(0, 4)))]
        kwargs = dict(
            first_bearing_rad=first,
            step_rad=step,
            count=count,
            max_distance_cm=float(rng.uniform(100, 600)),
            min_points=int(rng.integers(1, 5)),
            extra=extra,
        )
        fast = sectors.sector_scan(X, Y, **kwargs)
        ref = sector_scan_reference(X, Y, **kwargs)
        assert (fast.first_bearing_rad, fast.step_rad, fast.count) == (ref.first_bearing_rad, ref.step_rad, ref.count)
        np.testing.assert_allclose(fast.distances_cm, ref.distances_cm, rtol=1e-12, equal_nan=True)
        known += int(np.isfinite(ref.distances_cm).sum())
    assert known > 1000


def test_the_clear_and_too_close_marks_equal_numpys():
    from tests.oracles.sectors_reference import marks_reference

    rng = np.random.default_rng(67)
    marked = 0
    for trial in range(300):
        n = int(rng.integers(0, 200))
        X, Y = rng.uniform(-300, 300, n), rng.uniform(-50, 500, n)
        count, step, first = int(rng.integers(1, 40)), float(rng.uniform(0.01, 0.2)), float(rng.uniform(-1.2, 0.2))
        kwargs = dict(first_bearing_rad=first, step_rad=step, count=count, max_distance_cm=float(rng.uniform(100, 600)))
        kwargs["min_points"] = int(rng.integers(1, 5))

        def bearings():
            b = rng.uniform(-1.6, 1.6, int(rng.integers(0, 300)))
            b[rng.random(b.size) < 0.05] = np.nan
            b[rng.random(b.size) < 0.02] = np.inf
            return b if trial % 7 else None

        seen, near = bearings(), bearings()
        plain = sectors.sector_scan(X, Y, **kwargs).distances_cm
        got = sectors.sector_scan(X, Y, seen_bearings=seen, too_close_bearings=near, **kwargs).distances_cm
        want = marks_reference(plain, first - 0.5 * step, step, count, kwargs["min_points"], seen, near)
        assert got.tobytes() == want.tobytes()
        marked += int(np.isinf(want).sum())
    assert marked > 500
