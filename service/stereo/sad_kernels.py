"""CBMA's block SAD kernels (numba, single-threaded): the window costs over the disparities, the
pick of the minimum (sub-pixel fit, uniqueness, the look past the range) and the left-right check.
Their own file, so that editing the Python around them keeps numba's on-disk cache;
`service.stereo.matcher` is their one caller.
"""

import numpy as np
from numba import njit

# The loops over d vectorise in chunks of up to 32 lanes (AVX-512: 32 uint16 costs) and LLVM leaves
# the remainder to a scalar loop: 159 disparities cost 2.5x what 160 do. The kernels compute
# whole chunks (the extra costs are garbage past d1, never read) where the caller's buffers have
# room (`service.stereo.matcher`'s workspace leaves D_CHUNK spare costs and columns).
D_CHUNK = 32


@njit(cache=True)
def _chunked(n, d0, cx, half, width, cost, right_rev):
    """n rounded up to whole D_CHUNKs where ``cost`` (from d0) and ``right_rev`` (the columns the
    window at cx reads at d0 + n - 1) hold them, else n."""
    padded = (n + D_CHUNK - 1) // D_CHUNK * D_CHUNK
    room = min(cost.shape[0] - d0, right_rev.shape[1] - width + 1 + cx - half - d0)
    return padded if padded <= room else n


@njit(cache=True)
def _block_costs(left, right_rev, cx, cy, half, d0, d1, cost, row_step=1, row0=0, clear=True):
    """SAD of the (2·half+1)² window at (cx, cy) for d = d0..d1-1 into cost[d] (d beyond cx-half: garbage;
    cost[d1:] up to the next whole `D_CHUNK` too, `_chunked`).

    ``right_rev`` is the right view mirrored (column W-1-x) with ≥ d1 + 3 spare columns, so
    the loop over d reads forward and vectorises; four pixels per pass halve the cost traffic.
    The loops index slices that start at d0 (indices from 0: no negative-index test, which
    would stop LLVM from vectorising). ``row_step`` 2 sums every other row of the window (about
    half the cost: the look past the range only needs to tell a clear match); the rows summed
    start ``row0`` rows below the window's top, and ``clear`` False adds them to ``cost``.
    """
    width = left.shape[1]
    n = _chunked(d1 - d0, d0, cx, half, width, cost, right_rev)
    out = cost[d0 : d0 + n]
    if clear:
        out[:] = 0
    for y in range(cy - half + row0, cy + half + 1, row_step):
        x = cx - half
        end = cx + half + 1
        while x + 4 <= end:
            l0 = left[y, x]
            l1 = left[y, x + 1]
            l2 = left[y, x + 2]
            l3 = left[y, x + 3]
            base = width - 4 - x + d0  # mirrored column of x + 3, at d0
            row = right_rev[y, base : base + n + 3]
            for j in range(n):
                r3 = row[j]
                r2 = row[j + 1]
                r1 = row[j + 2]
                r0 = row[j + 3]
                out[j] += (
                    (max(l0, r0) - min(l0, r0))
                    + (max(l1, r1) - min(l1, r1))
                    + (max(l2, r2) - min(l2, r2))
                    + (max(l3, r3) - min(l3, r3))
                )
            x += 4
        while x < end:
            lv = left[y, x]
            base = width - 1 - x + d0
            row = right_rev[y, base : base + n]
            for j in range(n):
                rv = row[j]
                out[j] += max(lv, rv) - min(lv, rv)
            x += 1


@njit(cache=True, inline="always")
def _absdiff_narrow(a, b):
    """|a - b| of two uint8 values at most 127 apart (the narrow views: 63): the difference wraps
    into int8 and its absolute value is one SIMD instruction (vpabsb / abs), two instead of
    max - min's three."""
    t = np.int8(np.int16(a) - np.int16(b))
    return np.uint8(max(t, np.int8(-t)))


