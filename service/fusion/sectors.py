"""Sector scan: the nearest valid obstacle distance per angular sector over the field of view.

Pure functions on arrays. Bearings are on the floor, from the robot's origin (the point below the
left camera's centre), 0 straight ahead (+Y), positive to the right (+X), radians; sector ``i`` is
centred on ``first_bearing + i·step`` (the serial link's 0x03 convention).

What counts as an obstacle: a stereo point clearly above the floor, i.e. whose disparity exceeds
the bare floor's at its pixel by more than the matcher's error (the floor itself is not an
obstacle), within a height band above it and within ``max_distance_cm`` on the floor (the daemon
takes its points from `service.detect.obstacles.obstacle_points`, the obstacles' own).

A sector is *measured* (its nearest obstacle, cm), *clear* (+inf: no obstacle up to the maximum
distance, and the matcher saw texture there — the floor, or anything outside the height band),
*too close* (−inf: something nearer than the matcher's search range) or *unknown* (NaN: too few
matched points to tell, e.g. a blank floor). REP 117's values.

The per-point loops are compiled (`service.fusion.sector_kernels`; tests/oracles/sectors_reference.py keeps the
numpy code they replaced, which the tests compare them with).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.core.geometry import RigGeometry
from service.fusion import sector_kernels as _kernels


@dataclass(frozen=True)
class SectorScan:
    """Nearest distance per sector (cm; +inf clear, NaN unknown, -inf too close), sector ``i``
    centred on first + i·step (rad)."""

    first_bearing_rad: float
    step_rad: float
    distances_cm: np.ndarray

    @property
    def count(self) -> int:
        return int(self.distances_cm.size)


def field_of_view(geometry: RigGeometry, shape: tuple[int, int]) -> tuple[float, float]:
    """Bearings (rad) of the image's left and right edges on the floor (outer pixel borders, at the centre row)."""
    height, width = shape
    d = geometry.rays(np.array([-0.5, width - 0.5]), np.array([geometry.cy, geometry.cy]))
    left = math.atan2(d[0, 0], d[0, 1])
    right = math.atan2(d[1, 0], d[1, 1])
    return min(left, right), max(left, right)


def sector_layout(geometry: RigGeometry, shape: tuple[int, int], count: int) -> tuple[float, float]:
    """(first_bearing_rad, step_rad) of ``count`` equal sectors spanning the field of view."""
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"sector count must be a positive integer, got {count!r}")
    lo, hi = field_of_view(geometry, shape)
    step = (hi - lo) / count
    return lo + 0.5 * step, step


