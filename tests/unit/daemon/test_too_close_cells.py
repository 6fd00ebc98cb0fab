"""`service.daemon.obstacles.too_close_cells`: the bare floor's own too-near cells, looked up in a
table made once per floor, leave exactly the cells the per-cell floor disparity leaves; a new
floor (another pitch) gets its own table."""

from __future__ import annotations

import cv2
import numpy as np

from service.core.geometry import RigGeometry
from service.daemon import obstacles

SHAPE = (240, 320)
STEP, HALF, MAX_DISPARITY = 13, 6, 64


def _expected(near: np.ndarray, geometry: RigGeometry) -> set[tuple[int, int]]:
    """The cells of ``near`` the floor does not hold that near, in groups of ≥ TOO_CLOSE_MIN_CELLS
    (the check made per cell, as before the table)."""
    rows, cols = np.nonzero(near)
    v = np.clip(HALF + rows * STEP, 0, SHAPE[0] - 1)
    u = np.clip(HALF + cols * STEP, 0, SHAPE[1] - 1)
    keep = ~(obstacles.floor_disparity_at(geometry, u, v) >= MAX_DISPARITY - 2)
    rows, cols = rows[keep], cols[keep]
    grid = np.zeros(near.shape, np.uint8)
    grid[rows, cols] = 1
    _, labels, stats, _ = cv2.connectedComponentsWithStats(grid, connectivity=8)
    big = stats[labels[rows, cols], cv2.CC_STAT_AREA] >= obstacles.TOO_CLOSE_MIN_CELLS
    return set(zip(rows[big].tolist(), cols[big].tolist()))


def test_floor_table_matches_the_per_cell_check_and_follows_the_floor():
    rng = np.random.default_rng(3)
    grid_shape = (SHAPE[0] // STEP, SHAPE[1] // STEP)
    steep = RigGeometry(300.0, 159.5, 119.5, 16.0, 40.0, 45.0, 2.0)  # its feet nearer than the range
    level = RigGeometry(300.0, 159.5, 119.5, 16.0, 40.0, 5.0, 0.0)
    assert (obstacles.floor_disparity_at(steep, 160.0, 235.0) >= MAX_DISPARITY - 2).all()
    for geometry in (steep, level, steep, None):
        for _ in range(4):
            near = rng.random(grid_shape) < 0.5
            near[-4:, :] = True  # the bottom rows: the steep rig's floor there
            rows, cols = obstacles.too_close_cells(
                near, STEP, HALF, geometry=geometry, shape=SHAPE, max_disparity=MAX_DISPARITY
            )
            got = set(zip(rows.tolist(), cols.tolist()))
            if geometry is None:  # no floor: every group of too-close cells is kept
                assert got and all(near[r, c] for r, c in got)
                continue
            assert got == _expected(near, geometry)
            if geometry is steep:
                assert not any(r >= grid_shape[0] - 2 for r, _ in got)  # the floor at its feet left out
