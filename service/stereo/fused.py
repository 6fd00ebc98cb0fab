"""CBMA's default single-pair matching in one compiled call (`service.stereo.fused_kernels`): the
driver's path for the x-Sobel cost, the default Canny (σ 1, the 5×5 Gaussian), no left-right
check, no temporal state, a fixed window. The same kernels as the separate stages
(`service.stereo.prefilters`, `service.stereo.sad_kernels`, the grid's median) and the same
buffers, one Python-level call instead of eight: what a daemon whose caches are cold after each
sleep pays for.
"""

from __future__ import annotations

import time

from service.stereo.fused_kernels import _cbma_xsobel_pass, _prepare_views
from service.stereo.prefilters import _CANNY_WS, _COST_WS, CANNY_MIN_GRADIENT, XSOBEL_CAP


def applies(opts: dict, shape: tuple[int, int]) -> bool:
    """Whether `match` gives the stages' results for these (checked) options and view size."""
    return opts["cost"] == "xsobel" and opts["sigma"] == 1.0 and not opts["lr_check"] and min(shape) >= 5


def match(left, right, opts, ws, half_of, step, ndisp, min_edges, subpixel, beyond, near_ratio, clear_ratio, timings):
    """Canny of ``left``, both x-Sobel views, the block SAD into ``ws.grid`` (the matcher's
    workspace: ``right_rev``, ``cost``, ``cost_r``, ``grid``), the too-close blocks, the median;
    the ratios and ``subpixel`` (its code) as `_cbma_blocks` takes them.

    Returns (left view, right view, edges, near, filtered): the views and edges in this thread's
    buffers (valid until its next call), ``near`` and ``filtered`` new arrays. ``timings`` (a
    dict or None): ``canny`` gets Canny and both views (``cost`` 0), ``sad`` the block SAD, the
    too-close blocks and the median.
    """
    c, v = _CANNY_WS.get(left.shape), _COST_WS.get(left.shape)
    canny = (c.rows, c.blurred, c.dx, c.dy, c.mag, c.weak, c.stack, c.edges)
    views = (v.view_left, v.view_right)
    t_high = float(opts["t_high"])
    if timings is not None:  # the Canny and views apart (two calls), as the stages report them
        t0 = time.thread_time()
        _prepare_views(left, right, t_high, CANNY_MIN_GRADIENT, XSOBEL_CAP, canny, views, ws.right_rev)
        t1 = time.thread_time()
        timings.update(canny=timings.get("canny", 0.0) + t1 - t0, cost=0.0)
    median = int(opts["median"])
    near, filtered = _cbma_xsobel_pass(
        left,
        right,
        t_high,
        CANNY_MIN_GRADIENT,
        XSOBEL_CAP,
        canny,
        views,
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
    return v.view_left, v.view_right, c.edges, near, filtered
