"""The simulated rig: determinism, truth consistent with the images, motion, timing (reported)."""

from __future__ import annotations

import logging
import math
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.core.model import TruthObject
from service.sim.rig import SCALE2_RIBBON, SimRig
from service.sim.scene_renderer import sphere_bboxes

ROOT = Path(__file__).resolve().parents[3]
LOG = logging.getLogger(__name__)

# poses, seeds and ball counts the rig must handle (not tuned to the default one)
RIGS = {
    "default": dict(),
    "low-wide": dict(camera_height_cm=40.0, pitch_deg=15.0, yaw_deg=2.0, roll_deg=-2.0, balls=3, seed=4),
    "high-steep": dict(camera_height_cm=60.0, pitch_deg=25.0, yaw_deg=-2.0, roll_deg=2.0, balls=1, seed=9),
    "level-far": dict(camera_height_cm=50.0, pitch_deg=12.0, balls=4, seed=2, floor_style="wood"),
    "cut-top": dict(ball_view="lower-half", balls=2, seed=3),
}


@pytest.fixture(scope="module")
def rigs():
    return {name: SimRig(supersample=2, **kw) for name, kw in RIGS.items()}


def _silhouette_mask(cam, centre, radius):
    """Pixels whose centre ray hits the sphere (from the silhouette conic, not the renderer)."""
    c = cam.to_camera(centre)
    k_inv = np.linalg.inv(np.array([[cam.f_px, 0, cam.cx], [0, cam.f_px, cam.cy], [0, 0, 1.0]]))
    q = k_inv.T @ (np.outer(c, c) - (c @ c - radius**2) * np.eye(3)) @ k_inv
    vv, uu = np.mgrid[: cam.height, : cam.width]
    x = np.stack([uu, vv, np.ones_like(uu)], -1).astype(float)
    return np.einsum("...i,ij,...j->...", x, q, x) >= 0


def _orange(image):
    return cv2.inRange(cv2.cvtColor(image, cv2.COLOR_BGR2HSV), (5, 120, 70), (22, 255, 255)) > 0


def test_pairs_are_deterministic_and_seeded(rigs):
    rig = rigs["default"]
    a = rig.pair(17)
    b = rig.pair(17)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    for img in a[:2]:
        assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    again = SimRig(supersample=2).pair(17)  # a fresh rig with the same seed
    assert np.array_equal(a[0], again[0]) and a[2] == again[2]
    other = SimRig(supersample=2, seed=1).pair(17)
    assert other[2] != a[2] and not np.array_equal(other[0], a[0])
    assert not np.array_equal(rig.pair(18)[0], a[0])  # the noise and the balls change per frame


@pytest.mark.parametrize("name", list(RIGS))
def test_truth_matches_the_images(rigs, name):
    rig = rigs[name]
    left_cam, right_cam = rig.cameras
    assert len(rig.pair(0)[2]) == RIGS[name].get("balls", 2)
    for index in (0, 97, 401, 1234):
        left, right, truth = rig.pair(index)
        assert all(isinstance(o, TruthObject) and o.label == "ball" for o in truth)
        assert [o.id for o in truth] == list(range(1, len(truth) + 1))
        for image, cam in ((left, left_cam), (right, right_cam)):
            expected = np.zeros(image.shape[:2], bool)
            for o in truth:
                centre = np.array([o.x_cm, o.y_cm, o.radius_cm])
                expected |= _silhouette_mask(cam, centre, o.radius_cm)
                box = sphere_bboxes(cam, centre[None, :], o.radius_cm)[0]
                assert box[0] >= 0 and box[1] <= cam.width - 1 and box[3] <= cam.height - 1
                if rig.ball_view == "whole":  # wholly inside the image
                    assert box[2] >= 0
                else:  # the centre row at least
                    assert cam.project(centre)[1] >= 0
            found = _orange(image)
            # away from a 2 px band around the silhouettes (blur, JPEG chroma bleeding), the
            # orange pixels are exactly the balls' pixels
            kernel = np.ones((5, 5), np.uint8)
            grown = cv2.dilate(expected.astype(np.uint8), kernel) > 0
            core = cv2.erode(expected.astype(np.uint8), kernel) > 0
            assert (found & ~grown).sum() < 0.01 * expected.sum(), (name, index, "orange outside the balls")
            assert (core & ~found).sum() < 0.01 * expected.sum(), (name, index, "ball pixels missed")
            iou = (found & expected).sum() / (found | expected).sum()
            assert iou > 0.9, (name, index, iou)
        for o in truth:
            assert math.isclose(o.distance_m, math.hypot(o.x_cm, o.y_cm) / 100.0)
            assert 0.6 <= o.distance_m <= 4.0


