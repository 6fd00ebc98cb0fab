"""The measured points (service/fusion/points.py): the blocks triangulated, only those on a surface
with their neighbours, thinned to a bound; the floor frame."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.geometry import RigGeometry
from service.fusion.points import floor_frame, measured_points

F, B, CX, CY = 400.0, 10.0, 159.5, 119.5
KW = dict(step=13, half=6, focal_px=F, baseline_cm=B, cx=CX, cy=CY)


def test_a_wall_gives_its_depth_at_every_matched_block():
    grid = np.full((18, 24), 20.0)  # z = 400 · 10 / 20 = 200 cm
    pts = measured_points(grid, max_points=10_000, **KW)
    # every block but the grid's four corners (a neighbour pair along neither its row nor its column)
    assert pts.shape == (18 * 24 - 4, 3) and pts.dtype == np.float32
    assert np.allclose(pts[:, 2], 2.0)
    u, v = 6 + 13 * np.arange(1, 23), 6 + 13 * np.arange(18)
    assert np.allclose(pts[:22, 0], (u - CX) * 2.0 / F)  # the top row, its corners left out
    assert np.allclose(pts[22:-22:24, 1], (v[1:-1] - CY) * 2.0 / F)


def test_unmatched_lone_and_edge_blocks_are_left_out():
    grid = np.full((10, 10), np.nan)
    grid[2:8, 2:8] = 30.0  # a box face
    grid[0, 9] = 12.0  # a lone match
    grid[5, 5] = 45.0  # one block off its surface
    grid[1, 1] = np.inf  # too close: no depth
    pts = measured_points(grid, max_points=1000, **KW)
    z = 100.0 * pts[:, 2]
    assert np.allclose(z, F * B / 30.0)  # only the face's points, and not the odd block
    assert len(pts) == 36 - 1 - 4  # the odd one and the face's four corners


def test_a_floor_ramp_is_a_surface():
    rows = np.linspace(5.0, 60.0, 18)[:, None] * np.ones((1, 24))  # disparity affine in the row
    assert len(measured_points(rows, max_points=10_000, **KW)) == 18 * 24 - 4


def test_at_most_max_points_evenly_thinned():
    grid = np.full((18, 24), 20.0)
    pts = measured_points(grid, max_points=100, **KW)
    assert len(pts) == 100
    assert pts[0, 1] < 0 < pts[-1, 1]  # from the top rows to the bottom ones
    with pytest.raises(ValueError, match="max_points"):
        measured_points(grid, max_points=0, **KW)
    with pytest.raises(ValueError, match="2-D"):
        measured_points(grid.ravel(), max_points=10, **KW)


def test_the_floor_frame_is_rep_103():
    g = RigGeometry(F, CX, CY, B, 50.0, 0.0)  # level camera 50 cm up
    pts = np.array([[0.0, 0.5, 2.0], [0.3, 0.0, 1.0]], np.float32)  # optical: x right, y down, z forward
    out = floor_frame(pts, g)
    assert np.allclose(out, [[2.0, 0.0, 0.0], [1.0, -0.3, 0.5]], atol=1e-6)  # x forward, y left, z up
