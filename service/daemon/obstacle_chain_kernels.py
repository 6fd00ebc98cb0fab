"""Compiled kernels of `service.daemon.obstacle_chain` (numba ``@njit(cache=True)``, single-threaded).

`matched_blocks`: the block grid's matched cells (finite, positive) as the pixels and disparities
the floor and the obstacles read, in one pass (was ``np.nonzero`` and five numpy temporaries).
`points_chain`: the obstacle chain of one pair — the obstacle points and the blocks under the
band (`service.detect.obstacle_kernels.obstacle_points`, twice), their components
(``cluster_labels``), the components that are surfaces (``surface_mask``) and the surfaces'
points — in one dispatch: the same kernels called with the same arguments as the numpy wrappers
of `service.detect.obstacles` and `service.daemon.obstacles` pass them (the sample cells
``rint(u / spacing)``, the disparities ``f·B / z``), so the results are the same bits
(tests/unit/daemon/test_obstacle_chain.py). Kept apart so that editing the Python side does not
invalidate numba's on-disk cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.core import numba_cache
from service.detect.obstacle_kernels import _root, cluster_labels, obstacle_points, surface_mask

# numba's cache of this file stamps this file only: drop it when the kernels above change.
numba_cache.follow(__file__, ("service.detect.obstacle_kernels",))


@njit(cache=True)
def matched_blocks(grid, step, half):
    """(pu, pv, pd) float32: the pixel column, row and disparity of each finite, positive cell of
    ``grid`` (row-major order, as ``np.nonzero``); cell (gy, gx) is pixel (half + gx·step, half + gy·step)."""
    h, w = grid.shape
    n = 0
    for y in range(h):
        for x in range(w):
            g = grid[y, x]
            if math.isfinite(g) and g > 0:
                n += 1
    pu = np.empty(n, np.float32)
    pv = np.empty(n, np.float32)
    pd = np.empty(n, np.float32)
    k = 0
    for y in range(h):
        for x in range(w):
            g = grid[y, x]
            if math.isfinite(g) and g > 0:
                pu[k] = np.float32(half + x * step)
                pv[k] = np.float32(half + y * step)
                pd[k] = np.float32(g)
                k += 1
    return pu, pv, pd


@njit(cache=True)
def _cells(values, spacing):
    out = np.empty(values.size, np.int64)
    for i in range(values.size):
        out[i] = np.int64(np.rint(values[i] / spacing))
    return out


@njit(cache=True)
def points_chain(
    pu,
    pv,
    pd,
    c2w,
    f,
    cx,
    cy,
    fb,
    height_cm,
    margin_px,
    margin_rel,
    min_z,
    max_z,
    max_r,
    width,
    height,
    spacing,
    gap_cm,
    lateral_cells,
    depth_tol_px,
    min_support,
    min_cells,
    min_points,
):
    """The obstacle points of the matched blocks (pu, pv, pd: float32), their components and the
    surface mask, and the surfaces' subset (see the module docstring).

    Returns (index, X, Y, Z, z, u, v, bearings, labels, surface, keep): the points as
    `service.detect.obstacles.ObstaclePoints` holds them, their labels, the surface mask, and the
    indices of the surface points (``np.flatnonzero(surface)``).
    """
    n = pd.size
    u = np.empty(n)
    v = np.empty(n)
    for i in range(n):
        u[i] = np.float64(pu[i])
        v[i] = np.float64(pv[i])
    index, X, Y, Z, z, bearings = obstacle_points(
        u, v, pd, c2w, f, cx, cy, fb, height_cm, margin_px, margin_rel, min_z, max_z, max_r, width, height
    )
    m = index.size
    pu_pts = np.empty(m)
    pv_pts = np.empty(m)
    for i in range(m):
        pu_pts[i] = u[index[i]]
        pv_pts[i] = v[index[i]]
    col = _cells(pu_pts, spacing)
    row = _cells(pv_pts, spacing)
    labels = cluster_labels(X, Y, z, col, row, f, fb, spacing, gap_cm, lateral_cells, depth_tol_px, min_support)
    if m < min_points:
        surface = np.zeros(m, np.bool_)
    else:
        bindex, _, _, _, bz, _ = obstacle_points(
            u, v, pd, c2w, f, cx, cy, fb, height_cm, margin_px, margin_rel, 0.0, min_z, max_r, width, height
        )
        nb = bindex.size
        bu = np.empty(nb)
        bv = np.empty(nb)
        xdisp = np.empty(nb)
        for j in range(nb):
            bu[j] = u[bindex[j]]
            bv[j] = v[bindex[j]]
            xdisp[j] = fb / bz[j]
        disp = np.empty(m)
        for i in range(m):
            disp[i] = fb / z[i]
        surface = surface_mask(
            labels, col, row, disp, min_cells, 1.0, 0.1, min_points, _cells(bu, spacing), _cells(bv, spacing), xdisp
        )
    keep = np.flatnonzero(surface)
    return index, X, Y, Z, z, pu_pts, pv_pts, bearings, labels, surface, keep


@njit(cache=True)
def any_set(grid):
    """Whether any cell of the bool grid is set (``grid.any()``, whose reduction costs ~45 µs on a
    cold cache for a block grid's few hundred cells)."""
    for value in grid.flat:
        if value:
            return True
    return False


@njit(cache=True)
def too_close_cells(near, floor_near, use_floor, min_cells):
    """`service.daemon.obstacles.too_close_cells` on arrays: the cells of the bool grid ``near``
    (less those ``floor_near`` holds, with ``use_floor``) in 8-connected groups of at least
    ``min_cells``, as (rows, cols) int64 in row-major order (``np.nonzero``'s)."""
    h, w = near.shape
    n = 0
    for y in range(h):
        for x in range(w):
            if near[y, x] and not (use_floor and floor_near[y, x]):
                n += 1
    rows = np.empty(n, np.int64)
    cols = np.empty(n, np.int64)
    if n < min_cells:
        return rows[:0], cols[:0]
    at = np.full((h, w), -1, np.int64)
    k = 0
    for y in range(h):
        for x in range(w):
            if near[y, x] and not (use_floor and floor_near[y, x]):
                rows[k], cols[k] = y, x
                at[y, x] = k
                k += 1
    parent = np.arange(n)
    for k in range(n):
        y, x = rows[k], cols[k]
        for dy, dx in ((-1, -1), (-1, 0), (-1, 1), (0, -1)):  # the neighbours met before this cell
            yy, xx = y + dy, x + dx
            if yy >= 0 and 0 <= xx < w and at[yy, xx] >= 0:
                a, b = _root(parent, k), _root(parent, at[yy, xx])
                if a != b:
                    parent[max(a, b)] = min(a, b)
    size = np.zeros(n, np.int64)
    for k in range(n):
        size[_root(parent, k)] += 1
    m = 0
    for k in range(n):
        if size[_root(parent, k)] >= min_cells:
            rows[m], cols[m] = rows[k], cols[k]
            m += 1
    return rows[:m], cols[:m]


@njit(cache=True)
def object_groups(labels, surface, u, v, boxes, min_points):
    """`service.daemon.obstacles.grid_obstacles`' groups in one pass: the surface points outside
    every box (``boxes``: (k, 4) float64 x0, y0, x1, y1, already grown by a block: a point is
    inside when x0 ≤ u < x1 and y0 ≤ v < y1) per component of ``labels`` with at least
    ``min_points`` of them, as ``groups_of`` gives them (components in label order, each point
    index ascending): (order, starts, True), group g being ``order[starts[g]:starts[g + 1]]``;
    (…, False) when a label is not a point index (the caller takes ``groups_of``)."""
    n = labels.size
    for i in range(n):
        if labels[i] < 0 or labels[i] >= n:
            return np.empty(0, np.int64), np.zeros(1, np.int64), False
    keep = np.empty(n, np.bool_)
    for i in range(n):
        ok = surface[i]
        if ok:
            for b in range(boxes.shape[0]):
                if u[i] >= boxes[b, 0] and u[i] < boxes[b, 2] and v[i] >= boxes[b, 1] and v[i] < boxes[b, 3]:
                    ok = False
                    break
        keep[i] = ok
    counts = np.zeros(n + 1, np.int64)  # labels are point indices
    for i in range(n):
        if keep[i]:
            counts[labels[i]] += 1
    first = np.zeros(n + 1, np.int64)  # where each label's points go, over the labels kept
    total = 0
    groups = 0
    for lab in range(n):
        first[lab] = total
        if counts[lab] >= min_points and counts[lab] > 0:
            total += counts[lab]
            groups += 1
    order = np.empty(total, np.int64)
    fill = first.copy()
    for i in range(n):
        lab = labels[i]
        if keep[i] and counts[lab] >= min_points:
            order[fill[lab]] = i
            fill[lab] += 1
    starts = np.empty(groups + 1, np.int64)
    g = 0
    for lab in range(n):
        if counts[lab] >= min_points and counts[lab] > 0:
            starts[g] = first[lab]
            g += 1
    starts[groups] = total
    return order, starts, True


@njit(cache=True)
def scan_camera_rays(u, v, n, step, half, rows, cols, cx, cy, f):
    """The camera-frame rays (x, y, 1) `service.daemon.obstacles.scan` turns into bearings, in the
    order it builds them: the ``n`` points' left window ends (u − step/2, v), their right ends
    (u + step/2, v), then the too-close cells' centres (half + col·step, half + row·step); the
    same arithmetic as ``RigGeometry.rays`` before its rotation ((u − cx) / f, (v − cy) / f), without
    the concatenations and the stack."""
    m = rows.size
    cam = np.empty((2 * n + m, 3))
    for i in range(n):
        y = (v[i] - cy) / f
        cam[i, 0] = (u[i] - 0.5 * step - cx) / f
        cam[n + i, 0] = (u[i] + 0.5 * step - cx) / f
        cam[i, 1] = y
        cam[n + i, 1] = y
        cam[i, 2] = 1.0
        cam[n + i, 2] = 1.0
    for j in range(m):
        k = 2 * n + j
        cam[k, 0] = (np.float64(half + cols[j] * step) - cx) / f
        cam[k, 1] = (np.float64(half + rows[j] * step) - cy) / f
        cam[k, 2] = 1.0
    return cam
