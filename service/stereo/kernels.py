"""CBMA's compiled kernels (numba, single-threaded): Canny, rank transform, block SAD, grid
filters, discontinuity refinement. Their own file, so that editing the Python around them keeps
numba's on-disk cache; `service.stereo.matcher` is their one caller.
"""

import numpy as np
from numba import njit


@njit(cache=True)
def _canny_core(dx, dy, t_high, min_gradient, mag, stack, edges):
    """Canny from Sobel derivatives: L2 magnitude, non-maximum suppression, hysteresis.

    Thresholds are fractions of the largest magnitude (T_low = 0.4·T_high), compared squared;
    T_high is at least ``min_gradient`` (Sobel units), so sensor noise in a flat region is no edge.
    The suppression computes all four directions and selects one without branching (LLVM
    vectorises it; a branch per pixel mispredicts on texture). ``mag`` (int32 H×W) and
    ``stack`` (int32 H·W) are workspaces; ``edges`` gets 255 on edges, 0 elsewhere.
    """
    height, width = dx.shape
    peak = np.int32(0)
    for y in range(height):
        for x in range(width):
            gx = np.int32(dx[y, x])
            gy = np.int32(dy[y, x])
            g = gx * gx + gy * gy
            mag[y, x] = g
            peak = max(peak, g)
    edges[:, :] = 0
    if peak < 1:
        return 0
    high_sq = max(t_high * t_high * peak, min_gradient * min_gradient)
    high = np.int32(min(high_sq, 2.0e9))
    low = np.int32(min(0.16 * high_sq, 2.0e9))  # (0.4·T_high)²
    tg22 = np.int32(13573)  # tan(22.5°)·2^15, as OpenCV
    top = 0
    for y in range(1, height - 1):
        above = mag[y - 1]
        here = mag[y]
        below = mag[y + 1]
        gxr = dx[y]
        gyr = dy[y]
        out = edges[y]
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
            t = ax * tg22
            is_h = (ay << 15) < t
            is_v = (ay << 15) > t + (ax << 16)
            same = (gx ^ gy) >= 0
            slanted = (same & diagonal) | (~same & anti)
            keep = (is_h & horizontal) | (~is_h & is_v & vertical) | (~is_h & ~is_v & slanted)
            out[x] = np.uint8(keep) * (np.uint8(m > low) + np.uint8(m > high) * np.uint8(253))  # 0, 1 weak, 254 strong
    # hysteresis: weak pixels touching a strong one (a vectorisable 3×3 test into ``mag``, free
    # now), then a flood from those through weak pixels (few: most edge pixels are strong)
    for y in range(1, height - 1):
        above = edges[y - 1]
        here = edges[y]
        below = edges[y + 1]
        flag = mag[y]
        for x in range(1, width - 1):
            near = max(
                max(max(above[x - 1], above[x]), max(above[x + 1], here[x - 1])),
                max(max(here[x + 1], below[x - 1]), max(below[x], below[x + 1])),
            )
            flag[x] = np.int32((here[x] == 1) & (near == 254))
    top = 0
    for y in range(1, height - 1):
        for x in range(1, width - 1):
            if mag[y, x] == 1:
                edges[y, x] = 255
                stack[top] = y * width + x
                top += 1
    count = top
    while top > 0:
        top -= 1
        p = stack[top]
        y = p // width
        x = p - y * width
        for j in range(y - 1, y + 2):
            for i in range(x - 1, x + 2):
                if edges[j, i] == 1:
                    edges[j, i] = 255
                    stack[top] = j * width + i
                    top += 1
                    count += 1
    for y in range(height):
        for x in range(width):
            edges[y, x] = 255 if edges[y, x] >= 254 else 0
    return count


