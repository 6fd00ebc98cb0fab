"""YUYV to BGR in a rectangle with each pixel's chroma interpolated (numba).

A YUYV camera (and `service.core.yuyv.to_yuyv`, OpenCV's conversion) gives one U and one V per
pixel pair, their mean: the sample sits between the two pixels. OpenCV's YUYV→BGR repeats it over
the pair, which shifts a coloured edge by up to a pixel in the colour masks. Here each pixel's
chroma is the linear interpolation of its pair's and the nearer neighbouring pair's (weights 3/4
and 1/4; the image's first and last pair repeated), converted with OpenCV's own BT.601 video-range
fixed-point formulae: where the chroma is flat the result is OpenCV's, bit for bit
(tests/unit/detect/test_chroma_kernels.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# OpenCV's ITUR_BT_601 coefficients of its YUV 4:2:2 → RGB conversion (SHIFT = 20)
_CY, _CUB, _CUG, _CVG, _CVR = 1220542, 2116026, -409993, -852492, 1673527
_HALF = 1 << 19


@njit(cache=True, nogil=True, inline="always")
def _sat(value):
    v = value >> 20
    return np.uint8(0 if v < 0 else (255 if v > 255 else v))


@njit(cache=True, nogil=True, inline="always")
def _pixel(out, y, x, luma, u, v):
    lum = (luma - 16 if luma > 16 else 0) * _CY + _HALF
    out[y, x, 0] = _sat(lum + _CUB * u)
    out[y, x, 1] = _sat(lum + _CVG * v + _CUG * u)
    out[y, x, 2] = _sat(lum + _CVR * v)


@njit(cache=True, nogil=True)
def yuyv_to_bgr_interpolated(yuyv, x0, y0, x1, y1, out):
    """Write BGR (uint8) of ``yuyv`` (H×W×2 uint8) rows y0..y1-1, columns x0..x1-1 into the same
    pixels of ``out`` (H×W×3 uint8), each pixel's chroma interpolated (module docstring)."""
    pairs = yuyv.shape[1] // 2
    k0, k1 = x0 >> 1, (x1 + 1) >> 1
    for y in range(y0, y1):
        row = yuyv[y]
        for k in range(k0, k1):
            kl = k - 1 if k > 0 else k
            kr = k + 1 if k + 1 < pairs else k
            uc, vc = 3 * np.int32(row[2 * k, 1]), 3 * np.int32(row[2 * k + 1, 1])
            x = 2 * k
            if x >= x0:
                u = ((uc + np.int32(row[2 * kl, 1]) + 2) >> 2) - 128
                v = ((vc + np.int32(row[2 * kl + 1, 1]) + 2) >> 2) - 128
                _pixel(out, y, x, np.int32(row[x, 0]), u, v)
            if x + 1 < x1:
                u = ((uc + np.int32(row[2 * kr, 1]) + 2) >> 2) - 128
                v = ((vc + np.int32(row[2 * kr + 1, 1]) + 2) >> 2) - 128
                _pixel(out, y, x + 1, np.int32(row[x + 1, 0]), u, v)
