"""Compiled kernels of `service.detect.obstacles` (numba ``@njit(cache=True)``, single-threaded).

The clustering links every pair of obstacle points (a few hundred per frame on the daemon's block
grid): as numpy it builds a dozen arrays of n²/2 pairs per frame (~1 ms at 300 points); these
loops do the same arithmetic in the same order, without them. Kept apart from obstacles.py so that
editing it does not invalidate numba's on-disk cache. tests/oracles/obstacles_reference.py keeps
the numpy code, which tests/unit/detect/test_obstacles.py compares this with.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True)
def cluster_labels(X, Y, z, col, row, f, fb, spacing_px, gap_cm, lateral_cells, depth_tol_px, min_support):
    """`service.detect.obstacles.cluster_labels` on arrays: per point the smallest point index of its
    component.

    ``X``, ``Y``: world floor position (cm); ``z``: camera depth (cm); ``col``, ``row``: int64
    sample cells (the pixel over ``spacing_px``, rounded); ``f``, ``fb``: focal length (px) and
    f·B (px·cm). Two points link when ``r̄·|Δθ| ≤ max(gap, lateral_cells·spacing·z̄/f)`` and
    ``|Δr| ≤ max(gap, depth_tol·z̄²/(f·B))``; with ``min_support`` > 0 only *core* points (at least
    ``min_support`` neighbouring sample cells of a consistent disparity) link each other, and every
    other point takes the component of the nearest core point it links to (the first such in
    index order on a tie).
    """
    n = X.size
    r = np.empty(n)
    theta = np.empty(n)
    disp = np.empty(n)
    for i in range(n):
        r[i] = math.hypot(X[i], Y[i])
        theta[i] = math.atan2(X[i], Y[i])
        disp[i] = fb / z[i]
    lateral = lateral_cells * spacing_px
    core = np.ones(n, np.bool_)
    if min_support > 0:
        support = np.zeros(n, np.int64)
        for i in range(n):
            for j in range(i + 1, n):
                if abs(col[i] - col[j]) <= 1 and abs(row[i] - row[j]) <= 1:
                    hi = disp[i] if disp[i] >= disp[j] else disp[j]
                    tol = 0.1 * hi
                    if tol < 1.0:
                        tol = 1.0
                    if abs(disp[i] - disp[j]) <= tol:
                        support[i] += 1
                        support[j] += 1
        for i in range(n):
            core[i] = support[i] >= min_support
    parent = np.arange(n)
    best = np.full(n, -1, np.int64)  # a border point's nearest linked core point
    best_d = np.full(n, np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            zbar = 0.5 * (z[i] + z[j])
            across = 0.5 * (r[i] + r[j]) * abs(theta[i] - theta[j])
            lim = lateral * zbar / f
            if not across <= (gap_cm if gap_cm >= lim else lim):
                continue
            lim = depth_tol_px * zbar * zbar / fb
            if not abs(r[i] - r[j]) <= (gap_cm if gap_cm >= lim else lim):
                continue
            if core[i] and core[j]:
                a = _root(parent, i)
                b = _root(parent, j)
                if a < b:
                    parent[b] = a
                elif b < a:
                    parent[a] = b
            elif core[i] != core[j]:
                bi, ci = (j, i) if core[i] else (i, j)
                dist = math.hypot(X[bi] - X[ci], Y[bi] - Y[ci])
                # pairs come in (i, j) order: for one border point its partners ascend, so the
                # strict test keeps the first of equally near ones
                if dist < best_d[bi] or (dist == best_d[bi] and ci < best[bi]):
                    best_d[bi] = dist
                    best[bi] = ci
    label = np.empty(n, np.int64)
    for i in range(n):
        label[i] = _root(parent, i)  # roots are the smallest index of their component
    for i in range(n):
        if not core[i] and best[i] >= 0:
            label[i] = label[best[i]]
    return label


@njit(cache=True)
def obstacle_points(u, v, d, c2w, f, cx, cy, fb, height_cm, margin_px, margin_rel, min_z, max_z, max_r, width, height):
    """`service.detect.obstacles.obstacle_points` on arrays, and the bearing of every valid point.

    ``u``, ``v``: float64 pixels; ``d``: float32 disparities; ``c2w``: the camera-to-world rotation
    (3×3 float64); ``margin_px``, ``margin_rel``: float32 (the floor test in float32, as the sector
    scan's). Returns (index, X, Y, Z, z_cam) of the obstacle points and the bearings (rad) of all
    the points with a valid disparity (what the matcher saw: the sectors' clear test).
    """
    n = d.size
    index = np.empty(n, np.int64)
    X = np.empty(n)
    Y = np.empty(n)
    Z = np.empty(n)
    zc = np.empty(n)
    bearings = np.empty(n)
    m = 0
    nb = 0
    for i in range(n):
        di = d[i]
        if not (math.isfinite(di) and di > 0 and math.isfinite(u[i]) and math.isfinite(v[i])):
            continue
        ui = np.rint(u[i])
        vi = np.rint(v[i])
        ui = 0.0 if ui < 0 else (width - 1.0 if ui > width - 1 else ui)
        vi = 0.0 if vi < 0 else (height - 1.0 if vi > height - 1 else vi)
        a = (ui - cx) / f
        b = (vi - cy) / f
        rx = a * c2w[0, 0] + b * c2w[0, 1] + c2w[0, 2]
        ry = a * c2w[1, 0] + b * c2w[1, 1] + c2w[1, 2]
        rz = a * c2w[2, 0] + b * c2w[2, 1] + c2w[2, 2]
        bearings[nb] = math.atan2(rx, ry)
        nb += 1
        floor = np.float32(-fb * rz / height_cm) if rz < 0 else np.float32(0.0)
        rel = margin_rel * di  # float32
        margin = margin_px if margin_px >= rel else rel
        if not di > floor + margin:
            continue
        z = fb / np.float64(di)
        xw = z * rx
        yw = z * ry
        zw = height_cm + z * rz
        if zw >= min_z and zw <= max_z and math.hypot(xw, yw) <= max_r and yw > 0:
            index[m] = i
            X[m] = xw
            Y[m] = yw
            Z[m] = zw
            zc[m] = z
            m += 1
    return index[:m], X[:m], Y[:m], Z[:m], zc[:m], bearings[:nb]


@njit(cache=True)
def surface_mask(label, col, row, disp, k, tol_px, tol_rel, min_points, xcol, xrow, xdisp):
    """`service.detect.obstacles.surface_mask` on arrays: whether each point's component (``label``:
    the smallest point index of it) has ``min_points`` points and a ``k`` × ``k`` square of
    neighbouring sample cells (``col``, ``row``: int64, one point per cell) of its own whose
    disparities ``disp`` agree within max(tol_px, tol_rel·largest).

    ``xcol``, ``xrow``, ``xdisp``: further cells (matched above the floor, but not points: e.g.
    below the height band) that may complete a square in cells no point holds, as long as at
    least half the square's cells are the component's own points (empty arrays: none).
    """
    n = label.size
    keep = np.zeros(n, np.bool_)
    if n == 0:
        return keep
    counts = np.zeros(n, np.int64)
    for i in range(n):
        counts[label[i]] += 1
    square = np.zeros(n, np.bool_)
    if k <= 1:
        for i in range(n):
            square[label[i]] = True
    else:
        c0 = col.min()
        r0 = row.min()
        c1 = col.max()
        r1 = row.max()
        # the further cells next to the points' box can complete a square too
        for j in range(xcol.size):
            if xcol[j] >= c0 - k and xcol[j] <= c1 + k and xrow[j] >= r0 - k and xrow[j] <= r1 + k:
                c0, c1 = min(c0, xcol[j]), max(c1, xcol[j])
                r0, r1 = min(r0, xrow[j]), max(r1, xrow[j])
        w = c1 - c0 + 1
        h = r1 - r0 + 1
        grid = np.full((h, w), -1, np.int64)  # a point's index; -2 - j: further cell j
        for j in range(xcol.size):
            r = xrow[j] - r0
            c = xcol[j] - c0
            if r >= 0 and r < h and c >= 0 and c < w:
                grid[r, c] = -2 - j
        for i in range(n):
            grid[row[i] - r0, col[i] - c0] = i
        own_min = (k * k + 1) // 2
        for i in range(n):
            lab = label[i]
            if square[lab] or counts[lab] < min_points:
                continue
            r = row[i] - r0
            c = col[i] - c0
            if r + k > h or c + k > w:
                continue
            ok = True
            own = 0
            lo = np.inf
            hi = -np.inf
            for dr in range(k):
                for dc in range(k):
                    j = grid[r + dr, c + dc]
                    if j >= 0 and label[j] == lab:
                        own += 1
                        dj = disp[j]
                    elif j <= -2:
                        dj = xdisp[-2 - j]
                    else:
                        ok = False
                        break
                    lo = min(lo, dj)
                    hi = max(hi, dj)
                if not ok:
                    break
            if ok and own >= own_min and hi - lo <= max(tol_px, tol_rel * hi):
                square[lab] = True
    for i in range(n):
        keep[i] = counts[label[i]] >= min_points and square[label[i]]
    return keep
