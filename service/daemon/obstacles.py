"""Obstacles from the matcher's block grid: cells above the floor, and blocks nearer than the range.

Pure functions on the block grid (cell ``k`` of a row or column covers the pixels ``half + k·step ±
step/2``); the results are `service.fusion.estimate.ObjectInputs` of kind ``obstacle`` for the
fusion, in pixel coordinates of the left rectified view.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from service.core.model import Detection
from service.detect import colour as detect_mod
from service.fusion import estimate as fusion


def _cells_bbox(
    gx0: int, gy0: int, gx1: int, gy1: int, step: int, half: int, shape: tuple[int, int]
) -> tuple[int, int, int, int]:
    """Pixel bbox (x0, y0, x1, y1), clipped to ``shape`` = (H, W), of the grid cells gx0..gx1-1 × gy0..gy1-1."""
    height, width = shape
    return (
        max(0, half + gx0 * step - step // 2),
        max(0, half + gy0 * step - step // 2),
        min(width, half + (gx1 - 1) * step + step // 2 + 1),
        min(height, half + (gy1 - 1) * step + step // 2 + 1),
    )


def _obstacle(bbox, u: float, v: float, score: float, disparity_px: float) -> fusion.ObjectInputs:
    """An ``obstacle`` input for the fusion: off the floor, the map's disparity uncertainty."""
    det = Detection(label="obstacle", bbox=bbox, u=u, v=v, contact_v=float(bbox[3] - 1), mask=None, score=score)
    return fusion.ObjectInputs(
        det,
        kind="obstacle",
        on_floor=False,
        disparity_px=disparity_px,
        sigma_d_px=fusion.SIGMA_D_MAP_PX,
        detection_quality=score,
    )


def too_close_cells(
    near: np.ndarray, step: int, half: int, *, geometry, shape: tuple[int, int], max_disparity: int
) -> tuple[np.ndarray, np.ndarray]:
    """Grid cells nearer than the search range, less those where the bare floor itself is that near.

    A steeply pitched camera sees the floor at its feet nearer than the range: those blocks are
    the floor, not an obstacle.

    Parameters
    ----------
    near : numpy.ndarray
        Bool block grid: the matcher's too-close blocks.
    step, half : int
        The grid's layout (px).
    geometry : RigGeometry or None
        The floor model (None: every too-close block is kept).
    shape : (int, int)
        Image (H, W).
    max_disparity : int
        The search range (px); CBMA measures up to ``max_disparity - 2``.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        Rows and columns (int64) of the kept cells.
    """
    if not near.any():
        return np.empty(0, np.int64), np.empty(0, np.int64)
    height, width = shape
    rows, cols = np.nonzero(near)
    if geometry is not None:
        floor = geometry.floor_disparity(shape)
        v = np.clip(half + rows * step, 0, height - 1)
        u = np.clip(half + cols * step, 0, width - 1)
        with np.errstate(invalid="ignore"):
            keep = ~(floor[v, u] >= max_disparity - 2)
        rows, cols = rows[keep], cols[keep]
    return rows, cols


def too_close_objects(
    cells: tuple[np.ndarray, np.ndarray], step: int, half: int, *, shape: tuple[int, int], max_disparity: int
) -> list[fusion.ObjectInputs]:
    """One obstacle per 8-connected group of ≥ 2 too-close cells, at the nearest measured disparity.

    The distance is an upper bound (``max_disparity - 2``): the daemon flags these estimates
    ``too_close``.

    Parameters
    ----------
    cells : (numpy.ndarray, numpy.ndarray)
        Rows and columns of the too-close cells (`too_close_cells`).
    step, half : int
        The grid's layout (px).
    shape : (int, int)
        Image (H, W).
    max_disparity : int
        The search range (px).

    Returns
    -------
    list of ObjectInputs
    """
    rows, cols = cells
    if rows.size < 2:
        return []
    grid = np.zeros((rows.max() + 1, cols.max() + 1), np.uint8)
    grid[rows, cols] = 1
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(grid, connectivity=8)
    out = []
    for k in range(1, count):
        gx0, gy0, gw, gh, area = (int(x) for x in stats[k])
        if area < 2:
            continue
        bbox = _cells_bbox(gx0, gy0, gx0 + gw, gy0 + gh, step, half, shape)
        u = half + float(centroids[k][0]) * step
        v = half + float(centroids[k][1]) * step
        out.append(_obstacle(bbox, u, v, 1.0, float(max_disparity - 2)))
    return out