@njit(cache=True)
def _block_costs_narrow(left, right_rev, cx, cy, half, d0, d1, cost, row_step=1, row0=0, clear=True):
    """`_block_costs` for views whose values differ by at most 63 (the x-Sobel and rank
    transforms): the four differences of a pass (≤ 4·63 = 252) are summed in uint8, twice the
    SIMD lanes of uint16, before they are added to ``cost``."""
    width = left.shape[1]
    n = _chunked(d1 - d0, d0, cx, half, width, cost, right_rev)
    out = cost[d0 : d0 + n]
    if clear:
        out[:] = 0
    if half == 6:
        _row_costs_13(left, right_rev, cx, cy, d0, n, out, row_step, row0)
        return
    for y in range(cy - half + row0, cy + half + 1, row_step):
        x = cx - half
        end = cx + half + 1
        while x + 4 <= end:
            l0 = left[y, x]
            l1 = left[y, x + 1]
            l2 = left[y, x + 2]
            l3 = left[y, x + 3]
            base = width - 4 - x + d0  # mirrored column of x + 3, at d0
            rights = right_rev[y, base : base + n + 3]
            for j in range(n):
                r3 = rights[j]
                r2 = rights[j + 1]
                r1 = rights[j + 2]
                r0 = rights[j + 3]
                out[j] += np.uint8(
                    _absdiff_narrow(l0, r0)
                    + _absdiff_narrow(l1, r1)
                    + _absdiff_narrow(l2, r2)
                    + _absdiff_narrow(l3, r3)
                )
            x += 4
        while x < end:
            lv = left[y, x]
            base = width - 1 - x + d0
            rights = right_rev[y, base : base + n]
            for j in range(n):
                rv = rights[j]
                out[j] += _absdiff_narrow(lv, rv)
            x += 1


