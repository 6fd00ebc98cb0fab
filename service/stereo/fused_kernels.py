"""CBMA's default single-pair path in one compiled call (numba, single-threaded): the 5×5
Gaussian (σ 1) and Canny of the left view, both x-Sobel views, the mirrored right view
(`_prepare_views`), the block SAD, the too-close blocks and the grid's median
(`_cbma_xsobel_pass`): the kernels of `service.stereo.kernels` and `service.stereo.sad_kernels`
called from compiled code instead of eight Python-level steps; a blank-view test
(`_one_grey_level`) likewise
(tests/unit/stereo/test_fused_exact.py).

Why: the daemon sleeps between pairs and its caches are cold after each sleep (bench/bench_paced.py):
each numpy, OpenCV or numba call it makes per pair costs several times its back-to-back time.

numba's on-disk index of these functions stamps this file only, not the kernels of `kernels.py`
and `sad_kernels.py` compiled into them: `service.core.numba_cache.follow`, called below before
the definitions, drops this module's cached files when those sources change (a stamp beside
them; tests/unit/core/test_numba_cache.py), so an edit there never runs stale code here.
"""

import numpy as np
from numba import njit

from service.core import numba_cache
from service.stereo.kernels import _canny_core, _gauss5_sigma1, _median_grid, _xsobel
from service.stereo.sad_kernels import _cbma_blocks

# numba's cache of this file stamps this file only: drop it when the kernels above change.
numba_cache.follow(__file__, ("service.stereo.kernels", "service.stereo.sad_kernels"))


@njit(cache=True)
def _mirror(view, out):
    """out[:, :W] = cv2.flip(view, 1) (unsigned indices: no negative-index test, so the reversed
    copy vectorises, 10× a slice read backwards)."""
    height, width = view.shape
    last = width - 1
    for y in range(height):
        source = view[y]
        row = out[y]
        for x in range(width):
            row[np.uint64(x)] = source[np.uint64(last - x)]


@njit(cache=True)
def _prepare_views(left, right, t_high, min_gradient, cap, canny, views, right_rev):
    """`_gauss5_sigma1` + `_canny_core` of ``left`` (``canny``: the rows, blurred, dx, dy, mag, weak,
    stack and edges buffers of `service.stereo.prefilters`), `_xsobel` of both views into ``views``
    (left, right), the right one mirrored into ``right_rev``; returns `_canny_core`'s count."""
    rows, blurred, dx, dy, mag, weak, stack, edges = canny
    _gauss5_sigma1(left, rows, blurred)
    count = _canny_core(blurred, t_high, min_gradient, dx, dy, mag, weak, stack, edges)
    _xsobel(left, cap, views[0])
    _xsobel(right, cap, views[1])
    _mirror(views[1], right_rev)
    return count


@njit(cache=True)
def _cbma_xsobel_pass(
    left,
    right,
    t_high,
    min_gradient,
    cap,
    canny,
    views,
    right_rev,
    half_of,
    step,
    ndisp,
    min_edges,
    uniqueness,
    subpixel,
    beyond,
    ratios,
    cost,
    cost_r,
    grid,
    median,
    prepare,
):
    """``prepare`` True: `_prepare_views` first (Canny of ``left`` into ``canny``'s edges, both
    x-Sobel views into ``views``, the right one mirrored into ``right_rev``); then
    `_cbma_blocks` of those
    (narrow, no left-right check; ``ratios``: beyond, clear) into ``grid``; the too-close blocks
    (+inf) into ``near`` and NaN in ``grid``; `_median_grid` of ``grid`` into ``filtered``
    (``median``: radius and threshold; radius < 0: a copy); returns (near, filtered), new arrays."""
    if prepare:
        _prepare_views(left, right, t_high, min_gradient, cap, canny, views, right_rev)
    _cbma_blocks(
        views[0],
        right_rev,
        views[1],
        canny[7],
        half_of,
        step,
        ndisp,
        min_edges,
        uniqueness,
        subpixel,
        False,
        1.0,
        True,
        beyond,
        ratios[0],
        ratios[1],
        cost,
        cost_r,
        grid,
    )
    nby, nbx = grid.shape
    near = np.empty((nby, nbx), np.bool_)
    filtered = np.empty((nby, nbx), np.float32)
    for by in range(nby):
        for bx in range(nbx):
            close = grid[by, bx] == np.inf
            near[by, bx] = close
            if close:
                grid[by, bx] = np.nan
    radius, threshold = median
    if radius >= 0:
        _median_grid(grid, radius, threshold, filtered)
    else:
        filtered[:] = grid
    return near, filtered


@njit(cache=True)
def _one_grey_level(image):
    """Whether every pixel of a 2-D image equals the first (cv2.minMaxLoc's low == high), stopping at
    the first that differs: on a real view after a few pixels, not a pass over the image."""
    first = image[0, 0]
    height, width = image.shape
    for y in range(height):
        for x in range(width):
            if image[y, x] != first:
                return False
    return True