@pytest.mark.parametrize("name", list(RIGS))
def test_balls_move_smoothly_and_never_touch(rigs, name):
    rig = rigs[name]
    pos = np.array([rig.ball_positions(i) for i in range(0, 30 * 120, 2)])  # 2 minutes, every 2nd frame
    step = np.linalg.norm(np.diff(pos, axis=0), axis=2)  # cm per 2 frames
    speed = step.max() * rig.fps / 2  # cm/s
    assert speed < 60.0, speed  # a slow roll
    assert step.min() >= 0.0 and np.all(pos.std(axis=0) > 1.0)  # every ball moves
    if pos.shape[1] > 1:
        gaps = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=3)
        gaps[:, range(pos.shape[1]), range(pos.shape[1])] = np.inf
        assert gaps.min() >= 2 * rig.radius_cm, gaps.min()


def test_lower_half_view_lets_balls_go_further(rigs):
    whole, cut = rigs["default"].ball_region()["y_cm"], rigs["cut-top"].ball_region()["y_cm"]
    assert cut[1] > whole[1] + 40
    cam = rigs["cut-top"].left_camera
    tops = [
        sphere_bboxes(cam, np.array([[o.x_cm, o.y_cm, o.radius_cm]]), o.radius_cm)[0, 2]
        for i in range(0, 30 * 120, 30)
        for o in rigs["cut-top"].truth(i)
    ]
    assert min(tops) < 0  # some frames do show a ball cut by the top edge


def test_ball_distance_range_follows_the_pose(rigs):
    # looking further up lets balls go further away; the requested range caps it
    near = rigs["default"].ball_region()["y_cm"]
    far = rigs["level-far"].ball_region()["y_cm"]
    assert far[1] > near[1] + 100
    capped = SimRig(supersample=1, pitch_deg=12.0, distance_range_m=(1.0, 2.0), balls=1, degrade=False)
    d = [capped.truth(i)[0].distance_m for i in range(0, 3000, 7)]
    assert 1.0 <= min(d) and max(d) <= 2.0
    with pytest.raises(ValueError, match="fit"):
        SimRig(supersample=1, balls=16)
    with pytest.raises(ValueError, match="index"):
        rigs["default"].pair(-1)


def test_ribbon_image_and_spec(rigs):
    rig = rigs["default"]
    spec = rig.ribbon_spec()
    assert set(spec) == {"start_cm", "width_cm", "first", "stripes_cm"}
    assert {k: spec[k] for k in ("width_cm", "first", "stripes_cm")} == {
        k: SCALE2_RIBBON[k] for k in ("width_cm", "first", "stripes_cm")
    }
    # laid where the left camera sees its near end (65 cm is below the default view's bottom row)
    cam = rig.left_camera
    assert spec["start_cm"] >= SCALE2_RIBBON["start_cm"] and spec["start_cm"] % 5 == 0
    near_v = cam.project(np.array([0.0, spec["start_cm"], 0.0]))[1]
    assert cam.height - 1 - 4 - 60 < near_v <= cam.height - 1 - 4  # in view, and not far from the bottom
    assert SimRig(supersample=1, balls=0, ribbon_start="spec").ribbon_spec()["start_cm"] == 65.0
    image = rig.ribbon_image()
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert _orange(image).sum() == 0  # no objects
    # the stripes are where projection puts them: sample the centre line between stripe edges
    edges = spec["start_cm"] + np.concatenate([[0.0], np.cumsum(spec["stripes_cm"])])
    mids = 0.5 * (edges[:-1] + edges[1:])
    u, v, _ = cam.project(np.column_stack([np.zeros_like(mids), mids, np.zeros_like(mids)]))
    grey = cv2.cvtColor(rig.ribbon_image(degrade=False), cv2.COLOR_BGR2GRAY)
    checked = 0
    for k in range(len(mids)):
        lo, hi = cam.project(np.array([[0.0, edges[k], 0.0], [0.0, edges[k + 1], 0.0]]))[1]
        if lo - hi < 4 or not (2 <= v[k] <= cam.height - 3):
            continue  # thinner than 4 rows or out of view
        white = (k % 2 == 0) == (spec["first"] == "white")
        value = grey[int(round(v[k])), int(round(u[k]))]
        assert (value > 170) if white else (value < 70), (k, value)
        checked += 1
    assert checked >= 10


def test_ribbon_is_the_printed_scale2_ribbon():
    path = ROOT / "calibration_tables" / "scale2.toml"
    if not path.exists():
        pytest.skip("calibration_tables/scale2.toml not in this checkout")
    printed = tomllib.loads(path.read_text())
    assert {k: printed[k] for k in SCALE2_RIBBON} == SCALE2_RIBBON


