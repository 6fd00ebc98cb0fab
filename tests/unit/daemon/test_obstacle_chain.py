"""`service.daemon.obstacle_chain`: the matched blocks and the obstacle chain in two compiled
dispatches give the same bits as the numpy code and the chain of calls they replace
(``np.nonzero`` and its temporaries; `service.daemon.obstacles` ``grid_points`` → ``cluster`` →
``below_band`` → ``surfaces`` → ``subset``), on block grids of a floor with boxes standing on it,
holes, too-close and wild blocks, seen by rigs of several poses."""

from __future__ import annotations

import cv2
import numpy as np

from service.core.geometry import RigGeometry
from service.core.model import Detection
from service.daemon import obstacle_chain, obstacle_chain_kernels, obstacles
from service.detect import obstacles as detect_obstacles
from service.fusion import sectors

SHAPE = (240, 320)
FIELDS = ("index", "X", "Y", "Z", "z_cm", "u", "v", "seen_bearings")


def _grid(rng, geometry: RigGeometry, step: int, half: int) -> np.ndarray:
    """A block grid: the floor's disparity with noise, one to three boxes (a face of near-constant
    disparity standing on the floor), holes (NaN), too-close (+inf), zeros and wild matches."""
    gh, gw = (SHAPE[0] - half) // step + 1, (SHAPE[1] - half) // step + 1
    rows, cols = np.indices((gh, gw))
    grid = obstacles.floor_disparity_at(geometry, half + cols * step, half + rows * step).astype(np.float32)
    grid += rng.normal(0.0, 0.3, grid.shape).astype(np.float32)
    for _ in range(rng.integers(1, 4)):
        r1 = rng.integers(gh // 3, gh)
        r0, c0 = max(0, r1 - rng.integers(2, 8)), rng.integers(0, gw - 2)
        c1 = min(gw, c0 + rng.integers(2, 8))
        grid[r0:r1, c0:c1] = grid[r1 - 1, c0] + rng.normal(0.0, 0.2, (r1 - r0, c1 - c0))
    grid[rng.random(grid.shape) < 0.15] = np.nan
    grid[rng.random(grid.shape) < 0.02] = np.inf
    grid[rng.random(grid.shape) < 0.02] = 0.0
    wild = rng.random(grid.shape) < 0.05
    grid[wild] = rng.uniform(1.0, 60.0, int(wild.sum()))
    return grid


def _reference(pu, pv, pd, geometry, settings, step):
    points = obstacles.grid_points(pu, pv, pd, geometry, SHAPE, settings)
    labels = obstacles.cluster(points, geometry, step=step)
    below = obstacles.below_band(pu, pv, pd, geometry, SHAPE, settings)
    surface = obstacles.surfaces(points, labels, geometry, step=step, settings=settings, below=below)
    return points, labels, surface, obstacles.subset(points, surface), labels[surface]


def _same(a, b) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape
    assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def test_the_chain_gives_the_same_bits_as_the_calls_it_replaces():
    rng = np.random.default_rng(20)
    rigs = [
        RigGeometry(300.0, 159.5, 119.5, 12.0, 38.0, 14.0, 0.0),
        RigGeometry(264.0, 161.0, 118.0, 7.0, 25.0, 24.0, -3.0),
        RigGeometry(420.0, 158.0, 121.5, 15.0, 55.0, 10.0, 2.0),
    ]
    surfaces = objects = 0
    for geometry in rigs:
        for step, half, min_points in ((13, 6, 4), (7, 3, 4), (13, 6, 1)):
            settings = obstacles.ObstacleSettings(min_points=min_points)
            for _ in range(12):
                grid = _grid(rng, geometry, step, half)
                gy, gx = np.nonzero(np.isfinite(grid) & (grid > 0))
                expected = ((half + gx * step).astype(np.float32), (half + gy * step).astype(np.float32))
                pu, pv, pd = obstacle_chain.matched_blocks(grid, step, half)
                for got, want in zip((pu, pv, pd), (*expected, grid[gy, gx].astype(np.float32))):
                    _same(got, want)
                chain = obstacle_chain.points_chain(pu, pv, pd, geometry, SHAPE, settings, step=step)
                points, labels, surface, kept, kept_labels = _reference(pu, pv, pd, geometry, settings, step)
                for name in FIELDS:
                    _same(getattr(chain.points, name), getattr(points, name))
                    _same(getattr(chain.surface_points, name), getattr(kept, name))
                _same(chain.labels, labels)
                _same(chain.surface, surface)
                _same(chain.surface_labels, kept_labels)
                surfaces += int(surface.sum())
                found = obstacles.grid_obstacles(
                    chain.points, chain.labels, chain.surface, [], geometry, step=step, shape=SHAPE, settings=settings
                )
                objects += len(found)
    assert surfaces > 1000 and objects > 50  # the boxes are surfaces and objects: the chain's every part ran


def test_a_strided_float64_grid_and_an_empty_one():
    """OpenCV's matchers give the grid as a strided view of their map; no match at all gives nothing."""
    geometry = RigGeometry(300.0, 159.5, 119.5, 12.0, 38.0, 14.0, 0.0)
    dense = np.random.default_rng(1).uniform(-5.0, 40.0, SHAPE)
    grid = dense[3::7, 3::7]
    gy, gx = np.nonzero(np.isfinite(grid) & (grid > 0))
    pu, pv, pd = obstacle_chain.matched_blocks(grid, 7, 3)
    _same(pd, grid[gy, gx].astype(np.float32))
    _same(pu, (3 + gx * 7).astype(np.float32))
    empty = obstacle_chain.matched_blocks(np.full((4, 5), np.nan, np.float32), 13, 6)
    assert all(a.size == 0 and a.dtype == np.float32 for a in empty)
    chain = obstacle_chain.points_chain(*empty, geometry, SHAPE, obstacles.ObstacleSettings(), step=13)
    assert chain.points.count == 0 and chain.surface.size == 0 and chain.surface_points.count == 0


def _too_close_before(near, geometry, step, half, max_disparity):
    """`obstacles.too_close_cells` as it was before its compiled pass."""
    if not near.any():
        return np.empty(0, np.int64), np.empty(0, np.int64)
    rows, cols = np.nonzero(near)
    if geometry is not None:
        keep = ~obstacles._floor_too_near(geometry, near.shape, step, half, SHAPE, max_disparity)[rows, cols]
        rows, cols = rows[keep], cols[keep]
    if rows.size < obstacles.TOO_CLOSE_MIN_CELLS:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    grid = np.zeros((rows.max() + 1, cols.max() + 1), np.uint8)
    grid[rows, cols] = 1
    _, labels, stats, _ = cv2.connectedComponentsWithStats(grid, connectivity=8)
    keep = stats[labels[rows, cols], cv2.CC_STAT_AREA] >= obstacles.TOO_CLOSE_MIN_CELLS
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


def test_any_set_is_numpy_any():
    rng = np.random.default_rng(5)
    for shape in ((18, 24), (1, 1), (0, 5), (3, 7)):
        for density in (0.0, 0.01, 0.5):
            grid = rng.random(shape) < density
            assert obstacle_chain_kernels.any_set(grid) == bool(grid.any())
    assert obstacle_chain_kernels.any_set(np.eye(4, dtype=np.bool_)[:, ::2])  # a strided grid too


def test_too_close_cells_in_one_pass_are_the_cells_as_before():
    rng = np.random.default_rng(11)
    steep = RigGeometry(300.0, 159.5, 119.5, 16.0, 40.0, 45.0, 2.0)
    level = RigGeometry(300.0, 159.5, 119.5, 16.0, 40.0, 5.0, 0.0)
    kept = 0
    for geometry in (steep, level, None):
        for density in (0.0, 0.02, 0.1, 0.3, 0.6, 1.0):
            for _ in range(8):
                near = rng.random((18, 24)) < density
                got = obstacles.too_close_cells(near, 13, 6, geometry=geometry, shape=SHAPE, max_disparity=64)
                want = _too_close_before(near, geometry, 13, 6, 64)
                for a, b in zip(got, want):
                    _same(a, b)
                kept += got[0].size
    assert kept > 1000


def _grid_obstacles_before(points, labels, surface, dets, geometry, *, step, shape, settings):
    """`obstacles.grid_obstacles` as it was before its compiled groups."""
    keep = np.array(surface, bool, copy=True)
    for det in dets:
        x0, y0, x1, y1 = det.bbox
        keep &= ~((points.u >= x0 - step) & (points.u < x1 + step) & (points.v >= y0 - step) & (points.v < y1 + step))
    groups = detect_obstacles.groups_of(labels, keep, settings.min_points)
    if not groups:
        return []
    found = detect_obstacles.obstacles_from_groups(points, groups, geometry, spacing_px=float(step), shape=shape)
    return [ob for ob in found if ob.distance_cm <= settings.max_distance_cm]


def test_grid_obstacles_with_compiled_groups_are_the_obstacles_as_before():
    rng = np.random.default_rng(21)
    geometry = RigGeometry(300.0, 159.5, 119.5, 12.0, 38.0, 14.0, 0.0)
    found = 0
    for step, half, min_points in ((13, 6, 4), (7, 3, 4), (13, 6, 1), (13, 6, 9)):
        settings = obstacles.ObstacleSettings(min_points=min_points)
        for _ in range(20):
            pu, pv, pd = obstacle_chain.matched_blocks(_grid(rng, geometry, step, half), step, half)
            chain = obstacle_chain.points_chain(pu, pv, pd, geometry, SHAPE, settings, step=step)
            dets = []
            for _ in range(rng.integers(0, 3)):
                x0, y0 = int(rng.integers(0, 300)), int(rng.integers(0, 220))
                box = (x0, y0, x0 + int(rng.integers(5, 80)), y0 + int(rng.integers(5, 60)))
                dets.append(Detection("ball", box, 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3]), box[3], None, 1.0))
            args = (chain.points, chain.labels, chain.surface, dets, geometry)
            got = obstacles.grid_obstacles(*args, step=step, shape=SHAPE, settings=settings)
            want = _grid_obstacles_before(*args, step=step, shape=SHAPE, settings=settings)
            assert repr(got) == repr(want)
            found += len(got)
    assert found > 50


