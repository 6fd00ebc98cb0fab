"""CBMA's compiled kernels around the block SAD (numba, single-threaded): Canny, the x-Sobel and
rank transforms, grid filters, row-offset costs (the block SAD itself is in
`service.stereo.sad_kernels`, the discontinuity refinement in `service.stereo.refine_kernels`).
Their own file, so that editing the Python around them keeps numba's on-disk cache; their callers
are the modules of `service.stereo`.
"""

import numpy as np
from numba import njit
from numba.cpython.unsafe.numbers import trailing_zeros


@njit(cache=True, inline="always")
def _squared_magnitude(gxr, gyr, out):
    """out = gx² + gy² of one row of derivatives (int32: twice numba's int64 lanes)."""
    for x in range(gxr.size):
        gx = np.int32(gxr[x])
        gy = np.int32(gyr[x])
        out[x] = np.int32(gx * gx + gy * gy)


@njit(cache=True)
def _canny_core(blurred, t_high, min_gradient, dx, dy, mag, weak, stack, edges):
    """Canny of a smoothed image: 3×3 Sobel, L2 magnitude, non-maximum suppression, hysteresis.

    The Sobel derivatives are cv2.Sobel's (CV_16S, border reflected as BORDER_REFLECT_101), computed
    in one pass with the largest magnitude: per row, the vertical 1-2-1 sums and differences go to
    buffers with a reflected column at each end, then the x-differences of those (loops that
    vectorise); the suppression computes each row's magnitudes again into a ring of three.
    Thresholds are fractions of the largest magnitude (T_low = 0.4·T_high), compared squared;
    T_high is at least ``min_gradient`` (Sobel units), so sensor noise in a flat region is no edge.
    The suppression computes all four directions and selects one without branching (LLVM
    vectorises it; a branch per pixel mispredicts on texture). Hysteresis keeps the weak pixels
    8-connected to a strong one (a set that does not depend on the visiting order): the weak
    pixels touching a strong one are marked in ``weak`` by a vectorised test, and the search for
    these few seeds reads that map 8 bytes at a time, a seed's column from the word's lowest set
    bit, all of them on the flood's stack first; the flood reads the neighbours by unsigned offsets
    into the flat buffer (``edges`` must be C-contiguous): half the hysteresis' former time, the
    same pixels (the kept set does not depend on the order).

    Parameters
    ----------
    blurred : numpy.ndarray
        uint8 H×W smoothed image, H and W ≥ 3.
    t_high : float
        High threshold, fraction of the largest magnitude.
    min_gradient : float
        Least high threshold, Sobel units.
    dx, dy : numpy.ndarray
        int16 H×W workspaces (the Sobel derivatives).
    mag : numpy.ndarray
        int32 workspace of ≥ 3 rows of W: a ring of squared magnitudes, rows y - 1 .. y + 1 for
        the suppression of row y (the first pass keeps only their largest: a full-size array
        is 307 kB more to write, read and keep resident at 320×240).
    weak : numpy.ndarray
        uint8 H×W8 workspace, W8 ≥ W a multiple of 8, columns W.. zero.
    stack : numpy.ndarray
        int32 H·W workspace (the flood's stack).
    edges : numpy.ndarray
        uint8 H×W output: 255 on edges, 0 elsewhere.

    Returns
    -------
    int
        The number of weak pixels kept.
    """
    height, width = blurred.shape
    smooth = np.empty(width + 2, np.int16)  # column x at index x + 1
    diff = np.empty(width + 2, np.int16)
    peak = np.int32(0)
    for y in range(height):
        above = blurred[1 if y == 0 else y - 1]
        here = blurred[y]
        below = blurred[height - 2 if y == height - 1 else y + 1]
        for x in range(width):
            smooth[x + 1] = np.int16(above[x]) + np.int16(here[x]) + np.int16(here[x]) + np.int16(below[x])
        for x in range(width):
            diff[x + 1] = np.int16(below[x]) - np.int16(above[x])
        smooth[0] = smooth[2]
        smooth[width + 1] = smooth[width - 1]
        diff[0] = diff[2]
        diff[width + 1] = diff[width - 1]
        gxr = dx[y]
        gyr = dy[y]
        for x in range(width):
            gxr[x] = smooth[x + 2] - smooth[x]
        for x in range(width):
            gyr[x] = diff[x] + diff[x + 1] + diff[x + 1] + diff[x + 2]
        for x in range(width):  # loops of their own: more stores in one would stop its vectorisation
            gx = np.int32(gxr[x])
            gy = np.int32(gyr[x])
            peak = max(peak, np.int32(gx * gx + gy * gy))  # int32, not numba's int64: twice the SIMD lanes
    for y in (0, height - 1):  # the suppression writes rows and columns 1 .. n-2
        edges[y, :] = 0
        weak[y, :] = 0
    for y in range(height):
        edges[y, 0] = 0
        edges[y, width - 1] = 0
        weak[y, 0] = 0
        weak[y, width - 1] = 0
    if peak < 1:
        for y in range(height):
            row = edges[y]
            for x in range(width):
                row[x] = 0
        return 0
    high_sq = max(t_high * t_high * peak, min_gradient * min_gradient)
    high = np.int32(min(high_sq, 2.0e9))
    low = np.int32(min(0.16 * high_sq, 2.0e9))  # (0.4·T_high)²
    tg22 = np.int32(13573)  # tan(22.5°)·2^15, as OpenCV
    _squared_magnitude(dx[0], dy[0], mag[0])
    _squared_magnitude(dx[1], dy[1], mag[1])
    for y in range(1, height - 1):
        below = mag[(y + 1) % 3]
        _squared_magnitude(dx[y + 1], dy[y + 1], below)
        above = mag[(y - 1) % 3]
        here = mag[y % 3]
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
            t = np.int32(ax * tg22)  # int32 throughout (numba would widen to int64: half the lanes)
            ay15 = np.int32(ay << 15)
            is_h = ay15 < t
            is_v = ay15 > np.int32(t + np.int32(ax << 16))
            same = np.int32(gx ^ gy) >= 0
            slanted = (same & diagonal) | (~same & anti)
            keep = (is_h & horizontal) | (~is_h & is_v & vertical) | (~is_h & ~is_v & slanted)
            out[x] = np.uint8(keep) * (np.uint8(m > low) + np.uint8(m > high) * np.uint8(253))  # 0, 1 weak, 254 strong
    # seeds: weak pixels touching a strong one (a vectorised 3×3 test; one more store in the loop
    # above would stop its vectorisation), then a flood from each through weak pixels
    for y in range(1, height - 1):
        above = edges[y - 1]
        here = edges[y]
        below = edges[y + 1]
        marks = weak[y]
        for x in range(1, width - 1):
            near = max(
                max(max(above[x - 1], above[x]), max(above[x + 1], here[x - 1])),
                max(max(here[x + 1], below[x - 1]), max(below[x], below[x + 1])),
            )
            marks[x] = np.uint8((here[x] == 1) & (near == 254))
    count = 0
    flat = edges.reshape(height * width)  # the buffer C-contiguous: the flood's pixels by offset
    n = np.uint64(width)
    one = np.uint64(1)
    top = 0
    for y in range(1, height - 1):  # every seed kept and on the stack first: one flood from all
        words = weak[y].view(np.uint64)
        for w in range(words.size):
            bits = words[w]  # the row's seed marks are 0 or 1 a byte: one bit per seed
            while bits != 0:
                x = 8 * w + (trailing_zeros(bits) >> 3)
                bits &= bits - one
                p = np.uint64(y) * n + np.uint64(x)
                flat[p] = 255  # a seed is weak (its mark says so) and not yet reached
                stack[top] = p
                top += 1
                count += 1
    while top > 0:
        top -= 1
        q = np.uint64(stack[top])
        # the 8 neighbours by unsigned offsets (no negative-index test, no division by the width):
        # a weak pixel is never on the border (the suppression zeroes it)
        for r in (q - n - one, q - n, q - n + one, q - one, q + one, q + n - one, q + n, q + n + one):
            if flat[r] == 1:
                flat[r] = 255
                stack[top] = r
                top += 1
                count += 1
    for y in range(height):
        row = edges[y]
        for x in range(width):
            row[x] = 255 if row[x] >= 254 else 0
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
    """Fill NaN blocks in place from the mean of valid 8-neighbours, ring by ring; False if none valid.

    Each ring reads the grid as the previous ring left it; only the blocks still missing are
    visited (a list of them, shortened ring by ring: a ring of the whole grid, a grid copy each,
    cost 3x this)."""
    nby, nbx = grid.shape
    todo = np.empty(nby * nbx, np.int64)  # flat indices of the NaN blocks
    count = 0
    for by in range(nby):
        for bx in range(nbx):
            if np.isnan(grid[by, bx]):
                todo[count] = by * nbx + bx
                count += 1
    if count == nby * nbx:
        return False
    values = np.empty(count, np.float32)
    filled = np.empty(count, np.bool_)
    while count > 0:
        for k in range(count):
            by = todo[k] // nbx
            bx = todo[k] - by * nbx
            total = 0.0
            n = 0
            for y in range(max(by - 1, 0), min(by + 2, nby)):
                for x in range(max(bx - 1, 0), min(bx + 2, nbx)):
                    v = grid[y, x]
                    if not np.isnan(v):
                        total += v
                        n += 1
            filled[k] = n > 0
            if n > 0:
                values[k] = total / n
        left = 0
        for k in range(count):  # this ring's values in, the rest kept for the next ring
            if filled[k]:
                grid[todo[k] // nbx, todo[k] % nbx] = values[k]
            else:
                todo[left] = todo[k]
                left += 1
        count = left
    return True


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
def _row_offset_costs(left, right, cys, cxs, ds, half, radius, out):
    """Zero-mean SAD of left windows against right windows ``dy`` rows off (dy = -radius..radius).

    Block i is centred at (cys[i], cxs[i]) in the left view with disparity ds[i] (px, integer);
    each right window is taken at columns x - d + (-1, 0, 1) and the lowest of the three kept
    (the disparity may be a pixel off). Means are removed per window, so a gain or offset
    between the cameras does not bias the rows. ``out[i, k]``: cost at dy = k - radius; +inf
    where a window leaves the image.

    The three windows of one ``dy`` are summed side by side when all three are inside (each its
    own sums, in the plain order: row by row, left to right; the same bits as one window after
    the other, tests/oracles/rows_reference.py), else one at a time (`_row_window_cost`).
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
            y0 = cy + k - radius - half
            x0 = xr0 - 1 - half  # the first window's left column
            if y0 < 0 or y0 + side > height or x0 < 0 or x0 + 2 + side > width:
                best = np.inf
                for dd in range(-1, 2):
                    xr = xr0 + dd
                    if y0 < 0 or y0 + side > height or xr - half < 0 or xr + half >= width:
                        continue
                    best = min(best, _row_window_cost(left, right, cy - half, cx - half, y0, xr - half, side, lmean))
                out[i, k] = best
                continue
            s0 = s1 = s2 = 0.0
            for j in range(side):
                for q in range(side):
                    s0 += right[y0 + j, x0 + q]
                    s1 += right[y0 + j, x0 + 1 + q]
                    s2 += right[y0 + j, x0 + 2 + q]
            m0, m1, m2 = s0 / area, s1 / area, s2 / area
            t0 = t1 = t2 = 0.0
            for j in range(side):
                for q in range(side):
                    a = left[cy - half + j, cx - half + q] - lmean
                    b0 = right[y0 + j, x0 + q] - m0
                    b1 = right[y0 + j, x0 + 1 + q] - m1
                    b2 = right[y0 + j, x0 + 2 + q] - m2
                    t0 += abs(a - b0)
                    t1 += abs(a - b1)
                    t2 += abs(a - b2)
            out[i, k] = min(min(min(np.inf, t0), t1), t2)


@njit(cache=True)
def _row_window_cost(left, right, ly, lx, ry, rx, side, lmean):
    """One right window's zero-mean SAD against the left window (tops-left ``ly, lx`` and ``ry, rx``)."""
    rsum = 0.0
    for y in range(ry, ry + side):
        for x in range(rx, rx + side):
            rsum += right[y, x]
    rmean = rsum / (side * side)
    total = 0.0
    for j in range(side):
        for q in range(side):
            a = left[ly + j, lx + q] - lmean
            b = right[ry + j, rx + q] - rmean
            total += abs(a - b)
    return total


@njit(cache=True)
def _xsobel(image, cap, out):
    """StereoBM's x-Sobel prefilter in one pass: out = clip(Sobel_x(image), -cap, cap) + cap (uint8).

    3×3 Sobel (1 2 1 rows), the border replicated (row and column 0 / last read themselves).
    Per row, the vertical 1-2-1 sums go to a buffer with a replicated column at each end, then
    the x-difference of that buffer: two int16 loops that vectorise (|g| ≤ 4·255 fits int16).
    """
    height, width = image.shape
    column = np.empty(width + 2, np.int16)
    c = np.int16(cap)
    top = np.int16(2 * cap)
    zero = np.int16(0)
    for y in range(height):
        above = image[max(y - 1, 0)]
        here = image[y]
        below = image[min(y + 1, height - 1)]
        for x in range(width):
            column[x + 1] = np.int16(above[x]) + np.int16(here[x]) + np.int16(here[x]) + np.int16(below[x])
        column[0] = column[1]
        column[width + 1] = column[width]
        row = out[y]
        for x in range(width):
            # every operand int16 (numba widens mixed or negated ones to int64: a quarter of the lanes)
            g = np.int16(np.int16(column[x + 2] - column[x]) + c)
            row[x] = np.uint8(min(max(g, zero), top))


# cv2.GaussianBlur(ksize 5, sigma 1) of uint8 in OpenCV's bit-exact fixed point: the taps in 8 fraction
# bits, summed across then down, rounded once (found equal on random and the demo's images, tested)
GAUSS5_TAPS = (14, 62, 104)


@njit(cache=True)
def _gauss5_sigma1(src, tmp, out):
    """``out`` = cv2.GaussianBlur(src, (5, 5), 1.0) (BORDER_REFLECT_101), bit for bit: each row
    filtered with the taps 14, 62, 104, 62, 14 into ``tmp`` (uint16: ≤ 255·256), the columns of
    that in uint32, + 2^15 >> 16. H and W ≥ 5; half OpenCV's single-threaded time here. Each
    operation cast to its width (numba would widen to int64: a quarter of the lanes); the loops
    index slices from 0 (no negative-index test, which stops LLVM from vectorising)."""
    u16 = np.uint16
    u32 = np.uint32
    height, width = src.shape
    w1 = width - 1
    for y in range(height):
        s = src[y]
        t = tmp[y]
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
        # the border columns, reflected: -1 -> 1, -2 -> 2, W -> W-2, W+1 -> W-3
        t[0] = 28 * np.int64(s[2]) + 124 * np.int64(s[1]) + 104 * np.int64(s[0])
        t[1] = 14 * (np.int64(s[1]) + s[3]) + 62 * (np.int64(s[0]) + s[2]) + 104 * np.int64(s[1])
        t[w1] = 28 * np.int64(s[w1 - 2]) + 124 * np.int64(s[w1 - 1]) + 104 * np.int64(s[w1])
        t[w1 - 1] = (
            14 * (np.int64(s[w1 - 3]) + s[w1 - 1]) + 62 * (np.int64(s[w1 - 2]) + s[w1]) + 104 * np.int64(s[w1 - 1])
        )
    last = height - 1
    for y in range(height):
        r0 = tmp[y - 2 if y >= 2 else 2 - y]
        r1 = tmp[y - 1 if y >= 1 else 1]
        r2 = tmp[y]
        r3 = tmp[y + 1 if y + 1 <= last else 2 * last - y - 1]
        r4 = tmp[y + 2 if y + 2 <= last else 2 * last - y - 2]
        o = out[y]
        for x in range(width):
            outer = u32(u32(r0[x]) + u32(r4[x]))
            near = u32(u32(r1[x]) + u32(r3[x]))
            v = u32(u32(u32(14) * outer) + u32(u32(62) * near) + u32(u32(104) * u32(r2[x])) + u32(32768))
            o[x] = np.uint8(v >> u32(16))
