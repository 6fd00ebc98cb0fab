"""Depth: z = f·B/d, the distance–disparity regression, ROI measurement, and the depth target.

The depth target (rendered fronto-parallel boards under webcam conditions) is at the bottom;
the helpers that render and measure the boards live in ``bench/bench_depth.py`` so that the test
and the by-hand benchmark measure exactly the same thing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.fusion.depth import RoiMeasurement, depth_from_disparity, measure_roi, nearest_measurable_cm, parse_roi
from service.fusion.regression import DistanceRegression, fit_distance_regression

F_PX = 586.491  # the CBMA paper's webcams (Table 3)
B_CM = 16.0
W, H = 320, 240
CX, CY = (W - 1) / 2, (H - 1) / 2


# ---------------------------------------------------------------------------------------------
# z = f·B/d
# ---------------------------------------------------------------------------------------------


def test_depth_from_disparity_known_values():
    d = np.array([313.0, 77.0, 23.46, 1.0])
    z = depth_from_disparity(d, focal_px=F_PX, baseline_cm=B_CM)
    np.testing.assert_allclose(z, F_PX * B_CM / d, rtol=1e-12)
    # the CBMA paper's Table 3, point A: d = 77 px → 121.887 cm
    assert depth_from_disparity(77, focal_px=F_PX, baseline_cm=B_CM) == pytest.approx(121.868, abs=0.02)
    assert isinstance(depth_from_disparity(40.0, focal_px=F_PX, baseline_cm=B_CM), float)


def test_depth_from_disparity_invalid_is_nan_and_shape_kept():
    d = np.array([[0.0, -3.0], [np.nan, 10.0]], dtype=np.float32)
    z = depth_from_disparity(d, focal_px=F_PX, baseline_cm=B_CM)
    assert z.shape == (2, 2) and z.dtype == np.float64
    assert np.isnan(z[0, 0]) and np.isnan(z[0, 1]) and np.isnan(z[1, 0])
    assert z[1, 1] == pytest.approx(F_PX * B_CM / 10)
    assert math.isnan(depth_from_disparity(0, focal_px=F_PX, baseline_cm=B_CM))
    assert math.isnan(depth_from_disparity(np.inf, focal_px=F_PX, baseline_cm=B_CM))


@pytest.mark.parametrize("focal, baseline", [(0, 16), (-1, 16), (586, 0), (float("nan"), 16), ("x", 16)])
def test_depth_from_disparity_bad_rig(focal, baseline):
    with pytest.raises(ValueError, match="focal_px|baseline_cm"):
        depth_from_disparity(10.0, focal_px=focal, baseline_cm=baseline)


# ---------------------------------------------------------------------------------------------
# Regression
# ---------------------------------------------------------------------------------------------

DISTANCES = np.arange(40.0, 401.0, 20.0)


def _samples(seed, *, offset_px=0.0, noise_px=0.05, repeats=4):
    """Measured disparities of a matcher with a constant offset (e.g. a principal point mismatch)."""
    rng = np.random.default_rng(seed)
    z = np.repeat(DISTANCES, repeats)
    d = F_PX * B_CM / z + offset_px + noise_px * rng.standard_normal(z.size)
    return d, z


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("offset_px", [1.5, 4.0])
def test_regression_recovers_known_curve(seed, offset_px):
    # z(d) = f·B / (d − offset): not f·B/d, and not a polynomial in d either
    d, z = _samples(seed, offset_px=offset_px)
    reg = fit_distance_regression(d, z)
    zz = np.linspace(45.0, 395.0, 71)
    truth_d = F_PX * B_CM / zz + offset_px
    rel = np.abs(reg.predict(truth_d) / zz - 1.0)
    assert np.median(rel) < 0.002 and rel.max() < 0.01
    # the bare z = f·B/d would be off by up to offset/d_min
    bare = np.abs(depth_from_disparity(truth_d, focal_px=F_PX, baseline_cm=B_CM) / zz - 1.0)
    assert bare.max() > 0.05
    assert reg.order >= 2  # an offset needs curvature in 1/d
    assert reg.n_samples == z.size and reg.folds == 5


def test_regression_order_choice_by_cross_validation():
    # exactly first order in 1/d (z = f·B/d) with noise: order 1 kept in most seeds, and whenever
    # a higher order is kept its CV RMSE is within a few % of order 1's (the one-SE rule)
    chosen = []
    for seed in range(20):
        d, z = _samples(seed, offset_px=0.0)
        reg = fit_distance_regression(d, z)
        chosen.append(reg.order)
        assert set(reg.cv_rmse_cm) == set(range(1, 7))
        best = min(v for v in reg.cv_rmse_cm.values() if v is not None)
        assert reg.cv_rmse_cm[reg.order] <= 1.1 * best
    assert chosen.count(1) >= 16
    # a strong offset: order 1 is clearly worse by CV, and is not kept
    d, z = _samples(0, offset_px=4.0)
    reg = fit_distance_regression(d, z)
    assert reg.cv_rmse_cm[1] > 3 * reg.cv_rmse_cm[reg.order]
    assert reg.order > 1


def test_regression_in_disparity_not_inverse_is_worse():
    # why the parametrisation is in 1/d: the paper's polynomial in d on the same samples
    d, z = _samples(3, offset_px=1.5)
    reg = fit_distance_regression(d, z)
    zz = np.linspace(45.0, 395.0, 71)
    truth_d = F_PX * B_CM / zz + 1.5
    ours = np.abs(reg.predict(truth_d) / zz - 1.0).max()
    in_d = np.polynomial.Polynomial.fit(d, z, reg.order)
    theirs = np.abs(in_d(truth_d) / zz - 1.0).max()
    assert ours < theirs / 3


def test_regression_round_trip_and_report():
    d, z = _samples(1, offset_px=1.5)
    reg = fit_distance_regression(d, z)
    data = reg.to_dict()
    assert data["kind"] == "polynomial-inverse-disparity" and data["order"] == reg.order
    back = DistanceRegression.from_dict(data)
    probe = np.array([10.0, 25.0, 60.0, 240.0, 500.0, 0.0, np.nan])
    np.testing.assert_array_equal(back.predict(probe), reg.predict(probe))
    assert back.cv_rmse_cm == reg.cv_rmse_cm and back.domain == reg.domain
    report = reg.report(d, z)
    assert [row["distance_cm"] for row in report.rows] == list(DISTANCES)
    assert all(row["samples"] == 4 for row in report.rows)
    assert report.rmse_cm == pytest.approx(reg.rmse_cm)
    assert 0 < report.mean_rel_error_pct <= report.max_rel_error_pct < 1.0
    table = report.format_table()
    assert "RMSE" in table and len(table.splitlines()) == len(DISTANCES) + 2


def test_regression_stored_in_calibration_file(tmp_path):
    calibration = pytest.importorskip("service.calib.calibration")
    d, z = _samples(2, offset_px=1.5)
    reg = fit_distance_regression(d, z)
    cal = calibration.ideal_calibration(f_px=F_PX, baseline_cm=B_CM, width=W, height=H)
    path = tmp_path / "rig.yaml"
    calibration.save_calibration(cal.replace(regression=reg.to_dict()), path)
    loaded = calibration.load_calibration(path)
    back = DistanceRegression.from_dict(loaded.regression)
    np.testing.assert_allclose(back.predict(d), reg.predict(d), rtol=1e-12)
    assert back.order == reg.order


def test_regression_prediction_outside_range_is_continuous_and_monotone():
    d, z = _samples(4, offset_px=1.5)
    reg = fit_distance_regression(d, z)
    d_min, d_max = reg.disparity_range_px
    eps = 1e-6
    for edge in (d_min, d_max):
        assert reg.predict(edge - eps) == pytest.approx(reg.predict(edge + eps), rel=1e-6)
    grid = np.linspace(0.5 * d_min, 2 * d_max, 400)
    assert np.all(np.diff(reg.predict(grid)) < 0)


def test_regression_too_few_samples():
    with pytest.raises(ValueError, match="3 or more distinct distances"):
        fit_distance_regression([50.0, 40.0, 30.0, 20.0], [100.0, 100.0, 200.0, 200.0])
    with pytest.raises(ValueError, match="too few samples"):
        fit_distance_regression([90.0, 60.0, 40.0], [100.0, 150.0, 200.0], orders=[3])
    with pytest.raises(ValueError, match="differ in length"):
        fit_distance_regression([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="positive"):
        fit_distance_regression([1.0, 2.0, 3.0], [1.0, -2.0, 3.0])
    with pytest.raises(ValueError, match="folds"):
        fit_distance_regression(*_samples(0), folds=1)
    with pytest.raises(ValueError, match="orders"):
        fit_distance_regression(*_samples(0), orders=[0, 1])
    # few distances: only the orders that fit are compared, the others reported as None
    z = np.array([50.0, 100.0, 150.0, 200.0, 300.0])
    reg = fit_distance_regression(F_PX * B_CM / z, z)
    assert reg.order == 1 and reg.cv_rmse_cm[6] is None


def test_regression_from_dict_errors():
    with pytest.raises(ValueError, match="coefficients"):
        DistanceRegression.from_dict({"order": 2, "domain_inv_px": [0.01, 0.04]})
    with pytest.raises(ValueError, match="needs 3 coefficients"):
        DistanceRegression.from_dict({"order": 2, "coefficients": [1, 2], "domain_inv_px": [0.01, 0.04]})
    with pytest.raises(ValueError, match="kind"):
        DistanceRegression.from_dict({"kind": "spline"})


# ---------------------------------------------------------------------------------------------
# ROI measurement
# ---------------------------------------------------------------------------------------------


def _measure(disp, roi, **kw):
    return measure_roi(disp, roi, focal_px=F_PX, baseline_cm=B_CM, cx=CX, cy=CY, **kw)


def test_measure_roi_constant_field_with_outliers():
    rng = np.random.default_rng(0)
    disp = np.full((H, W), 37.25, np.float32)
    mask = rng.random((H, W)) < 0.2
    disp[mask] = rng.uniform(0, 64, mask.sum())  # 20 % gross outliers
    disp[rng.random((H, W)) < 0.1] = np.nan  # 10 % invalid
    m = _measure(disp, (100, 80, 200, 160))
    assert isinstance(m, RoiMeasurement)
    assert m.disparity_px == pytest.approx(37.25, abs=1e-4)
    assert m.depth_cm == pytest.approx(F_PX * B_CM / 37.25, rel=1e-5)
    assert 0.85 < m.valid_fraction < 0.95
    assert 0.6 < m.confidence < 0.8  # ≈ the share of the ROI that agrees
    assert m.spread_px == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("background_share", [0.2, 0.35, 0.45])
def test_measure_roi_background_bleeding(background_share):
    # an object at 30 px with background at 12 px filling part of the ROI; the median of all valid
    # pixels is dragged, the mode is not
    rng = np.random.default_rng(1)
    disp = np.full((H, W), 12.0, np.float32) + rng.normal(0, 0.3, (H, W)).astype(np.float32)
    x0, y0, x1, y1 = 100, 60, 200, 180
    cols = int(round((x1 - x0) * (1 - background_share)))
    disp[y0:y1, x0 : x0 + cols] = 30.0 + rng.normal(0, 0.3, (y1 - y0, cols))
    m = _measure(disp, (x0, y0, x1, y1))
    assert m.disparity_px == pytest.approx(30.0, abs=0.05)
    assert m.spread_px == pytest.approx(0.3, rel=0.25)
    naive = np.nanmedian(disp[y0:y1, x0:x1])
    if background_share > 0.3:  # the plain median is dragged several times further
        assert abs(naive - 30.0) > 0.1 and abs(naive - 30.0) > 4 * abs(m.disparity_px - 30.0)


def test_measure_roi_slanted_surface_gives_centre_value():
    u = np.arange(W, dtype=np.float32)
    disp = np.broadcast_to(20.0 + 0.05 * u, (H, W)).astype(np.float32)  # a floor-like slant along u
    m = _measure(disp, (60, 100, 141, 140))
    assert m.disparity_px == pytest.approx(20.0 + 0.05 * 100, abs=0.05)


def test_measure_roi_range_is_3d_distance_along_centre_ray():
    disp = np.full((H, W), 40.0, np.float32)
    roi = (250, 10, 300, 50)  # far off the principal point
    m = _measure(disp, roi)
    z = F_PX * B_CM / 40.0
    uc, vc = (250 + 299) / 2, (10 + 49) / 2
    point = np.array([(uc - CX) * z / F_PX, (vc - CY) * z / F_PX, z])
    assert m.depth_cm == pytest.approx(z)
    assert m.range_cm == pytest.approx(float(np.linalg.norm(point)), rel=1e-9)
    assert m.range_cm > m.depth_cm * 1.02
    centred = _measure(disp, (150, 110, 170, 130))
    assert centred.range_cm == pytest.approx(centred.depth_cm, rel=1e-4)


def test_measure_roi_confidence_falls_with_spread_and_density():
    rng = np.random.default_rng(2)
    roi = (100, 80, 200, 160)
    clean = np.full((H, W), 25.0, np.float32) + rng.normal(0, 0.1, (H, W)).astype(np.float32)
    noisy = np.full((H, W), 25.0, np.float32) + rng.normal(0, 0.6, (H, W)).astype(np.float32)
    sparse = clean.copy()
    sparse[rng.random((H, W)) < 0.7] = np.nan
    c_clean, c_noisy, c_sparse = (_measure(x, roi).confidence for x in (clean, noisy, sparse))
    assert 0.9 < c_clean <= 1.0
    assert c_noisy < c_clean - 0.2
    assert c_sparse < 0.4


def test_measure_roi_nothing_valid():
    disp = np.full((H, W), np.nan, np.float32)
    disp[0, 0] = 10.0
    m = _measure(disp, (0, 0, 50, 50))
    assert math.isnan(m.depth_cm) and math.isnan(m.range_cm) and m.confidence == 0.0
    assert m.to_dict() == {
        "depth_cm": None,
        "range_cm": None,
        "disparity_px": None,
        "confidence": 0.0,
        "too_close": False,
    }


def test_measure_roi_measured_mask_counts_only_matched_pixels():
    # a dense map whose left part of the ROI was filled (not matched): the mask drops it, the
    # estimate is the matched value and the confidence is the matched share of the ROI
    disp = np.full((H, W), 20.0, np.float32)
    roi = (100, 80, 200, 160)
    disp[80:160, 100:160] = 55.0  # filled from a neighbour: the majority of the ROI
    mask = np.zeros((H, W), bool)
    mask[:, 160:] = True
    dense = _measure(disp, roi)
    assert dense.disparity_px == 55.0 and dense.confidence == pytest.approx(0.6)
    m = _measure(disp, roi, measured_mask=mask)
    assert m.disparity_px == 20.0 and m.valid_fraction == pytest.approx(0.4)
    assert m.confidence == pytest.approx(0.4)
    same = _measure(np.where(mask, disp, np.nan).astype(np.float32), roi)  # = the NaN (fill=False) form
    assert (same.disparity_px, same.confidence, same.valid_fraction) == (m.disparity_px, m.confidence, m.valid_fraction)
    nothing = _measure(disp, (100, 80, 150, 160), measured_mask=mask)
    assert math.isnan(nothing.depth_cm) and nothing.confidence == 0.0
    with pytest.raises(ValueError, match="measured_mask must be a bool array"):
        _measure(disp, roi, measured_mask=mask[:, :100])
    with pytest.raises(ValueError, match="measured_mask must be bool"):
        _measure(disp, roi, measured_mask=mask.astype(np.uint8))


def test_measure_roi_uses_regression():
    d, z = _samples(5, offset_px=2.0)
    reg = fit_distance_regression(d, z)
    disp = np.full((H, W), F_PX * B_CM / 150.0 + 2.0, np.float32)
    with_reg = _measure(disp, (100, 80, 200, 160), regression=reg)
    as_dict = _measure(disp, (100, 80, 200, 160), regression=reg.to_dict())
    bare = _measure(disp, (100, 80, 200, 160))
    assert with_reg.depth_cm == pytest.approx(150.0, rel=0.003)
    assert as_dict.depth_cm == with_reg.depth_cm
    assert bare.depth_cm < 146.0  # z = f·B/d ignores the offset: ~3 % short


@pytest.mark.parametrize(
    "roi",
    [
        (0, 0, 0, 10),
        (10, 10, 5, 20),
        (-1, 0, 10, 10),
        (0, 0, W + 1, 10),
        (0, 0, 10, H + 1),
        (0, 0, 10),
        (0.5, 0, 10, 10),
    ],
)
def test_measure_roi_bad_roi(roi):
    with pytest.raises(ValueError, match="roi"):
        _measure(np.zeros((H, W), np.float32), roi)


def test_measure_roi_clip_at_the_border():
    disp = np.full((H, W), 30.0, np.float32)
    m = _measure(disp, (W - 20, -10, W + 15, 30), clip=True)
    assert m.disparity_px == 30.0 and m.valid_fraction == 1.0
    with pytest.raises(ValueError, match="roi"):
        _measure(disp, (W + 5, 0, W + 15, 30), clip=True)  # nothing left inside


def test_measure_roi_bad_disparity():
    with pytest.raises(ValueError, match="2-D"):
        _measure(np.zeros((H, W, 3), np.float32), (0, 0, 10, 10))
    with pytest.raises(ValueError, match="float"):
        _measure(np.zeros((H, W), np.uint8), (0, 0, 10, 10))


def test_parse_roi():
    assert parse_roi("1, 2,30,40") == (1, 2, 30, 40)
    for bad in ("1,2,3", "a,b,c,d", "1,2,3,4,5", "1.5,2,3,4"):
        with pytest.raises(ValueError, match="x0,y0,x1,y1"):
            parse_roi(bad)


# ---------------------------------------------------------------------------------------------
# The depth target: rendered boards under webcam conditions (see bench/bench_depth.py)
# ---------------------------------------------------------------------------------------------

from bench import bench_depth as target  # noqa: E402  (shared with the by-hand benchmark)

# Distances where a board is measurable with this rig (see test_measurable_range): 34-400 cm.
TARGET_DISTANCES = (34, 40, 50, 70, 100, 150, 200, 250, 300, 350, 400)


def test_measurable_range_is_geometry_not_a_choice():
    # Only the W − d leftmost... rightmost columns of the left view are seen by the right camera.
    cases = {c.distance_cm: c for c in target.board_cases((30, 34, 400), poses=1)}
    common = {z: target.WIDTH - target.F_PX * target.BASELINE_CM / z for z in cases}
    assert common[30] < target.WINDOW  # 7 columns at 30 cm: less than one 13-px window
    assert not cases[30].measurable
    assert common[34] > target.WINDOW + 2 * 8 and cases[34].measurable
    assert cases[400].measurable
    # the search range covers the target and stays below the image width at every distance
    for z in (30, 34, 50, 100, 400):
        maxd = target.max_disparity_for(z)
        assert maxd < target.WIDTH
        if z >= 34:
            assert maxd > target.F_PX * target.BASELINE_CM / z + 2


@pytest.fixture(scope="module")
def board_results():
    return target.run(TARGET_DISTANCES, poses=2, methods=("cbma", "bm"), strip=True, seed=7)


def _errors(rows, method):
    return np.array([abs(r["error_pct"]) for r in rows if r["method"] == method])


def test_depth_target_cbma(board_results):
    err = _errors(board_results, "cbma")
    assert err.size == 2 * len(TARGET_DISTANCES)
    assert np.all(np.isfinite(err)), "CBMA gave no measurement on some boards"
    assert np.median(err) <= 0.5
    assert err.max() <= 2.0
    conf = np.array([r["confidence"] for r in board_results if r["method"] == "cbma"])
    assert conf.min() > 0.5


def test_depth_target_no_worse_than_stereobm(board_results):
    cbma = _errors(board_results, "cbma")
    bm = _errors(board_results, "bm")
    bm_ok = np.where(np.isfinite(bm), bm, np.inf)
    # CBMA measures (within 2 %) at least every board StereoBM measures, and its median error
    # on the boards both measure is not larger
    assert np.count_nonzero(cbma <= 2.0) >= np.count_nonzero(bm_ok <= 2.0)
    both = np.isfinite(bm) & (bm_ok <= 2.0)
    assert both.sum() >= len(TARGET_DISTANCES)
    assert np.median(cbma[both]) <= np.median(bm[both])


def test_depth_target_loose_roi_with_background_bleeding():
    # a detector-like box 1.3× the board: ~40 % of the ROI shows the wall 100-200 cm behind
    rows = target.run((200, 300, 400), poses=2, methods=("cbma",), seed=11, loose=1.3)
    err = _errors(rows, "cbma")
    assert np.all(np.isfinite(err))
    assert np.median(err) <= 0.5 and err.max() <= 2.0
    conf = np.array([r["confidence"] for r in rows])
    assert np.all((conf > 0.4) & (conf < 0.85))  # about the board's share of the ROI


def test_board_at_30_cm_gives_no_measurement():
    # 30 cm: d ≈ 313 px in a 320-px image, 7 common columns — no block can match. The dense map
    # fills that strip from neighbouring blocks and reports a wrong distance with confidence;
    # matched blocks only (what measure_case and `ranging measure` use) report nothing.
    rows = target.run((30,), poses=3, methods=("cbma",), strip=True, seed=7)
    dense = target.run((30,), poses=3, methods=("cbma",), strip=True, seed=7, dense=True)
    for row in rows:
        assert not math.isfinite(row["error_pct"]) or row["confidence"] < 0.2, row
    assert all(r["confidence"] < 0.2 for r in rows)
    # why: the interpolated map is confidently wrong on the same pairs
    assert max(abs(r["error_pct"]) for r in dense) > 50 and max(r["confidence"] for r in dense) > 0.3


def _untextured_cases(n: int, seed: int) -> list:
    """Uniform grey boards (no texture at all) in front of the textured wall, ROI well inside."""
    rng = np.random.default_rng(seed)
    cases = []
    for z in np.geomspace(50, 350, n):
        d = target.F_PX * target.BASELINE_CM / z
        cases.append(
            target.BoardCase(
                distance_cm=float(z),
                seed=int(rng.integers(1 << 30)),
                u_c=float(rng.uniform(min(d + 60, 250), 260)),
                v_c=float(rng.uniform(70, 170)),
                roi_half_px=20,
                board_cm=(0.2 * z, 0.16 * z),
                texel_cm=0.3,
                row_shift_px=0.3,
                measurable=True,
            )
        )
    return cases


def test_untextured_roi_gives_low_confidence():
    # Canny finds little but sensor noise and JPEG blocking on a uniform board: few blocks
    # match, and those that do disagree; the confidence (matched, agreeing share) must say so.
    measured, dense = [], []
    for case in _untextured_cases(8, seed=5):
        pair = target.render_case(case, strip=True, contrast=0.0)
        maxd = target.max_disparity_for(case.distance_cm)
        measured.append(target.measure_case(case, pair, method="cbma", max_disparity=maxd))
        dense.append(target.measure_case(case, pair, method="cbma", max_disparity=maxd, dense=True))
    conf = np.array([r["confidence"] for r in measured])
    assert np.all(conf < 0.3) and np.median(conf) < 0.15, conf
    # the interpolated map claims far more on some of the same pairs
    assert max(r["confidence"] for r in dense) > 0.5


def test_regression_on_matcher_output_corrects_a_focal_error(board_results):
    # The 2025 paper's use: fit distance against the matcher's disparity at known distances.
    # Here the rig's calibration underestimates f by 1.5 %, so z = f·B/d is 1.5 % short at
    # every distance; a regression fitted on one set of boards fixes it on the other set.
    rows = [r for r in board_results if r["method"] == "cbma"]
    fit_rows, check_rows = rows[0::2], rows[1::2]  # pose 0 / pose 1 of each distance
    f_wrong = target.F_PX * 0.985
    d_check = np.array([r["disparity_px"] for r in check_rows])
    z_check = np.array([r["distance_cm"] for r in check_rows])
    bare = np.abs(depth_from_disparity(d_check, focal_px=f_wrong, baseline_cm=B_CM) / z_check - 1)
    assert np.median(bare) > 0.014 and np.all(bare > 0.01)
    reg = fit_distance_regression([r["disparity_px"] for r in fit_rows], [r["distance_cm"] for r in fit_rows])
    fitted = np.abs(reg.predict(d_check) / z_check - 1)
    assert np.median(fitted) < 0.002 and fitted.max() < 0.01


# ---------------------------------------------------------------------------------------------
# Issue 9's target: f = 293 px, B = 16 cm, 320×240, ONE search range from a 0.3 m minimum range
# (the daemon's search_range_px), boards 30-400 cm and nearer than the range
# ---------------------------------------------------------------------------------------------

ISSUE9_MIN_RANGE_CM = 30.0
ISSUE9_DISTANCES = (30, 35, 40, 50, 60, 80, 100, 150, 200, 250, 300, 350, 400)
ISSUE9_BELOW = (20, 25, 28)  # d = 234, 188, 167 px; the 159-px search measures up to 157 px


def _issue9_rows(*, seed: int, right_exposure_seed=None, below_poses: int = 4, poses: int = 2) -> list:
    common = dict(
        methods=("cbma", "bm"),
        strip=True,
        rig=target.ISSUE9_RIG,
        min_range_cm=ISSUE9_MIN_RANGE_CM,
        right_exposure_seed=right_exposure_seed,
    )
    rows = target.run(ISSUE9_DISTANCES, poses=poses, seed=seed, **common)
    near = target.run(
        ISSUE9_BELOW,
        poses=below_poses,
        seed=seed + 1,
        **{**common, "right_exposure_seed": None if right_exposure_seed is None else right_exposure_seed + 500},
    )
    return rows + near


@pytest.fixture(scope="module")
def issue9_rows():
    return _issue9_rows(seed=9)


@pytest.fixture(scope="module")
def issue9_exposure_rows():
    return _issue9_rows(seed=19, right_exposure_seed=900)


def test_issue9_rig_search_range_is_the_daemons():
    rig = target.ISSUE9_RIG
    maxd = target.max_disparity_for(400, rig=rig, min_range_cm=ISSUE9_MIN_RANGE_CM)
    assert maxd == target.max_disparity_for(30, rig=rig, min_range_cm=ISSUE9_MIN_RANGE_CM) == 159  # one range
    assert 29.5 < nearest_measurable_cm(maxd, focal_px=rig.focal_px, baseline_cm=rig.baseline_cm) <= 30.0
    for z in ISSUE9_BELOW:
        assert rig.disparity_px(z) > maxd - 2
    cases = target.board_cases(ISSUE9_BELOW + ISSUE9_DISTANCES, poses=2, seed=9, rig=rig, roi_inside=True)
    assert all(c.measurable for c in cases)
    for c in cases:  # ROI inside the board (rows too) and inside the field both cameras see
        assert c.roi_half_px >= 4 and c.roi_half_v_px >= 4
        assert 0.5 * rig.focal_px * c.board_cm[1] / c.distance_cm - c.roi_half_v_px >= target.WINDOW // 2
        assert c.u_c - c.roi_half_px >= c.disparity_px + target.MARGIN_PX


def _check_issue9_target(rows):
    cbma = target.range_stats(rows, "cbma")
    assert cbma["boards"] == 2 * len(ISSUE9_DISTANCES)
    # every board at or beyond the minimum range gives a distance (no too-close, no nothing)
    assert cbma["distance"] == cbma["boards"], cbma
    assert cbma["median"] <= 0.5, cbma
    assert cbma["worst"] <= 2.0, cbma

    # no worse than StereoBM: as many boards within 2 %, and on the boards both measure a median
    # error no larger (StereoBM sees nothing in its first numDisparities = 160 columns)
    def within(m):
        return sum(
            r["outcome"] == "distance" and abs(r["error_pct"]) <= 2.0
            for r in rows
            if r["method"] == m and not r["below_range"]
        )

    assert within("cbma") >= within("bm")
    paired = target.paired_stats(rows, "cbma", "bm")
    assert paired["boards"] >= 8  # StereoBM: nothing left of column 160, so about half the boards
    assert paired["median"] <= paired["other_median"], paired
    # below the range: too close, never a distance
    near = target.below_range_stats(rows, "cbma")
    assert near["boards"] == 4 * len(ISSUE9_BELOW)
    assert near["distance"] == 0, near["distances_cm"]
    assert near["too_close"] == near["boards"], near


@pytest.mark.slow
def test_issue9_depth_target(issue9_rows):
    _check_issue9_target(issue9_rows)


@pytest.mark.slow
def test_issue9_depth_target_right_view_other_exposure(issue9_exposure_rows):
    # the right camera exposes differently (random_exposure: gain, gamma, offset, vignetting, white
    # balance), applied before the JPEG encoder
    assert all(r["exposure"] is not None for r in issue9_exposure_rows)
    _check_issue9_target(issue9_exposure_rows)


def test_issue9_below_range_never_a_distance_more_boards():
    # boards at 20-28 cm before the 30 cm range, two seeds' worth of poses, sharp and blurred: every
    # one too close (random in-range minima as cheap as 0.11 of the curve's mean once read far)
    rows = []
    for webcam in ({}, {"blur_sigma": 1.0}):
        rows += target.run(
            ISSUE9_BELOW,
            poses=8,
            seed=2,
            methods=("cbma",),
            strip=True,
            rig=target.ISSUE9_RIG,
            min_range_cm=ISSUE9_MIN_RANGE_CM,
            webcam=webcam,
        )
    near = target.below_range_stats(rows, "cbma")
    assert near["boards"] == 48
    assert near["distance"] == 0, near["distances_cm"]
    assert near["too_close"] == near["boards"]