def _scan_before(points, labels, near_cells, *, geometry, step, half, **layout):
    """`obstacles.scan` as it was before its rays were built in one compiled pass."""
    near_bearings = spans = None
    n, rows, cols = points.u.size if labels is not None else 0, near_cells[0], near_cells[1]
    if n or rows.size:
        u, v = points.u, points.v
        ends_u, ends_v = ((u - 0.5 * step, u + 0.5 * step), (v, v)) if n else ((), ())
        bearings = obstacles.bearings_at(
            geometry,
            np.concatenate((*ends_u, half + cols * step), dtype=np.float64),
            np.concatenate((*ends_v, half + rows * step), dtype=np.float64),
        )
        spans = (bearings[:n], bearings[n : 2 * n]) if n else None
        near_bearings = bearings[2 * n :] if rows.size else None
    return sectors.sector_scan(
        points.X, points.Y, **layout, too_close_bearings=near_bearings, seen_bearings=points.seen_bearings,
        spans_rad=spans, groups=None if spans is None else labels,
    )  # fmt: skip


def test_the_scan_with_compiled_rays_is_the_scan_as_before():
    rng = np.random.default_rng(22)
    kinds = 0
    for geometry in (
        RigGeometry(300.0, 159.5, 119.5, 12.0, 38.0, 14.0, 0.0),
        RigGeometry(264.0, 161.0, 118.0, 7.0, 25.0, 24.0, -3.0),
    ):
        first, step_rad = sectors.sector_layout(geometry, SHAPE, 16)
        for _ in range(25):
            settings = obstacles.ObstacleSettings()
            pu, pv, pd = obstacle_chain.matched_blocks(_grid(rng, geometry, 13, 6), 13, 6)
            chain = obstacle_chain.points_chain(pu, pv, pd, geometry, SHAPE, settings, step=13)
            near = rng.random((18, 24)) < rng.choice([0.0, 0.05, 0.3])
            cells = obstacles.too_close_cells(near, 13, 6, geometry=None, shape=SHAPE, max_disparity=64)
            u, v, (rows, cols) = chain.surface_points.u, chain.surface_points.v, cells
            cam = obstacle_chain_kernels.scan_camera_rays(
                u, v, u.size, 13, 6, rows, cols, geometry.cx, geometry.cy, geometry.focal_px
            )
            rays = cam @ geometry.camera_to_world_rotation.T
            want_bearings = obstacles.bearings_at(
                geometry,
                np.concatenate((u - 6.5, u + 6.5, 6 + cols * 13), dtype=np.float64),
                np.concatenate((v, v, 6 + rows * 13), dtype=np.float64),
            )
            _same(np.arctan2(rays[..., 0], rays[..., 1]), want_bearings)  # the bearings themselves, bit for bit
            for labels in (chain.surface_labels, None):
                layout = dict(first_bearing_rad=first, step_rad=step_rad, count=16, max_distance_cm=500.0)
                got = obstacles.scan(
                    chain.surface_points, labels, cells, geometry=geometry, step=13, half=6, extra=[], **layout
                )
                want = _scan_before(chain.surface_points, labels, cells, geometry=geometry, step=13, half=6, **layout)
                assert np.array_equal(got.distances_cm, want.distances_cm, equal_nan=True)
                kinds += int(np.isfinite(want.distances_cm).any()) + int(np.isneginf(want.distances_cm).any())
    assert kinds > 40
