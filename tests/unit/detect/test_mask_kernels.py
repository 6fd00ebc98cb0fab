"""`service.detect.mask_kernels`: `open_close` against OpenCV's 3×3 opening then closing, bit for bit;
`class_mask_crop` against ``cv2.inRange``, ``cv2.boundingRect`` and that."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.detect.classes import ColourClass, colour_mask, range_bounds
from service.detect.mask_kernels import class_mask_crop, open_close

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


# -- class_mask_crop: the window's class mask, its bounding box and open_close in one call ------


def _window_reference(hsv, colour_class, window, pad):
    """What tests/oracles/detect_reference.py's `_blob_contours(colour_mask(window))` computes before
    findContours: the opened and closed crop over the mask's bounding box grown by ``pad``, and its
    corner in the window."""
    x0, y0, x1, y1 = window
    mask = colour_mask(hsv[y0:y1, x0:x1], colour_class)
    bx, by, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return None
    cx0, cy0 = max(0, bx - pad), max(0, by - pad)
    cx1, cy1 = min(mask.shape[1], bx + bw + pad), min(mask.shape[0], by + bh + pad)
    return _opencv(np.ascontiguousarray(mask[cy0:cy1, cx0:cx1])), cx0, cy0


@pytest.mark.parametrize(
    "colour_class",
    [
        ColourClass(label="ball", hsv_ranges=(((4, 140, 50), (24, 255, 255)),), kind="ball"),
        ColourClass(label="red", hsv_ranges=(((170, 100, 60), (8, 255, 255)),), kind="ball"),  # across 179 → 0
        ColourClass(label="two", hsv_ranges=(((30, 40, 40), (60, 255, 255)), ((100, 50, 50), (130, 255, 255)))),
    ],
    ids=["orange", "red-wrap", "two-boxes"],
)
def test_class_mask_crop_equals_inrange_boundingrect_open_close(colour_class):
    rng = np.random.default_rng(11)
    lows, highs = range_bounds(colour_class)
    for trial in range(150):
        bgr = cv2.GaussianBlur(rng.integers(0, 256, (60, 80, 3), np.uint8), (5, 5), float(rng.uniform(0.5, 3)))
        for _ in range(int(rng.integers(0, 3))):  # discs of the class's colours
            hue = int(rng.integers(0, 180))
            colour = cv2.cvtColor(np.uint8([[[hue, 220, 200]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
            cv2.circle(bgr, tuple(int(v) for v in rng.integers(0, 80, 2)), int(rng.integers(2, 15)), colour, -1)
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        x0, y0 = (int(v) for v in rng.integers(0, 40, 2))
        x1, y1 = x0 + int(rng.integers(1, 80 - x0 + 1)), y0 + int(rng.integers(1, 60 - y0 + 1))
        pad = int(rng.integers(0, 6))
        crop, cx, cy = class_mask_crop(hsv, lows, highs, x0, y0, x1, y1, pad)
        expected = _window_reference(hsv, colour_class, (x0, y0, x1, y1), pad)
        if expected is None:
            assert crop.shape == (0, 0), trial
        else:
            np.testing.assert_array_equal(crop, expected[0], err_msg=f"trial {trial}")
            assert (cx, cy) == expected[1:], trial


def test_class_mask_crop_refuses_a_window_outside_the_view():
    """The kernel reads the view flat: a window past its sides would read other rows or memory."""
    klass = ColourClass(label="ball", hsv_ranges=(((4, 140, 50), (24, 255, 255)),), kind="ball")
    lows, highs = range_bounds(klass)
    hsv = np.zeros((20, 30, 3), np.uint8)
    for window in ((-1, 0, 10, 10), (0, -1, 10, 10), (0, 0, 31, 10), (0, 0, 10, 21)):
        with pytest.raises(ValueError, match="inside the view"):
            class_mask_crop(hsv, lows, highs, *window, 4)


def test_window_contours_clip_a_window_to_the_view():
    """`colour._window_contours` treats a window past the view's sides as a slice would (clipped)."""
    from service.detect import colour

    klass = ColourClass(label="ball", hsv_ranges=(((4, 140, 50), (24, 255, 255)),), kind="ball")
    bgr = np.full((40, 60, 3), 30, np.uint8)
    cv2.circle(bgr, (3, 20), 8, (20, 120, 235), -1)  # cut by the left side
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    whole = colour._window_contours(hsv, klass, (0, 0, 60, 40))
    assert len(whole) == 1
    for window in ((-5, -5, 65, 45), (-20, 0, 30, 40)):
        got = colour._window_contours(hsv, klass, window)
        assert len(got) == 1 and np.array_equal(got[0], whole[0])
    assert colour._window_contours(hsv, klass, (70, 0, 90, 40)) == ()
