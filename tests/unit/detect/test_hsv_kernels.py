"""`service.detect.hsv_kernels` (and `colour_inputs.hsv_into`, which calls it) against OpenCV's
reference HSV code (tests/oracles/hsv_reference.py) on every 8-bit colour, bit for bit, on every
machine; against ``cv2.cvtColor`` too: equal on x86, and on other machines (aarch64's NEON code)
at most one saturation level apart on a few colours."""

from __future__ import annotations

import platform

import cv2
import numpy as np
import pytest

from service.daemon.colour_inputs import hsv_into
from service.detect import hsv_kernels
from tests.oracles.hsv_reference import bgr_to_hsv_reference

X86 = platform.machine().lower() in ("x86_64", "amd64", "i686", "i386")


def _slab(index: int) -> np.ndarray:
    """Colours index·2^20 .. (index + 1)·2^20 - 1 (B the high byte) as a 1024×1024 BGR view."""
    codes = np.arange(index << 20, (index + 1) << 20, dtype=np.uint32)
    bgr = np.stack([(codes >> 16) & 255, (codes >> 8) & 255, codes & 255], -1).astype(np.uint8)
    return bgr.reshape(1024, 1024, 3)


def test_division_reproduces_opencv_tables():
    """The kernel's premise: float32 quotients rounded give OpenCV's two tables, every entry."""
    assert hsv_kernels.tables_from_division()
    sdiv, hdiv = hsv_kernels.opencv_tables()
    assert sdiv[0] == hdiv[0] == 0 and sdiv[1] == 255 << 12 and hdiv[1] == 122880


def test_every_colour_equals_opencvs_reference_code():
    """All 2^24 BGR values, in slabs of 2^20; ``cv2.cvtColor`` equal too on x86, elsewhere within
    one level of S (H and V equal) on at most 0.1 % of the colours."""
    differ = 0
    for slab in range(16):
        bgr = _slab(slab)
        got = np.zeros_like(bgr)
        hsv_kernels.bgr_to_hsv_rect(bgr, got, 0, 0, 1024, 1024)
        np.testing.assert_array_equal(got, bgr_to_hsv_reference(bgr), err_msg=f"slab {slab}")
        opencv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        if X86:
            np.testing.assert_array_equal(got, opencv, err_msg=f"slab {slab}")
        else:
            delta = got.astype(np.int16) - opencv
            assert np.all(delta[..., [0, 2]] == 0) and np.all(np.abs(delta[..., 1]) <= 1)
            differ += int(np.count_nonzero(delta[..., 1]))
    assert differ <= (1 << 24) // 1000


def test_only_the_rectangle_is_written():
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (60, 80, 3), np.uint8)
    reference = bgr_to_hsv_reference(bgr)
    for x0, y0, x1, y1 in ((0, 0, 80, 60), (5, 7, 6, 8), (10, 3, 71, 59), (79, 0, 80, 60), (0, 59, 80, 60)):
        out = np.full_like(bgr, 7)
        hsv_kernels.bgr_to_hsv_rect(bgr, out, x0, y0, x1, y1)
        expected = np.full_like(bgr, 7)
        expected[y0:y1, x0:x1] = reference[y0:y1, x0:x1]
        np.testing.assert_array_equal(out, expected)


def test_whole_views_and_hsv_into_clip_and_reject_bad_buffers():
    rng = np.random.default_rng(4)
    bgr = rng.integers(0, 256, (40, 50, 3), np.uint8)
    reference = bgr_to_hsv_reference(bgr)
    np.testing.assert_array_equal(hsv_kernels.bgr_to_hsv(bgr), reference)
    buffer = np.zeros_like(bgr)
    assert hsv_kernels.bgr_to_hsv(bgr[:, ::-1], buffer) is buffer  # a strided view: read as it is
    np.testing.assert_array_equal(buffer, bgr_to_hsv_reference(np.ascontiguousarray(bgr[:, ::-1])))
    out = np.zeros_like(bgr)
    hsv_into(bgr, out, -5, -3, 70, 60)  # clipped to the view
    np.testing.assert_array_equal(out, reference)
    before = out.copy()
    hsv_into(bgr, out, 30, 20, 30, 25)  # empty: nothing written
    np.testing.assert_array_equal(out, before)
    view = bgr[:, 10:40]  # a strided source is read as it is
    got = np.zeros((40, 30, 3), np.uint8)
    hsv_into(view, got, 0, 0, 30, 40)
    np.testing.assert_array_equal(got, reference[:, 10:40])
    with pytest.raises(ValueError, match="one shape"):
        hsv_into(bgr, np.zeros((40, 51, 3), np.uint8), 0, 0, 5, 5)
    with pytest.raises(ValueError, match="C-contiguous"):
        hsv_into(view, np.zeros((40, 60, 3), np.uint8)[:, ::2], 0, 0, 5, 5)
    with pytest.raises(ValueError, match="C-contiguous"):
        hsv_kernels.bgr_to_hsv(bgr, np.zeros((40, 100, 3), np.uint8)[:, ::2])
    with pytest.raises(ValueError, match="H×W×3"):
        hsv_kernels.bgr_to_hsv(bgr[..., 0])


def test_the_kernel_refuses_rectangles_outside_the_views():
    bgr = np.zeros((10, 12, 3), np.uint8)
    for rect in ((-1, 0, 5, 5), (0, 0, 13, 5), (0, 0, 5, 11)):
        with pytest.raises(ValueError, match="inside them"):
            hsv_kernels.bgr_to_hsv_rect(bgr, np.zeros_like(bgr), *rect)
    with pytest.raises(ValueError, match="one shape"):
        hsv_kernels.bgr_to_hsv_rect(bgr, np.zeros((10, 13, 3), np.uint8), 0, 0, 5, 5)
