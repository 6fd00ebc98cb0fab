"""CBMA's default single-pair path in one compiled call (numba, single-threaded): the 5×5
Gaussian (σ 1) and Canny of the left view, both x-Sobel views and the mirrored right view in one
pass over the rows (`_prepare_streamed`), then the block SAD, the too-close blocks and the grid's
median (`_cbma_xsobel_pass`): the arithmetic of `service.stereo.kernels` and
`service.stereo.sad_kernels` bit for bit (tests/unit/stereo/test_fused_exact.py).

Why: the daemon sleeps between pairs and its caches are cold after each sleep (bench/bench_paced.py):
every Python-level call, dispatch, temporary and buffer it touches per pair costs several times
its back-to-back time. The separate stages took eight Python-level steps and kept the blurred
image, both Sobel derivatives and the magnitudes as whole images (≈ 0.9 MB at 320×240); here
those live in rings of a few rows.
"""

import numpy as np
from numba import njit

from service.stereo.kernels import _median_grid
from service.stereo.sad_kernels import _cbma_blocks

# The suppressed magnitudes are kept saturated at 65535 (uint16) by `_prepare_streamed`: exact where
# both thresholds are below it, which holds for any image when T_high² · the largest squared
# magnitude possible (2·(4·255)²) is: T_high < 0.177 (the default is 0.02).
MAX_T_HIGH = 0.177


@njit(cache=True)
def _xsobel_row(image, ya, y, yb, column, cap, out, yo):
    """Row y of `_xsobel` (rows ya, yb above and below, replicated at the border) into out[yo]."""
    width = image.shape[1]
    c = np.int16(cap)
    top = np.int16(2 * cap)
    zero = np.int16(0)
    for x in range(width):
        column[x + 1] = np.int16(image[ya, x]) + np.int16(image[y, x]) + np.int16(image[y, x]) + np.int16(image[yb, x])
    column[0] = column[1]
    column[width + 1] = column[width]
    for x in range(width):
        g = np.int16(np.int16(column[x + 2] - column[x]) + c)
        out[yo, x] = np.uint8(min(max(g, zero), top))


@njit(cache=True)
def _mirror_row(src, ys, out, yo):
    """out[yo, x] = src[ys, W - 1 - x] for x < W (cv2.flip(·, 1) of one row)."""
    width = src.shape[1]
    w1 = width - 1
    for x in range(width):
        out[yo, x] = src[ys, w1 - x]


@njit(cache=True)
def _gauss_row(src, y, t, ty):
    """Row y's pass of `_gauss5_sigma1` (taps 14, 62, 104, 62, 14, reflected borders) into t[ty]."""
    u16 = np.uint16
    width = src.shape[1]
    w1 = width - 1
    for x in range(width - 4):
        outer = u16(u16(src[y, x]) + u16(src[y, x + 4]))
        near = u16(u16(src[y, x + 1]) + u16(src[y, x + 3]))
        t[ty, x + 2] = u16(u16(u16(14) * outer) + u16(u16(62) * near) + u16(u16(104) * u16(src[y, x + 2])))
    s0, s1, s2, s3 = np.int64(src[y, 0]), np.int64(src[y, 1]), np.int64(src[y, 2]), np.int64(src[y, 3])
    e0, e1, e2, e3 = np.int64(src[y, w1]), np.int64(src[y, w1 - 1]), np.int64(src[y, w1 - 2]), np.int64(src[y, w1 - 3])
    t[ty, 0] = 28 * s2 + 124 * s1 + 104 * s0
    t[ty, 1] = 14 * (s1 + s3) + 62 * (s0 + s2) + 104 * s1
    t[ty, w1] = 28 * e2 + 124 * e1 + 104 * e0
    t[ty, w1 - 1] = 14 * (e3 + e1) + 62 * (e2 + e0) + 104 * e1


@njit(cache=True)
def _gauss_column(t, i0, i1, i2, i3, i4, out, yo):
    """`_gauss5_sigma1`'s column pass over the row passes t[i0] .. t[i4] into out[yo]."""
    u32 = np.uint32
    for x in range(t.shape[1]):
        outer = u32(u32(t[i0, x]) + u32(t[i4, x]))
        near = u32(u32(t[i1, x]) + u32(t[i3, x]))
        v = u32(u32(u32(14) * outer) + u32(u32(62) * near) + u32(u32(104) * u32(t[i2, x])) + u32(32768))
        out[yo, x] = np.uint8(v >> u32(16))


