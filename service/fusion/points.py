"""The measured points of a pair: the matcher's blocks triangulated (no interpolated fill).

Pure: `measured_points` turns the block grid (`service.stereo.matcher.CbmaResult.filtered`, the
disparity of each matched block, NaN unmatched) into 3-D points in the left rectified camera's
optical frame (x right, y down, z forward; metres, REP 103's ``_optical`` convention), at most
``max_points`` of them (evenly thinned, in grid order), for ROS 2's PointCloud2 and Foxglove.
"""

from __future__ import annotations

import numpy as np

__all__ = ["floor_frame", "measured_points"]

NEIGHBOUR_TOLERANCE = 0.05  # a block's disparity vs its neighbours', relative


def measured_points(
    grid: np.ndarray,
    *,
    step: int,
    half: int,
    focal_px: float,
    baseline_cm: float,
    cx: float,
    cy: float,
    max_points: int,
) -> np.ndarray:
    """Points of the matched blocks, (N, 3) float32, metres, left optical frame.

    Parameters
    ----------
    grid : (rows, cols) float array
        Disparity of each block, px (NaN: no match; ≤ 0 and infinite values are left out too:
        no depth, or nearer than the search range; so is a block fewer than two of whose four
        neighbours agree with it, see `_consistent`); block (i, j) is centred on pixel
        ``(half + j·step, half + i·step)`` (u, v).
    step, half : int
        The grid's spacing and first centre, px.
    focal_px, baseline_cm, cx, cy : float
        The rectified rig: z = f·B/d.
    max_points : int
        At most this many points (≥ 1); more are thinned evenly over the grid order.
    """
    grid = np.asarray(grid)
    if grid.ndim != 2:
        raise ValueError(f"grid must be 2-D, got shape {grid.shape}")
    if int(max_points) < 1:
        raise ValueError(f"max_points must be ≥ 1, got {max_points!r}")
    gy, gx = np.nonzero(_consistent(grid))
    if gy.size > max_points:
        keep = np.linspace(0, gy.size - 1, int(max_points)).round().astype(np.int64)
        gy, gx = gy[keep], gx[keep]
    d = grid[gy, gx].astype(np.float64)
    z = focal_px * baseline_cm / d / 100.0
    u = half + gx * float(step)
    v = half + gy * float(step)
    out = np.empty((gy.size, 3), np.float32)
    out[:, 0] = (u - cx) * z / focal_px
    out[:, 1] = (v - cy) * z / focal_px
    out[:, 2] = z
    return out


def _consistent(grid: np.ndarray) -> np.ndarray:
    """Bool mask of the blocks with a disparity (finite, > 0) that lies on a surface with its
    neighbours: along the row or the column, the mean of the two neighbours' disparities within
    `NEIGHBOUR_TOLERANCE` of it (relative, 0.5 px at least; on a plane, disparity is affine in
    the pixel, so the mean is exact). A lone block, or one straddling a depth edge (its centre
    possibly on the far side), is no point of a surface."""
    good = np.isfinite(grid) & (grid > 0)
    d = np.where(good, grid, np.nan).astype(np.float64)
    p = np.pad(d, 1, constant_values=np.nan)
    tol = np.maximum(NEIGHBOUR_TOLERANCE * d, 0.5)
    with np.errstate(invalid="ignore"):
        rows = np.abs(0.5 * (p[:-2, 1:-1] + p[2:, 1:-1]) - d) <= tol
        cols = np.abs(0.5 * (p[1:-1, :-2] + p[1:-1, 2:]) - d) <= tol
    return good & (rows | cols)


def floor_frame(points: np.ndarray, geometry) -> np.ndarray:
    """Optical-frame points (N, 3) m → the ranging floor frame (REP 103: x forward, y left, z up,
    origin the floor point below the left camera; ``geometry`` a `service.core.geometry.RigGeometry`)."""
    world = geometry.camera_to_world(np.asarray(points, np.float64) * 100.0)  # X right, Y forward, Z up, cm
    out = np.empty((world.shape[0], 3), np.float32)
    out[:, 0] = world[:, 1] / 100.0
    out[:, 1] = -world[:, 0] / 100.0
    out[:, 2] = world[:, 2] / 100.0
    return out
