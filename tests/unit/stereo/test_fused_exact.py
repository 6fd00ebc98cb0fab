"""CBMA's single-pair path in one compiled call (`service.stereo.fused`, issue 20: fewer calls per
pair for a daemon whose caches are cold after each sleep) gives what the separate stages give: the
Canny map, both views and the mirror (cv2.flip's) of its first part, and the matcher's Canny map,
block grids, too-close blocks and maps either way on textured, binary, faint, blank and
odd-sized pairs, with the daemon's options and others; the block points and the blank test are
numpy's and OpenCV's answers."""

from __future__ import annotations

import contextlib

import cv2
import numpy as np
import pytest

from service.stereo import fused, matcher
from service.stereo.fused_kernels import _one_grey_level, _prepare_views
from service.stereo.kernels import _canny_core, _gauss5_sigma1, _xsobel
from service.stereo.prefilters import CANNY_MIN_GRADIENT, XSOBEL_CAP


def separate(left, right, t_high):
    """The stages' kernels one after the other: (edges, weak pixels kept, left view, right view)."""
    shape = left.shape
    rows, blurred = np.empty(shape, np.uint16), np.empty(shape, np.uint8)
    _gauss5_sigma1(left, rows, blurred)
    dx, dy, mag = np.empty(shape, np.int16), np.empty(shape, np.int16), np.empty(shape, np.int32)
    weak = np.zeros((shape[0], -(-shape[1] // 8) * 8), np.uint8)
    stack, edges = np.empty(left.size, np.int32), np.empty(shape, np.uint8)
    count = _canny_core(blurred, t_high, CANNY_MIN_GRADIENT, dx, dy, mag, weak, stack, edges)
    views = np.empty(shape, np.uint8), np.empty(shape, np.uint8)
    _xsobel(left, XSOBEL_CAP, views[0])
    _xsobel(right, XSOBEL_CAP, views[1])
    return edges, count, *views


def in_one_call(left, right, t_high):
    """`_prepare_views` into buffers as `service.stereo.fused` gives them, the mirror's spare columns."""
    height, width = left.shape
    shape = left.shape
    canny = (
        np.empty(shape, np.uint16),
        np.empty(shape, np.uint8),
        np.empty(shape, np.int16),
        np.empty(shape, np.int16),
    )
    canny += (np.empty(shape, np.int32), np.zeros((height, -(-width // 8) * 8), np.uint8))
    canny += (np.empty(left.size, np.int32), np.empty(shape, np.uint8))
    views = (np.empty(shape, np.uint8), np.empty(shape, np.uint8))
    right_rev = np.full((height, width + 40), 9, np.uint8)
    count = _prepare_views(left, right, t_high, CANNY_MIN_GRADIENT, XSOBEL_CAP, canny, views, right_rev)
    assert (right_rev[:, width:] == 9).all()  # the spare columns untouched
    return canny[7], count, views[0], views[1], right_rev[:, :width]


def textures(shape, seed):
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    yield noise
    yield cv2.GaussianBlur(noise, (0, 0), 2.0)
    yield np.where(rng.random(shape) < 0.5, 0, 255).astype(np.uint8)  # the extremes
    yield np.full(shape, 77, np.uint8)  # blank: no gradient
    steps = np.zeros(shape, np.uint8)
    steps[:, shape[1] // 3 :] = 200
    steps[shape[0] // 2 :, :] //= 2
    yield steps + rng.integers(0, 3, shape, dtype=np.uint8)  # edges in faint noise


@pytest.mark.parametrize("shape", [(5, 5), (6, 9), (31, 17), (121, 163), (240, 320)])
@pytest.mark.parametrize("t_high", [0.02, 0.005, 0.3])
def test_the_one_call_gives_the_stages_kernels_results(shape, t_high):
    for index, left in enumerate(textures(shape, shape[0] * 7 + shape[1])):
        right = np.roll(left, -3, axis=1) if index % 2 else left[::-1].copy()
        edges, count, view_left, view_right = separate(left, right, t_high)
        got = in_one_call(left, right, t_high)
        assert np.array_equal(got[0], edges), index
        assert got[1] == count
        assert np.array_equal(got[2], view_left) and np.array_equal(got[3], view_right)
        assert np.array_equal(got[4], cv2.flip(view_right, 1))


def pairs():
    rng = np.random.default_rng(5)
    base = cv2.GaussianBlur(rng.integers(0, 256, (240, 480), dtype=np.uint8), (0, 0), 1.2)
    yield base[:, 100:420], base[:, 80:400]  # 20 px everywhere
    near = base[:, 100:420].copy()
    near[60:180, 100:200] = base[60:180, 0:100]  # a patch nearer than the range
    yield near, base[:, 80:400]
    yield np.full((240, 320), 90, np.uint8), np.full((240, 320), 90, np.uint8)  # blank
    yield base[:101, 7:200], base[:101, 0:193]  # an odd size
    binary = np.where(rng.random((120, 200)) < 0.5, 0, 255).astype(np.uint8)  # the extremes
    yield binary[:, 10:], binary[:, :-10]
    faint = np.full((120, 160), 100, np.uint8) + rng.integers(0, 3, (120, 160), dtype=np.uint8)
    faint[:, 80:] += 60  # one edge in sensor noise (Canny's least threshold)
    yield faint, np.roll(faint, -4, axis=1)


@pytest.mark.parametrize(
    "options",
    [
        dict(max_disparity=64),
        dict(max_disparity=159, refine=False),  # the daemon's
        dict(max_disparity=48, median=0, near_check=False, subpixel="parabola", fill=False),
        dict(max_disparity=32, window=9, step=5, min_edges=3, uniqueness=0.0),
    ],
)
def test_the_matcher_gives_the_same_results_either_way(options, monkeypatch):
    for left, right in pairs():
        for keep, lazy in ((True, False), (False, False), (False, True)):
            with pytest.warns(RuntimeWarning) if left.min() == left.max() else contextlib.nullcontext():
                left, right = matcher.validate_pair(
                    left, right, max_disparity=options["max_disparity"], window=options.get("window", 13)
                )
            runs = []
            for path in ("stages", "fused", "fused, timed"):  # timed: Canny and the views a call apart
                if path == "stages":
                    monkeypatch.setattr(fused, "applies", lambda opts, shape: False)
                else:
                    monkeypatch.undo()
                    assert fused.applies(matcher._check_options("cbma", _cbma(options)), left.shape)
                timings = {} if path.endswith("timed") else None
                result = matcher.cbma_stages(left, right, keep=keep, lazy=lazy, timings=timings, **options)
                dense = result.later() if lazy else result.disparity
                runs.append((dense.copy(), result.filtered.copy(), result.near.copy(), result.edges))
                assert timings is None or {"canny", "cost", "sad"} <= set(timings)
            monkeypatch.undo()
            (a, fa, na, ea) = runs[0]
            for b, fb, nb, eb in runs[1:]:
                assert np.array_equal(a, b, equal_nan=True)
                assert np.array_equal(fa, fb, equal_nan=True) and np.array_equal(na, nb)
                assert (ea is None and eb is None) or np.array_equal(ea, eb)


def _cbma(options):
    return {k: v for k, v in options.items() if k not in ("max_disparity", "window")}


def test_one_grey_level_is_minmaxlocs_low_equal_high():
    rng = np.random.default_rng(4)
    flat = np.full((240, 320), 17, np.uint8)
    last = flat.copy()
    last[-1, -1] = 18  # the only other level, the last pixel read
    colour = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    colour[..., 1] = 5
    for image in (flat, last, rng.integers(0, 256, (13, 13), dtype=np.uint8), colour[:, :, 1], flat[::2, 3:]):
        low, high, _, _ = cv2.minMaxLoc(image)
        assert _one_grey_level(image) == (low == high)