@njit(cache=True)
def _sobel_row(blurred, ia, ih, ib, smooth, diff, dx, dy, mag, yo):
    """`_canny_core`'s Sobel derivatives and squared magnitudes of the blurred row ih (rows ia, ib
    above and below) into dx[yo], dy[yo], mag[yo]; returns the row's largest magnitude."""
    width = blurred.shape[1]
    for x in range(width):
        smooth[x + 1] = (
            np.int16(blurred[ia, x]) + np.int16(blurred[ih, x]) + np.int16(blurred[ih, x]) + np.int16(blurred[ib, x])
        )
    for x in range(width):
        diff[x + 1] = np.int16(blurred[ib, x]) - np.int16(blurred[ia, x])
    smooth[0] = smooth[2]
    smooth[width + 1] = smooth[width - 1]
    diff[0] = diff[2]
    diff[width + 1] = diff[width - 1]
    for x in range(width):
        dx[yo, x] = smooth[x + 2] - smooth[x]
    for x in range(width):
        dy[yo, x] = diff[x] + diff[x + 1] + diff[x + 1] + diff[x + 2]
    peak = np.int32(0)
    for x in range(width):
        gx = np.int32(dx[yo, x])
        gy = np.int32(dy[yo, x])
        g = np.int32(gx * gx + gy * gy)
        mag[yo, x] = g
        peak = max(peak, g)
    return peak


@njit(cache=True)
def _suppress_row(mag, ia, ih, ib, dx, dy, out, yo):
    """`_canny_core`'s non-maximum suppression of the ring row ih (ia, ib above and below), columns
    1 .. W-2, into out[yo]: the magnitude where it is kept (saturated at 65535), else 0."""
    width = mag.shape[1]
    tg22 = np.int32(13573)  # tan(22.5°)·2^15, as OpenCV
    cap = np.int32(65535)
    for x in range(1, width - 1):
        m = mag[ih, x]
        gx = np.int32(dx[ih, x])
        gy = np.int32(dy[ih, x])
        ax = abs(gx)
        ay = abs(gy)
        horizontal = (m > mag[ih, x - 1]) & (m >= mag[ih, x + 1])
        vertical = (m > mag[ia, x]) & (m >= mag[ib, x])
        diagonal = (m > mag[ia, x - 1]) & (m > mag[ib, x + 1])
        anti = (m > mag[ia, x + 1]) & (m > mag[ib, x - 1])
        t = np.int32(ax * tg22)
        ay15 = np.int32(ay << 15)
        is_h = ay15 < t
        is_v = ay15 > np.int32(t + np.int32(ax << 16))
        same = np.int32(gx ^ gy) >= 0
        slanted = (same & diagonal) | (~same & anti)
        keep = (is_h & horizontal) | (~is_h & is_v & vertical) | (~is_h & ~is_v & slanted)
        out[yo, x] = np.uint16(min(m, cap) * np.int32(keep))


@njit(cache=True)
def _class_row(nms, y, low, high, edges):
    """The classes of row y (columns 1 .. W-2) into edges[y]: 0, 1 weak, 254 strong."""
    for x in range(1, nms.shape[1] - 1):
        m = np.int32(nms[y, x])
        edges[y, x] = np.uint8(m > low) + np.uint8(m > high) * np.uint8(253)


@njit(cache=True)
def _seed_row(edges, y, weak):
    """`_canny_core`'s seeds of row y into weak[y]: weak pixels touching a strong one."""
    for x in range(1, edges.shape[1] - 1):
        near = max(
            max(max(edges[y - 1, x - 1], edges[y - 1, x]), max(edges[y - 1, x + 1], edges[y, x - 1])),
            max(max(edges[y, x + 1], edges[y + 1, x - 1]), max(edges[y + 1, x], edges[y + 1, x + 1])),
        )
        weak[y, x] = np.uint8((edges[y, x] == 1) & (near == 254))


@njit(cache=True)
def _hysteresis(edges, weak, stack):
    """`_canny_core`'s flood from the seeds through the weak pixels, then 255 on edges, 0 elsewhere;
    returns the number of weak pixels kept."""
    height, width = edges.shape
    count = 0
    for y in range(1, height - 1):
        words = weak[y].view(np.uint64)
        for w in range(words.size):
            if words[w] == 0:
                continue
            for x in range(8 * w, min(8 * w + 8, width)):
                if weak[y, x] == 0 or edges[y, x] != 1:  # not a seed, or reached by a flood already
                    continue
                edges[y, x] = 255
                count += 1
                stack[0] = y * width + x
                top = 1
                while top > 0:
                    top -= 1
                    p = stack[top]
                    py = p // width
                    px = p - py * width
                    for j in range(py - 1, py + 2):
                        for q in range(px - 1, px + 2):
                            if edges[j, q] == 1:
                                edges[j, q] = 255
                                stack[top] = j * width + q
                                top += 1
                                count += 1
    for y in range(height):
        for x in range(width):
            edges[y, x] = 255 if edges[y, x] >= 254 else 0
    return count


