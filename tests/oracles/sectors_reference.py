"""`service.fusion.sectors`' per-pair functions as they were before their compiled kernels (numpy), the
references tests/unit/fusion/test_sectors.py compares the kernels with. Verbatim, only renamed."""

from __future__ import annotations

import math

import numpy as np

from service.core.geometry import RigGeometry
from service.fusion.sectors import SectorScan


def obstacle_points_reference(
    u: np.ndarray,
    v: np.ndarray,
    d: np.ndarray,
    geometry: RigGeometry,
    shape: tuple[int, int],
    *,
    floor_margin_px: float = 0.75,
    floor_margin_rel: float = 0.06,
    min_height_cm: float = 3.0,
    max_height_cm: float = 150.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stereo points (pixels u, v with disparity d, px) that are obstacles → (X, Y, Z) world cm.

    A point is kept when its disparity exceeds the floor's at its pixel by more than
    max(floor_margin_px, floor_margin_rel·d) and it stands min_height_cm..max_height_cm above the floor.
    """
    u = np.asarray(u)
    v = np.asarray(v)
    d = np.asarray(d, np.float32)
    if not (u.shape == v.shape == d.shape):
        raise ValueError(f"u, v and d must have one shape, got {u.shape}, {v.shape}, {d.shape}")
    height, width = shape
    ui = np.clip(np.rint(u).astype(np.intp), 0, width - 1)
    vi = np.clip(np.rint(v).astype(np.intp), 0, height - 1)
    floor_d = geometry.floor_disparity(shape)[vi, ui]
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(d) & (d > 0) & (d > floor_d + np.maximum(floor_margin_px, floor_margin_rel * d))
    if not keep.any():
        empty = np.empty(0, np.float64)
        return empty, empty, empty
    dx, dy, dz = geometry.pixel_tables(shape)
    ui, vi, dk = ui[keep], vi[keep], d[keep].astype(np.float64)
    z = geometry.focal_px * geometry.baseline_cm / dk  # camera z, cm
    X = z * dx[vi, ui]
    Y = z * dy[vi, ui]
    Z = geometry.height_cm + z * dz[vi, ui]
    ok = (Z >= min_height_cm) & (Z <= max_height_cm)
    return X[ok], Y[ok], Z[ok]


def sector_scan_reference(
    X: np.ndarray,
    Y: np.ndarray,
    *,
    first_bearing_rad: float,
    step_rad: float,
    count: int,
    max_distance_cm: float,
    min_points: int = 2,
    extra: list[tuple[float, float]] | None = None,
) -> SectorScan:
    """Nearest distance per sector from obstacle floor positions.

    Parameters
    ----------
    X, Y : numpy.ndarray
        Obstacle points on the floor (world cm: lateral, forward).
    first_bearing_rad, step_rad : float
        Sector ``i`` is centred on first + i·step (rad, positive right).
    count : int
        Number of sectors.
    max_distance_cm : float
        Points farther away are ignored.
    min_points : int
        A sector's distance is its ``min_points``-th nearest point (one stray match is not an
        obstacle); fewer points → unknown (NaN).
    extra : list of (distance_cm, bearing_rad), optional
        Objects found by the detectors, always counted (one is enough).

    Returns
    -------
    SectorScan
    """
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"sector count must be a positive integer, got {count!r}")
    if not (step_rad > 0):
        raise ValueError(f"step_rad must be positive, got {step_rad!r}")
    if min_points < 1:
        raise ValueError(f"min_points must be ≥ 1, got {min_points!r}")
    X = np.asarray(X, np.float64)
    Y = np.asarray(Y, np.float64)
    out = np.full(count, np.nan)
    lo = first_bearing_rad - 0.5 * step_rad
    if X.size:
        dist = np.hypot(X, Y)
        bearing = np.arctan2(X, Y)
        index = np.floor((bearing - lo) / step_rad).astype(np.intp)
        ok = (index >= 0) & (index < count) & (dist <= max_distance_cm) & (Y > 0)
        index, dist = index[ok], dist[ok]
        if index.size:
            order = np.lexsort((dist, index))
            index, dist = index[order], dist[order]
            starts = np.searchsorted(index, np.arange(count), side="left")
            ends = np.searchsorted(index, np.arange(count), side="right")
            enough = ends - starts >= min_points
            out[enough] = dist[starts[enough] + min_points - 1]
    for distance_cm, bearing in extra or ():
        if not (math.isfinite(distance_cm) and distance_cm <= max_distance_cm):
            continue
        i = int(math.floor((bearing - lo) / step_rad))
        if 0 <= i < count and not (out[i] <= distance_cm):
            out[i] = distance_cm
    return SectorScan(float(first_bearing_rad), float(step_rad), out)


def marks_reference(out, lo, step_rad, count, min_points, seen_bearings=None, too_close_bearings=None):
    """`sector_scan`'s clear (+inf) and too-close (-inf) marks as numpy did them (before
    `service.fusion.sector_kernels.mark_sectors`), on a copy of ``out``."""

    def per_sector(bearings):
        index = np.floor((np.asarray(bearings, np.float64).ravel() - lo) / step_rad)
        index = index[(index >= 0) & (index < count)].astype(np.int64)
        return np.bincount(index, minlength=count)[:count]

    out = np.array(out, np.float64)
    if seen_bearings is not None and np.size(seen_bearings):
        out[np.isnan(out) & (per_sector(seen_bearings) >= min_points)] = np.inf
    if too_close_bearings is not None and np.size(too_close_bearings):
        out[per_sector(too_close_bearings) >= min_points] = -np.inf
    return out
