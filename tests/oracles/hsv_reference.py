"""OpenCV's BGR → HSV of uint8 as its reference (scalar) code writes it (``RGB2HSV_b`` in
imgproc's color_hsv: ``hsv_shift`` 12, the two division tables of double quotients rounded as
``cvRound``), in numpy over whole arrays: the oracle `service.detect.hsv_kernels` is checked
against on every machine (tests/unit/detect/test_hsv_kernels.py; OpenCV's own SIMD code equals it
on x86 and differs on aarch64)."""

from __future__ import annotations

import numpy as np

SHIFT = 12


def tables() -> tuple[np.ndarray, np.ndarray]:
    """``sdiv_table`` and ``hdiv_table180``: entry i = round(255·2^12 / i), round(180·2^12 / 6i)
    (ties to even, as cvRound), entry 0 = 0."""
    sdiv, hdiv = np.zeros(256, np.int64), np.zeros(256, np.int64)
    i = np.arange(1, 256, dtype=np.float64)
    sdiv[1:] = np.rint((255 << SHIFT) / i)
    hdiv[1:] = np.rint((180 << SHIFT) / (6.0 * i))
    return sdiv, hdiv


def bgr_to_hsv_reference(bgr: np.ndarray) -> np.ndarray:
    """H×W×3 uint8 BGR → H×W×3 uint8 HSV (H 0..179)."""
    sdiv, hdiv = tables()
    b, g, r = (bgr[..., k].astype(np.int64) for k in range(3))
    v = np.maximum(np.maximum(b, g), r)
    vmin = np.minimum(np.minimum(b, g), r)
    diff = v - vmin
    vr = np.where(v == r, -1, 0)
    vg = np.where(v == g, -1, 0)
    s = (diff * sdiv[v] + (1 << (SHIFT - 1))) >> SHIFT
    h = (vr & (g - b)) + (~vr & ((vg & (b - r + 2 * diff)) + (~vg & (r - g + 4 * diff))))
    h = (h * hdiv[diff] + (1 << (SHIFT - 1))) >> SHIFT
    h = np.where(h < 0, h + 180, h)
    return np.stack([h, s, v], -1).astype(np.uint8)
