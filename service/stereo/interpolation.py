"""CBMA's interpolation from the block grid to every pixel, and the mask of the pixels a matched block gave.

Pure functions on float32 block grids (nby × nbx, px, NaN invalid); block (by, bx) is centred at
(half + by·step, half + bx·step).
"""

from __future__ import annotations

import cv2
import numpy as np


def _upsample_linear(grid: np.ndarray, *, step: int, half0: int, shape: tuple[int, int], ws=None) -> np.ndarray:
    """Bilinear interpolation from block centres (half0 + i·step) to every pixel, edges replicated.

    With a workspace ``ws`` the result is in its buffer (valid until the thread's next call).
    """
    height, width = shape
    nby, nbx = grid.shape
    if 2 * half0 + 1 == step:
        # cv2.resize by an integer factor puts source sample i exactly at i·step + half0
        if ws is None:
            up = cv2.resize(grid, (nbx * step, nby * step), interpolation=cv2.INTER_LINEAR)
            return cv2.copyMakeBorder(up, 0, height - nby * step, 0, width - nbx * step, cv2.BORDER_REPLICATE)
        up, full = ws.upsample_buffers(nby * step, nbx * step)
        cv2.resize(grid, (nbx * step, nby * step), dst=up, interpolation=cv2.INTER_LINEAR)
        cv2.copyMakeBorder(up, 0, height - nby * step, 0, width - nbx * step, cv2.BORDER_REPLICATE, dst=full)
        return full
    matrix = np.array([[1.0 / step, 0.0, -half0 / step], [0.0, 1.0 / step, -half0 / step]])
    return cv2.warpAffine(
        grid, matrix, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
    )


def _upsample_poly(
    grid: np.ndarray, *, step: int, half0: int, shape: tuple[int, int], order: int, block: int
) -> np.ndarray:
    """Per block, a least-squares polynomial (order 1: plane, 2: quadric) over block×block neighbours."""
    height, width = shape
    r = block // 2
    offsets = np.arange(-r, r + 1, dtype=np.float64)
    gv, gu = np.meshgrid(offsets, offsets, indexing="ij")
    gu, gv = gu.ravel(), gv.ravel()
    if order == 1:
        design = np.stack([np.ones_like(gu), gu, gv], axis=1)
    else:
        design = np.stack([np.ones_like(gu), gu, gv, gu * gu, gu * gv, gv * gv], axis=1)
    pinv = np.linalg.pinv(design)  # coefficients = pinv @ neighbourhood values (a fixed filter)
    coefs = [
        cv2.filter2D(grid, cv2.CV_32F, row.reshape(block, block).astype(np.float32), borderType=cv2.BORDER_REPLICATE)
        for row in pinv
    ]
    ys = np.arange(height)
    xs = np.arange(width)
    by = np.clip((ys - half0 + step // 2) // step, 0, grid.shape[0] - 1)
    bx = np.clip((xs - half0 + step // 2) // step, 0, grid.shape[1] - 1)
    v = ((ys - (half0 + by * step)) / step).astype(np.float32)[:, None]
    u = ((xs - (half0 + bx * step)) / step).astype(np.float32)[None, :]
    pick = [c[by][:, bx] for c in coefs]
    out = pick[0] + pick[1] * u + pick[2] * v
    if order == 2:
        out = out + pick[3] * u * u + pick[4] * u * v + pick[5] * v * v
    return out.astype(np.float32)


def measured_mask(grid: np.ndarray, *, step: int, half: int, shape: tuple[int, int]) -> np.ndarray:
    """Pixels whose disparity comes from a matched block, not from the interpolation's filling.

    Parameters
    ----------
    grid : numpy.ndarray
        The block grid (nby × nbx, px), NaN (or ≤ 0) where the block was not matched: the
        ``blocks`` or ``filtered`` field of `service.stereo.matcher.CbmaResult` (the median keeps NaN
        blocks NaN).
    step : int
        Block pitch, px; block (by, bx) is centred at (half + by·step, half + bx·step).
    half : int
        Offset of the first block centre, px (``(step - 1) // 2`` in CBMA).
    shape : tuple of int
        (H, W) of the disparity map.

    Returns
    -------
    numpy.ndarray
        bool H×W: True inside the step×step cell (rows/columns k·step .. k·step + step - 1) of a
        matched block. Pixels past the last cell (the right and bottom remainder, fewer than
        ``step`` px, which the dense map extrapolates) are False.
    """
    grid = np.asarray(grid)
    if grid.ndim != 2:
        raise ValueError(f"grid must be a 2-D block grid, got shape {grid.shape}")
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"step must be a positive integer (px), got {step!r}")
    height, width = (int(n) for n in shape)
    nby, nbx = grid.shape
    if nby * step > height or nbx * step > width:
        raise ValueError(f"a {nbx}×{nby} block grid at step {step} px does not fit a {width}×{height} map")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(grid) & (grid > 0)
    mask = np.zeros((height, width), bool)
    mask[: nby * step, : nbx * step] = np.repeat(np.repeat(valid, step, axis=0), step, axis=1)
    return mask


class LazyMap:
    """A dense map made on its first call and kept (the daemon's outputs mostly read only the block
    grid); ``LazyMap(array=...)`` holds one already made."""

    __slots__ = ("_make", "_map")

    def __init__(self, make=None, *, array: np.ndarray | None = None) -> None:
        self._make, self._map = make, array

    def __call__(self) -> np.ndarray:
        if self._map is None:
            self._map = self._make()
        return self._map
