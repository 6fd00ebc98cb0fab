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