def obstacle_points(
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
    dx, dy, dz = geometry.pixel_tables(shape)
    return _kernels.obstacle_points(
        np.ascontiguousarray(u, np.float64).ravel(),
        np.ascontiguousarray(v, np.float64).ravel(),
        np.ascontiguousarray(d).ravel(),
        geometry.floor_disparity(shape),
        dx,
        dy,
        dz,
        float(geometry.focal_px * geometry.baseline_cm),
        float(geometry.height_cm),
        np.float32(floor_margin_px),
        np.float32(floor_margin_rel),
        float(min_height_cm),
        float(max_height_cm),
    )


def warm_kernels() -> None:
    """Load the spans kernel (compiled once, then from numba's cache) before the first frame: a
    kernel first loaded on a later pair brings numba's LLVM pages back into the resident set."""
    z = np.array([100.0, 120.0])
    _kernels.nearest_per_sector_spans(z, z, z * 0.0, z * 0.0, np.zeros(2, np.int64), -0.5, 0.1, 10, 500.0, 1)
    _kernels.mark_sectors(np.full(2, np.nan), z, -0.5, 0.1, 2, 1, np.inf, True)
    ends, extra = np.zeros(4), np.zeros((1, 2))
    _kernels.scan_spans(z, z, ends, np.zeros(2, np.int64), -0.5, 0.1, 10, 500.0, 1, extra, z, z)


def sector_scan(
    X: np.ndarray,
    Y: np.ndarray,
    *,
    first_bearing_rad: float,
    step_rad: float,
    count: int,
    max_distance_cm: float,
    min_points: int = 2,
    extra: list[tuple[float, float]] | None = None,
    too_close_bearings: np.ndarray | None = None,
    seen_bearings: np.ndarray | None = None,
    spans_rad: tuple[np.ndarray, np.ndarray] | None = None,
    groups: np.ndarray | None = None,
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
    too_close_bearings : numpy.ndarray, optional
        Bearings (rad) of stereo points nearer than the matcher's search range: a sector with
        ``min_points`` of them is too close (-inf), whatever else it holds.
    seen_bearings : numpy.ndarray, optional
        Bearings (rad) of every matched stereo point (floor, obstacle or beyond): a sector with
        ``min_points`` of them and no obstacle is clear (+inf); without, such sectors stay NaN.
    spans_rad : (numpy.ndarray, numpy.ndarray), optional
        Per point the bearings (rad) of the two ends of what it was measured on (a matched block's
        window): the point also counts in the other sectors that span overlaps where one holds
        (by its own bearing) a point of its group — a block straddling two sectors of one object
        measures both (the nearest corner of a box at a sector's edge), but never makes a clear
        sector measured nor lends one object's distance to a sector only another shows in.
        Needs ``groups``. Default: each point in its own bearing's sector only.
    groups : numpy.ndarray, optional
        Per point a non-negative integer: its object (e.g. its cluster label).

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
    X = np.ascontiguousarray(X, np.float64).ravel()
    Y = np.ascontiguousarray(Y, np.float64).ravel()
    if X.shape != Y.shape:
        raise ValueError(f"X and Y must have one shape, got {X.shape} and {Y.shape}")
    lo = first_bearing_rad - 0.5 * step_rad
    if spans_rad is None:
        out = _kernels.nearest_per_sector(
            X, Y, float(lo), float(step_rad), int(count), float(max_distance_cm), int(min_points)
        )
    else:
        span_lo, span_hi = (np.ascontiguousarray(a, np.float64).ravel() for a in spans_rad)
        group = None if groups is None else np.ascontiguousarray(groups, np.int64).ravel()
        if not (span_lo.shape == span_hi.shape == X.shape) or group is None or group.shape != X.shape:
            raise ValueError("spans_rad needs one bearing pair and groups one integer per point")
        if group.size and group.min() < 0:
            raise ValueError("groups must be non-negative integers")
        out = _kernels.nearest_per_sector_spans(
            X,
            Y,
            np.minimum(span_lo, span_hi),
            np.maximum(span_lo, span_hi),
            group,
            float(lo),
            float(step_rad),
            int(count),
            float(max_distance_cm),
            int(min_points),
        )
    for distance_cm, bearing in extra or ():
        if not (math.isfinite(distance_cm) and distance_cm <= max_distance_cm):
            continue
        i = int(math.floor((bearing - lo) / step_rad))
        if 0 <= i < count and not (out[i] <= distance_cm):
            out[i] = distance_cm
    for bearings, value, only_unknown in ((seen_bearings, np.inf, True), (too_close_bearings, -np.inf, False)):
        if bearings is not None and np.size(bearings):  # clear where only seen, then too close whatever it held
            b = np.ascontiguousarray(bearings, np.float64).ravel()
            _kernels.mark_sectors(out, b, float(lo), float(step_rad), int(count), int(min_points), value, only_unknown)
    return SectorScan(float(first_bearing_rad), float(step_rad), out)


def sector_scan_spans(
    X: np.ndarray,
    Y: np.ndarray,
    ends_rad: np.ndarray,
    groups: np.ndarray,
    *,
    first_bearing_rad: float,
    step_rad: float,
    count: int,
    max_distance_cm: float,
    min_points: int = 2,
    extra: list[tuple[float, float]] | None = None,
    too_close_bearings: np.ndarray | None = None,
    seen_bearings: np.ndarray | None = None,
) -> SectorScan:
    """`sector_scan` with ``spans_rad`` and ``groups``, in one compiled pass (`sector_kernels.scan_spans`):
    ``ends_rad`` holds the points' spans as their one end's bearings, then their other end's (2n
    values, either order); the same result, bit for bit. An object ``extra`` of non-finite
    bearing takes `sector_scan` (its error)."""
    X = np.ascontiguousarray(X, np.float64).ravel()
    Y = np.ascontiguousarray(Y, np.float64).ravel()
    ends = np.ascontiguousarray(ends_rad, np.float64).ravel()
    group = np.ascontiguousarray(groups, np.int64).ravel()
    extra = list(extra or ())
    shapes_ok = X.shape == Y.shape == group.shape and ends.size == 2 * X.size
    if not (shapes_ok and all(math.isfinite(b) for _, b in extra)):
        return sector_scan(
            X,
            Y,
            first_bearing_rad=first_bearing_rad,
            step_rad=step_rad,
            count=count,
            max_distance_cm=max_distance_cm,
            min_points=min_points,
            extra=extra,
            too_close_bearings=too_close_bearings,
            seen_bearings=seen_bearings,
            spans_rad=(ends[: X.size], ends[X.size :]),
            groups=group,
        )
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"sector count must be a positive integer, got {count!r}")
    if not (step_rad > 0):
        raise ValueError(f"step_rad must be positive, got {step_rad!r}")
    if min_points < 1:
        raise ValueError(f"min_points must be ≥ 1, got {min_points!r}")
    empty = np.empty(0)
    seen = empty if seen_bearings is None else np.ascontiguousarray(seen_bearings, np.float64).ravel()
    near = empty if too_close_bearings is None else np.ascontiguousarray(too_close_bearings, np.float64).ravel()
    out = _kernels.scan_spans(
        X,
        Y,
        ends,
        group,
        float(first_bearing_rad - 0.5 * step_rad),
        float(step_rad),
        int(count),
        float(max_distance_cm),
        int(min_points),
        np.array(extra, np.float64).reshape(-1, 2),
        seen,
        near,
    )
    return SectorScan(float(first_bearing_rad), float(step_rad), out)