@njit(cache=True)
def _row_costs_13(left, right_rev, cx, cy, d0, n, out, row_step, row0):
    """`_block_costs_narrow` of a 13×13 window (the default) with whole window rows per pass over d,
    two at a time (y and y + row_step): a row's three 4-pixel sums in uint8 and the
    13th difference are added to ``out`` once per row instead of four times, two rows' sums once
    per pass (a fifth faster than a row a pass; the same sums: ≤ 169·63 fits uint16)."""
    width = left.shape[1]
    x = cx - 6
    base = width - 13 - x + d0  # mirrored column of x + 12, at d0
    y = cy - 6 + row0
    while y + row_step <= cy + 6:  # rows y and y + row_step
        la = left[y, x : x + 13]
        lb = left[y + row_step, x : x + 13]
        a0 = la[0]
        a1 = la[1]
        a2 = la[2]
        a3 = la[3]
        a4 = la[4]
        a5 = la[5]
        a6 = la[6]
        a7 = la[7]
        a8 = la[8]
        a9 = la[9]
        a10 = la[10]
        a11 = la[11]
        a12 = la[12]
        b0 = lb[0]
        b1 = lb[1]
        b2 = lb[2]
        b3 = lb[3]
        b4 = lb[4]
        b5 = lb[5]
        b6 = lb[6]
        b7 = lb[7]
        b8 = lb[8]
        b9 = lb[9]
        b10 = lb[10]
        b11 = lb[11]
        b12 = lb[12]
        ra = right_rev[y, base : base + n + 12]
        rb = right_rev[y + row_step, base : base + n + 12]
        for j in range(n):
            aq0 = np.uint8(
                _absdiff_narrow(a0, ra[j + 12])
                + _absdiff_narrow(a1, ra[j + 11])
                + _absdiff_narrow(a2, ra[j + 10])
                + _absdiff_narrow(a3, ra[j + 9])
            )
            aq1 = np.uint8(
                _absdiff_narrow(a4, ra[j + 8])
                + _absdiff_narrow(a5, ra[j + 7])
                + _absdiff_narrow(a6, ra[j + 6])
                + _absdiff_narrow(a7, ra[j + 5])
            )
            aq2 = np.uint8(
                _absdiff_narrow(a8, ra[j + 4])
                + _absdiff_narrow(a9, ra[j + 3])
                + _absdiff_narrow(a10, ra[j + 2])
                + _absdiff_narrow(a11, ra[j + 1])
            )
            bq0 = np.uint8(
                _absdiff_narrow(b0, rb[j + 12])
                + _absdiff_narrow(b1, rb[j + 11])
                + _absdiff_narrow(b2, rb[j + 10])
                + _absdiff_narrow(b3, rb[j + 9])
            )
            bq1 = np.uint8(
                _absdiff_narrow(b4, rb[j + 8])
                + _absdiff_narrow(b5, rb[j + 7])
                + _absdiff_narrow(b6, rb[j + 6])
                + _absdiff_narrow(b7, rb[j + 5])
            )
            bq2 = np.uint8(
                _absdiff_narrow(b8, rb[j + 4])
                + _absdiff_narrow(b9, rb[j + 3])
                + _absdiff_narrow(b10, rb[j + 2])
                + _absdiff_narrow(b11, rb[j + 1])
            )
            q3 = np.uint8(_absdiff_narrow(a12, ra[j]) + _absdiff_narrow(b12, rb[j]))
            out[j] += (
                np.uint16(aq0)
                + np.uint16(aq1)
                + np.uint16(aq2)
                + np.uint16(bq0)
                + np.uint16(bq1)
                + np.uint16(bq2)
                + np.uint16(q3)
            )
        y += 2 * row_step
    while y <= cy + 6:
        la = left[y, x : x + 13]
        a0 = la[0]
        a1 = la[1]
        a2 = la[2]
        a3 = la[3]
        a4 = la[4]
        a5 = la[5]
        a6 = la[6]
        a7 = la[7]
        a8 = la[8]
        a9 = la[9]
        a10 = la[10]
        a11 = la[11]
        a12 = la[12]
        ra = right_rev[y, base : base + n + 12]
        for j in range(n):
            aq0 = np.uint8(
                _absdiff_narrow(a0, ra[j + 12])
                + _absdiff_narrow(a1, ra[j + 11])
                + _absdiff_narrow(a2, ra[j + 10])
                + _absdiff_narrow(a3, ra[j + 9])
            )
            aq1 = np.uint8(
                _absdiff_narrow(a4, ra[j + 8])
                + _absdiff_narrow(a5, ra[j + 7])
                + _absdiff_narrow(a6, ra[j + 6])
                + _absdiff_narrow(a7, ra[j + 5])
            )
            aq2 = np.uint8(
                _absdiff_narrow(a8, ra[j + 4])
                + _absdiff_narrow(a9, ra[j + 3])
                + _absdiff_narrow(a10, ra[j + 2])
                + _absdiff_narrow(a11, ra[j + 1])
            )
            out[j] += np.uint16(aq0) + np.uint16(aq1) + np.uint16(aq2) + np.uint16(_absdiff_narrow(a12, ra[j]))
        y += row_step