def floor_at_cells(floor: np.ndarray, grid_shape: tuple[int, int], step: int, half: int) -> np.ndarray:
    """The floor's disparity (px) at the centres of a block grid's cells.

    Parameters
    ----------
    floor : numpy.ndarray
        Per-pixel floor disparity (H×W, NaN above the horizon).
    grid_shape : (int, int)
        Cells (rows, columns) of the block grid.
    step, half : int
        The grid's layout (px).

    Returns
    -------
    numpy.ndarray
        The floor disparity sampled at each cell's centre pixel (clipped to the image).
    """
    height, width = floor.shape
    nby, nbx = grid_shape
    rows = np.clip(half + np.arange(nby) * step, 0, height - 1)
    cols = np.clip(half + np.arange(nbx) * step, 0, width - 1)
    return floor[np.ix_(rows, cols)]


def grid_obstacles(
    grid: np.ndarray,
    step: int,
    half: int,
    dets,
    *,
    grid_floor: np.ndarray,
    min_disparity: float,
    min_area_px: int,
    shape: tuple[int, int],
) -> list[fusion.ObjectInputs]:
    """Obstacles from the block grid: cells above the floor and near enough, connected.

    Cells more than max(1 px, 8 %) above the floor's disparity are candidates; the colour
    detections' cells are left out (they are measured on their own); connected groups of at least
    ``min_area_px`` pixels (two cells at least) nearer than ``min_disparity`` become obstacles at
    their median disparity.

    Parameters
    ----------
    grid : numpy.ndarray
        The matcher's block grid (px, NaN no match).
    step, half : int
        The grid's layout (px).
    dets : sequence of Detection
        The colour detections of the pair.
    grid_floor : numpy.ndarray
        The floor's disparity at the cells (`floor_at_cells`).
    min_disparity : float
        Disparity (px) of the farthest obstacle reported.
    min_area_px : int
        Smallest obstacle, in image pixels.
    shape : (int, int)
        Image (H, W).

    Returns
    -------
    list of ObjectInputs
    """
    nby, nbx = grid.shape
    with np.errstate(invalid="ignore"):
        above = grid > grid_floor + np.maximum(1.0, 0.08 * grid)
    cand = np.where(above, grid, np.nan).astype(np.float32)
    for det in dets:  # colour objects are measured on their own
        x0, y0, x1, y1 = det.bbox
        c0, c1 = max(0, (x0 - half) // step), min(nbx, (x1 - half) // step + 2)
        r0, r1 = max(0, (y0 - half) // step), min(nby, (y1 - half) // step + 2)
        cand[r0:r1, c0:c1] = np.nan
    min_cells = max(2, int(math.ceil(min_area_px / float(step * step))))
    regions = detect_mod.detect_obstacles(
        cand,
        min_disparity=min_disparity,
        tolerance_px=max(1.0, 0.1 * min_disparity),
        min_points=min_cells,
        join_px=3,
    )
    out = []
    for det in regions:
        values = cand[det.bbox[1] : det.bbox[3], det.bbox[0] : det.bbox[2]][det.mask]
        gx0, gy0, gx1, gy1 = det.bbox  # grid cells
        bbox = _cells_bbox(gx0, gy0, gx1, gy1, step, half, shape)
        out.append(_obstacle(bbox, half + det.u * step, half + det.v * step, det.score, float(np.median(values))))
    return out
