"""CBMA's transforms of the views before the block SAD: the Canny edge map of the left view (which
blocks carry texture to match) and the cost views (x-Sobel, rank) the SAD compares.

Pure functions on grey uint8 arrays. The driver's entry points (`_canny_into`, `_cost_views`) write
into per-thread buffers reused between calls of the same size (arrays this size would otherwise
be mmap'ed and page-faulted on every call); `canny_edges` returns its own copy.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from service.stereo.kernels import _canny_core, _gauss5_sigma1, _rank_padded, _xsobel

COSTS = ("xsobel", "rank", "sad")
# Canny's T_high is at least this Sobel magnitude (a 3-grey-level step; the 3×3 Sobel gains 4):
# the relative threshold alone lets a webcam's noise in a flat region through as edges (σ = 2
# noise, blurred as here: gradient magnitude p99.9 ≈ 9.5, largest 12 on a 320×240 frame).
CANNY_MIN_GRADIENT = 12.0
RANK_RADIUS, RANK_STRIDE = 3, 2  # 7×7 window sampled every 2 px: 16 neighbours (bench/README.md)
XSOBEL_CAP = 31  # StereoBM's preFilterCap


class _CannyWorkspace(threading.local):
    """Per-thread Canny buffers (arrays this size would be mmap'ed and page-faulted per call)."""

    def __init__(self) -> None:
        self.shape = None

    def get(self, shape):
        if shape != self.shape:
            self.blurred = np.empty(shape, np.uint8)
            self.rows = np.empty(shape, np.uint16)  # the 5x5 Gaussian's row pass (`_gauss5_sigma1`)
            self.dx = np.empty(shape, np.int16)
            self.dy = np.empty(shape, np.int16)
            self.mag = np.empty((3, shape[1]), np.int32)  # `_canny_core`'s ring of magnitudes
            self.weak = np.zeros((shape[0], -(-shape[1] // 8) * 8), np.uint8)  # columns past W stay 0
            self.stack = np.empty(shape[0] * shape[1], np.int32)
            self.edges = np.empty(shape, np.uint8)
            self.shape = shape
        return self


_CANNY_WS = _CannyWorkspace()


def canny_edges(grey: np.ndarray, *, sigma: float = 1.0, t_high: float = 0.05) -> np.ndarray:
    """Canny edge map as the paper specifies it.

    Parameters
    ----------
    grey : numpy.ndarray
        uint8 H×W image.
    sigma : float
        Standard deviation of the Gaussian smoothing, px (paper: 0.5-5).
    t_high : float
        High hysteresis threshold as a fraction of the largest gradient magnitude in the image
        (MATLAB's convention, paper: 0.01-0.2); the low threshold is 0.4·t_high.

    Returns
    -------
    numpy.ndarray
        uint8 H×W, 255 on edges, 0 elsewhere.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 px, got {sigma!r}")
    if not 0 < t_high < 1:
        raise ValueError(f"t_high must be a fraction in (0, 1), got {t_high!r}")
    return _canny_into(grey, float(sigma), float(t_high)).copy()


def _canny_into(grey: np.ndarray, sigma: float, t_high: float) -> np.ndarray:
    """`canny_edges` into this thread's workspace (valid until the next call of the thread)."""
    ws = _CANNY_WS.get(grey.shape)
    size = 2 * int(np.ceil(2.0 * sigma)) + 1  # ±2σ (OpenCV's default for 8-bit is ±3σ: 2x the work)
    if size == 5 and sigma == 1.0 and min(grey.shape) >= 5:  # the default: OpenCV's result in half its time
        _gauss5_sigma1(grey, ws.rows, ws.blurred)
    else:
        cv2.GaussianBlur(grey, (size, size), sigma, dst=ws.blurred)
    _canny_core(ws.blurred, t_high, CANNY_MIN_GRADIENT, ws.dx, ws.dy, ws.mag, ws.weak, ws.stack, ws.edges)
    return ws.edges


def _cost_views(left: np.ndarray, right: np.ndarray, cost: str) -> tuple[np.ndarray, np.ndarray]:
    """Both views as the block SAD compares them (in this thread's buffers, valid until its next call)."""
    if cost == "sad":
        return left, right
    ws = _COST_WS.get(left.shape)
    if cost == "xsobel":
        _xsobel(left, XSOBEL_CAP, ws.view_left)
        _xsobel(right, XSOBEL_CAP, ws.view_right)
        return ws.view_left, ws.view_right
    for view, padded, out in ((left, ws.padded_left, ws.view_left), (right, ws.padded_right, ws.view_right)):
        cv2.copyMakeBorder(view, RANK_RADIUS, RANK_RADIUS, RANK_RADIUS, RANK_RADIUS, cv2.BORDER_REPLICATE, dst=padded)
        _rank_padded(padded, RANK_RADIUS, RANK_STRIDE, out)
    return ws.view_left, ws.view_right


class _CostWorkspace(threading.local):
    """Per-thread buffers of the cost transforms."""

    def __init__(self) -> None:
        self.shape = None

    def get(self, shape: tuple[int, int]):
        if shape != self.shape:
            padded = (shape[0] + 2 * RANK_RADIUS, shape[1] + 2 * RANK_RADIUS)
            self.padded_left = np.empty(padded, np.uint8)
            self.padded_right = np.empty(padded, np.uint8)
            self.view_left = np.empty(shape, np.uint8)
            self.view_right = np.empty(shape, np.uint8)
            self.shape = shape
        return self


_COST_WS = _CostWorkspace()