@njit(cache=True)
def _pick(cost, nd, uniqueness, subpixel):
    """Best disparity of cost[:nd]; NaN when not unique, +inf when the minimum is the last one.

    A minimum at d = nd - 1 is where the cost is still falling: the match lies beyond the
    search (a target nearer than the range covers), not at it. ``subpixel``: 0 integer,
    1 equiangular fit (SAD costs are V-shaped near the minimum; a parabola pulls estimates
    towards integers), 2 parabola.
    """
    # the first minimum as one vectorised min over (cost << bits) | d (a running argmin, a branch per
    # disparity, does not vectorise; a min then a scan for its first place costs twice this)
    view = cost[:nd]
    if view.itemsize <= 2 and nd <= 65536:  # uint16 costs: 32-bit keys, twice the lanes of 64-bit ones
        key32 = np.uint32(view[0]) << np.uint32(16)
        for d in range(1, nd):
            key32 = min(key32, (np.uint32(view[d]) << np.uint32(16)) | np.uint32(d))
        best = np.int64(key32 & np.uint32(0xFFFF))
    else:
        key64 = np.uint64(view[0]) << np.uint64(32)
        for d in range(1, nd):
            key64 = min(key64, (np.uint64(view[d]) << np.uint64(32)) | np.uint64(d))
        best = np.int64(key64 & np.uint64(0xFFFFFFFF))
    best_cost = view[best]
    if best == nd - 1:
        return np.inf
    if best < 2 and best > nd - 3:
        second = np.inf  # nothing beyond ±1 px of the minimum
    else:
        lowest = view[0] if best >= 2 else view[nd - 1]  # a value of the ranges below
        for d in range(0, best - 1):
            lowest = min(lowest, view[d])
        for d in range(best + 2, nd):
            lowest = min(lowest, view[d])
        second = np.float64(lowest)
    if second * 100.0 <= best_cost * (100.0 + uniqueness):
        return np.nan
    value = np.float64(best)
    if subpixel > 0 and 0 < best < nd - 1:
        cm = np.float64(cost[best - 1])
        cp = np.float64(cost[best + 1])
        c0 = np.float64(best_cost)
        if subpixel == 1:
            slope = max(cm, cp) - c0
            if slope > 0:
                value += 0.5 * (cm - cp) / slope  # equiangular (symmetric V) fit
        else:
            curve = cm + cp - 2.0 * c0
            if curve > 0:
                value += 0.5 * (cm - cp) / curve  # parabola
    return value


