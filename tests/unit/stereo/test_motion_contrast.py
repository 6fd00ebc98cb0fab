"""`service.stereo.motion.reduce_view_contrast`: the reduced view and its contrast in one compiled
pass are `reduce_view`'s view and ``cv2.meanStdDev``'s standard deviation, the same bits, on
views of every contrast (blank to full range) and sizes (scales 4 and 8; other scales and dtypes
take the two calls)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.stereo import motion as mo


def _views(rng):
    for k in range(300):
        h, w = int(rng.integers(64, 260)), int(rng.integers(64, 340))
        spread = (0.0, 0.4, 3.0, 20.0, 80.0)[k % 5]
        view = rng.normal(rng.uniform(20, 230), spread, (h, w)) if spread else np.full((h, w), rng.integers(256))
        yield np.clip(np.rint(view), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("scale", [4, 8, 2, 3])
def test_reduce_view_contrast_is_reduce_view_and_opencvs_std(scale):
    rng = np.random.default_rng(scale)
    for grey in _views(rng):
        small, contrast = mo.reduce_view_contrast(grey, scale)
        want = mo.reduce_view(grey, scale)
        assert small.dtype == want.dtype and np.array_equal(small, want)
        assert type(contrast) is float and contrast == float(cv2.meanStdDev(want)[1][0, 0])


def test_float_views_and_bad_input_take_reduce_view():
    grey = np.random.default_rng(0).uniform(0, 255, (120, 160)).astype(np.float32)
    small, contrast = mo.reduce_view_contrast(grey, 4)
    assert np.array_equal(small, mo.reduce_view(grey, 4)) and contrast == float(cv2.meanStdDev(small)[1][0, 0])
    with pytest.raises(ValueError):
        mo.reduce_view_contrast(np.zeros((40, 40), np.uint8), 8)