@njit(cache=True)
def _block_costs(left, right_rev, cx, cy, half, d0, d1, cost, row_step=1):
    """SAD of the (2·half+1)² window at (cx, cy) for d = d0..d1-1 into cost[d] (d beyond cx-half: garbage).

    ``right_rev`` is the right view mirrored (column W-1-x) with ≥ d1 + 3 spare columns, so
    the loop over d reads forward and vectorises; four pixels per pass halve the cost traffic.
    The loops index slices that start at d0 (indices from 0: no negative-index test, which
    would stop LLVM from vectorising). ``row_step`` 2 sums every other row of the window (about
    half the cost: the look past the range only needs to tell a clear match).
    """
    width = left.shape[1]
    n = d1 - d0
    out = cost[d0:d1]
    out[:] = 0
    for y in range(cy - half, cy + half + 1, row_step):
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


@njit(cache=True)
def _block_costs_narrow(left, right_rev, cx, cy, half, d0, d1, cost, row_step=1):
    """`_block_costs` for views whose values differ by at most 63 (the x-Sobel and rank
    transforms): the four differences of a pass (≤ 4·63 = 252) are summed in uint8, twice the
    SIMD lanes of uint16, before they are added to ``cost``."""
    width = left.shape[1]
    n = d1 - d0
    out = cost[d0:d1]
    out[:] = 0
    for y in range(cy - half, cy + half + 1, row_step):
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
                    (max(l0, r0) - min(l0, r0))
                    + (max(l1, r1) - min(l1, r1))
                    + (max(l2, r2) - min(l2, r2))
                    + (max(l3, r3) - min(l3, r3))
                )
            x += 4
        while x < end:
            lv = left[y, x]
            base = width - 1 - x + d0
            rights = right_rev[y, base : base + n]
            for j in range(n):
                rv = rights[j]
                out[j] += max(lv, rv) - min(lv, rv)
            x += 1


@njit(cache=True)
def _pick(cost, nd, uniqueness, subpixel):
    """Best disparity of cost[:nd]; NaN when not unique, +inf when the minimum is the last one.

    A minimum at d = nd - 1 is where the cost is still falling: the match lies beyond the
    search (a target nearer than the range covers), not at it. ``subpixel``: 0 integer,
    1 equiangular fit (SAD costs are V-shaped near the minimum; a parabola pulls estimates
    towards integers), 2 parabola.
    """
    best = 0
    best_cost = cost[0]
    for d in range(1, nd):
        if cost[d] < best_cost:  # ties keep the smaller d: a flat tail is not "still falling"
            best_cost = cost[d]
            best = d
    if best == nd - 1:
        return np.inf
    second = np.inf
    for d in range(nd):
        if (d < best - 1 or d > best + 1) and cost[d] < second:
            second = cost[d]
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
                for y in range(max(cy - half0, 0), min(cy + half0 + 1, height)):
                    for x in range(max(cx - half0, 0), min(cx + half0 + 1, width)):
                        count += edges[y, x]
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
            total = 0.0
            best_cost = cost[0]
            for d in range(nd):
                total += cost[d]
                best_cost = min(best_cost, cost[d])
            mean = total / nd
            if nd == ndisp and far > ndisp:
                if ambiguous or at_end or best_cost > beyond_ratio * mean:  # not clearly a match: look past the range
                    # every other row of the window: rows cy-half, cy-half+2, … (half + 1 of 2·half + 1)
                    if narrow:
                        _block_costs_narrow(left, right_rev, cx, cy, half, ndisp, far, cost, 2)
                    else:
                        _block_costs(left, right_rev, cx, cy, half, ndisp, far, cost, 2)
                    past = cost[ndisp]
                    for d in range(ndisp + 1, far):
                        past = min(past, cost[d])
                    past = past * (2.0 * half + 1.0) / (half + 1.0)  # to the full window's scale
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


