"""The matcher: known answers on Middlebury, shifted real images, stages, bad input.

Real data only: the vendored Tsukuba (tests/data/middlebury, always there) and the other
Middlebury scenes of ../shared/data (skipped when absent). Targets from issue 2.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from service.stereo import evaluation
from service.stereo import matcher as stereo
from service.stereo.interpolation import measured_mask
from service.stereo.prefilters import canny_edges
from tests.conftest import VENDORED, shared_path

TSUKUBA = VENDORED / "middlebury" / "tsukuba"
PAPER_TSUKUBA_13 = 11.24  # CBMA paper, Table 1, 13×13 (bad > 1 px, %)


@pytest.fixture(scope="module")
def tsukuba():
    return evaluation.load_scene(TSUKUBA)


@pytest.fixture(scope="module")
def texture():
    """A real textured grey image: Tsukuba's left view at 320×240."""
    grey = cv2.imread(str(TSUKUBA / "left.png"), cv2.IMREAD_GRAYSCALE)
    return cv2.resize(grey, (320, 240), interpolation=cv2.INTER_AREA)


def fourier_shift(image: np.ndarray, d: float) -> np.ndarray:
    """Grey ``out(x) = image(x + d)`` along rows: a band-limited (sinc) shift, exact for fractional d.

    The rows are mirror-extended first so the periodic FFT sees no jump at the ends (no ringing).
    """
    f = image.astype(np.float64)
    width = f.shape[1]
    ext = np.concatenate([f, f[:, ::-1]], axis=1)
    freq = np.fft.rfftfreq(2 * width)
    out = np.fft.irfft(np.fft.rfft(ext, axis=1) * np.exp(2j * np.pi * freq * d), n=2 * width, axis=1)[:, :width]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def integer_pair(image: np.ndarray, k: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Left and right views of a scene k px away: a point at column X is at X (left), X - k (right)."""
    return image[:, :width], image[:, k : k + width]


# -- known answers on Middlebury ---------------------------------------------------------------


def test_tsukuba_13_beats_the_paper_and_stereobm(tsukuba):
    # CBMA searches two past the scene's bound: its last disparity means "too close" (search_range)
    cbma = stereo.disparity(tsukuba.left, tsukuba.right, max_disparity=evaluation.search_range(tsukuba, "cbma"))
    bm = stereo.disparity(tsukuba.left, tsukuba.right, method="bm", max_disparity=tsukuba.max_disparity)
    ours = evaluation.metrics(cbma, tsukuba.truth, tsukuba.mask)
    theirs = evaluation.metrics(bm, tsukuba.truth, tsukuba.mask)
    assert cbma.dtype == np.float32 and cbma.shape == tsukuba.truth.shape
    assert ours["density"] == 100.0  # dense after the interpolation
    assert theirs["bad1"] == pytest.approx(12.40, abs=0.05)  # the shared README's reference figure
    assert ours["bad1"] <= PAPER_TSUKUBA_13
    assert ours["bad1"] < theirs["bad1"]


@pytest.mark.parametrize("method", ["cbma-adaptive"])
def test_tsukuba_other_methods_beat_stereobm(tsukuba, method):
    result = stereo.disparity(
        tsukuba.left, tsukuba.right, method=method, max_disparity=evaluation.search_range(tsukuba, method)
    )
    assert evaluation.metrics(result, tsukuba.truth, tsukuba.mask)["bad1"] < 12.40


@pytest.mark.parametrize("interpolation", ["poly1", "poly2"])
def test_tsukuba_polynomial_interpolations_are_dense_and_sound(tsukuba, interpolation):
    result = stereo.disparity(
        tsukuba.left, tsukuba.right, max_disparity=evaluation.search_range(tsukuba, "cbma"), interpolation=interpolation
    )
    m = evaluation.metrics(result, tsukuba.truth, tsukuba.mask)
    assert m["density"] == 100.0 and m["bad1"] < 15.0 and m["mae"] < 1.0


@pytest.mark.shared
def test_all_middlebury_scenes_beat_stereobm_on_average():
    folders = evaluation.find_scenes([shared_path("middlebury")])
    assert len(folders) == 11
    ours, theirs = [], []
    for folder in folders:
        scene = evaluation.load_scene(folder)
        for method, out in (("cbma", ours), ("bm", theirs)):
            result = stereo.disparity(scene.left, scene.right, method=method, max_disparity=scene.max_disparity)
            out.append(evaluation.metrics(result, scene.truth, scene.mask)["bad1"])
    assert np.mean(theirs) == pytest.approx(20.41, abs=0.05)  # the shared README's reference figure
    assert np.mean(ours) <= 15.0
    assert np.mean(ours) < np.mean(theirs)
    # looser, per scene: never far behind StereoBM
    for scene_bad, bm_bad, folder in zip(ours, theirs, folders):
        assert scene_bad <= bm_bad + 10.0, folder.name


# -- shifted real images ---------------------------------------------------------------------


@pytest.mark.parametrize("window", [5, 9, 13, 17, 21])
@pytest.mark.parametrize("k", [3, 11, 23])
def test_integer_shift_gives_k(texture, window, k):
    left, right = integer_pair(texture, k, 280)
    result = stereo.disparity(left, right, max_disparity=32, window=window)
    inner = result[window:-window, 40:-window]  # columns < max_disparity see past the right view
    assert np.isfinite(inner).all()
    assert np.median(inner) == pytest.approx(k, abs=0.05)
    assert np.mean(np.abs(inner - k) <= 0.5) >= 0.97


@pytest.mark.parametrize("colour", [False, True])
def test_colour_and_grey_input_agree(tsukuba, colour):
    k = 7
    image = cv2.imread(str(TSUKUBA / "left.png"), cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
    left, right = integer_pair(image, k, 340)
    result = stereo.disparity(left, right, max_disparity=24)
    grey = (
        stereo.disparity(*(cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) for v in (left, right)), max_disparity=24)
        if colour
        else result
    )
    np.testing.assert_array_equal(result, grey)
    assert np.median(result[20:-20, 40:-20]) == pytest.approx(k, abs=0.05)


@pytest.mark.parametrize("fraction", [0.0, 0.2, 0.5, 0.7])
def test_fractional_shift_without_pixel_locking(texture, fraction):
    """Sub-pixel: block disparities of a band-limited fractional shift, both fits compared."""
    d = 20.0 + fraction
    right = fourier_shift(texture, d)  # right(x) = left(x + d): disparity d
    errors = {}
    for fit in ("equiangular", "parabola"):
        stages = stereo.cbma_stages(texture, right, max_disparity=40, window=13, subpixel=fit)
        blocks = stages.blocks[:, 4:-2]  # blocks whose window sees the right view
        values = blocks[np.isfinite(blocks)]
        assert values.size > 200
        errors[fit] = float(np.median(values) - d)
        if fit == "equiangular":
            assert abs(errors[fit]) <= 0.05  # 0.1 px is 0.5 % at 23 px (4 m on the paper's rig)
            assert np.mean(np.abs(values - d) <= 0.15) >= 0.85
    assert abs(errors["equiangular"]) <= abs(errors["parabola"]) + 0.01


def test_step_smaller_than_window_gives_a_finer_grid(texture):
    left, right = integer_pair(texture, 9, 280)
    coarse = stereo.cbma_stages(left, right, max_disparity=24, window=13)
    fine = stereo.cbma_stages(left, right, max_disparity=24, window=13, step=7)
    assert fine.blocks.size > 3 * coarse.blocks.size
    assert np.nanmedian(fine.disparity[20:-20, 40:-20]) == pytest.approx(9, abs=0.05)


def test_left_right_check_marks_more_blocks_invalid(tsukuba):
    plain = stereo.cbma_stages(tsukuba.left, tsukuba.right, max_disparity=16, window=13)
    checked = stereo.cbma_stages(tsukuba.left, tsukuba.right, max_disparity=16, window=13, lr_check=True)
    assert np.isfinite(checked.blocks).sum() <= np.isfinite(plain.blocks).sum()
    assert evaluation.metrics(checked.disparity, tsukuba.truth, tsukuba.mask)["bad1"] <= PAPER_TSUKUBA_13


# -- stages ------------------------------------------------------------------------------------


def test_canny_matches_opencv_canny(texture):
    """Our Canny (σ, T_high fraction of the largest gradient, T_low = 0.4 T_high) vs cv2.Canny."""
    edges = canny_edges(texture, sigma=1.0, t_high=0.05)
    blurred = cv2.GaussianBlur(texture, (5, 5), 1.0)  # the same ±2σ Gaussian
    dx = cv2.Sobel(blurred, cv2.CV_16S, 1, 0)
    dy = cv2.Sobel(blurred, cv2.CV_16S, 0, 1)
    peak = float(np.sqrt((dx.astype(np.float64) ** 2 + dy.astype(np.float64) ** 2).max()))
    reference = cv2.Canny(dx, dy, 0.4 * 0.05 * peak, 0.05 * peak, L2gradient=True)
    assert set(np.unique(edges)) <= {0, 255}
    assert 0.05 < (edges > 0).mean() < 0.5
    assert np.mean(edges == reference) >= 0.995
    # a higher threshold keeps fewer edges
    assert (canny_edges(texture, t_high=0.2) > 0).sum() < (edges > 0).sum()


def reference_canny(
    dx: np.ndarray, dy: np.ndarray, t_high: float, min_gradient: float, *, hysteresis: bool = True
) -> np.ndarray:
    """The kernel's Canny written plainly (numpy suppression, a Python flood): the oracle
    (``hysteresis`` False: the strong pixels only)."""
    gx, gy = dx.astype(np.int64), dy.astype(np.int64)
    m = gx * gx + gy * gy
    high_sq = max(t_high * t_high * m.max(), min_gradient * min_gradient)
    high, low = int(min(high_sq, 2e9)), int(min(0.16 * high_sq, 2e9))
    c, ax, ay = m[1:-1, 1:-1], np.abs(gx[1:-1, 1:-1]), np.abs(gy[1:-1, 1:-1])
    up, down = m[:-2], m[2:]
    horizontal = (c > m[1:-1, :-2]) & (c >= m[1:-1, 2:])
    vertical = (c > up[:, 1:-1]) & (c >= down[:, 1:-1])
    diagonal = (c > up[:, :-2]) & (c > down[:, 2:])
    anti = (c > up[:, 2:]) & (c > down[:, :-2])
    t = ax * 13573
    is_h = (ay << 15) < t
    is_v = ~is_h & ((ay << 15) > t + (ax << 16))
    same = (gx[1:-1, 1:-1] ^ gy[1:-1, 1:-1]) >= 0
    keep = (is_h & horizontal) | (is_v & vertical) | (~is_h & ~is_v & np.where(same, diagonal, anti))
    strong = np.zeros(m.shape, bool)
    weak = np.zeros(m.shape, bool)
    strong[1:-1, 1:-1] = keep & (c > high)
    weak[1:-1, 1:-1] = keep & (c > low) & (c <= high)
    edges = strong.copy()
    frontier = list(zip(*np.nonzero(strong))) if hysteresis else []
    while frontier:
        y, x = frontier.pop()
        for j in range(y - 1, y + 2):
            for i in range(x - 1, x + 2):
                if 0 <= j < m.shape[0] and 0 <= i < m.shape[1] and weak[j, i] and not edges[j, i]:
                    edges[j, i] = True
                    frontier.append((j, i))
    return np.where(edges, 255, 0).astype(np.uint8)


@pytest.mark.parametrize("shape", [(3, 3), (5, 7), (17, 9), (60, 83), (31, 329), (240, 320)])
@pytest.mark.parametrize("ring", [True, False], ids=["magnitude-ring", "full-magnitude"])
def test_canny_kernel_equals_its_plain_reference(shape, ring, tsukuba):
    """The kernel's one-pass Sobel equals cv2.Sobel (CV_16S, reflected border) bit for bit, and its
    vectorised suppression, 8-byte seed search and flood give exactly the plain reference's edges
    and count of weak pixels kept."""
    from service.stereo.kernels import _canny_core

    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    if shape == (240, 320):
        blurred = cv2.GaussianBlur(cv2.resize(tsukuba.left, (320, 240)), (5, 5), 1.0)
    else:
        blurred = cv2.GaussianBlur(rng.integers(0, 256, shape, dtype=np.uint8), (3, 3), 0)
    dx, dy = np.empty(shape, np.int16), np.empty(shape, np.int16)
    mag = np.empty((3, shape[1]) if ring else shape, np.int32)  # the workspace's 3-row ring, or a whole image
    weak = np.zeros((shape[0], -(-shape[1] // 8) * 8), np.uint8)
    stack = np.empty(shape[0] * shape[1], np.int32)
    edges = np.empty(shape, np.uint8)
    for t_high, min_gradient in ((0.02, 12.0), (0.3, 0.0)):
        count = _canny_core(blurred, t_high, min_gradient, dx, dy, mag, weak, stack, edges)
        assert np.array_equal(dx, cv2.Sobel(blurred, cv2.CV_16S, 1, 0))
        assert np.array_equal(dy, cv2.Sobel(blurred, cv2.CV_16S, 0, 1))
        expected = reference_canny(dx, dy, t_high, min_gradient)
        assert np.array_equal(edges, expected)
        strong = reference_canny(dx, dy, t_high, min_gradient, hysteresis=False)
        assert count == int((expected > 0).sum() - (strong > 0).sum())  # the weak pixels kept


def test_fast_path_gives_the_map_and_the_measured_grid_of_the_full_run(tsukuba):
    """``keep=False`` (the daemon's path) returns the same map, too-close blocks and measured grid."""
    full = stereo.cbma_stages(tsukuba.left, tsukuba.right, max_disparity=16, window=13)
    fast = stereo.cbma_stages(tsukuba.left, tsukuba.right, max_disparity=16, window=13, keep=False)
    assert np.array_equal(full.disparity, fast.disparity, equal_nan=True)
    assert np.array_equal(full.filtered, fast.filtered, equal_nan=True)
    assert np.array_equal(full.near, fast.near)
    assert fast.edges is None and fast.blocks is None and fast.interpolated is None


def test_blocks_without_edges_are_not_matched_but_filled(texture):
    left, right = integer_pair(texture, 6, 280)
    left = left.copy()
    right = right.copy()
    left[100:160, 100:180] = 128  # a flat patch: no edge, nothing to match
    right[100:160, 94:174] = 128
    stages = stereo.cbma_stages(left, right, max_disparity=24, window=13)
    assert not stages.edges[106:154, 106:174].any()
    assert np.isnan(stages.blocks[8:11, 9:12]).all()  # blocks inside the patch
    assert np.isfinite(stages.disparity).all()  # filled by the interpolation
    assert np.median(stages.disparity[110:150, 110:170]) == pytest.approx(6, abs=0.5)


def test_fill_false_keeps_only_matched_blocks(texture):
    # the same flat patch: the dense map fills it, fill=False leaves it NaN; elsewhere identical
    left, right = integer_pair(texture, 6, 280)
    left, right = left.copy(), right.copy()
    left[100:160, 100:180] = 128
    right[100:160, 94:174] = 128
    stages = stereo.cbma_stages(left, right, max_disparity=24, window=13)
    dense = stereo.disparity(left, right, max_disparity=24)
    sparse = stereo.disparity(left, right, max_disparity=24, fill=False)
    np.testing.assert_array_equal(dense, stages.disparity)  # the default stays the dense map
    np.testing.assert_array_equal(dense, stereo.disparity(left, right, max_disparity=24, fill=True))
    measured = stages.measured
    assert measured.dtype == bool and measured.shape == dense.shape
    np.testing.assert_array_equal(np.isfinite(sparse), measured & np.isfinite(dense))
    np.testing.assert_array_equal(sparse[measured], dense[measured])
    assert np.isnan(sparse[104:143, 117:156]).all()  # the cells of the blocks inside the patch (8..10, 9..11)
    assert measured.mean() > 0.7  # the textured rest is measured
    assert np.median(sparse[np.isfinite(sparse)]) == pytest.approx(6, abs=0.05)
    # the mask is the block grid's cells: block (by, bx) covers rows/columns k·step .. k·step + 12
    step, grid = stages.step, stages.filtered
    assert step == 13
    np.testing.assert_array_equal(measured[6::13, 6::13][: grid.shape[0], : grid.shape[1]], np.isfinite(grid))
    assert not measured[grid.shape[0] * step :].any() and not measured[:, grid.shape[1] * step :].any()


def test_measured_mask_of_a_grid():
    grid = np.array([[1.0, np.nan, 0.0], [np.nan, 2.5, 3.0]], np.float32)
    mask = measured_mask(grid, step=4, half=1, shape=(10, 13))
    expected = np.zeros((10, 13), bool)
    expected[0:4, 0:4] = True
    expected[4:8, 4:12] = True  # d = 0 is not a measurement (≤ 0 is invalid everywhere)
    np.testing.assert_array_equal(mask, expected)
    with pytest.raises(ValueError, match="does not fit"):
        measured_mask(grid, step=4, half=1, shape=(7, 13))
    with pytest.raises(ValueError, match="2-D"):
        measured_mask(grid.ravel(), step=4, half=1, shape=(10, 13))


def test_blank_pair_warns_and_returns_nan():
    blank = np.full((120, 160), 90, np.uint8)
    with pytest.warns(RuntimeWarning, match="blank"):
        result = stereo.disparity(blank, blank, max_disparity=16)
    assert result.shape == (120, 160) and np.isnan(result).all()


def test_repeated_calls_do_not_share_output_buffers(texture):
    a_left, a_right = integer_pair(texture, 5, 280)
    b_left, b_right = integer_pair(texture, 12, 280)
    first = stereo.disparity(a_left, a_right, max_disparity=24)
    kept = first.copy()
    stereo.disparity(b_left, b_right, max_disparity=24)
    np.testing.assert_array_equal(first, kept)


# -- bad input ---------------------------------------------------------------------------------

GOOD = np.zeros((60, 80), np.uint8)


@pytest.mark.parametrize(
    "left, right, kwargs, message",
    [
        (GOOD, np.zeros((60, 81), np.uint8), {}, r"differ in size: \(80, 60\) vs \(81, 60\)"),
        (GOOD, GOOD, {"window": 12}, "window must be an odd integer ≥ 3, got 12"),
        (GOOD, GOOD, {"window": 1}, "window must be an odd integer ≥ 3, got 1"),
        (GOOD, GOOD, {"window": 61}, r"window \(61\) is larger than the image \(80×60\)"),
        (GOOD, GOOD, {"max_disparity": 80}, r"max_disparity \(80\) must be smaller than the image width \(80\)"),
        (GOOD, GOOD, {"max_disparity": 0}, "max_disparity must be a positive integer, got 0"),
        (GOOD.astype(np.float32), GOOD, {}, "left must be uint8, got float32"),
        (GOOD, GOOD.astype(np.uint16), {}, "right must be uint8, got uint16"),
        (np.zeros((60, 80, 4), np.uint8), GOOD, {}, r"left must be H×W grey or H×W×3 colour, got shape \(60, 80, 4\)"),
        ([[0]], GOOD, {}, "left must be a numpy array, got list"),
        (GOOD, GOOD, {"method": "census"}, "unknown method 'census'"),
        (GOOD, GOOD, {"step": 14}, r"step must be an integer in 1..window \(13\), got 14"),
        (GOOD, GOOD, {"interpolation": "cubic"}, "interpolation must be one of linear, poly1, poly2, got 'cubic'"),
        (GOOD, GOOD, {"subpixel": "gauss"}, "subpixel must be one of"),
        (GOOD, GOOD, {"sigma": 0}, "sigma must be > 0 px, got 0"),
        (GOOD, GOOD, {"t_high": 1.5}, r"t_high must be a fraction in \(0, 1\), got 1.5"),
        (GOOD, GOOD, {"median": 4}, r"median must be odd \(blocks\), got 4"),
        (GOOD, GOOD, {"windw": 3}, "unknown option.*windw"),
        (GOOD, GOOD, {"fill": "no"}, "fill must be True or False, got 'no'"),
    ],
)
def test_bad_input_is_a_precise_value_error(left, right, kwargs, message):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the zero images are blank
        with pytest.raises(ValueError, match=message):
            stereo.disparity(left, right, max_disparity=kwargs.pop("max_disparity", 16), **kwargs)


def test_opencv_search_range_never_reaches_the_image_width():
    """max_disparity 319 in a 320-px image: OpenCV's multiple of 16 must stay below the width."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur((rng.random((60, 440)) * 255).astype(np.uint8), (3, 3), 0.8)
    left, right = texture[:, 80:400], texture[:, 120:440]  # a left x shows in the right at x - 40
    assert left.shape == right.shape == (60, 320)
    for method in ("bm", "sgbm"):
        with pytest.warns(RuntimeWarning, match="searches disparities below 304"):
            disp = stereo.disparity(left, right, method=method, max_disparity=319, window=9)
        found = disp[10:50][np.isfinite(disp[10:50])]  # BM leaves x < numDisparities invalid
        assert found.size >= 50, method
        assert np.median(found) == pytest.approx(40, abs=0.5), method
