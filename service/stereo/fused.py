"""CBMA's default single-pair matching in two compiled calls (`service.stereo.fused_kernels`): the
driver's path for the x-Sobel cost, the default Canny (σ 1, T_high below `MAX_T_HIGH`), no
left-right check, no temporal state, a fixed window. Same results as the separate stages
(`service.stereo.prefilters`, `service.stereo.sad_kernels`, the grid's median), fewer buffers
and calls per pair: what a daemon whose caches are cold after each sleep pays for.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from service.stereo.fused_kernels import MAX_T_HIGH, _blocks_near_median, _prepare_xsobel
from service.stereo.prefilters import CANNY_MIN_GRADIENT, XSOBEL_CAP


def applies(opts: dict, shape: tuple[int, int]) -> bool:
    """Whether `match` gives the stages' results for these (checked) options and view size."""
    return (
        opts["cost"] == "xsobel"
        and opts["sigma"] == 1.0
        and 0 < opts["t_high"] < MAX_T_HIGH
        and not opts["lr_check"]
        and min(shape) >= 5
    )


class _Workspace(threading.local):
    """Per-thread buffers reused between calls of the same size (rings of rows, whole images)."""

    def __init__(self) -> None:
        self.key = None

    def get(self, shape: tuple[int, int], whole_right: bool):
        key = (shape, whole_right)
        if key != self.key:
            height, width = shape
            self.rows5 = np.empty((5, width), np.uint16)
            self.blur3 = np.empty((3, width), np.uint8)
            self.dx3 = np.empty((3, width), np.int16)
            self.dy3 = np.empty((3, width), np.int16)
            self.mag3 = np.empty((3, width), np.int32)
            self.nms = np.empty(shape, np.uint16)
            self.weak = np.zeros((height, -(-width // 8) * 8), np.uint8)  # columns past W stay 0
            self.stack = np.empty(height * width, np.int32)
            self.edges = np.empty(shape, np.uint8)
            self.view_left = np.empty(shape, np.uint8)
            self.view_right = np.empty(shape if whole_right else (1, width), np.uint8)
            self.key = key
        return self


_WS = _Workspace()


def match(left, right, opts, ws, half_of, step, ndisp, min_edges, subpixel, beyond, ratios, whole_right, timings):
    """Canny of ``left``, both x-Sobel views, the block SAD into ``ws.grid`` (the matcher's
    workspace: ``right_rev``, ``cost``, ``cost_r``, ``grid``), the too-close blocks, the median;
    ``ratios`` (near, clear) as `_cbma_blocks` takes them, ``subpixel`` its code. ``timings``
    (a dict or None): ``canny`` gets Canny and both views (``cost`` 0), ``sad`` the rest.

    Returns (left view, right view or None unless ``whole_right``, edges, near, filtered): the
    views and edges in this thread's buffers (valid until its next call), ``near`` and
    ``filtered`` new arrays.
    """
    clock = time.thread_time if timings is not None else None
    if clock:
        t0 = clock()
    own = _WS.get(left.shape, whole_right)
    _prepare_xsobel(
        left,
        right,
        float(opts["t_high"]),
        CANNY_MIN_GRADIENT,
        XSOBEL_CAP,
        own.rows5,
        own.blur3,
        own.dx3,
        own.dy3,
        own.mag3,
        own.nms,
        own.weak,
        own.stack,
        own.edges,
        own.view_left,
        own.view_right,
        ws.right_rev,
    )
    if clock:
        t1 = clock()
        timings.update(canny=timings.get("canny", 0.0) + t1 - t0, cost=0.0)
    near = np.empty(ws.grid.shape, np.bool_)
    filtered = np.empty(ws.grid.shape, np.float32)
    median = int(opts["median"])
    _blocks_near_median(
        own.view_left,
        ws.right_rev,
        own.edges,
        half_of,
        step,
        ndisp,
        min_edges,
        float(opts["uniqueness"]),
        subpixel,
        beyond,
        *ratios,
        ws.cost,
        ws.cost_r,
        ws.grid,
        median // 2 if median > 1 else -1,
        float(opts["median_threshold"]),
        near,
        filtered,
    )
    if clock:
        timings["sad"] = clock() - t1
    return own.view_left, own.view_right if whole_right else None, own.edges, near, filtered
