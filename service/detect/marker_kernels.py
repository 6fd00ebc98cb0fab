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
