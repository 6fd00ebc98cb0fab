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
