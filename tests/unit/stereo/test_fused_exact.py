"""CBMA's single-pair path in one compiled call (`service.stereo.fused`, issue 20: fewer calls per
pair for a daemon whose caches are cold after each sleep) gives what the separate stages give: the
mirror is cv2.flip's, and the matcher's Canny map, block grids, too-close blocks and maps are
equal either way on textured, binary, faint, blank and odd-sized pairs, with the daemon's options
and others."""

from __future__ import annotations

import contextlib

import cv2
import numpy as np
import pytest

from service.stereo import fused, matcher
from service.stereo.fused_kernels import _mirror


@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (240, 320), (33, 161)])
def test_the_mirror_is_cv2_flip(shape):
    view = np.random.default_rng(shape[1]).integers(0, 256, shape, dtype=np.uint8)
    out = np.full((shape[0], shape[1] + 37), 9, np.uint8)  # the workspace's spare columns
    _mirror(view, out)
    assert np.array_equal(out[:, : shape[1]], cv2.flip(view, 1)) and (out[:, shape[1] :] == 9).all()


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
            for path in ("fused", "stages"):
                if path == "stages":
                    monkeypatch.setattr(fused, "applies", lambda opts, shape: False)
                else:
                    monkeypatch.undo()
                    assert fused.applies(matcher._check_options("cbma", _cbma(options)), left.shape)
                result = matcher.cbma_stages(left, right, keep=keep, lazy=lazy, **options)
                dense = result.later() if lazy else result.disparity
                runs.append((dense.copy(), result.filtered.copy(), result.near.copy(), result.edges))
            monkeypatch.undo()
            (a, fa, na, ea), (b, fb, nb, eb) = runs
            assert np.array_equal(a, b, equal_nan=True)
            assert np.array_equal(fa, fb, equal_nan=True) and np.array_equal(na, nb)
            assert (ea is None and eb is None) or np.array_equal(ea, eb)


def _cbma(options):
    return {k: v for k, v in options.items() if k not in ("max_disparity", "window")}
