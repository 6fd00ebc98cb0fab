"""YUYV to BGR and the Y plane in one pass (numba), OpenCV's ``COLOR_YUV2BGR_YUYV`` bit for bit.

OpenCV's BT.601 video-range fixed-point formulae (``ITUR_BT_601_*``, SHIFT 20; chroma repeated
over each pixel pair), in int32 so that LLVM vectorises the loop: both views of a 320×240 pair
with their Y planes in ≈ 0.06 ms of CPU against ≈ 0.35 ms for OpenCV's cvtColor and
extractChannel on one thread (tests/unit/core/test_yuyv.py checks every (Y, U, V)). Its own file
so that editing the Python around it keeps numba's on-disk cache.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_CY, _CUB, _CUG, _CVG, _CVR = 1220542, 2116026, -409993, -852492, 1673527
_HALF = 1 << 19


@njit(cache=True, nogil=True, boundscheck=False)
def yuyv_to_bgr_grey(raw, bgr, grey):
    """``raw``: 2·N YUYV bytes (1-D uint8, N even); writes ``bgr`` (3·N, 1-D uint8) and the Y plane
    ``grey`` (N, 1-D uint8)."""
    half, cy, cub, cug, cvg, cvr = (
        np.int32(_HALF),
        np.int32(_CY),
        np.int32(_CUB),
        np.int32(_CUG),
        np.int32(_CVG),
        np.int32(_CVR),
    )
    zero, sixteen, mid = np.int32(0), np.int32(16), np.int32(128)
    for i in range(grey.size // 2):
        y0 = np.int32(raw[4 * i])
        u = np.int32(raw[4 * i + 1]) - mid
        y1 = np.int32(raw[4 * i + 2])
        v = np.int32(raw[4 * i + 3]) - mid
        grey[2 * i] = y0
        grey[2 * i + 1] = y1
        r = half + cvr * v
        g = half + cvg * v + cug * u
        b = half + cub * u
        a = max(y0 - sixteen, zero) * cy
        c = max(y1 - sixteen, zero) * cy
        bgr[6 * i] = min(max((a + b) >> 20, 0), 255)
        bgr[6 * i + 1] = min(max((a + g) >> 20, 0), 255)
        bgr[6 * i + 2] = min(max((a + r) >> 20, 0), 255)
        bgr[6 * i + 3] = min(max((c + b) >> 20, 0), 255)
        bgr[6 * i + 4] = min(max((c + g) >> 20, 0), 255)
        bgr[6 * i + 5] = min(max((c + r) >> 20, 0), 255)
