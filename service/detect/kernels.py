"""Compiled kernels of `service.detect.colour`'s per-blob geometry (numba ``@njit(cache=True)``, single-threaded).

The ball path of `service.detect.colour.detect_colour` did its circle work in many small numpy calls
(~0.7 ms per large blob, most of it call overhead); these kernels do the same arithmetic in one
pass each:

- `kasa_fit`: the least-squares (Kåsa) circle of `service.detect.colour.fit_circle`.
- `ball_geometry`: the contour fit off the image border with its two robust re-fits and the
  fallback to the area-equivalent circle (`service.detect.colour._ball_geometry`).
- `disk_support`: the share of a circle's pixels that are blob pixels and the mask of those
  (`service.detect.colour._disk_support`); the disk test is the same IEEE expression, so the masks are
  bit-identical for the same circle.
- `ball_fit`: `ball_geometry` and `disk_support` of its circle in one call (a ball blob's first fit).
- `contour_moments`, `ball_blob`: OpenCV's contour moments (m00, m10, m01), and a ball blob's pixel
  count, centroid and `ball_fit` in one call.
- `ransac_step`: one round of `service.detect.colour._ransac_circles` (score the hypotheses drawn by the
  caller's generator, refine the best twice, accept or stop).

Sums run in a plain loop rather than numpy's pairwise/BLAS order: results agree with the numpy
versions to ~1e-12 px (tests/unit/detect/test_detect_kernels.py compares them against
tests/oracles/detect_reference.py).
Kept apart from detect.py so that editing detect.py does not invalidate numba's on-disk cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _dist(dx, dy):
    """Euclidean length: sqrt(dx² + dy²), not math.hypot (a libm call numba cannot inline, ~5×
    slower in the residual loops); the two differ in the last bit at most, which moves a point
    across a threshold only when it lies on it to ~1e-13 px."""
    return math.sqrt(dx * dx + dy * dy)


@njit(cache=True)
def kasa_fit(xs, ys, n):
    """Kåsa circle through the first ``n`` points (float64 px): (ok, cx, cy, radius).

    ok is False for fewer than 5 points, collinear points (|det| < 1e-9) or r² ≤ 0, exactly
    the cases where `service.detect.colour.fit_circle` returns None.
    """
    if n < 5:
        return False, 0.0, 0.0, 0.0
    sx = 0.0
    sy = 0.0
    for i in range(n):
        sx += xs[i]
        sy += ys[i]
    mx = sx / n
    my = sy / n
    suu = 0.0
    svv = 0.0
    suv = 0.0
    su = 0.0
    sv = 0.0
    szz = 0.0
    for i in range(n):
        x = xs[i] - mx
        y = ys[i] - my
        zz = x * x + y * y
        suu += x * x
        svv += y * y
        suv += x * y
        su += x * zz
        sv += y * zz
        szz += zz
    det = suu * svv - suv * suv
    if abs(det) < 1e-9:
        return False, 0.0, 0.0, 0.0
    # centred normal equations of x² + y² = 2a·x + 2b·y + c (the mean terms vanish)
    a = 0.5 * (su * svv - sv * suv) / det
    b = 0.5 * (sv * suu - su * suv) / det
    r2 = a * a + b * b + szz / n
    if not (r2 > 0):
        return False, 0.0, 0.0, 0.0
    return True, a + mx, b + my, math.sqrt(r2)


@njit(cache=True)
def ball_geometry(pts, area, mx, my, width, height):
    """Centre and radius (px) of a ball blob from its contour ``pts`` (int32 N×2, x, y).

    ``area``: the blob's pixel count; ``mx, my``: its centroid (the fallback). Points on the
    image border are left out; two robust re-fits drop points off the circle by more than
    max(1, 2.5 × median residual); +0.5 px on the radius (contour pixels are the outermost inside
    pixels). Returns (cx, cy, r, fitted): fitted is False when the area-equivalent circle at the
    centroid was returned instead.
    """
    n_all = pts.shape[0]
    xs = np.empty(n_all)
    ys = np.empty(n_all)
    m = 0
    for i in range(n_all):
        px = pts[i, 0]
        py = pts[i, 1]
        if px > 0 and py > 0 and px < width - 1 and py < height - 1:
            xs[m] = px
            ys[m] = py
            m += 1
    equivalent_r = math.sqrt(area / math.pi)
    min_pts = max(8.0, 0.4 * n_all)
    ok = False
    cx = 0.0
    cy = 0.0
    r = 0.0
    if m >= min_pts:
        ok, cx, cy, r = kasa_fit(xs, ys, m)
    res = np.empty(max(m, 1))
    for _ in range(2):  # robust: drop contour points off the circle (a speck touching the ball)
        if not ok:
            break
        for i in range(m):
            res[i] = abs(_dist(xs[i] - cx, ys[i] - cy) - r)
        thr = max(1.0, 2.5 * np.median(res[:m]))
        kept = 0
        for i in range(m):
            if res[i] <= thr:
                kept += 1
        if kept == m or kept < min_pts:
            break
        j = 0
        for i in range(m):
            if res[i] <= thr:
                xs[j] = xs[i]
                ys[j] = ys[i]
                j += 1
        m = j
        ok, cx, cy, r = kasa_fit(xs, ys, m)
    if ok:
        # a fit wildly off the blob (not round: several balls touching, a shadow) falls back
        if abs(r + 0.5 - equivalent_r) < 0.5 * equivalent_r + 1.0 and _dist(cx - mx, cy - my) < equivalent_r:
            return cx, cy, r + 0.5, True
    return mx, my, equivalent_r, False


@njit(cache=True)
def disk_support(blob, x, y, cx, cy, r, width, height):
    """A circle against a blob mask (``blob``: uint8 h×w, nonzero inside, origin ``x, y``).

    Returns (n_disk, n_in, x0, y0, x1, y1, mask): the circle's in-image pixel count, how many of
    them are blob pixels, the circle's bbox clipped to the image (x1, y1 exclusive) and the bool
    mask of those blob pixels in that bbox. A pixel (xx, yy) is in the circle when
    (xx - cx)² + (yy - cy)² ≤ r².
    """
    x0 = max(0, int(math.floor(cx - r)))
    y0 = max(0, int(math.floor(cy - r)))
    x1 = min(width, int(math.ceil(cx + r)) + 1)
    y1 = min(height, int(math.ceil(cy + r)) + 1)
    if x1 <= x0 or y1 <= y0:
        return 0, 0, x0, y0, x0, y0, np.zeros((0, 0), np.bool_)
    mask = np.zeros((y1 - y0, x1 - x0), np.bool_)
    bh, bw = blob.shape
    rr = r * r
    n_disk = 0
    n_in = 0
    for yy in range(y0, y1):
        dy2 = (yy - cy) ** 2
        by = yy - y
        row_in = 0 <= by < bh
        for xx in range(x0, x1):
            if (xx - cx) ** 2 + dy2 <= rr:
                n_disk += 1
                bx = xx - x
                if row_in and 0 <= bx < bw and blob[by, bx] != 0:
                    mask[yy - y0, xx - x0] = True
                    n_in += 1
    return n_disk, n_in, x0, y0, x1, y1, mask


@njit(cache=True)
def ball_fit(pts, blob, x, y, area, mx, my, width, height):
    """`ball_geometry` then `disk_support` of its circle against ``blob`` in one call (one
    dispatch): (cx, cy, r, n_disk, n_in, x0, y0, x1, y1, mask)."""
    cx, cy, r, _ = ball_geometry(pts, area, mx, my, width, height)
    n_disk, n_in, x0, y0, x1, y1, mask = disk_support(blob, x, y, cx, cy, r, width, height)
    return cx, cy, r, n_disk, n_in, x0, y0, x1, y1, mask


@njit(cache=True)
def contour_moments(pts):
    """(m00, m10, m01) of a contour's polygon (int32 N×2): OpenCV's ``moments(contour)``, its
    arithmetic (contourMoments: Green's sums over the edges from the last point, then ×±1/2 and
    ×±1/6). The sums of integer points are integers in float64, exact in any order."""
    n = pts.shape[0]
    if n == 0:
        return 0.0, 0.0, 0.0
    a00 = 0.0
    a10 = 0.0
    a01 = 0.0
    xi_1 = float(pts[n - 1, 0])
    yi_1 = float(pts[n - 1, 1])
    for i in range(n):
        xi = float(pts[i, 0])
        yi = float(pts[i, 1])
        dxy = xi_1 * yi - xi * yi_1
        a00 += dxy
        a10 += dxy * (xi_1 + xi)
        a01 += dxy * (yi_1 + yi)
        xi_1 = xi
        yi_1 = yi
    if not abs(a00) > 1.1920928955078125e-07:  # FLT_EPSILON: OpenCV's moments stay 0
        return 0.0, 0.0, 0.0
    if a00 > 0:
        db1_2, db1_6 = 0.5, 0.16666666666666666666666666666667
    else:
        db1_2, db1_6 = -0.5, -0.16666666666666666666666666666667
    return a00 * db1_2, a10 * db1_6, a01 * db1_6


@njit(cache=True)
def ball_blob(pts, blob, x, y, width, height):
    """A ball blob's first fit in one call: its pixel count (``blob``'s nonzero pixels: OpenCV's
    ``countNonZero``), its centroid (`contour_moments`; the points' mean when m00 is 0) and
    `ball_fit`. Returns (n_px, cx, cy, r, n_disk, n_in, x0, y0, x1, y1, mask)."""
    bh, bw = blob.shape
    n_px = 0
    for r in range(bh):
        row = blob[r]
        n_row = np.int32(0)
        for c in range(bw):  # branch-free: vectorised
            n_row += np.int32(row[c] != 0)
        n_px += n_row
    m00, m10, m01 = contour_moments(pts)
    if m00 > 0:
        mx, my = m10 / m00, m01 / m00
    else:
        n = pts.shape[0]
        sx = 0.0
        sy = 0.0
        for i in range(n):
            sx += pts[i, 0]
            sy += pts[i, 1]
        mx, my = sx / n, sy / n
    cx, cy, r, n_disk, n_in, x0, y0, x1, y1, mask = ball_fit(pts, blob, x, y, float(n_px), mx, my, width, height)
    return n_px, cx, cy, r, n_disk, n_in, x0, y0, x1, y1, mask


@njit(cache=True)
def ransac_step(pts, sub_step, idx, r_min, r_max, tol):
    """One round of the greedy RANSAC of `service.detect.colour._ransac_circles`.

    ``pts``: float64 N×2 contour points left; hypotheses are the circumcircles of the triples
    ``idx`` (trials×3 indices into ``pts[::sub_step]``), scored by the number of those subsampled
    points within ``tol`` px; the best (first of the most) is refined twice by a Kåsa fit of its
    inliers among all ``pts``. Returns (status, cx, cy, r, inliers, rest): status 0 = stop (no
    usable triple, no hypothesis with r_min ≤ r ≤ r_max, or an arc under 35 % of its circle /
    12 points); inliers: bool N (within tol of the circle); rest: bool N, the points farther than
    1.5 tol (what the next round works on).
    """
    n = pts.shape[0]
    ns = (n + sub_step - 1) // sub_step
    sx = np.empty(ns)  # the scored subsample, contiguous (the scoring loop vectorises)
    sy = np.empty(ns)
    for j in range(ns):
        sx[j] = pts[j * sub_step, 0]
        sy[j] = pts[j * sub_step, 1]
    best_count = -1
    bx = 0.0
    by = 0.0
    br = 0.0
    for t in range(idx.shape[0]):
        ia = idx[t, 0] * sub_step
        ib = idx[t, 1] * sub_step
        ic = idx[t, 2] * sub_step
        a0 = pts[ia, 0]
        a1 = pts[ia, 1]
        b0 = pts[ib, 0]
        b1 = pts[ib, 1]
        c0 = pts[ic, 0]
        c1 = pts[ic, 1]
        # circumcircle of the triple
        d = 2.0 * (a0 * (b1 - c1) + b0 * (c1 - a1) + c0 * (a1 - b1))
        if not (abs(d) > 1e-6):
            continue
        sa = a0 * a0 + a1 * a1
        sb = b0 * b0 + b1 * b1
        sc = c0 * c0 + c1 * c1
        ux = (sa * (b1 - c1) + sb * (c1 - a1) + sc * (a1 - b1)) / d
        uy = (sa * (c0 - b0) + sb * (a0 - c0) + sc * (b0 - a0)) / d
        rr = _dist(a0 - ux, a1 - uy)
        if not (rr >= r_min and rr <= r_max):
            continue
        count = 0
        for j in range(ns):
            dx = sx[j] - ux
            dy = sy[j] - uy
            if abs(math.sqrt(dx * dx + dy * dy) - rr) <= tol:
                count += 1
        if count > best_count:
            best_count = count
            bx = ux
            by = uy
            br = rr
    inl = np.zeros(n, np.bool_)
    rest = np.zeros(n, np.bool_)
    if best_count < 0:
        return 0, 0.0, 0.0, 0.0, inl, rest
    xs = np.empty(n)
    ys = np.empty(n)
    m = 0
    for i in range(n):
        if abs(_dist(pts[i, 0] - bx, pts[i, 1] - by) - br) <= tol:
            inl[i] = True
            xs[m] = pts[i, 0]
            ys[m] = pts[i, 1]
            m += 1
    for _ in range(2):
        ok, fx, fy, fr = kasa_fit(xs, ys, m)
        if not ok:
            break
        bx = fx
        by = fy
        br = fr
        m = 0
        for i in range(n):
            on = abs(_dist(pts[i, 0] - bx, pts[i, 1] - by) - br) <= tol
            inl[i] = on
            if on:
                xs[m] = pts[i, 0]
                ys[m] = pts[i, 1]
                m += 1
    # an arc must cover a fair part of its circle to count (35 % of the circumference)
    if m < max(12.0, 0.35 * 2 * math.pi * br):
        return 0, bx, by, br, inl, rest
    for i in range(n):
        rest[i] = abs(_dist(pts[i, 0] - bx, pts[i, 1] - by) - br) > 1.5 * tol
    return 1, bx, by, br, inl, rest