@njit(cache=True)
def _prepare_streamed(left, right, t_high, min_gradient, cap, rings, nms, weak, stack, edges, views, right_rev):
    """`_gauss5_sigma1` + `_canny_core` of ``left`` into ``edges``, `_xsobel` of ``left`` into
    ``views[0]`` and of ``right`` into ``views[1]`` (H rows; 1 row: a scratch row) and mirrored
    into ``right_rev[:, :W]``, in one pass over the rows; returns `_canny_core`'s count.

    ``rings`` (rows5 uint16 5×W, blurred uint8 3×W, dx, dy int16 3×W, mag int32 3×W; row r at
    index r % n) hold the Gaussian's row passes, the blurred rows, the derivatives and the
    magnitudes of the rows in flight instead of whole images; ``nms`` (uint16 H×W) the
    magnitudes the suppression keeps, which the thresholds read once the largest is known.
    H, W ≥ 5 and ``t_high`` < `MAX_T_HIGH`. The rows' loops are functions of their own indexing
    whole arrays (no per-row views: their reference counts cost more than the rows).
    """
    rows5, blurred, dx, dy, mag = rings
    view_left, view_right = views
    height, width = left.shape
    last = height - 1
    smooth = np.empty(width + 2, np.int16)
    diff = np.empty(width + 2, np.int16)
    column = np.empty(width + 2, np.int16)
    whole = view_right.shape[0] == height
    peak = np.int32(0)
    for i in range(height + 3):
        if i < height:  # the x-Sobel views of row i, the right one mirrored; the Gaussian's row pass
            up, down = max(i - 1, 0), min(i + 1, last)
            _xsobel_row(left, up, i, down, column, cap, view_left, i)
            yr = i if whole else 0
            _xsobel_row(right, up, i, down, column, cap, view_right, yr)
            _mirror_row(view_right, yr, right_rev, i)
            _gauss_row(left, i, rows5, i % 5)
        y = i - 2  # blurred row y from the row passes of y-2 .. y+2 (reflected), all in the ring
        if 0 <= y <= last:
            i0 = (y - 2 if y >= 2 else 2 - y) % 5
            i1 = (y - 1 if y >= 1 else 1) % 5
            i3 = (y + 1 if y + 1 <= last else 2 * last - y - 1) % 5
            i4 = (y + 2 if y + 2 <= last else 2 * last - y - 2) % 5
            _gauss_column(rows5, i0, i1, y % 5, i3, i4, blurred, y % 3)
        y = i - 3  # Sobel and magnitude of row y from the blurred rows y-1 .. y+1 (reflected)
        if 0 <= y <= last:
            ia = (1 if y == 0 else y - 1) % 3
            ib = (height - 2 if y == last else y + 1) % 3
            peak = max(peak, _sobel_row(blurred, ia, y % 3, ib, smooth, diff, dx, dy, mag, y % 3))
        y = i - 4  # suppression of row y from the magnitudes of y-1 .. y+1
        if 1 <= y <= last - 1:
            _suppress_row(mag, (y - 1) % 3, y % 3, (y + 1) % 3, dx, dy, nms, y)
    for y in (0, last):
        for x in range(width):
            edges[y, x] = 0
            weak[y, x] = 0
    for y in range(height):
        edges[y, 0] = 0
        edges[y, width - 1] = 0
        weak[y, 0] = 0
        weak[y, width - 1] = 0
    if peak < 1:
        for y in range(height):
            for x in range(width):
                edges[y, x] = 0
        return 0
    high_sq = max(t_high * t_high * peak, min_gradient * min_gradient)
    high = np.int32(min(high_sq, 2.0e9))
    low = np.int32(min(0.16 * high_sq, 2.0e9))  # (0.4·T_high)²
    for y in range(1, height):  # the classes of row y, the seeds of row y - 1
        if y < last:
            _class_row(nms, y, low, high, edges)
        if y >= 2:
            _seed_row(edges, y - 1, weak)
    return _hysteresis(edges, weak, stack)


@njit(cache=True)
def _cbma_xsobel_pass(
    left,
    right,
    t_high,
    min_gradient,
    cap,
    rings,
    nms,
    weak,
    stack,
    edges,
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
    """``prepare`` True: `_prepare_streamed` first (Canny of ``left`` into ``edges``, both x-Sobel
    views into ``views``, the right one mirrored into ``right_rev``; its buffers); then
    `_cbma_blocks` of those
    (narrow, no left-right check; ``ratios``: beyond, clear) into ``grid``; the too-close blocks
    (+inf) into ``near`` and NaN in ``grid``; `_median_grid` of ``grid`` into ``filtered``
    (``median``: radius and threshold; radius < 0: a copy); returns (near, filtered), new arrays."""
    if prepare:
        _prepare_streamed(left, right, t_high, min_gradient, cap, rings, nms, weak, stack, edges, views, right_rev)
    _cbma_blocks(
        views[0],
        right_rev,
        right_rev,  # the unmirrored right view: read by the left-right check only (off here)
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
def _block_points(grid, step, half):
    """The blocks with a finite positive disparity, in row-major order: their centres' x and y
    (``half`` + index·``step``) and disparities, float32 (what np.nonzero and three casts give)."""
    nby, nbx = grid.shape
    count = 0
    for by in range(nby):
        for bx in range(nbx):
            v = grid[by, bx]
            if v > 0 and v < np.inf:
                count += 1
    pu = np.empty(count, np.float32)
    pv = np.empty(count, np.float32)
    pd = np.empty(count, np.float32)
    n = 0
    for by in range(nby):
        for bx in range(nbx):
            v = grid[by, bx]
            if v > 0 and v < np.inf:
                pu[n] = half + bx * step
                pv[n] = half + by * step
                pd[n] = v
                n += 1
    return pu, pv, pd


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