@njit(cache=True)
def _median_grid(grid, radius, threshold, out):
    """NaN-aware median over (2r+1)² blocks; a NaN block stays NaN.

    With ``threshold`` > 0 (px) a block keeps its own value unless it differs from the median
    by more than that (an outlier): the filter then removes isolated mismatches without
    rounding off the corners of objects a few blocks wide.
    """
    nby, nbx = grid.shape
    buf = np.empty((2 * radius + 1) ** 2, np.float32)
    for by in range(nby):
        for bx in range(nbx):
            if np.isnan(grid[by, bx]):
                out[by, bx] = np.nan
                continue
            n = 0
            for y in range(max(by - radius, 0), min(by + radius + 1, nby)):
                for x in range(max(bx - radius, 0), min(bx + radius + 1, nbx)):
                    v = grid[y, x]
                    if not np.isnan(v):
                        buf[n] = v
                        n += 1
            for a in range(1, n):  # insertion sort: at most (2r+1)² values
                v = buf[a]
                b = a - 1
                while b >= 0 and buf[b] > v:
                    buf[b + 1] = buf[b]
                    b -= 1
                buf[b + 1] = v
            if n % 2 == 1:
                med = buf[n // 2]
            else:
                med = 0.5 * (buf[n // 2 - 1] + buf[n // 2])
            if threshold > 0 and abs(grid[by, bx] - med) <= threshold:
                out[by, bx] = grid[by, bx]
            else:
                out[by, bx] = med


@njit(cache=True)
def _fill_grid(grid):
    """Fill NaN blocks in place from the mean of valid 8-neighbours, ring by ring; False if none valid."""
    nby, nbx = grid.shape
    any_valid = False
    for by in range(nby):
        for bx in range(nbx):
            if not np.isnan(grid[by, bx]):
                any_valid = True
    if not any_valid:
        return False
    work = grid.copy()
    while True:
        missing = 0
        for by in range(nby):
            for bx in range(nbx):
                if not np.isnan(grid[by, bx]):
                    continue
                total = 0.0
                n = 0
                for y in range(max(by - 1, 0), min(by + 2, nby)):
                    for x in range(max(bx - 1, 0), min(bx + 2, nbx)):
                        v = grid[y, x]
                        if not np.isnan(v):
                            total += v
                            n += 1
                if n > 0:
                    work[by, bx] = total / n
                else:
                    missing += 1
        grid[:, :] = work
        if missing == 0:
            return True


@njit(cache=True)
def _refine_discontinuities(left, right, edges, grid, dense, step, half0, radius, threshold, absd, hsum, best, out):
    """Where the interpolation blends different depths, give each pixel the corner disparity that matches best.

    The bilinear cell between four block centres spans a depth discontinuity when its corner
    disparities differ by more than ``threshold`` px: interpolating there blends foreground and
    background. For each pixel of such a cell, each distinct (0.5 px apart) corner disparity is
    scored by the SAD of a (2·radius+1)² window (running box sums over the cell, so the cost
    per pixel barely depends on the radius; pixels outside the image count 0 for every
    candidate alike, outside the right view 255) and the best one is kept. Elsewhere ``dense``
    is copied. ``absd``, ``hsum``, ``best`` (int32) are workspaces of at least
    (2·step + 2·radius) rows and columns plus the grid's remainder.
    Returns the number of cells refined.
    """
    height, width = left.shape
    nby, nbx = grid.shape
    out[:, :] = dense
    cands = np.empty(4, np.float32)
    refined = 0
    side = 2 * radius + 1
    for j in range(-1, nby):
        ja = max(j, 0)
        jb = min(j + 1, nby - 1)
        y0 = 0 if j < 0 else half0 + j * step
        y1 = height - 1 if j + 1 >= nby else half0 + (j + 1) * step - 1
        if y1 < y0:
            continue
        ny = y1 - y0 + 1
        for i in range(-1, nbx):
            ia = max(i, 0)
            ib = min(i + 1, nbx - 1)
            x0 = 0 if i < 0 else half0 + i * step
            x1 = width - 1 if i + 1 >= nbx else half0 + (i + 1) * step - 1
            if x1 < x0:
                continue
            nx = x1 - x0 + 1
            v00 = grid[ja, ia]
            v01 = grid[ja, ib]
            v10 = grid[jb, ia]
            v11 = grid[jb, ib]
            lo = min(min(v00, v01), min(v10, v11))
            hi = max(max(v00, v01), max(v10, v11))
            if hi - lo <= threshold:
                continue
            found = False  # a depth edge shows as an intensity edge: without one, a smooth blend
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    if edges[y, x] != 0:
                        found = True
                        break
                if found:
                    break
            if not found:
                continue
            n = 0
            for v in (v00, v01, v10, v11):
                dup = False
                for k in range(n):
                    if abs(cands[k] - v) < 0.5:
                        dup = True
                if not dup:
                    cands[n] = v
                    n += 1
            refined += 1
            rows = ny + 2 * radius
            cols = nx + 2 * radius
            xa = x0 - radius
            ya = y0 - radius
            c_in0 = max(0, -xa)
            c_in1 = min(cols, width - xa)
            r_in0 = max(0, -ya)
            r_in1 = min(rows, height - ya)
            border = r_in0 > 0 or r_in1 < rows or c_in0 > 0 or c_in1 < cols  # window leaves the image
            for k in range(n):
                shift = int(cands[k] + 0.5)
                c_r0 = min(max(c_in0, shift - xa), c_in1)  # first column the right view sees
                _cell_absdiff(
                    left,
                    right,
                    absd,
                    rows,
                    cols,
                    xa,
                    ya,
                    shift,
                    r_in0,
                    r_in1,
                    c_in0,
                    c_r0,
                    c_in1,
                    border or c_r0 > c_in0,
                )
                # |L - R(x - shift)| is in absd (0 outside the image, 255 outside the right view);
                # vertical sums over side rows, incrementally down the cell
                h0 = hsum[0]
                for c in range(cols):
                    h0[c] = 0
                for q in range(side):
                    a = absd[q]
                    for c in range(cols):
                        h0[c] += a[c]
                for y in range(1, ny):
                    prev = hsum[y - 1]
                    cur = hsum[y]
                    add = absd[y + side - 1]
                    sub = absd[y - 1]
                    for c in range(cols):
                        cur[c] = prev[c] + add[c] - sub[c]
                value = cands[k]
                first = k == 0
                for y in range(ny):  # horizontal sums of side columns, best candidate so far
                    h = hsum[y]
                    b = best[y]
                    o = out[y0 + y, x0 : x0 + nx]
                    for c in range(nx):
                        t = h[c] + h[c + 1] + h[c + 2] + h[c + 3] + h[c + 4] if side == 5 else h[c]
                        if side != 5:
                            for q in range(1, side):
                                t += h[c + q]
                        better = first | (t < b[c])
                        b[c] = t if better else b[c]
                        o[c] = value if better else o[c]
    return refined


@njit(cache=True)
def _rank_padded(padded, radius, stride, out):
    """Rank transform: out[y, x] = neighbours of (y, x) darker than it, in a (2·radius+1)² window
    sampled every ``stride`` px; ``padded`` is the image with ``radius`` px replicated borders.

    Invariant to any monotonic change of grey levels (gain, offset, gamma) that is locally
    constant; the inner loop runs over contiguous rows and vectorises.
    """
    height, width = out.shape
    for y in range(height):
        row = out[y]
        for x in range(width):
            row[x] = 0
    for dy in range(-radius, radius + 1, stride):
        for dx in range(-radius, radius + 1, stride):
            if dy == 0 and dx == 0:
                continue
            for y in range(height):
                centre = padded[y + radius, radius : radius + width]
                other = padded[y + radius + dy, radius + dx : radius + dx + width]
                row = out[y]
                for x in range(width):
                    row[x] += np.uint8(other[x] < centre[x])


@njit(cache=True)
def _cell_absdiff(left, right, absd, rows, cols, xa, ya, shift, r_in0, r_in1, c_in0, c_r0, c_in1, clear):
    """absd[r, c] = |L(ya + r, xa + c) - R(ya + r, xa + c - shift)| over a refinement cell with its
    margins: 0 outside the image, 255 where the right view has no column."""
    if clear:
        for r in range(rows):
            a = absd[r]
            for c in range(cols):
                a[c] = 0
    n = c_in1 - c_r0
    for r in range(r_in0, r_in1):
        a = absd[r]
        for c in range(c_in0, c_r0):
            a[c] = 255
        lrow = left[ya + r, xa + c_r0 : xa + c_r0 + n]
        rrow = right[ya + r, xa + c_r0 - shift : xa + c_r0 - shift + n]
        dst = a[c_r0 : c_r0 + n]
        for c in range(n):
            p = lrow[c]
            q = rrow[c]
            dst[c] = max(p, q) - min(p, q)


@njit(cache=True)
def _row_offset_costs(left, right, cys, cxs, ds, half, radius, out):
    """Zero-mean SAD of left windows against right windows ``dy`` rows off (dy = -radius..radius).

    Block i is centred at (cys[i], cxs[i]) in the left view with disparity ds[i] (px, integer);
    each right window is taken at columns x - d + (-1, 0, 1) and the lowest of the three kept
    (the disparity may be a pixel off). Means are removed per window, so a gain or offset
    between the cameras does not bias the rows. ``out[i, k]``: cost at dy = k - radius; +inf
    where a window leaves the image.
    """
    height, width = left.shape
    side = 2 * half + 1
    area = side * side
    for i in range(cys.size):
        cy = cys[i]
        cx = cxs[i]
        xr0 = cx - ds[i]
        lsum = 0.0
        for y in range(cy - half, cy + half + 1):
            for x in range(cx - half, cx + half + 1):
                lsum += left[y, x]
        lmean = lsum / area
        for k in range(2 * radius + 1):
            dy = k - radius
            best = np.inf
            for dd in range(-1, 2):
                xr = xr0 + dd
                if cy + dy - half < 0 or cy + dy + half >= height or xr - half < 0 or xr + half >= width:
                    continue
                rsum = 0.0
                for y in range(cy + dy - half, cy + dy + half + 1):
                    for x in range(xr - half, xr + half + 1):
                        rsum += right[y, x]
                rmean = rsum / area
                total = 0.0
                for j in range(side):
                    for q in range(side):
                        a = left[cy - half + j, cx - half + q] - lmean
                        b = right[cy + dy - half + j, xr - half + q] - rmean
                        total += abs(a - b)
                best = min(best, total)
            out[i, k] = best


@njit(cache=True)
def _xsobel(image, cap, out):
    """StereoBM's x-Sobel prefilter in one pass: out = clip(Sobel_x(image), -cap, cap) + cap (uint8).

    3×3 Sobel (1 2 1 rows), the border replicated (row and column 0 / last read themselves).
    """
    height, width = image.shape
    for y in range(height):
        above = image[max(y - 1, 0)]
        here = image[y]
        below = image[min(y + 1, height - 1)]
        row = out[y]
        for x in range(1, width - 1):
            g = (
                np.int32(above[x + 1])
                - np.int32(above[x - 1])
                + 2 * (np.int32(here[x + 1]) - np.int32(here[x - 1]))
                + np.int32(below[x + 1])
                - np.int32(below[x - 1])
            )
            row[x] = np.uint8(min(max(g, -cap), cap) + cap)
        for x in (0, width - 1):
            xl = max(x - 1, 0)
            xr = min(x + 1, width - 1)
            g = (
                np.int32(above[xr])
                - np.int32(above[xl])
                + 2 * (np.int32(here[xr]) - np.int32(here[xl]))
                + np.int32(below[xr])
                - np.int32(below[xl])
            )
            row[x] = np.uint8(min(max(g, -cap), cap) + cap)
