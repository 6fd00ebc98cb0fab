"""CBMA's default single-pair path in one compiled pass over preallocated buffers (numba,
single-threaded): the 5×5 Gaussian (σ 1), Canny, both x-Sobel views and the mirrored right view
(`_prepare_xsobel`), then the block SAD, the too-close blocks and the grid's median
(`_cbma_xsobel_pass`), the same arithmetic as `service.stereo.kernels` and
`service.stereo.sad_kernels` (tests/unit/stereo/test_fused_exact.py), with fewer buffers touched.

Why: the daemon sleeps between pairs and its caches are cold after each sleep (bench/bench_paced.py),
so a pair pays for every buffer and every call it touches. The separate kernels kept the blurred
image, both Sobel derivatives and the magnitudes as whole images (≈ 0.9 MB at 320×240) and took
eight Python-level calls; here the Gaussian's rows, the blurred rows, the derivatives and the
magnitudes live in rings of a few rows, and only the suppressed magnitudes (uint16) go to a whole
image, which the thresholds read once the largest magnitude is known.
"""

import numpy as np
from numba import njit

from service.stereo.kernels import _median_grid
from service.stereo.sad_kernels import _cbma_blocks

# The suppressed magnitudes are kept saturated at 65535 (uint16): exact where both thresholds are
# below it, which holds for any image when T_high² · the largest possible squared magnitude
# (2·(4·255)²) is below it: T_high < 0.177 (the default is 0.02).
MAX_T_HIGH = 0.177


