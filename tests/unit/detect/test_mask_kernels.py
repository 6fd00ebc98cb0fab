"""`service.detect.mask_kernels.open_close` against OpenCV's 3×3 opening then closing, bit for bit."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.detect.mask_kernels import open_close

KERNEL3 = np.ones((3, 3), np.uint8)


def _opencv(mask: np.ndarray) -> np.ndarray:
    return cv2.morphologyEx(cv2.morphologyEx(mask, cv2.MORPH_OPEN, KERNEL3), cv2.MORPH_CLOSE, KERNEL3)


@pytest.mark.parametrize("density", [0.02, 0.3, 0.5, 0.7, 0.98])
def test_open_close_equals_opencv_on_random_crops(density):
    rng = np.random.default_rng(int(density * 100))
    for _ in range(200):
        h, w = (int(n) for n in rng.integers(1, 40, 2))
        mask = np.where(rng.random((h + 12, w + 12)) < density, 255, 0).astype(np.uint8)
        y0, x0 = (int(n) for n in rng.integers(0, 12, 2))
        crop = mask[y0 : y0 + h, x0 : x0 + w]
        got = open_close(mask, x0, y0, x0 + w, y0 + h)
        assert got.dtype == np.uint8 and got.shape == (h, w)
        np.testing.assert_array_equal(got, _opencv(crop))


def test_open_close_equals_opencv_on_discs_and_edges():
    """Discs with holes and specks, cut by the crop's sides; one-pixel rows and columns."""
    mask = np.zeros((120, 160), np.uint8)
    cv2.circle(mask, (60, 50), 30, 255, -1)
    cv2.circle(mask, (62, 45), 4, 0, -1)  # a highlight's hole
    cv2.circle(mask, (150, 110), 20, 255, -1)  # cut by the image's corner
    mask[5, 5] = mask[100, 20] = 255  # salt
    mask[50, 60] = 0  # pepper
    for x0, y0, x1, y1 in (
        (0, 0, 160, 120),
        (25, 10, 100, 90),
        (40, 30, 61, 51),
        (130, 90, 160, 120),
        (0, 50, 160, 51),
        (60, 0, 61, 120),
    ):
        np.testing.assert_array_equal(open_close(mask, x0, y0, x1, y1), _opencv(mask[y0:y1, x0:x1]))
    assert open_close(mask, 0, 0, 160, 120).sum() > 0
