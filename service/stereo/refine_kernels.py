"""CBMA's discontinuity refinement (numba, single-threaded): where the bilinear interpolation blends
blocks of different depth, each pixel takes the corner disparity whose small-window SAD is lowest.
Its own file, so that editing the Python around it keeps numba's on-disk cache;
`service.stereo.matcher` is its one caller.

A refined cell is about 13×13 pixels: loops over its rows are too short to fill SIMD lanes, and
a numba slice per row costs more than the row's work. The costs are therefore computed on the
cell's buffers as flat arrays (row stride = the cell's width plus margins), where each pass is one
long loop (the margin columns then hold sums nobody reads), and the views are read through
unsigned flat offsets. The views and the output must be C-contiguous.
"""

import numpy as np
from numba import njit


@njit(cache=True)
def _cell_absdiff_flat(left, right, width, absd, rows, cols, xa, ya, shift, r_in0, r_in1, c_in0, c_r0, c_in1, clear):
    """absd[r·cols + c] = |L(ya + r, xa + c) - R(ya + r, xa + c - shift)| over a cell and its
    margins: 0 outside the image, 255 where the right view has no column.

    ``left`` and ``right`` are the views flattened (row stride ``width``), indexed with unsigned
    offsets: a slice per 17-pixel row costs more than the row, and an unsigned index needs no
    negative-index test, which would stop LLVM from vectorising.
    """
    if clear:
        for i in range(rows * cols):
            absd[i] = 0
    n = np.uint64(c_in1 - c_r0)
    for r in range(r_in0, r_in1):
        base = r * cols
        for c in range(c_in0, c_r0):
            absd[base + c] = 255
        lo = np.uint64((ya + r) * width + xa + c_r0)
        ro = np.uint64((ya + r) * width + xa + c_r0 - shift)
        do = np.uint64(base + c_r0)
        for c in range(n):
            p = left[lo + c]
            q = right[ro + c]
            absd[do + c] = max(p, q) - min(p, q)


@njit(cache=True)
def _refine_discontinuities(
    left, right, edges, grid, dense, step, half0, radius, threshold, absd, vsum, cost, best, choice, out
):
    """Where the interpolation blends different depths, give each pixel the corner disparity that matches best.

    The bilinear cell between four block centres spans a depth discontinuity when its corner
    disparities differ by more than ``threshold`` px and it holds a Canny edge: interpolating
    there blends foreground and background. For each pixel of such a cell, each distinct (0.5 px
    apart) corner disparity is scored by the SAD of a (2·radius+1)² window (pixels outside the
    image count 0 for every candidate alike, outside the right view 255); the lowest wins, a tie
    the first candidate (corner order: top-left, top-right, bottom-left, bottom-right).
    Elsewhere ``dense`` is copied.

    Parameters
    ----------
    left, right : numpy.ndarray
        uint8 H×W views the costs compare.
    edges : numpy.ndarray
        uint8 H×W Canny map of the left view (non-zero on edges).
    grid : numpy.ndarray
        float32 nby × nbx block disparities, px, every block filled.
    dense : numpy.ndarray
        float32 H×W interpolated map.
    step, half0 : int
        Block pitch and first block centre, px.
    radius : int
        Half side of the SAD window, px.
    threshold : float
        Corner spread that marks a discontinuity, px.
    absd, vsum, cost, best, choice : numpy.ndarray
        1-D workspaces of at least (cell rows + 2·radius) · (cell columns + 2·radius) values:
        absd, vsum, cost and best unsigned integers wide enough for (2·radius+1)²·255, choice uint8.
    out : numpy.ndarray
        float32 H×W result.

    Returns
    -------
    int
        The number of cells refined.
    """
    height, width = left.shape
    nby, nbx = grid.shape
    left_flat = left.reshape(-1)
    right_flat = right.reshape(-1)
    out_flat = out.reshape(-1)
    for y in range(height):  # row by row: numba's 2-D slice assignment is ~5x slower
        o = out[y]
        d = dense[y]
        for x in range(width):
            o[x] = d[x]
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
            count_v = ny * cols  # vertical sums: one per cell row and buffer column
            count = count_v - (side - 1)  # window sums at flat index y·cols + c (c < nx are read)
            for k in range(n):
                shift = int(cands[k] + 0.5)
                c_r0 = min(max(c_in0, shift - xa), c_in1)  # first column the right view sees
                clear = border or c_r0 > c_in0
                _cell_absdiff_flat(
                    left_flat,
                    right_flat,
                    width,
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
                    clear,
                )
                for q in range(count_v):
                    vsum[q] = absd[q]
                for r in range(1, side):
                    shifted = absd[r * cols : r * cols + count_v]
                    for q in range(count_v):
                        vsum[q] += shifted[q]
                for q in range(count):
                    cost[q] = vsum[q]
                for c in range(1, side):
                    shifted = vsum[c : c + count]
                    for q in range(count):
                        cost[q] += shifted[q]
                if k == 0:
                    for q in range(count):
                        best[q] = cost[q]
                        choice[q] = 0
                else:
                    kk = np.uint8(k)
                    for q in range(count):  # branch-free: a select here does not vectorise
                        cq = cost[q]
                        bq = best[q]
                        better = np.uint8(cq < bq)
                        best[q] = min(cq, bq)
                        choice[q] = choice[q] + better * (kk - choice[q])
            for y in range(ny):  # unsigned flat offsets: no slice per row (see `_cell_absdiff_flat`)
                oo = np.uint64((y0 + y) * width + x0)
                co = np.uint64(y * cols)
                for c in range(np.uint64(nx)):
                    out_flat[oo + c] = cands[choice[co + c]]
    return refined
