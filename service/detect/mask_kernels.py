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


@njit(cache=True)
def _box_mask_row(flat, start, lo, hi, row):
    """row[c] = 255 where ``lo <= flat[start + 3c : start + 3c + 3] <= hi`` in all three channels
    (``cv2.inRange`` of one row of pixels), else 0; a branch-free loop over a contiguous 1-D
    array that vectorises. Returns the row's largest value."""
    l0, l1, l2 = lo[0], lo[1], lo[2]
    h0, h1, h2 = hi[0], hi[1], hi[2]
    px = flat[start : start + 3 * row.size]
    top = np.uint8(0)
    for c in range(row.size):
        a = px[3 * c]
        b = px[3 * c + 1]
        v = px[3 * c + 2]
        inside = np.uint8((a >= l0) & (a <= h0) & (b >= l1) & (b <= h1) & (v >= l2) & (v <= h2))
        value = inside * np.uint8(255)
        row[c] = value
        top = max(top, value)
    return top


@njit(cache=True)
def class_mask_crop(hsv, lows, highs, x0, y0, x1, y1, pad):
    """A colour class's blobs in the window ``hsv[y0:y1, x0:x1]`` in one call: the mask of the
    pixels inside any of the boxes ``lows[k] <= (h, s, v) <= highs[k]`` (``cv2.inRange`` of each,
    or-ed: `service.detect.classes.colour_mask`), the bounding box of its set pixels grown by
    ``pad`` inside the window, and `open_close` of that crop.

    ``hsv``: C-contiguous H×W×3 uint8; the window inside it (else ValueError).
    Returns ``(crop, cx, cy)``: the opened and closed crop (uint8 0/255) and its top-left corner
    in window coordinates; a 0×0 crop when no pixel is set. The same crop as `open_close` of
    `colour_mask`'s window mask over ``cv2.boundingRect`` grown by ``pad`` (what
    tests/oracles/detect_reference.py's `_blob_contours` does with three calls, ``cv2.inRange``'s
    alone ~50 µs on a cold cache).
    """
    if x0 < 0 or y0 < 0 or x1 > hsv.shape[1] or y1 > hsv.shape[0]:
        raise ValueError("class_mask_crop: the window must lie inside the view")
    h, w = max(y1 - y0, 0), max(x1 - x0, 0)
    mask = np.empty((h, w), np.uint8)
    extra = np.empty(w, np.uint8)
    top, bottom, left, right = h, -1, w, -1
    flat = hsv.reshape(-1)  # C-contiguous H×W×3: rows of pixels at unit stride (a view)
    width = hsv.shape[1]
    for r in range(h):
        start = 3 * ((y0 + r) * width + x0)
        row = mask[r]
        peak = _box_mask_row(flat, start, lows[0], highs[0], row)
        for k in range(1, lows.shape[0]):  # a hue range across 179 → 0: two boxes, or-ed
            peak = max(peak, _box_mask_row(flat, start, lows[k], highs[k], extra))
            for c in range(w):
                row[c] |= extra[c]
        if peak == 0:
            continue
        for c in range(w):
            if row[c]:
                left = min(left, c)
                break
        for c in range(w - 1, -1, -1):
            if row[c]:
                right = max(right, c)
                break
        top = min(top, r)
        bottom = r
    if bottom < 0:
        return np.empty((0, 0), np.uint8), 0, 0
    cx0, cy0 = max(0, left - pad), max(0, top - pad)
    cx1, cy1 = min(w, right + 1 + pad), min(h, bottom + 1 + pad)
    return open_close(mask, cx0, cy0, cx1, cy1), cx0, cy0
