"""CBMA's default single-pair path in one compiled call (numba, single-threaded): the 5×5
Gaussian (σ 1) and Canny of the left view, both x-Sobel views, the mirrored right view, the block
SAD, the too-close blocks and the grid's median (`_cbma_xsobel_pass`): the kernels of
`service.stereo.kernels` and `service.stereo.sad_kernels` called from compiled code instead of
eight Python-level steps (tests/unit/stereo/test_fused_exact.py).

Why: the daemon sleeps between pairs and its caches are cold after each sleep (bench/bench_paced.py):
every Python-level call, dispatch and temporary it makes per pair costs several times its
back-to-back time.
"""

import numpy as np
from numba import njit

from service.stereo.kernels import _canny_core, _gauss5_sigma1, _median_grid, _xsobel
from service.stereo.sad_kernels import _cbma_blocks


@njit(cache=True)
def _mirror(view, out):
    """out[:, :W] = cv2.flip(view, 1)."""
    height, width = view.shape
    for y in range(height):
        back = view[y, ::-1]
        row = out[y]
        for x in range(width):
            row[x] = back[x]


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
    near,
    filtered,
):
    """`_gauss5_sigma1` + `_canny_core` of ``left`` (``canny``: the rows, blurred, dx, dy, mag,
    weak, stack and edges buffers of `service.stereo.prefilters`), `_xsobel` of both views into
    ``views`` (left, right), the right one mirrored into ``right_rev``, `_cbma_blocks` of those
    (narrow, no left-right check; ``ratios``: beyond, clear) into ``grid``; the too-close blocks
    (+inf) into ``near`` and NaN in ``grid``; `_median_grid` of ``grid`` into ``filtered``
    (``median``: radius and threshold; radius < 0: a copy)."""
    rows, blurred, dx, dy, mag, weak, stack, edges = canny
    view_left, view_right = views
    _gauss5_sigma1(left, rows, blurred)
    _canny_core(blurred, t_high, min_gradient, dx, dy, mag, weak, stack, edges)
    _xsobel(left, cap, view_left)
    _xsobel(right, cap, view_right)
    _mirror(view_right, right_rev)
    _cbma_blocks(
        view_left,
        right_rev,
        view_right,
        edges,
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
