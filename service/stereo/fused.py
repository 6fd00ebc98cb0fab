"""CBMA's default single-pair matching in one compiled call (`service.stereo.fused_kernels`): the
driver's path for the x-Sobel cost, the default Canny (σ 1, the 5×5 Gaussian), no left-right
check, no temporal state, a fixed window. The same kernels as the separate stages
(`service.stereo.prefilters`, `service.stereo.sad_kernels`, the grid's median) and the same
buffers, one Python-level call instead of eight: what a daemon whose caches are cold after each
sleep pays for.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from service.stereo.fused_kernels import MAX_T_HIGH, _block_points, _cbma_xsobel_pass, _prepare_streamed
from service.stereo.prefilters import CANNY_MIN_GRADIENT, XSOBEL_CAP


def applies(opts: dict, shape: tuple[int, int]) -> bool:
    """Whether `match` gives the stages' results for these (checked) options and view size."""
    return (
        opts["cost"] == "xsobel"
        and opts["sigma"] == 1.0
        and opts["t_high"] < MAX_T_HIGH
        and not opts["lr_check"]
        and min(shape) >= 5
    )


class _Streamed(threading.local):
    """Per-thread buffers of `_prepare_streamed`: its rings of rows and whole images."""

    def __init__(self) -> None:
        self.key = None

    def get(self, shape: tuple[int, int], whole_right: bool):
        if (shape, whole_right) != self.key:
            height, width = shape
            ring = (3, width)
            self.rings = (
                np.empty((5, width), np.uint16),
                np.empty(ring, np.uint8),
                np.empty(ring, np.int16),
                np.empty(ring, np.int16),
                np.empty(ring, np.int32),
            )
            self.nms = np.empty(shape, np.uint16)
            self.weak = np.zeros((height, -(-width // 8) * 8), np.uint8)  # columns past W stay 0
            self.stack = np.empty(height * width, np.int32)
            self.edges = np.empty(shape, np.uint8)
            self.views = (np.empty(shape, np.uint8), np.empty(shape if whole_right else (1, width), np.uint8))
            self.key = (shape, whole_right)
        return self


_STREAMED = _Streamed()


def match(left, right, opts, ws, half_of, step, ndisp, min_edges, subpixel, beyond, near_ratio, clear_ratio, timings):
    """Canny of ``left``, both x-Sobel views, the block SAD into ``ws.grid`` (the matcher's
    workspace: ``right_rev``, ``cost``, ``cost_r``, ``grid``), the too-close blocks, the median;
    the ratios and ``subpixel`` (its code) as `_cbma_blocks` takes them.

    Returns (left view, right view (None without ``refine``, its one reader), edges, near,
    filtered): the views and edges in this thread's buffers (valid until its next call), ``near``
    and ``filtered`` new arrays. ``timings`` (a dict or None): ``canny`` gets Canny and both
    views (``cost`` 0), ``sad`` the block SAD, the too-close blocks and the median.
    """
    whole_right = bool(opts["refine"])
    b = _STREAMED.get(left.shape, whole_right)
    t_high = float(opts["t_high"])
    if timings is not None:  # the Canny and views apart (two calls), as the stages report them
        t0 = time.thread_time()
        buffers = (b.rings, b.nms, b.weak, b.stack, b.edges, b.views, ws.right_rev)
        _prepare_streamed(left, right, t_high, CANNY_MIN_GRADIENT, XSOBEL_CAP, *buffers)
        t1 = time.thread_time()
        timings.update(canny=timings.get("canny", 0.0) + t1 - t0, cost=0.0)
    median = int(opts["median"])
    near, filtered = _cbma_xsobel_pass(
        left,
        right,
        t_high,
        CANNY_MIN_GRADIENT,
        XSOBEL_CAP,
        b.rings,
        b.nms,
        b.weak,
        b.stack,
        b.edges,
        b.views,
        ws.right_rev,
        half_of,
        step,
        ndisp,
        min_edges,
        float(opts["uniqueness"]),
        subpixel,
        beyond,
        (near_ratio, clear_ratio),
        ws.cost,
        ws.cost_r,
        ws.grid,
        (median // 2 if median > 1 else -1, float(opts["median_threshold"])),
        timings is None,
    )
    if timings is not None:
        timings["sad"] = time.thread_time() - t1
    return b.views[0], b.views[1] if whole_right else None, b.edges, near, filtered


def block_points(grid: np.ndarray, step: int, half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The measured blocks of a block grid (finite, > 0), row-major: centres' x, y and disparities
    (float32, px), in one compiled call (the same arrays as ``np.nonzero`` and three casts)."""
    return _block_points(grid, int(step), int(half))