@njit(cache=True)
def _prepare_xsobel(
    left,
    right,
    t_high,
    min_gradient,
    cap,
    rows5,
    blur3,
    dx3,
    dy3,
    mag3,
    nms,
    weak,
    stack,
    edges,
    view_left,
    view_right,
    right_rev,
):
    """`_gauss5_sigma1` + `_canny_core` of ``left`` into ``edges``, `_xsobel` of ``left`` into
    ``view_left`` and of ``right`` mirrored into ``right_rev[:, :W]`` (and unmirrored into
    ``view_right`` if it has H rows; one row: a scratch row), in one pass over the rows.

    Rings (row r at index r % n): ``rows5`` uint16 5×W (the Gaussian's row pass), ``blur3`` uint8
    3×W, ``dx3``/``dy3`` int16 3×W, ``mag3`` int32 3×W; ``nms`` uint16 H×W the magnitudes kept by
    the suppression (saturated at 65535, 0 elsewhere); ``weak``, ``stack`` as `_canny_core`.
    H and W ≥ 5, ``t_high`` < `MAX_T_HIGH`. Returns `_canny_core`'s count of weak pixels kept.
    """
    u16 = np.uint16
    u32 = np.uint32
    height, width = left.shape
    w1 = width - 1
    last = height - 1
    smooth = np.empty(width + 2, np.int16)
    diff = np.empty(width + 2, np.int16)
    column = np.empty(width + 2, np.int16)
    scratch = view_right.shape[0] != height
    c = np.int16(cap)
    top_cap = np.int16(2 * cap)
    zero = np.int16(0)
    peak = np.int32(0)
    tg22 = np.int32(13573)  # tan(22.5°)·2^15, as OpenCV
    for i in range(height + 3):
        if i < height:
            # the x-Sobel views of row i (border replicated), the right one mirrored
            for view, is_left in ((left, True), (right, False)):
                above = view[max(i - 1, 0)]
                here = view[i]
                below = view[min(i + 1, last)]
                for x in range(width):
                    column[x + 1] = np.int16(above[x]) + np.int16(here[x]) + np.int16(here[x]) + np.int16(below[x])
                column[0] = column[1]
                column[width + 1] = column[width]
                out = view_left[i] if is_left else view_right[0 if scratch else i]
                for x in range(width):
                    g = np.int16(np.int16(column[x + 2] - column[x]) + c)
                    out[x] = np.uint8(min(max(g, zero), top_cap))
                if not is_left:
                    mirrored = right_rev[i]
                    for x in range(width):
                        mirrored[x] = out[w1 - x]
            # the Gaussian's row pass of row i
            s = left[i]
            t = rows5[i % 5]
            a0 = s[0 : width - 4]
            a1 = s[1 : width - 3]
            a2 = s[2 : width - 2]
            a3 = s[3:w1]
            a4 = s[4:width]
            inner = t[2 : width - 2]
            for x in range(width - 4):
                outer = u16(u16(a0[x]) + u16(a4[x]))
                near = u16(u16(a1[x]) + u16(a3[x]))
                inner[x] = u16(u16(u16(14) * outer) + u16(u16(62) * near) + u16(u16(104) * u16(a2[x])))
            t[0] = 28 * np.int64(s[2]) + 124 * np.int64(s[1]) + 104 * np.int64(s[0])
            t[1] = 14 * (np.int64(s[1]) + s[3]) + 62 * (np.int64(s[0]) + s[2]) + 104 * np.int64(s[1])
            t[w1] = 28 * np.int64(s[w1 - 2]) + 124 * np.int64(s[w1 - 1]) + 104 * np.int64(s[w1])
            t[w1 - 1] = (
                14 * (np.int64(s[w1 - 3]) + s[w1 - 1]) + 62 * (np.int64(s[w1 - 2]) + s[w1]) + 104 * np.int64(s[w1 - 1])
            )
        y = i - 2  # blurred row y: the row passes of y-2 .. y+2 (reflected) are in the ring
        if 0 <= y <= last:
            r0 = rows5[(y - 2 if y >= 2 else 2 - y) % 5]
            r1 = rows5[(y - 1 if y >= 1 else 1) % 5]
            r2 = rows5[y % 5]
            r3 = rows5[(y + 1 if y + 1 <= last else 2 * last - y - 1) % 5]
            r4 = rows5[(y + 2 if y + 2 <= last else 2 * last - y - 2) % 5]
            o = blur3[y % 3]
            for x in range(width):
                outer = u32(u32(r0[x]) + u32(r4[x]))
                near = u32(u32(r1[x]) + u32(r3[x]))
                v = u32(u32(u32(14) * outer) + u32(u32(62) * near) + u32(u32(104) * u32(r2[x])) + u32(32768))
                o[x] = np.uint8(v >> u32(16))
        y = i - 3  # Sobel and magnitude of row y: blurred rows y-1 .. y+1 (reflected)
        if 0 <= y <= last:
            above = blur3[(1 if y == 0 else y - 1) % 3]
            here = blur3[y % 3]
            below = blur3[(height - 2 if y == last else y + 1) % 3]
            for x in range(width):
                smooth[x + 1] = np.int16(above[x]) + np.int16(here[x]) + np.int16(here[x]) + np.int16(below[x])
            for x in range(width):
                diff[x + 1] = np.int16(below[x]) - np.int16(above[x])
            smooth[0] = smooth[2]
            smooth[width + 1] = smooth[width - 1]
            diff[0] = diff[2]
            diff[width + 1] = diff[width - 1]
            gxr = dx3[y % 3]
            gyr = dy3[y % 3]
            mr = mag3[y % 3]
            for x in range(width):
                gxr[x] = smooth[x + 2] - smooth[x]
            for x in range(width):
                gyr[x] = diff[x] + diff[x + 1] + diff[x + 1] + diff[x + 2]
            for x in range(width):
                gx = np.int32(gxr[x])
                gy = np.int32(gyr[x])
                g = np.int32(gx * gx + gy * gy)
                mr[x] = g
                peak = max(peak, g)
        y = i - 4  # suppression of row y: magnitudes of y-1 .. y+1
        if 1 <= y <= last - 1:
            above = mag3[(y - 1) % 3]
            here = mag3[y % 3]
            below = mag3[(y + 1) % 3]
            gxr = dx3[y % 3]
            gyr = dy3[y % 3]
            out = nms[y]
            for x in range(1, width - 1):
                m = here[x]
                gx = np.int32(gxr[x])
                gy = np.int32(gyr[x])
                ax = abs(gx)
                ay = abs(gy)
                horizontal = (m > here[x - 1]) & (m >= here[x + 1])
                vertical = (m > above[x]) & (m >= below[x])
                diagonal = (m > above[x - 1]) & (m > below[x + 1])
                anti = (m > above[x + 1]) & (m > below[x - 1])
                t = np.int32(ax * tg22)
                ay15 = np.int32(ay << 15)
                is_h = ay15 < t
                is_v = ay15 > np.int32(t + np.int32(ax << 16))
                same = np.int32(gx ^ gy) >= 0
                slanted = (same & diagonal) | (~same & anti)
                keep = (is_h & horizontal) | (~is_h & is_v & vertical) | (~is_h & ~is_v & slanted)
                out[x] = np.uint16(np.int32(keep) * min(m, np.int32(65535)))
    for y in (0, last):
        edges[y, :] = 0
        weak[y, :] = 0
    for y in range(height):
        edges[y, 0] = 0
        edges[y, w1] = 0
        weak[y, 0] = 0
        weak[y, w1] = 0
    if peak < 1:
        for y in range(height):
            row = edges[y]
            for x in range(width):
                row[x] = 0
        return 0
    high_sq = max(t_high * t_high * peak, min_gradient * min_gradient)
    high = np.int32(min(high_sq, 2.0e9))
    low = np.int32(min(0.16 * high_sq, 2.0e9))  # (0.4·T_high)²
    for y in range(1, height):  # the classes of row y (0, 1 weak, 254 strong), the seeds of row y - 1
        if y < last:
            src = nms[y]
            out = edges[y]
            for x in range(1, width - 1):
                m = np.int32(src[x])
                out[x] = np.uint8(m > low) + np.uint8(m > high) * np.uint8(253)
        if y >= 2:
            r = y - 1
            above = edges[r - 1]
            here = edges[r]
            below = edges[r + 1]
            marks = weak[r]
            for x in range(1, width - 1):
                near = max(
                    max(max(above[x - 1], above[x]), max(above[x + 1], here[x - 1])),
                    max(max(here[x + 1], below[x - 1]), max(below[x], below[x + 1])),
                )
                marks[x] = np.uint8((here[x] == 1) & (near == 254))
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
        row = edges[y]
        for x in range(width):
            row[x] = 255 if row[x] >= 254 else 0
    return count


@njit(cache=True)
def _blocks_near_median(
    left,
    right_rev,
    edges,
    half_of,
    step,
    ndisp,
    min_edges,
    uniqueness,
    subpixel,
    beyond,
    beyond_ratio,
    clear_ratio,
    cost,
    cost_r,
    grid,
    radius,
    threshold,
    near,
    filtered,
):
    """`_cbma_blocks` of the x-Sobel views (narrow, no left-right check) into ``grid``; then the
    too-close blocks (+inf) into ``near`` and NaN in ``grid``; then `_median_grid` of ``grid``
    (``radius`` < 0: a copy) into ``filtered``."""
    _cbma_blocks(
        left,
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
        beyond_ratio,
        clear_ratio,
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
    if radius >= 0:
        _median_grid(grid, radius, threshold, filtered)
    else:
        filtered[:] = grid
