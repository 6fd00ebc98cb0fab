"""The daemon's obstacle chain of one pair in two compiled dispatches (`obstacle_chain_kernels`).

`matched_blocks`: the block grid's matched cells as pixels and disparities (float32 ``pu``, ``pv``,
``pd``: what `FloorWatch.update` and the obstacles read). `points_chain`: what
`service.daemon.obstacles` ``grid_points`` → ``cluster`` → ``below_band`` → ``surfaces`` →
``subset`` give, the same bits (tests/unit/daemon/test_obstacle_chain.py), without their dozen
numpy calls and temporaries and four kernel dispatches: paced as the daemon runs (cold caches after
each frame's sleep), each of those costs far more than its arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.daemon import obstacle_chain_kernels as _kernels
from service.detect.obstacles import ObstaclePoints

# `service.detect.obstacles.cluster_labels`' and `obstacle_points`' defaults, as the daemon calls them
GAP_CM, LATERAL_CELLS, DEPTH_TOL_PX, MIN_SUPPORT, MIN_CELLS = 8.0, 1.5, 0.75, 2, 2
FLOOR_MARGIN_PX, FLOOR_MARGIN_REL = np.float32(0.75), np.float32(0.06)


def matched_blocks(grid: np.ndarray, step: int, half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pu, pv, pd), float32: pixel column, row and disparity of each finite, positive cell of the
    block grid (row-major), cell (gy, gx) at pixel (half + gx·step, half + gy·step)."""
    if grid.dtype == np.float32:  # OpenCV's matchers' grid is a strided view: the kernel warmed up on C order
        grid = np.ascontiguousarray(grid)
    return _kernels.matched_blocks(grid, int(step), int(half))


@dataclass(frozen=True)
class PointsChain:
    """One pair's obstacle points (``points``), their components (``labels``), which are in a
    surface (``surface``), and the surfaces' points and labels (``surface_points``, ``surface_labels``)."""

    points: ObstaclePoints
    labels: np.ndarray
    surface: np.ndarray
    surface_points: ObstaclePoints
    surface_labels: np.ndarray


def points_chain(pu, pv, pd, geometry, shape: tuple[int, int], settings, *, step: int) -> PointsChain:
    """`service.daemon.obstacles` ``grid_points``, ``cluster``, ``below_band``, ``surfaces`` and
    ``subset`` of the matched blocks (pu, pv, pd: float32, `matched_blocks`) in one dispatch."""
    fb = float(geometry.focal_px) * float(geometry.baseline_cm)
    index, X, Y, Z, z, u, v, bearings, labels, surface, keep = _kernels.points_chain(
        np.ascontiguousarray(pu, np.float32),
        np.ascontiguousarray(pv, np.float32),
        np.ascontiguousarray(pd, np.float32),
        np.ascontiguousarray(geometry.camera_to_world_rotation, np.float64),
        float(geometry.focal_px),
        float(geometry.cx),
        float(geometry.cy),
        fb,
        float(geometry.height_cm),
        FLOOR_MARGIN_PX,
        FLOOR_MARGIN_REL,
        100.0 * float(settings.min_height_m),
        100.0 * float(settings.max_height_m),
        100.0 * float(settings.max_range_m),
        int(shape[1]),
        int(shape[0]),
        max(1.0, float(step)),
        GAP_CM,
        LATERAL_CELLS,
        DEPTH_TOL_PX,
        MIN_SUPPORT,
        MIN_CELLS,
        int(settings.min_points),
    )
    points = ObstaclePoints(index, X, Y, Z, z, u, v, bearings)
    kept = ObstaclePoints(index[keep], X[keep], Y[keep], Z[keep], z[keep], u[keep], v[keep], bearings)
    return PointsChain(points, labels, surface, kept, labels[keep])


def warm_kernels() -> None:
    """Load the kernels (compiled once, then from numba's cache) before the first frame."""
    near = np.ones((3, 3), np.bool_)
    _kernels.any_set(near), _kernels.too_close_cells(near, near, True, 3)  # `obstacles.too_close_cells`'
    cells = np.zeros(2, np.int64)  # `service.daemon.obstacles.grid_obstacles`'
    _kernels.object_groups(cells, np.ones(2, np.bool_), np.zeros(2), np.zeros(2), np.zeros((1, 4)), 1)
    _kernels.scan_camera_rays(np.zeros(2), np.zeros(2), 2, 13, 6, cells, cells, 160.0, 120.0, 300.0)  # `scan`'s
    grid = np.full((3, 3), 2.0, np.float32)
    pu, pv, pd = matched_blocks(grid, 13, 6)
    c2w = np.eye(3)
    _kernels.points_chain(
        pu, pv, pd, c2w, 300.0, 160.0, 120.0, 3000.0, 30.0, FLOOR_MARGIN_PX, FLOOR_MARGIN_REL,
        5.0, 150.0, 500.0, 320, 240, 13.0, GAP_CM, LATERAL_CELLS, DEPTH_TOL_PX, MIN_SUPPORT, MIN_CELLS, 1,
    )  # fmt: skip
