"""Compiled kernel of `service.detect.markers` (numba ``@njit(cache=True)``, single-threaded): the
square's corners as its sides' crossings (`service.detect.markers.refine_edges` documents it).
Its own file so that editing the Python around it keeps numba's on-disk cache."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _sample(grey, x, y):
    """Bilinear sample of ``grey`` at (x, y) px, the border replicated."""
    h, w = grey.shape
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0, y0 = int(x), int(y)
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = grey[y0, x0] * (1.0 - fx) + grey[y0, x1] * fx
    bottom = grey[y1, x0] * (1.0 - fx) + grey[y1, x1] * fx
    return top * (1.0 - fy) + bottom * fy


@njit(cache=True)
def side_crossings(grey, corners, reach_px, min_step, max_move_px):
    """(corners (4, 2) float64, refined?) — see `service.detect.markers.refine_edges`."""
    out = corners.copy()
    cx = 0.25 * (corners[0, 0] + corners[1, 0] + corners[2, 0] + corners[3, 0])
    cy = 0.25 * (corners[0, 1] + corners[1, 1] + corners[2, 1] + corners[3, 1])
    shortest = 1e30
    for k in range(4):
        dx = corners[(k + 1) % 4, 0] - corners[k, 0]
        dy = corners[(k + 1) % 4, 1] - corners[k, 1]
        shortest = min(shortest, math.hypot(dx, dy))
    if shortest < 6.0:
        return out, False
    count = int(min(16.0, max(3.0, 0.4 * shortest)))
    n_steps = int(round(2.0 * reach_px / 0.5)) + 1
    prof = np.empty(n_steps)
    px = np.empty(count)
    py = np.empty(count)
    mx = np.empty(4)
    my = np.empty(4)
    rx = np.empty(4)
    ry = np.empty(4)
    for k in range(4):
        ax, ay = corners[k, 0], corners[k, 1]
        dx, dy = corners[(k + 1) % 4, 0] - ax, corners[(k + 1) % 4, 1] - ay
        length = math.hypot(dx, dy)
        tx, ty = dx / length, dy / length
        nx, ny = ty, -tx
        if nx * (ax + 0.5 * dx - cx) + ny * (ay + 0.5 * dy - cy) < 0.0:
            nx, ny = -nx, -ny  # outwards: from the dark square to the light margin
        n = 0
        for i in range(count):
            t = 0.2 + 0.6 * i / (count - 1)
            bx, by = ax + t * dx, ay + t * dy
            for j in range(n_steps):
                s = -reach_px + 0.5 * j
                prof[j] = _sample(grey, bx + s * nx, by + s * ny)
            lo = 0.5 * (prof[0] + prof[1])
            hi = 0.5 * (prof[n_steps - 2] + prof[n_steps - 1])
            if hi - lo <= min_step:
                continue
            half = 0.5 * (lo + hi)
            j = 0
            while j < n_steps and prof[j] < half:
                j += 1
            if j == 0 or j == n_steps:
                continue
            p0, p1 = prof[j - 1], prof[j]
            offset = -reach_px + 0.5 * (j - 1) + 0.5 * (half - p0) / max(1e-9, p1 - p0)
            px[n] = bx + offset * nx
            py[n] = by + offset * ny
            n += 1
        if n < 3:
            return out, False
        sx = sy = 0.0
        for i in range(n):
            sx += px[i]
            sy += py[i]
        sx /= n
        sy /= n
        sxx = syy = sxy = 0.0
        for i in range(n):
            ex, ey = px[i] - sx, py[i] - sy
            sxx += ex * ex
            syy += ey * ey
            sxy += ex * ey
        angle = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
        mx[k], my[k], rx[k], ry[k] = sx, sy, math.cos(angle), math.sin(angle)
    for k in range(4):  # corner k: where side k-1 (into it) meets side k (out of it)
        p = (k + 3) % 4
        den = rx[p] * ry[k] - ry[p] * rx[k]
        if abs(den) < 1e-6:
            return corners.copy(), False
        t = ((mx[k] - mx[p]) * ry[k] - (my[k] - my[p]) * rx[k]) / den
        out[k, 0] = mx[p] + t * rx[p]
        out[k, 1] = my[p] + t * ry[p]
        if abs(out[k, 0] - corners[k, 0]) > max_move_px or abs(out[k, 1] - corners[k, 1]) > max_move_px:
            return corners.copy(), False  # a side fitted to something else
    return out, True


@njit(cache=True)
def row_match(left, right, corners, half, max_disparity, min_score):
    """(right-view corners (4, 2) float64, found?) — see `service.detect.markers.MarkerDetector._match_right`:
    each corner's (2·half+1)² patch of ``left`` matched along its row of ``right`` over
    ``max_disparity`` px to its left (normalised correlation, as OpenCV's TM_CCOEFF_NORMED), the
    peak refined to a parabola's vertex; not found when a patch leaves the view, the band is too
    short or the best score is under ``min_score``."""
    h, w = right.shape
    size = 2 * half + 1
    n = size * size
    out = np.zeros((4, 2))
    patch = np.empty((size, size))
    for i in range(4):
        u, v = corners[i, 0], corners[i, 1]
        iu, iv = int(round(u)), int(round(v))
        if iv - half < 0 or iv + half + 1 > h or iu - half < 0 or iu + half + 1 > w:
            return out, False
        c0 = max(0, iu - half - max_disparity)
        positions = iu + half + 1 - c0 - size + 1  # patch starts c0 … iu - half
        if positions < 3:
            return out, False
        mean = 0.0
        for y in range(size):
            for x in range(size):
                mean += left[iv - half + y, iu - half + x]
        mean /= n
        tt = 0.0
        for y in range(size):
            for x in range(size):
                t = left[iv - half + y, iu - half + x] - mean
                patch[y, x] = t
                tt += t * t
        scores = np.zeros(positions)
        for k in range(positions):
            s = ss = st = 0.0
            for y in range(size):
                for x in range(size):
                    p = float(right[iv - half + y, c0 + k + x])
                    s += p
                    ss += p * p
                    st += p * patch[y, x]
            var = ss - s * s / n  # Σ (I - Ī)²; Σ T'·(I - Ī) = Σ T'·I since Σ T' = 0
            den = math.sqrt(max(0.0, var) * tt)
            scores[k] = st / den if den > 1e-9 else 0.0
        k = 0
        for j in range(1, positions):
            if scores[j] > scores[k]:
                k = j
        if scores[k] < min_score:
            return out, False
        dk = 0.0
        if 0 < k < positions - 1:
            a, b, c = scores[k - 1], scores[k], scores[k + 1]
            den = a - 2.0 * b + c
            if den < 0:
                dk = 0.5 * (a - c) / den
        # the best patch starts at column c0 + k: its centre (left column iu) at c0 + k + half
        out[i, 0] = c0 + k + dk + half + (u - iu)
        out[i, 1] = v
    return out, True


@njit(cache=True)
def cell_errors(grey, hom, bits, contrast_min):
    """How many of the square's cells disagree with ``bits`` ((n, n) uint8 of the marker's inner
    cells, 1 white; the ring of cells around them black), the square seen through ``hom`` (3×3,
    cell coordinates 0 … n + 2 to px): each cell's mean over 3 × 3 samples about its centre
    against the half-way level between the expected-white and expected-black cells' means. All
    cells disagree when those means differ by less than ``contrast_min`` grey levels."""
    n = bits.shape[0]
    cells = n + 2
    means = np.empty((cells, cells))
    for r in range(cells):
        for c in range(cells):
            s = 0.0
            for dy in range(3):
                for dx in range(3):
                    x = c + 0.25 + 0.25 * dx
                    y = r + 0.25 + 0.25 * dy
                    q = hom[2, 0] * x + hom[2, 1] * y + hom[2, 2]
                    if abs(q) < 1e-12:
                        return cells * cells
                    u = (hom[0, 0] * x + hom[0, 1] * y + hom[0, 2]) / q
                    v = (hom[1, 0] * x + hom[1, 1] * y + hom[1, 2]) / q
                    s += _sample(grey, u, v)
            means[r, c] = s / 9.0
    white = black = 0.0
    n_white = 0
    for r in range(cells):
        for c in range(cells):
            if 0 < r < cells - 1 and 0 < c < cells - 1 and bits[r - 1, c - 1] != 0:
                white += means[r, c]
                n_white += 1
            else:
                black += means[r, c]
    if n_white == 0:
        return cells * cells
    white /= n_white
    black /= cells * cells - n_white
    if white - black < contrast_min:
        return cells * cells
    half = 0.5 * (white + black)
    errors = 0
    for r in range(cells):
        for c in range(cells):
            is_white = 0 < r < cells - 1 and 0 < c < cells - 1 and bits[r - 1, c - 1] != 0
            if (means[r, c] > half) != is_white:
                errors += 1
    return errors


@njit(cache=True)
def square_homography(corners, n):
    """The 3×3 homography from cell coordinates (the square 0 … ``n`` a side, corner k of
    ``corners`` (4, 2) px at (0, 0), (n, 0), (n, n), (0, n) in turn) to px."""
    src = ((0.0, 0.0), (n, 0.0), (n, n), (0.0, n))
    a = np.zeros((8, 9))
    for k in range(4):
        x, y = src[k]
        u, v = corners[k, 0], corners[k, 1]
        a[2 * k, 0], a[2 * k, 1], a[2 * k, 2] = x, y, 1.0
        a[2 * k, 6], a[2 * k, 7], a[2 * k, 8] = -u * x, -u * y, u
        a[2 * k + 1, 3], a[2 * k + 1, 4], a[2 * k + 1, 5] = x, y, 1.0
        a[2 * k + 1, 6], a[2 * k + 1, 7], a[2 * k + 1, 8] = -v * x, -v * y, v
    for col in range(8):  # Gauss-Jordan, partial pivoting
        piv = col
        for r in range(col + 1, 8):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if abs(a[piv, col]) < 1e-12:
            return np.zeros((3, 3))
        if piv != col:
            for j in range(9):
                a[col, j], a[piv, j] = a[piv, j], a[col, j]
        for r in range(8):
            if r != col:
                f = a[r, col] / a[col, col]
                for j in range(col, 9):
                    a[r, j] -= f * a[col, j]
    hom = np.ones((3, 3))
    for i in range(8):
        hom[i // 3, i % 3] = a[i, 8] / a[i, i]
    return hom


@njit(cache=True)
def follow(grey, corners, bits, reach_px, min_step, max_move_px, contrast_min):
    """(corners (4, 2) float64, cells wrong) of a tracked marker re-fitted at its last
    ``corners`` (`side_crossings`) and read through them (`cell_errors`); all cells wrong when
    the sides cannot be re-fitted."""
    out, ok = side_crossings(grey, corners, reach_px, min_step, max_move_px)
    cells = bits.shape[0] + 2
    if not ok:
        return out, cells * cells
    hom = square_homography(out, float(cells))
    if hom[2, 2] == 0.0:
        return out, cells * cells
    return out, cell_errors(grey, hom, bits, contrast_min)


@njit(cache=True)
def measure_square(
    left,
    right,
    corners,
    reach_px,
    min_step,
    max_move_px,
    half,
    max_disparity,
    min_score,
    plane_tol,
    row_tol,
    f,
    b,
    cx,
    cy,
):
    """A marker's square measured in one call (`service.detect.markers.MarkerDetector._measure`):
    ``(edges (4, 2), stereo (7,), stereo?, u, v)``: the left corners as the sides' crossings
    (`side_crossings`), the diagonals' crossing (u, v) px, and when the four corners are matched
    in ``right`` (`row_match`, then `side_crossings` there), on a plane (d0 + d2 vs d1 + d3 within
    ``plane_tol`` px or a tenth of the mean disparity) and triangulated (every disparity > 0.05 px,
    rows within ``row_tol``): ``stereo`` = the square's centre (3, cm), its mean disparity px, and
    its face's normal unnormalised (3, towards the camera)."""
    edges, _ = side_crossings(left, corners, reach_px, min_step, max_move_px)
    # the centre pixel: where the diagonals (corners 0–2 and 1–3) cross
    rx, ry = edges[2, 0] - edges[0, 0], edges[2, 1] - edges[0, 1]
    sx, sy = edges[3, 0] - edges[1, 0], edges[3, 1] - edges[1, 1]
    den = rx * sy - ry * sx
    if abs(den) < 1e-9:
        u = 0.25 * (edges[0, 0] + edges[1, 0] + edges[2, 0] + edges[3, 0])
        v = 0.25 * (edges[0, 1] + edges[1, 1] + edges[2, 1] + edges[3, 1])
    else:
        t = ((edges[1, 0] - edges[0, 0]) * sy - (edges[1, 1] - edges[0, 1]) * sx) / den
        u, v = edges[0, 0] + t * rx, edges[0, 1] + t * ry
    stereo = np.zeros(7)
    guess, found = row_match(left, right, edges, half, max_disparity, min_score)
    if not found:
        return edges, stereo, False, u, v
    rc, _ = side_crossings(right, guess, reach_px, min_step, max_move_px)
    d = np.empty(4)
    mean_abs = 0.0
    for k in range(4):
        d[k] = edges[k, 0] - rc[k, 0]
        mean_abs += 0.25 * abs(d[k])
    if abs(d[0] + d[2] - d[1] - d[3]) > max(plane_tol, 0.1 * mean_abs):
        return edges, stereo, False, u, v
    pts = np.empty((4, 3))
    for k in range(4):
        if d[k] <= 0.05 or abs(edges[k, 1] - rc[k, 1]) > row_tol:
            return edges, stereo, False, u, v
        z = f * b / d[k]
        pts[k, 0] = (edges[k, 0] - cx) * z / f
        pts[k, 1] = (edges[k, 1] - cy) * z / f
        pts[k, 2] = z
    for j in range(3):
        stereo[j] = 0.25 * (pts[0, j] + pts[1, j] + pts[2, j] + pts[3, j])
    stereo[3] = 0.25 * (d[0] + d[1] + d[2] + d[3])
    ax, ay, az = pts[3, 0] - pts[0, 0], pts[3, 1] - pts[0, 1], pts[3, 2] - pts[0, 2]
    bx, by, bz = pts[1, 0] - pts[0, 0], pts[1, 1] - pts[0, 1], pts[1, 2] - pts[0, 2]
    stereo[4], stereo[5], stereo[6] = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    return edges, stereo, True, u, v
