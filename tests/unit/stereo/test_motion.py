"""The motion estimator and the compensation's geometry (service/stereo/motion.py), on rendered views.

Known answers: a rendered carpet view moved by a known sub-pixel shift gives that velocity over the
stamps' interval (both signs, both axes); views of a rig turned by a known yaw give f·ω within a
few per cent; the failure cases (no previous view, a gap, a blank view, a cut, too fast) give no
velocity and say why.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.stereo import motion as mo
from tests.support import turning_scenes as ts

DT_NS = 33_333_333


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def carpet() -> np.ndarray:
    return grey(ts.base_setup(0)["views"][0])


def moved(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(image, m, image.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("dx, dy", [(6.4, 0.0), (-6.4, 0.0), (13.0, 1.5), (-2.3, -3.1), (0.0, 0.0)])
def test_a_known_shift_gives_its_velocity_over_the_stamps(dx, dy):
    view = carpet()
    est = mo.ImageMotion()
    assert est.update(view, 0).state == "first"
    got = est.update(moved(view, dx, dy), DT_NS)
    assert got.state == "ok" and got.response > 0.3
    vx, vy = got.velocity_px_s
    assert vx * DT_NS * 1e-9 == pytest.approx(dx, abs=0.25)
    assert vy * DT_NS * 1e-9 == pytest.approx(dy, abs=0.25)
    assert got.dt_s == pytest.approx(DT_NS * 1e-9)


def test_the_time_comes_from_the_stamps_not_the_call_rate():
    """The same two views 66 ms apart give half the velocity of 33 ms apart (a slow replay of a
    30 fps recording keeps the stamps' interval)."""
    view = carpet()
    a, b = mo.ImageMotion(), mo.ImageMotion()
    a.update(view, 0)
    b.update(view, 0)
    va = a.update(moved(view, 8.0, 0.0), DT_NS).velocity_px_s[0]
    vb = b.update(moved(view, 8.0, 0.0), 2 * DT_NS).velocity_px_s[0]
    assert vb == pytest.approx(va / 2, rel=1e-6)


@pytest.mark.parametrize("yaw_rate", [1.2, -2.5])
def test_a_turning_rig_gives_f_omega_and_the_yaw_rates_velocity_agrees(yaw_rate):
    """Left views of the issue's rig (f 293 px, pitched 14°) turned by ω/30 s apart: the measured
    velocity is `turn_velocity_px_s` of ω about the floor's up axis within 4 %; positive ω (turning
    left) slides the scene right."""
    p = ts.rig_params(0)
    est = mo.ImageMotion()
    est.update(grey(ts.view(0, "left", -yaw_rate * ts.FRAME_S, [])), 0)
    got = est.update(grey(ts.view(0, "left", 0.0, [])), round(ts.FRAME_S * 1e9))
    axis = mo.up_axis(pitch_deg=p["pitch_deg"])
    expected = mo.turn_velocity_px_s(
        yaw_rate, focal_px=p["f_px"], cx=(ts.W - 1) / 2, cy=(ts.H - 1) / 2, size=(ts.W, ts.H), axis=axis
    )
    assert math.copysign(1.0, got.velocity_px_s[0]) == math.copysign(1.0, yaw_rate)
    assert got.velocity_px_s[0] == pytest.approx(expected[0], rel=0.04)
    assert abs(expected[0]) == pytest.approx(p["f_px"] * abs(yaw_rate), rel=0.06)  # ~ f·ω


def test_failures_give_no_velocity_and_say_why():
    view = carpet()
    est = mo.ImageMotion()
    assert est.update(view, 0).state == "first"
    assert est.update(view, 10**9).state == "gap"  # a second apart
    assert est.update(view, 10**9 - DT_NS).state == "gap"  # back in time
    blank = np.full_like(view, 128)
    assert est.update(blank, 10**9).state == "blank"
    assert est.update(view, 10**9 + DT_NS).state == "blank"  # the previous one was blank
    est.update(view, 10**9 + 2 * DT_NS)
    other = grey(ts.base_setup(2)["views"][0])  # another carpet: a cut
    cut = est.update(np.ascontiguousarray(other[::-1]), 10**9 + 3 * DT_NS)
    assert cut.state in ("cut", "low_confidence") and cut.velocity_px_s is None
    est.reset()
    est.update(view, 0)
    fast = est.update(moved(view, 0.3 * view.shape[1], 0.0), DT_NS)
    assert fast.state in ("too_fast", "cut", "low_confidence") and not fast.ok
    for state in (cut.state, fast.state):
        assert state in mo.STATES


def test_reduce_view_checks_its_input():
    with pytest.raises(ValueError, match="H×W"):
        mo.reduce_view(np.zeros((10, 10, 3), np.uint8), 2)
    with pytest.raises(ValueError, match="fewer than 8×8"):
        mo.reduce_view(np.zeros((40, 40), np.uint8), 8)


def test_the_homography_is_the_identity_without_shift_and_moves_the_windowed_mean_by_the_shift():
    cam = dict(focal_px=293.0, cx=159.5, cy=119.5, size=(320, 240))
    assert np.allclose(mo.compensation_homography((0.0, 0.0), **cam), np.eye(3))
    for axis in (None, mo.up_axis(pitch_deg=14.0), mo.up_axis(pitch_deg=30.0, roll_deg=5.0)):
        h = mo.compensation_homography((3.0, 0.0), axis=axis, vertical=False, **cam)
        u, v = np.meshgrid(np.linspace(0, 319, 33), np.linspace(0, 239, 25))
        w = np.outer(np.sin(np.linspace(0, np.pi, 25)) ** 2, np.sin(np.linspace(0, np.pi, 33)) ** 2)
        p = h @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        du = (p[0] / p[2]).reshape(u.shape) - u
        assert float((w * du).sum() / w.sum()) == pytest.approx(3.0, rel=1e-3)
    # the vertical part: what the turn does not explain is shifted
    h = mo.compensation_homography((0.0, 1.5), vertical=True, **cam)
    centre = h @ np.array([159.5, 119.5, 1.0])
    assert centre[1] / centre[2] - 119.5 == pytest.approx(1.5, abs=1e-6)


def test_near_still_views_are_settled_without_the_phase_correlation_and_a_sudden_turn_is_not_missed():
    """Standing still with a webcam's noise, then sub-pixel drifts, then a sudden fast shift (a turn
    starting at full rate): each estimate within a quarter pixel of the truth; the near-still
    ones answered by the Gauss-Newton steps from zero (`ImageMotion._still_shift`, cheaper: no phase
    correlation), the sudden one, and the one after it, measured by the phase correlation."""
    view = carpet().astype(np.float64)
    rng = np.random.default_rng(5)
    est = mo.ImageMotion()
    shifts = [0.0, 0.0, 0.0, 0.6, -1.2, 0.0, 14.0, 14.0, 0.0]  # px a frame (full size), along x
    position, seen = 0.0, []
    calls = []
    original = mo.view_shift
    try:
        mo.view_shift = lambda *a, **k: calls.append(True) or original(*a, **k)
        for k, step in enumerate(shifts):
            position += step
            noisy = np.clip(moved(view, position, 0.0) + rng.normal(0.0, 2.0, view.shape), 0, 255)
            calls.clear()
            got = est.update(noisy.astype(np.uint8), k * DT_NS)
            seen.append((got.state, bool(calls)))
            if k:
                assert got.state == "ok"
                assert got.velocity_px_s[0] * DT_NS * 1e-9 == pytest.approx(step, abs=0.25)
                assert abs(got.velocity_px_s[1]) * DT_NS * 1e-9 < 0.25
    finally:
        mo.view_shift = original
    phase = [c for _, c in seen]
    assert phase[1]  # the first estimate: in full (nothing known yet)
    assert not (phase[2] or phase[3] or phase[5])  # near still after a near-still estimate: no phase correlation
    assert phase[6] and phase[7]  # the sudden shift and the next (still moving fast): measured in full


def test_the_gauss_newton_kernel_agrees_with_opencvs_steps():
    """`motion_kernels.gauss_newton_shift` against the same two steps written with OpenCV (warpAffine,
    Sobel): the shift within 0.01 px (warpAffine rounds the position to 1/32 px), the match within 1e-3."""
    a = mo.reduce_view(carpet(), 4)
    b = mo.reduce_view(moved(carpet(), 5.3, -2.1), 4)
    window = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    sa, sb = mo.smooth_view(a), mo.smooth_view(b)
    dx, dy, match = 1.1, -0.4, 0.0
    for _ in range(2):
        m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
        warped = cv2.warpAffine(sa, m, a.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        mean = 0.5 * warped + 0.5 * sb
        gx = cv2.Sobel(mean, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
        gy = cv2.Sobel(mean, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
        r = sb - warped
        lhs = np.array([[(window * gx * gx).sum(), (window * gx * gy).sum()], [0.0, (window * gy * gy).sum()]])
        lhs[1, 0] = lhs[0, 1]
        step = -np.linalg.solve(lhs, [(window * gx * r).sum(), (window * gy * r).sum()])
        wa, wb = warped - (window * warped).sum() / window.sum(), sb - (window * sb).sum() / window.sum()
        match = (window * wa * wb).sum() / math.sqrt((window * wa * wa).sum() * (window * wb * wb).sum())
        dx, dy = dx + step[0], dy + step[1]
    got = mo._refine(sa, sb, 1.1, -0.4, window)
    assert got[0] == pytest.approx(dx, abs=0.01) and got[1] == pytest.approx(dy, abs=0.01)
    assert got[2] == pytest.approx(match, abs=1e-3)
    assert got[0] == pytest.approx(5.3 / 4, abs=0.05) and got[1] == pytest.approx(-2.1 / 4, abs=0.05)


@pytest.mark.parametrize("scale", [2, 3, 4, 8, 16])
def test_reduce_view_is_opencvs_area_reduction(scale):
    """The halving steps give exactly ``cv2.INTER_AREA``'s values (rounded half to even), on a real
    view and on noise, any scale (a power of two or not)."""
    rng = np.random.default_rng(scale)
    for grey_view in (carpet(), rng.integers(0, 256, (243, 322), dtype=np.uint8)):
        h, w = grey_view.shape[0] // scale, grey_view.shape[1] // scale
        expected = cv2.resize(grey_view[: h * scale, : w * scale], (w, h), interpolation=cv2.INTER_AREA)
        got = mo.reduce_view(grey_view, scale)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, expected.astype(np.float32))


def _homography_uncached(shift_px, *, focal_px, cx, cy, size, axis=None, vertical=True):
    """`compensation_homography` as it was before its camera and axis constants were cached."""
    sx, sy = float(shift_px[0]), float(shift_px[1])
    a = np.array([0.0, -1.0, 0.0]) if axis is None else np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    if abs(a[1]) < 0.3:
        a = np.array([0.0, -1.0, 0.0])
    k = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    k_inv = np.array([[1.0 / focal_px, 0.0, -cx / focal_px], [0.0, 1.0 / focal_px, -cy / focal_px], [0.0, 0.0, 1.0]])
    gain_u, gain_v = mo._window_gain(k, k_inv, a, size)
    beta = sx / gain_u if abs(gain_u) > 1e-9 else 0.0
    rot, _ = cv2.Rodrigues(beta * a)
    h = k @ rot @ k_inv
    if vertical:
        h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, sy - beta * gain_v], [0.0, 0.0, 1.0]]) @ h
    return h / h[2, 2]


