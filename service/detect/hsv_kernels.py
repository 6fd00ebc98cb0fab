"""BGR to HSV (numba): OpenCV's ``COLOR_BGR2HSV`` of uint8 as its reference (scalar) code computes
it, bit for bit, on every machine.

OpenCV's integer formulae (``RGB2HSV_b``: ``hsv_shift`` 12; H in 0..179): its two division
tables (255·2^12 / V and 180·2^12 / 6·(V − min), rounded as ``cvRound``) are, for every entry,
float32 quotients rounded to the nearest integer (`tables_from_division` checks it at import),
so the loop computes them per pixel instead of looking them up and vectorises. Why: the daemon
converts a few small rectangles a pair (the tracked balls' windows in the left view, the balls'
epipolar strips in the right), and a ``cv2.cvtColor`` call costs ~40 µs of set-up on a cold
cache whatever its size; and the values are the same on every machine, which OpenCV's are not:
on x86 its SIMD code equals its scalar code, on aarch64 (OpenCV 5.1.0, NEON) it gives S one
lower for 0.045 % of the colours (e.g. BGR 3, 8, 18: S 212 against 213; `make arm64-check`
measures it), so a view converted by OpenCV and one converted here would not give the same
masks there. The daemon converts every view it reads colour from here (`bgr_to_hsv`), windows
and full passes alike. Equal to tests/oracles/hsv_reference.py on all 2^24 colours, and to
``cv2.cvtColor`` on x86 (tests/unit/detect/test_hsv_kernels.py). Its own file so that editing the
Python around it keeps numba's on-disk cache.
"""

from __future__ import annotations

import numpy as np
from numba import njit

HSV_SHIFT = 12
_S_NUM = np.float32(255 << HSV_SHIFT)  # sdiv_table[v] = round(_S_NUM / v)
_H_NUM = np.float32((180 << HSV_SHIFT) / 6)  # hdiv_table180[d] = round(_H_NUM / d): 122880, exact


def opencv_tables() -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's ``sdiv_table`` and ``hdiv_table180`` as it builds them (double quotients, cvRound:
    half to even; entry 0 is 0)."""
    sdiv, hdiv = np.zeros(256, np.int64), np.zeros(256, np.int64)
    for i in range(1, 256):
        sdiv[i] = int(np.rint((255 << HSV_SHIFT) / float(i)))
        hdiv[i] = int(np.rint((180 << HSV_SHIFT) / (6.0 * i)))
    return sdiv, hdiv


def tables_from_division() -> bool:
    """Whether float32 division and rounding give OpenCV's tables for every entry 1..255 (the
    kernel's premise; true by arithmetic, checked once here)."""
    sdiv, hdiv = opencv_tables()
    levels = np.arange(1, 256, dtype=np.float32)
    return bool(
        np.array_equal(np.rint(_S_NUM / levels).astype(np.int64), sdiv[1:])
        and np.array_equal(np.rint(_H_NUM / levels).astype(np.int64), hdiv[1:])
    )


if not tables_from_division():  # pragma: no cover - arithmetic, the same on every IEEE machine
    raise ImportError("float32 division does not reproduce OpenCV's HSV tables here")


@njit(cache=True, nogil=True)
def bgr_to_hsv_rect(bgr, hsv, x0, y0, x1, y1):
    """``hsv[y0:y1, x0:x1]`` = OpenCV's HSV of ``bgr[y0:y1, x0:x1]`` (both C-contiguous H×W×3
    uint8 of one shape; the rectangle inside them, else ValueError)."""
    if bgr.shape != hsv.shape or x0 < 0 or y0 < 0 or x1 > bgr.shape[1] or y1 > bgr.shape[0]:
        raise ValueError("bgr_to_hsv_rect: two views of one shape, the rectangle inside them")
    width = bgr.shape[1]
    src = bgr.reshape(-1)
    dst = hsv.reshape(-1)
    half = np.int32(1 << (HSV_SHIFT - 1))
    s_num, h_num = np.float32(_S_NUM), np.float32(_H_NUM)
    one, zero, full = np.int32(1), np.int32(0), np.int32(180)
    n = x1 - x0
    for y in range(y0, y1):
        start = 3 * (y * width + x0)
        a = src[start : start + 3 * n]
        o = dst[start : start + 3 * n]
        for c in range(n):
            b = np.int32(a[3 * c])
            g = np.int32(a[3 * c + 1])
            r = np.int32(a[3 * c + 2])
            v = max(b, max(g, r))
            diff = v - min(b, min(g, r))
            vr = -np.int32(v == r)
            vg = -np.int32(v == g)
            sdiv = np.int32(np.rint(s_num / np.float32(max(v, one))))
            hdiv = np.int32(np.rint(h_num / np.float32(max(diff, one))))
            s = (diff * sdiv + half) >> HSV_SHIFT
            h = (vr & (g - b)) + (~vr & ((vg & (b - r + 2 * diff)) + (~vg & (r - g + 4 * diff))))
            h = (h * hdiv + half) >> HSV_SHIFT
            h += np.int32(h < zero) * full
            o[3 * c] = np.uint8(h)
            o[3 * c + 1] = np.uint8(s)
            o[3 * c + 2] = np.uint8(v)


def bgr_to_hsv(bgr: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The HSV of a whole BGR view (H×W×3 uint8) as `bgr_to_hsv_rect` computes it, into ``out``
    (a C-contiguous array of its shape, e.g. a reused buffer) or a new array."""
    if not isinstance(bgr, np.ndarray) or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"bgr_to_hsv needs an H×W×3 uint8 image, got {getattr(bgr, 'shape', type(bgr).__name__)}")
    src = bgr if bgr.flags.c_contiguous else np.ascontiguousarray(bgr)
    if out is None:
        out = np.empty_like(src)
    elif out.shape != src.shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous uint8 array of shape {src.shape}")
    bgr_to_hsv_rect(src, out, 0, 0, src.shape[1], src.shape[0])
    return out
