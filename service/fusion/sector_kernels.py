"""Compiled kernels of `service.fusion.sectors` (numba ``@njit(cache=True)``, single-threaded).

The per-pair sector scan works on a few hundred stereo points; as numpy it is ~30 small array
operations of a few microseconds each. These loops do the same arithmetic in the same types
(float32 for the floor test, as numpy does it on float32 disparities; float64 for positions).
Kept apart from sectors.py so that editing it does not invalidate numba's on-disk cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def obstacle_points(
    u, v, d, floor, dx, dy, dz, focal_baseline, height_cm, margin_px, margin_rel, min_height_cm, max_height_cm
):
    """`service.fusion.sectors.obstacle_points` on arrays: (X, Y, Z) world cm of the points kept.

    ``u``, ``v``: float64 pixels; ``d``: float32 disparities; ``floor``: float32 H×W floor
    disparity; ``dx``, ``dy``, ``dz``: float32 H×W world ray components (camera z = 1);
    ``margin_px``, ``margin_rel``: float32 (the floor margin, in float32 like numpy's).
    """
    height, width = floor.shape
    n = d.size
    X = np.empty(n, np.float64)
    Y = np.empty(n, np.float64)
    Z = np.empty(n, np.float64)
    m = 0
    for i in range(n):
        di = d[i]
        if not (math.isfinite(di) and di > 0):
            continue
        ui = int(np.rint(u[i]))
        vi = int(np.rint(v[i]))
        ui = 0 if ui < 0 else (width - 1 if ui > width - 1 else ui)
        vi = 0 if vi < 0 else (height - 1 if vi > height - 1 else vi)
        rel = margin_rel * di  # float32
        margin = margin_px if margin_px >= rel else rel
        if not di > floor[vi, ui] + margin:
            continue
        z = focal_baseline / np.float64(di)  # camera z, cm
        zw = height_cm + z * np.float64(dz[vi, ui])
        if zw >= min_height_cm and zw <= max_height_cm:
            X[m] = z * np.float64(dx[vi, ui])
            Y[m] = z * np.float64(dy[vi, ui])
            Z[m] = zw
            m += 1
    return X[:m], Y[:m], Z[:m]


@njit(cache=True)
def nearest_per_sector(X, Y, lo, step_rad, count, max_distance_cm, min_points):
    """Per sector the ``min_points``-th nearest point's floor distance (NaN: fewer points).

    Sector of a point: floor((atan2(X, Y) - lo) / step); points farther than
    ``max_distance_cm`` or behind (Y <= 0) are ignored.
    """
    out = np.full(count, np.nan)
    best = np.full((count, min_points), np.inf)  # the min_points nearest, ascending
    seen = np.zeros(count, np.int64)
    for i in range(X.size):
        dist = math.hypot(X[i], Y[i])
        b = (math.atan2(X[i], Y[i]) - lo) / step_rad  # 0 <= b < count ⟺ 0 <= floor(b) < count
        if not (b >= 0 and b < count and dist <= max_distance_cm and Y[i] > 0):
            continue
        k = int(math.floor(b))
        seen[k] += 1
        row = best[k]
        if dist < row[min_points - 1]:
            j = min_points - 1
            while j > 0 and row[j - 1] > dist:
                row[j] = row[j - 1]
                j -= 1
            row[j] = dist
    for k in range(count):
        if seen[k] >= min_points:
            out[k] = best[k, min_points - 1]
    return out


@njit(cache=True)
def nearest_per_sector_spans(X, Y, span_lo, span_hi, group, lo, step_rad, count, max_distance_cm, min_points):
    """`nearest_per_sector` where point ``i`` also counts in the other sectors its bearing span
    ``span_lo[i]``..``span_hi[i]`` (rad) overlaps, when one of them holds (by its own bearing) a
    point of the same ``group`` (int64; e.g. its object)."""
    n = X.size
    dist = np.empty(n)
    own = np.full(n, -1, np.int64)
    for i in range(n):
        dist[i] = math.hypot(X[i], Y[i])
        b = (math.atan2(X[i], Y[i]) - lo) / step_rad
        if b >= 0 and b < count and dist[i] <= max_distance_cm and Y[i] > 0:
            own[i] = int(math.floor(b))
    # the groups each sector holds: sorted (sector, group) keys
    m = 0
    for i in range(n):
        if own[i] >= 0:
            m += 1
    keys = np.empty(m, np.int64)
    gmax = 1
    for i in range(n):
        if group[i] + 1 > gmax:
            gmax = group[i] + 1
    m = 0
    for i in range(n):
        if own[i] >= 0:
            keys[m] = own[i] * gmax + group[i]
            m += 1
    keys = np.sort(keys)
    best = np.full((count, min_points), np.inf)
    seen = np.zeros(count, np.int64)
    for i in range(n):
        if own[i] < 0:
            continue
        a = (span_lo[i] - lo) / step_rad
        b = (span_hi[i] - lo) / step_rad
        k0 = own[i] if not a < own[i] else (0 if a < 0 else int(math.floor(a)))
        k1 = own[i] if not b >= own[i] + 1 else (count - 1 if b >= count else int(math.floor(b)))
        for k in range(k0, k1 + 1):
            if k != own[i]:
                key = k * gmax + group[i]
                j = np.searchsorted(keys, key)
                if not (j < keys.size and keys[j] == key):
                    continue
            seen[k] += 1
            row = best[k]
            if dist[i] < row[min_points - 1]:
                j = min_points - 1
                while j > 0 and row[j - 1] > dist[i]:
                    row[j] = row[j - 1]
                    j -= 1
                row[j] = dist[i]
    out = np.full(count, np.nan)
    for k in range(count):
        if seen[k] >= min_points:
            out[k] = best[k, min_points - 1]
    return out


@njit(cache=True)
def mark_sectors(out, bearings, lo, step_rad, count, min_points, value, only_unknown):
    """`service.fusion.sectors.sector_scan`'s marks: ``out[i] = value`` where sector ``i`` holds at
    least ``min_points`` of ``bearings`` (float64 rad; sector floor((b - lo) / step), as numpy
    computes it; NaN and out-of-range bearings count nowhere), only where ``out[i]`` is NaN with
    ``only_unknown``."""
    counts = np.zeros(count, np.int64)
    for b in bearings:
        index = np.floor((b - lo) / step_rad)
        if index >= 0 and index < count:
            counts[int(index)] += 1
    for i in range(count):
        if counts[i] >= min_points and (not only_unknown or math.isnan(out[i])):
            out[i] = value


@njit(cache=True)
def scan_spans(X, Y, ends, group, lo, step_rad, count, max_distance_cm, min_points, extra, seen, near):
    """`service.fusion.sectors.sector_scan` with spans, in one dispatch: the spans from their two
    ends (``ends``: the n points' one end, then their other, rad; low and high as ``np.minimum`` /
    ``np.maximum``), `nearest_per_sector_spans`, the objects ``extra`` ((k, 2): distance cm,
    bearing rad, finite bearings), then `mark_sectors` clear where ``seen`` and too close where
    ``near`` hold ``min_points`` bearings."""
    n = X.size
    span_lo = np.empty(n)
    span_hi = np.empty(n)
    for i in range(n):
        a, b = ends[i], ends[n + i]
        span_lo[i] = a if (a <= b or a != a) else b  # NaN propagates, as in np.minimum
        span_hi[i] = a if (a >= b or a != a) else b
    for i in range(n):
        if group[i] < 0:
            raise ValueError("groups must be non-negative integers")
    out = nearest_per_sector_spans(X, Y, span_lo, span_hi, group, lo, step_rad, count, max_distance_cm, min_points)
    for j in range(extra.shape[0]):
        distance_cm, bearing = extra[j, 0], extra[j, 1]
        if not (math.isfinite(distance_cm) and distance_cm <= max_distance_cm):
            continue
        q = math.floor((bearing - lo) / step_rad)
        if 0 <= q < count:
            i = int(q)
            if not (out[i] <= distance_cm):
                out[i] = distance_cm
    if seen.size:
        mark_sectors(out, seen, lo, step_rad, count, min_points, np.inf, True)
    if near.size:
        mark_sectors(out, near, lo, step_rad, count, min_points, -np.inf, False)
    return out