def test_the_cached_homography_is_bit_for_bit_the_uncached_one():
    rng = np.random.default_rng(7)
    axes = (None, mo.up_axis(pitch_deg=14.0), mo.up_axis(pitch_deg=30.0, roll_deg=5.0), np.array([0.0, 0.0, 1.0]))
    for cam in (
        dict(focal_px=293.0, cx=159.5, cy=119.5, size=(320, 240)),
        dict(focal_px=420.0, cx=300.2, cy=231.7, size=(640, 480)),
    ):
        for axis in axes:
            for _ in range(20):
                shift = tuple(rng.normal(0.0, 3.0, 2))
                for vertical in (False, True):
                    got = mo.compensation_homography(shift, axis=axis, vertical=vertical, **cam)
                    want = _homography_uncached(shift, axis=axis, vertical=vertical, **cam)
                    assert got.tobytes() == want.tobytes()


def test_reduce_view_contrast_equals_reduce_view_and_meanstddev():
    """The fused reduction and contrast: `reduce_view`'s view exactly, and its deviation from exact
    integer sums with ``cv2.meanStdDev``'s formula (the same on every machine), which is
    ``cv2.meanStdDev``'s value up to its own accumulation (equal on x86; aarch64's OpenCV gives
    7e-7 for a blank view's 0), on textured, smooth, blank and odd-sized views and every path (scales 4 and 8
    compiled; 2 and 3 through OpenCV)."""
    rng = np.random.default_rng(21)
    views = [rng.integers(0, 256, (240, 320), np.uint8), carpet()]
    views += [cv2.GaussianBlur(views[0], (0, 0), 6), np.full((240, 320), 93, np.uint8)]
    views += [rng.integers(0, 256, (123, 201), np.uint8)]
    for view in views:
        for scale in (2, 3, 4, 8):
            small, contrast = mo.reduce_view_contrast(view, scale)
            expected = mo.reduce_view(view, scale)
            np.testing.assert_array_equal(small, expected)
            opencv = float(cv2.meanStdDev(expected)[1][0, 0])
            assert abs(contrast - opencv) <= 1e-5, (view.shape, scale)  # aarch64: 7e-7 on a blank view
            if scale in (4, 8):
                levels = expected.astype(np.int64)
                inv = 1.0 / levels.size
                mean = float(levels.sum()) * inv
                assert contrast == math.sqrt(max(float((levels * levels).sum()) * inv - mean * mean, 0.0))
    with pytest.raises(ValueError, match="H×W"):
        mo.reduce_view_contrast(np.zeros((40, 40, 3), np.uint8), 4)


