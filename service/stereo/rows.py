"""Rectification drift watch: the vertical misalignment of a rectified pair, measured on matched blocks.

A correct rectification gives a row offset of 0; a camera knocked since calibration shows as a
steady offset (the daemon compares it with ``stereo.row_error_max_px`` and may shift the right view
back by it). Pure functions on arrays.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from service.stereo.kernels import _row_offset_costs
from service.stereo.matcher import validate_pair


def row_misalignment(
    left: np.ndarray,
    right: np.ndarray,
    grid: np.ndarray,
    *,
    step: int,
    half: int,
    radius: int = 3,
    window: int = 13,
    max_blocks: int = 64,
    iterations: int = 2,
) -> tuple[float, int]:
    """Vertical misalignment of a rectified pair, measured on matched blocks.

    Parameters
    ----------
    left, right : numpy.ndarray
        Rectified views (uint8, grey or BGR), the pair ``grid`` was matched on.
    grid : numpy.ndarray
        The matcher's block grid (px, NaN invalid; ``filtered`` of `service.stereo.matcher.CbmaResult`):
        blocks with a disparity are the ones searched.
    step, half : int
        The grid's layout: block (by, bx) is centred at (half + by·step, half + bx·step).
    radius : int
        Rows searched either way, px.
    window : int
        Odd window side, px.
    max_blocks : int
        At most this many blocks, evenly spread over the valid ones.
    iterations : int
        Measurements: each after moving the right view back by the offset found so far (a
        1.5-row offset reads about 1.3 at first; the sub-pixel fit is exact near zero).

    Returns
    -------
    (float, int)
        The median row offset (px: a left point at row y is seen by the right camera at row
        y + offset; equiangular sub-pixel fit per block) and the number of blocks that gave a
        distinct minimum; (NaN, 0) without any. A correct rectification gives 0; a camera that
        was knocked since calibration shows as a steady offset.
    """
    left_grey, right_grey = validate_pair(left, right, max_disparity=1, window=window)
    rows, cols = np.nonzero(np.isfinite(grid) & (grid > 0))
    if rows.size == 0:
        return math.nan, 0
    if rows.size > max_blocks:
        pick = np.linspace(0, rows.size - 1, max_blocks).round().astype(np.int64)
        rows, cols = rows[pick], cols[pick]
    wh = window // 2
    cys = (half + rows * step).astype(np.int64)
    cxs = (half + cols * step).astype(np.int64)
    ds = np.rint(grid[rows, cols]).astype(np.int64)
    inside = (
        (cys - wh - radius >= 0)
        & (cys + wh + radius < left_grey.shape[0])
        & (cxs - wh >= 0)
        & (cxs + wh < left_grey.shape[1])
    )
    cys, cxs, ds = cys[inside], cxs[inside], ds[inside]
    left_f = left_grey.astype(np.float32)
    right_f = right_float = right_grey.astype(np.float32)
    total, count = 0.0, 0
    for iteration in range(iterations):  # re-measured on the right view moved back: the fit is exact near 0
        offset, count = _row_offset(left_f, right_f, cys, cxs, ds, wh, radius)
        if count == 0:
            return (math.nan, 0) if total == 0.0 else (total, count)
        total += offset
        if iteration == iterations - 1:
            break  # the last measurement: no view to move back for another
        right_f = cv2.warpAffine(
            right_float,
            np.float32([[1, 0, 0], [0, 1, -total]]),
            (right_grey.shape[1], right_grey.shape[0]),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return total, count


def _row_offset(left_f, right_f, cys, cxs, ds, wh: int, radius: int) -> tuple[float, int]:
    """Median row offset of the blocks with a distinct minimum, and their number."""
    costs = np.empty((cys.size, 2 * radius + 1), np.float64)
    _row_offset_costs(left_f, right_f, cys, cxs, ds, wh, radius, costs)
    k = np.argmin(costs, axis=1)
    rows = np.arange(costs.shape[0])
    inner = (k > 0) & (k < costs.shape[1] - 1) & np.isfinite(costs[rows, k])
    k, rows = k[inner], rows[inner]  # a minimum at the search's edge gives no estimate
    if rows.size == 0:
        return math.nan, 0
    c0, cm, cp = costs[rows, k], costs[rows, k - 1], costs[rows, k + 1]
    others = costs[rows].copy()
    for j in (-1, 0, 1):
        others[np.arange(rows.size), k + j] = np.inf
    distinct = others.min(axis=1) > c0 * 1.05  # else a block free of horizontal edges slides along its rows
    slope = np.maximum(cm, cp) - c0
    with np.errstate(invalid="ignore", divide="ignore"):
        fraction = np.where(slope > 0, 0.5 * (cm - cp) / slope, 0.0)
    offsets = (k - radius + fraction)[distinct]
    if offsets.size == 0:
        return math.nan, 0
    return float(np.median(offsets)), int(offsets.size)