@njit(cache=True)
def _cbma_blocks(
    left,
    right_rev,
    right,
    edges,
    half_of,
    step,
    ndisp,
    min_edges,
    uniqueness,
    subpixel,
    lr_check,
    lr_tolerance,
    narrow,
    beyond,
    beyond_ratio,
    clear_ratio,
    cost,
    cost_r,
    out,
):
    """Block-by-block SAD: out[by, bx] = disparity of the block centred at (half0+bx·step, half0+by·step).

    half_of[by, bx] is the half window of each block (0: do not match). Blocks need
    ``min_edges`` edge pixels inside the step×step block around their centre; ``narrow``:
    the views differ by at most 63 per pixel (`_block_costs_narrow`). NaN: no match; +inf: too
    close. Where the best cost is not clearly a match (above ``beyond_ratio`` of the curve's
    mean), not unique, or still falls at the last disparity, the search looks past the range up to
    ``beyond`` px: a lower cost there that is clearly a match (at most ``clear_ratio`` of the
    mean) means too close; a lower one that is not, or none after a still-falling end, means
    unknown (random minima of a target nearer than the range would otherwise read as far).
    Where the image border cuts that look short, only a clear match counts. Without the look
    (``beyond`` ≤ ndisp), a still-falling end is too close. ``cost`` holds max(ndisp, beyond)
    values.
    """
    height, width = left.shape
    nby, nbx = out.shape
    half0 = (step - 1) // 2
    for by in range(nby):
        cy = half0 + by * step
        for bx in range(nbx):
            out[by, bx] = np.nan
            half = half_of[by, bx]
            if half <= 0:
                continue
            cx = half0 + bx * step
            if cy - half < 0 or cy + half >= height or cx - half < 0 or cx + half >= width:
                continue
            if min_edges > 0:
                count = 0  # edges are 0/255: a branch-free sum (a branch per pixel mispredicts)
                x0 = max(cx - half0, 0)
                x1 = min(cx + half0 + 1, width)
                for y in range(max(cy - half0, 0), min(cy + half0 + 1, height)):
                    row = edges[y, x0:x1]  # indexed from 0: no negative-index test, the sum vectorises
                    for x in range(x1 - x0):
                        count += row[x]
                if count < 255 * min_edges:
                    continue
            nd = min(ndisp, cx - half + 1)  # right window stays inside the image
            if nd < 3:
                continue
            if narrow:  # only the disparities this block can see (fewer near the left border)
                _block_costs_narrow(left, right_rev, cx, cy, half, 0, nd, cost)
            else:
                _block_costs(left, right_rev, cx, cy, half, 0, nd, cost)
            value = _pick(cost, nd, uniqueness, subpixel)
            ambiguous = np.isnan(value)  # no unique minimum in the range
            at_end = np.isinf(value)  # the cost still falls at the last disparity
            far = min(beyond, cx - half + 1)
            total = 0  # an integer sum vectorises (a float one must keep its order) and is exact
            best_cost = cost[0]
            for d in range(nd):
                total += np.int64(cost[d])
                best_cost = min(best_cost, cost[d])
            mean = np.float64(total) / nd
            if nd == ndisp and far > ndisp:
                if ambiguous or at_end or best_cost > beyond_ratio * mean:  # not clearly a match: look past the range
                    # every other row of the window: rows cy-half, cy-half+2, … (half + 1 of 2·half + 1),
                    # every 4th first: their sums bound the look's from below, which often decides it
                    scale = (2.0 * half + 1.0) / (half + 1.0)  # to the full window's scale
                    if narrow:
                        _block_costs_narrow(left, right_rev, cx, cy, half, ndisp, far, cost, 4)
                    else:
                        _block_costs(left, right_rev, cx, cy, half, ndisp, far, cost, 4)
                    bound = cost[ndisp]
                    for d in range(ndisp + 1, far):
                        bound = min(bound, cost[d])
                    bound = bound * scale
                    if bound >= best_cost:  # nothing past the range beats the match in it
                        if ambiguous or at_end:
                            continue
                    elif (ambiguous or at_end) and bound > clear_ratio * mean:
                        continue  # no clear match past the range either: unknown
                    else:
                        if narrow:
                            _block_costs_narrow(left, right_rev, cx, cy, half, ndisp, far, cost, 4, 2, False)
                        else:
                            _block_costs(left, right_rev, cx, cy, half, ndisp, far, cost, 4, 2, False)
                        past = cost[ndisp]
                        for d in range(ndisp + 1, far):
                            past = min(past, cost[d])
                        past = past * scale
                        if past < best_cost and past <= clear_ratio * mean:
                            out[by, bx] = np.inf  # a clear match nearer than the range
                            continue
                        if ambiguous or at_end or past < best_cost:
                            continue  # neither a measurement nor evidence of a near target: unknown
            elif ambiguous:
                continue
            elif at_end:
                if nd == ndisp and beyond <= ndisp:  # no look past the range: a still-falling end is too close
                    out[by, bx] = np.inf
                continue  # beyond a range cut short by the image border: unknown
            elif beyond > ndisp and best_cost > clear_ratio * mean:
                # the match may lie past what this block can search (a near target's left strip,
                # which the right camera does not see): only a clear match counts here
                continue
            if lr_check:
                # match the right block at x_r back into the left view (d' = x_l - x_r)
                xr = cx - int(value + 0.5)
                nd_r = min(ndisp, width - half - xr)
                if nd_r < 3:
                    continue
                _lr_costs(right, left, xr, cy, half, ndisp, cost_r)
                back = _pick(cost_r, nd_r, 0.0, subpixel)
                if not np.isfinite(back) or abs(back - value) > lr_tolerance:
                    continue
            out[by, bx] = value


@njit(cache=True)
def _lr_costs(right, left, xr, cy, half, ndisp, cost):
    """SAD of the right window at (xr, cy) against left windows at xr + d."""
    width = right.shape[1]
    cost[:] = 0
    for y in range(cy - half, cy + half + 1):
        for x in range(xr - half, xr + half + 1):
            rv = right[y, x]
            n = min(ndisp, width - x)
            row = left[y, x : x + n]
            for d in range(n):
                lv = row[d]
                cost[d] += max(lv, rv) - min(lv, rv)
            for d in range(n, ndisp):
                cost[d] = 65535