def test_smooth_view_is_opencvs_gaussian_in_a_fixed_order():
    """`smooth_view` (and `motion_views`' smoothed view, the same call) against
    ``cv2.GaussianBlur(view, (0, 0), 1.5)``: within 16 units in the last place at 255 (2.4e-4 grey
    levels: OpenCV's own order, fused multiply-adds and SIMD paths differ by build and machine;
    3 units measured here), the border reflected alike."""
    rng = np.random.default_rng(8)
    for shape in ((60, 80), (30, 40), (8, 8), (61, 83)):
        view = np.rint(rng.random(shape) * 255).astype(np.float32)
        got = mo.smooth_view(view)
        want = cv2.GaussianBlur(view, (0, 0), 1.5)
        assert got.dtype == np.float32 and got.shape == shape
        np.testing.assert_allclose(got, want, rtol=0, atol=16 * np.spacing(np.float32(255)))
    grey = rng.integers(0, 256, (240, 320), np.uint8)
    small, contrast, smoothed = mo.motion_views(grey, 4)
    np.testing.assert_array_equal(small, mo.reduce_view(grey, 4))
    np.testing.assert_array_equal(smoothed, mo.smooth_view(small))
    assert contrast == mo.reduce_view_contrast(grey, 4)[1]
    tiny = np.ones((5, 5), np.float32)  # smaller than the taps' reach: OpenCV's
    np.testing.assert_array_equal(mo.smooth_view(tiny), cv2.GaussianBlur(tiny, (0, 0), 1.5))


def test_gauss_smooth_refuses_what_it_cannot_reflect():
    from service.stereo.motion_kernels import gauss_smooth

    taps = mo.SMOOTH_TAPS
    with pytest.raises(ValueError, match="larger than their half"):
        gauss_smooth(np.zeros((6, 40), np.float32), taps, np.zeros((6, 40), np.float32))
    with pytest.raises(ValueError, match="out of its shape"):
        gauss_smooth(np.zeros((20, 40), np.float32), taps, np.zeros((20, 41), np.float32))
