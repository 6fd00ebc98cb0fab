"""Compiled kernels of `service.fusion.estimate`'s hot path (numba ``@njit(cache=True)``, single-threaded).

- `rim_costs`: a ball's rim match in one pass: the soft colour membership of the left ROI and of
  the right epipolar strip (the per-box H, S, V penalty tables of `fusion._membership_luts`,
  saturating sums, max over boxes: exactly `fusion.colour_membership`), then the SSD of the ROI
  at every disparity, exact (integer-valued float32 partial sums below 2²⁴; OpenCV's
  ``matchTemplate(TM_SQDIFF)`` that it replaces rounds in float32).
- `rim_match`: `pick_minimum` of `rim_costs` in one call.
- `pick_minimum`: the sub-pixel minimum and the match quality of a cost curve (the rules of
  `fusion.rim_disparity`).
- `floor_table_distance`: one point of a floor table (`fusion.table_distances`' fast path).
- `band_counts`: how many sorted values each band holds (`depth.measure_roi`'s mode search).

Kept apart from fusion.py so that editing fusion.py does not invalidate numba's on-disk cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _membership(hsv, luts, y0, y1, x0, x1, out):
    """Soft membership (0..255) of ``hsv[y0:y1, x0:x1]`` into ``out`` ((y1-y0)×(x1-x0)):
    per box 255 - min(255, pen_h + pen_s + pen_v), the maximum over the boxes."""
    nbox = luts.shape[0]
    w = x1 - x0
    for r in range(y1 - y0):
        o = out[r]
        src = hsv[y0 + r, x0:x1]  # one row's pixels: no 3-D index arithmetic per pixel
        if nbox == 1:  # one box: its membership (never below 0, the maximum's start)
            lut_h = luts[0, 0]
            lut_s = luts[0, 1]
            lut_v = luts[0, 2]
            for c in range(w):
                p = np.int32(lut_h[src[c, 0]]) + np.int32(lut_s[src[c, 1]]) + np.int32(lut_v[src[c, 2]])
                o[c] = np.float32(255 - min(p, 255))
            continue
        for c in range(w):
            o[c] = 0.0
        for b in range(nbox):
            lut_h = luts[b, 0]
            lut_s = luts[b, 1]
            lut_v = luts[b, 2]
            for c in range(w):
                p = np.int32(lut_h[src[c, 0]]) + np.int32(lut_s[src[c, 1]]) + np.int32(lut_v[src[c, 2]])
                m = np.float32(255 - min(p, 255))
                if m > o[c]:
                    o[c] = m


@njit(cache=True, fastmath=True)
def _ssd_row_sums(ml, mr, costs):
    """costs[i] += Σ_r Σ_k (mr[r, k + n-1-i] - ml[r, k])² (float32 memberships 0..255).

    Exact: every partial sum is an integer below 2²⁴ (at most 256 columns of 255² per chunk),
    so float32 holds it exactly in any summation order (fastmath only lets it vectorise).
    """
    h, w = ml.shape
    n = costs.size
    for r in range(h):
        for k0 in range(0, w, 256):
            k1 = min(w, k0 + 256)
            a = ml[r, k0:k1]  # 1-D slices: numba vectorises the inner loop
            for i in range(n):
                shift = n - 1 - i
                b = mr[r, k0 + shift : k1 + shift]
                acc = np.float32(0.0)
                for k in range(k1 - k0):
                    diff = b[k] - a[k]
                    acc += diff * diff
                costs[i] += acc


@njit(cache=True)
def rim_costs(left_hsv, right_hsv, luts, y0, y1, x0, x1, d_lo, d_hi):
    """SSD of the left ROI's membership against the right view's, per disparity.

    Parameters
    ----------
    left_hsv, right_hsv : uint8 H×W×3 (OpenCV HSV)
    luts : uint8 (boxes, 3, 256)
        Penalty tables (255 = one whole unit) for H, S and V per HSV box.
    y0, y1, x0, x1 : int
        The ROI in the left view (y1, x1 exclusive); needs x0 - d_hi + 1 >= 0.
    d_lo, d_hi : int
        Disparities d_lo .. d_hi - 1, px.

    Returns
    -------
    float64 array, (d_hi - d_lo,)
        Entry i: Σ (M_R[y, x - (d_lo + i)] - M_L[y, x])² over the ROI (membership units²), exact.
    """
    h = y1 - y0
    w = x1 - x0
    n = d_hi - d_lo
    xs = x0 - d_hi + 1  # the strip's first column in the right view
    ml = np.empty((h, w), np.float32)
    mr = np.empty((h, w + n - 1), np.float32)
    _membership(left_hsv, luts, y0, y1, x0, x1, ml)
    _membership(right_hsv, luts, y0, y1, xs, x1 - d_lo, mr)
    costs = np.zeros(n, np.float64)
    _ssd_row_sums(ml, mr, costs)
    return costs


@njit(cache=True)
def pick_minimum(costs):
    """(index + sub-pixel offset, quality) of a cost curve's minimum; (NaN, 0) at a range end.

    The parabola through the minimum and its neighbours gives the offset (clipped to ±0.5; 0 if
    not convex); quality = 1 - min / median, clipped to 0..1 (0 if the median is 0).
    """
    n = costs.size
    best = 0
    for i in range(1, n):
        if costs[i] < costs[best]:
            best = i
    if best == 0 or best == n - 1:
        return np.nan, 0.0
    cm, c0, cp = costs[best - 1], costs[best], costs[best + 1]
    denom = cm - 2.0 * c0 + cp
    offset = 0.0
    if denom > 0:
        offset = min(0.5, max(-0.5, 0.5 * (cm - cp) / denom))
    median = np.median(costs)
    quality = 0.0
    if median > 0:
        quality = min(1.0, max(0.0, 1.0 - c0 / median))
    return best + offset, quality


@njit(cache=True)
def floor_table_distance(forward, lateral, valid, u, v):
    """Ground distance (cm) of one image point in a floor table's arrays; NaN outside its field.

    `calibration_tables.table.FloorTable.lookup_many`'s rule for one point, in the same float64
    arithmetic: bilinear between pixel centres of ``forward`` and ``lateral`` (H×W), valid where
    the nearest pixel (rounded half to even) is.
    """
    h, w = forward.shape
    if not (u >= 0.0 and u <= w - 1 and v >= 0.0 and v <= h - 1):  # also False for NaN
        return np.nan
    if not valid[int(np.rint(v)), int(np.rint(u))]:
        return np.nan
    u0 = min(int(math.floor(u)), w - 2) if w > 1 else 0
    v0 = min(int(math.floor(v)), h - 2) if h > 1 else 0
    fu = u - u0
    fv = v - v0
    u1 = min(u0 + 1, w - 1)
    v1 = min(v0 + 1, h - 1)
    gu = 1 - fu
    gv = 1 - fv
    f = (
        np.float64(forward[v0, u0]) * gu * gv
        + np.float64(forward[v0, u1]) * fu * gv
        + np.float64(forward[v1, u0]) * gu * fv
        + np.float64(forward[v1, u1]) * fu * fv
    )
    lat = (
        np.float64(lateral[v0, u0]) * gu * gv
        + np.float64(lateral[v0, u1]) * fu * gv
        + np.float64(lateral[v1, u0]) * gu * fv
        + np.float64(lateral[v1, u1]) * fu * fv
    )
    if not (math.isfinite(f) and math.isfinite(lat)):
        return np.nan
    return math.hypot(f, lat)


@njit(cache=True)
def band_counts(values, lo, hi):
    """int64 counts[k] = #{i: lo[k] <= values[i] <= hi[k]} of sorted ``values``: exactly
    ``searchsorted(values, hi, "right") - searchsorted(values, lo, "left")``, each bound found by
    walking from the previous key's (a few steps for sorted keys, any order correct)."""
    n = values.size
    out = np.empty(lo.size, np.int64)
    i = 0
    j = 0
    for k in range(lo.size):
        a = lo[k]
        while i < n and values[i] < a:
            i += 1
        while i > 0 and values[i - 1] >= a:
            i -= 1
        b = hi[k]
        while j < n and values[j] <= b:
            j += 1
        while j > 0 and values[j - 1] > b:
            j -= 1
        out[k] = j - i
    return out


@njit(cache=True)
def rim_match(left_hsv, right_hsv, luts, y0, y1, x0, x1, d_lo, d_hi):
    """`pick_minimum` of `rim_costs` in one compiled call (one dispatch, the cost curve never
    leaves the kernel): (index + sub-pixel offset, quality), (NaN, 0) at a range end."""
    return pick_minimum(rim_costs(left_hsv, right_hsv, luts, y0, y1, x0, x1, d_lo, d_hi))
