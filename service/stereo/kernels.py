"""CBMA's compiled kernels around the block SAD (numba, single-threaded): Canny, the x-Sobel and
rank transforms, grid filters, discontinuity refinement, row-offset costs (the block SAD itself is
in `service.stereo.sad_kernels`). Their own file, so that editing the Python around them keeps
numba's on-disk cache; their callers are the modules of `service.stereo`.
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
        gxr = dx[y]
        gyr = dy[y]
        mr = mag[y]
        for x in range(width):
            gx = np.int32(gxr[x])
            gy = np.int32(gyr[x])
            g = np.int32(gx * gx + gy * gy)  # int32, not numba's int64: twice the SIMD lanes
            mr[x] = g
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
