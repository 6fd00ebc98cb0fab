"""`service.detect.hsv_kernels.bgr_to_hsv_rect` (and `colour_inputs.hsv_into`, which calls it)
against OpenCV's ``COLOR_BGR2HSV``, bit for bit, on every 8-bit colour."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.daemon.colour_inputs import hsv_into
from service.detect import hsv_kernels


def test_division_reproduces_opencv_tables():
    """The kernel's premise: float32 quotients rounded give OpenCV's two tables, every entry."""
    assert hsv_kernels.tables_from_division()
    sdiv, hdiv = hsv_kernels.opencv_tables()
    assert sdiv[0] == hdiv[0] == 0 and sdiv[1] == 255 << 12 and hdiv[1] == 122880


def test_every_colour_equals_opencv():
    """All 2^24 BGR values, in slabs of 2^20 (a 1024×1024 view each)."""
    for slab in range(16):
        codes = np.arange(slab << 20, (slab + 1) << 20, dtype=np.uint32)
        bgr = np.stack([(codes >> 16) & 255, (codes >> 8) & 255, codes & 255], -1).astype(np.uint8)
        bgr = bgr.reshape(1024, 1024, 3)
        got = np.zeros_like(bgr)
        hsv_kernels.bgr_to_hsv_rect(bgr, got, 0, 0, 1024, 1024)
        np.testing.assert_array_equal(got, cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV), err_msg=f"slab {slab}")


def test_only_the_rectangle_is_written():
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (60, 80, 3), np.uint8)
    for x0, y0, x1, y1 in ((0, 0, 80, 60), (5, 7, 6, 8), (10, 3, 71, 59), (79, 0, 80, 60), (0, 59, 80, 60)):
        out = np.full_like(bgr, 7)
        hsv_kernels.bgr_to_hsv_rect(bgr, out, x0, y0, x1, y1)
        expected = np.full_like(bgr, 7)
        expected[y0:y1, x0:x1] = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)[y0:y1, x0:x1]
        np.testing.assert_array_equal(out, expected)


def test_hsv_into_clips_and_rejects_bad_buffers():
    rng = np.random.default_rng(4)
    bgr = rng.integers(0, 256, (40, 50, 3), np.uint8)
    out = np.zeros_like(bgr)
    hsv_into(bgr, out, -5, -3, 70, 60)  # clipped to the view
    np.testing.assert_array_equal(out, cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV))
    before = out.copy()
    hsv_into(bgr, out, 30, 20, 30, 25)  # empty: nothing written
    np.testing.assert_array_equal(out, before)
    view = bgr[:, 10:40]  # a strided source is read as it is
    got = np.zeros((40, 30, 3), np.uint8)
    hsv_into(view, got, 0, 0, 30, 40)
    np.testing.assert_array_equal(got, cv2.cvtColor(np.ascontiguousarray(view), cv2.COLOR_BGR2HSV))
    with pytest.raises(ValueError, match="one shape"):
        hsv_into(bgr, np.zeros((40, 51, 3), np.uint8), 0, 0, 5, 5)
    with pytest.raises(ValueError, match="C-contiguous"):
        hsv_into(view, np.zeros((40, 60, 3), np.uint8)[:, ::2], 0, 0, 5, 5)
