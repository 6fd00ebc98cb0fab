"""Compiled kernels of `service.detect.colour`'s class masks (numba ``@njit(cache=True)``, single-threaded).

- `open_close`: the 3×3 opening then closing of a mask's crop in one call, exactly OpenCV's
  ``morphologyEx(MORPH_OPEN)`` then ``(MORPH_CLOSE)`` with a 3×3 rectangle on that crop (outside
  the crop counts as neither set nor clear: OpenCV's default border of erosion and dilation).
  The two OpenCV calls cost ~25 µs each on a near ball's 110×110 crop, mostly set-up; the four
  separable min/max passes here ~5 µs (tests/unit/detect/test_mask_kernels.py compares them).

Kept apart from colour.py so that editing colour.py does not invalidate numba's on-disk cache.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _erode_rows(src, dst):
    """dst[r, c] = min of src[r, c-1 .. c+1] inside the crop (0/255 masks: min is bitwise and)."""
    h, w = src.shape
    for r in range(h):
        s = src[r]
        d = dst[r]
        if w == 1:
            d[0] = s[0]
            continue
        d[0] = s[0] & s[1]
        for c in range(1, w - 1):
            d[c] = s[c - 1] & s[c] & s[c + 1]
        d[w - 1] = s[w - 2] & s[w - 1]


@njit(cache=True)
def _erode_cols(src, dst):
    """dst[r, c] = min of src[r-1 .. r+1, c] inside the crop (0/255 masks: min is bitwise and)."""
    h, w = src.shape
    for r in range(h):
        ra = r - 1 if r > 0 else r
        re = r + 1 if r + 1 < h else r
        for c in range(w):
            dst[r, c] = src[ra, c] & src[r, c] & src[re, c]


@njit(cache=True)
def _dilate_rows(src, dst):
    """dst[r, c] = max of src[r, c-1 .. c+1] inside the crop (0/255 masks: max is bitwise or)."""
    h, w = src.shape
    for r in range(h):
        s = src[r]
        d = dst[r]
        if w == 1:
            d[0] = s[0]
            continue
        d[0] = s[0] | s[1]
        for c in range(1, w - 1):
            d[c] = s[c - 1] | s[c] | s[c + 1]
        d[w - 1] = s[w - 2] | s[w - 1]


@njit(cache=True)
def _dilate_cols(src, dst):
    """dst[r, c] = max of src[r-1 .. r+1, c] inside the crop (0/255 masks: max is bitwise or)."""
    h, w = src.shape
    for r in range(h):
        ra = r - 1 if r > 0 else r
        re = r + 1 if r + 1 < h else r
        for c in range(w):
            dst[r, c] = src[ra, c] | src[r, c] | src[re, c]


@njit(cache=True)
def open_close(mask, x0, y0, x1, y1):
    """uint8 (y1-y0)×(x1-x0): ``mask[y0:y1, x0:x1]`` (uint8) opened, then closed, 3×3 (module docstring)."""
    h, w = y1 - y0, x1 - x0
    a = np.empty((h, w), np.uint8)
    b = np.empty((h, w), np.uint8)
    for r in range(h):
        for c in range(w):
            a[r, c] = mask[y0 + r, x0 + c]
    # opening: erode, dilate; closing: dilate, erode (each a row pass, then a column pass)
    _erode_rows(a, b)
    _erode_cols(b, a)
    _dilate_rows(a, b)
    _dilate_cols(b, a)
    _dilate_rows(a, b)
    _dilate_cols(b, a)
    _erode_rows(a, b)
    _erode_cols(b, a)
    return a