def test_intrinsics_and_calibration(rigs):
    rig = rigs["low-wide"]
    info = rig.intrinsics()
    assert info == dict(f_px=586.491, cx=159.5, cy=119.5, width=320, height=240, baseline_cm=16.0)
    # disparity of a truth ball's centre is f*B/z, z its depth in the left camera
    o = rig.truth(5)[0]
    centre = np.array([o.x_cm, o.y_cm, o.radius_cm])
    (ul, vl, zl), (ur, vr, _) = (cam.project(centre) for cam in rig.cameras)
    assert math.isclose(ul - ur, info["f_px"] * info["baseline_cm"] / zl) and math.isclose(vl, vr)
    try:
        from service.calib.calibration import ideal_calibration  # noqa: F401
    except ImportError:
        pytest.skip("service.calib.calibration.ideal_calibration not available")
    cal = rig.calibration()
    assert tuple(cal.image_size) == (320, 240)
    assert np.allclose(cal.M1, [[586.491, 0, 159.5], [0, 586.491, 119.5], [0, 0, 1]])


def test_pair_time_is_reported(rigs, capsys):
    # timings are noisy on a shared machine: report against OpenCV's StereoBM on the same pair
    cv2.setNumThreads(1)
    rig = rigs["low-wide"]
    left, right, _ = rig.pair(0)
    gl, gr = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    bm = cv2.StereoBM_create(numDisparities=64, blockSize=15)

    def median_ms(fn, n=40):
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            fn(i)
            times.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(times))

    pair_ms = median_ms(rig.pair)
    bm_ms = median_ms(lambda i: bm.compute(gl, gr))
    with capsys.disabled():
        print(
            f"\nsim pair: {pair_ms:.2f} ms median (3 balls, degraded); StereoBM 64x15 on it: {bm_ms:.2f} ms; "
            f"ratio {pair_ms / bm_ms:.2f}"
        )
    assert pair_ms < 100.0  # only a gross regression fails


@pytest.mark.parametrize("name", ["default", "low-wide"])
def test_table_built_from_the_ribbon_image_gives_the_truth(rigs, name):
    # end to end: the table builder measures the sim's ribbon image; looking up the image point
    # below each ball's centre gives its ground distance
    table_mod = pytest.importorskip("calibration_tables.table")
    ribbon_mod = pytest.importorskip("calibration_tables.ribbon")
    rig = rigs[name]
    table = table_mod.build_table([rig.ribbon_image()], ribbon_mod.ribbon_from_dict(rig.ribbon_spec()), camera_id="sim")
    errors = []
    for index in range(0, 3000, 100):
        for o in rig.truth(index):
            u, v, _ = rig.left_camera.project(np.array([o.x_cm, o.y_cm, 0.0]))
            found = table.lookup(float(u), float(v))
            assert found is not None, (index, o)
            errors.append(abs(found[2] / 100.0 - o.distance_m) / o.distance_m)
    assert np.median(errors) < 0.005 and max(errors) < 0.02, (np.median(errors), max(errors))


def test_right_view_row_shift():
    # a residual vertical misalignment of the right camera, sub-pixel, content moving down
    plain = SimRig(supersample=1, degrade=False, balls=1)
    shifted = SimRig(supersample=1, degrade=False, balls=1, row_shift_px=0.5)
    l0, r0, t0 = plain.pair(12)
    l1, r1, t1 = shifted.pair(12)
    assert np.array_equal(l0, l1) and t0 == t1
    expected = (r0[:-1].astype(float) + r0[1:]) / 2  # row v + 1 now holds (v + (v+1)) / 2
    assert np.abs(r1[1:].astype(float) - expected).max() <= 1.0


@pytest.mark.parametrize("name", ["default", "low-wide"])
def test_motion_is_periodic_over_the_loop(rigs, name):
    rig = rigs[name]
    n = rig.loop_frames
    assert n == 600  # 20 s at 30 fps
    k = 137
    left, right, truth = rig.pair(k)
    left2, right2, truth2 = rig.pair(k + 2 * n)
    assert np.array_equal(left, left2) and np.array_equal(right, right2)
    assert [o.distance_m for o in truth] == pytest.approx([o.distance_m for o in truth2], abs=1e-9)
    # nothing jumps at the wrap: the step from the loop's last frame to its first is an ordinary one
    pos = np.array([rig.ball_positions(i) for i in range(n - 3, n + 3)])
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=2)
    ordinary = np.linalg.norm(rig.ball_positions(n // 2 + 1) - rig.ball_positions(n // 2), axis=1)
    assert steps.max() * rig.fps < 60.0 and steps.max() < ordinary.max() + 1.0


def test_aperiodic_without_a_loop():
    rig = SimRig(supersample=1, loop_s=None, degrade=False)
    assert rig.loop_frames is None
    assert not np.allclose(rig.ball_positions(600), rig.ball_positions(0))
    with pytest.raises(ValueError, match="loop_s"):
        SimRig(supersample=1, loop_s=0.0)
