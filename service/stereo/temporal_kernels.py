"""Temporal CBMA's kernels (numba): each block searched only near its disparity in the previous
pair (`service.stereo.temporal`, their one caller); the full search stays `sad_kernels._cbma_blocks`.

numba's on-disk index stamps this file only: `service.core.numba_cache.follow` below drops this
module's cached files when `sad_kernels.py` (compiled into them) changes."""

import numpy as np
from numba import njit

from service.core import numba_cache
from service.stereo.sad_kernels import _block_costs, _block_costs_narrow, _pick

# numba's cache of this file stamps this file only: drop it when the kernels above change.
numba_cache.follow(__file__, ("service.stereo.sad_kernels",))


@njit(cache=True)
def _window_cost(left, right_rev, cx, cy, half, d0, d1, narrow, cost):
    """The lowest SAD of the block at (cx, cy) over d = d0..d1-1 (costs left in ``cost[d0:d1]``)."""
    if narrow:
        _block_costs_narrow(left, right_rev, cx, cy, half, d0, d1, cost)
    else:
        _block_costs(left, right_rev, cx, cy, half, d0, d1, cost)
    best = cost[d0]
    for d in range(d0 + 1, d1):
        best = min(best, cost[d])
    return np.float32(best)


@njit(cache=True)
def _has_edges(edges, cx, cy, half0, min_edges):
    """Whether the step×step cell at (cx, cy) holds ``min_edges`` Canny edge pixels (`_cbma_blocks`' test)."""
    height, width = edges.shape
    count = 0
    x0 = max(cx - half0, 0)
    x1 = min(cx + half0 + 1, width)
    for y in range(max(cy - half0, 0), min(cy + half0 + 1, height)):
        row = edges[y, x0:x1]
        for x in range(x1 - x0):
            count += row[x]
    return count >= 255 * min_edges


@njit(cache=True)
def _temporal_blocks(
    left,
    right_rev,
    half_of,
    step,
    ndisp,
    prev,
    prev_cost,
    changed_left,
    changed_right,
    edges,
    min_edges,
    margin,
    poor_ratio,
    support,
    min_span,
    uniqueness,
    subpixel,
    narrow,
    cost,
    out,
    out_cost,
    full_halves,
    counts,
):
    """Plan and run the narrow searches of one pair.

    Per block (``half_of`` > 0): unmatched or too close in the previous pair (NaN, +inf) or
    without its cost there (that pair searched in full after a turn), or its cell changed in the
    left view (the window, at the default step = window) or the right view's cells under its
    previous match: ``full_halves`` = its half window (the caller's full search, so that no block
    the single-pair matcher measures is lost). Else, unmatched where the full search leaves it so
    too (outside the image, or fewer than ``min_edges`` Canny edge pixels in its cell: NaN,
    ``kept``); else d over the interval its and its eight neighbours' previous disparities span,
    ± ``margin`` (at least ``min_span`` wide), when at least ``support`` of those neighbours lay within
    ``margin`` of the block (on a surface with it: a lone match may be a wrong one, which the
    narrow search would keep over pairs): the picked minimum (sub-pixel, uniqueness inside the
    interval) into ``out`` and its cost into ``out_cost``; when the interval reaches the range's
    end or the image border, the minimum is not unique or sits at the interval's lower end, or the
    cost rose above ``poor_ratio`` × the previous one (plus two grey levels a pixel): the full
    search instead. ``counts`` += [full, narrow, kept, fallback].
    """
    height, width = left.shape
    nby, nbx = out.shape
    half0 = (step - 1) // 2
    for by in range(nby):
        cy = half0 + by * step
        for bx in range(nbx):
            out[by, bx] = np.nan
            out_cost[by, bx] = np.nan
            full_halves[by, bx] = 0
            half = half_of[by, bx]
            if half <= 0:
                continue
            cx = half0 + bx * step
            p = prev[by, bx]
            changed = changed_left[by, bx] or not np.isfinite(p) or not np.isfinite(prev_cost[by, bx])
            if not changed:  # the right cells the previous match's window covers
                x0 = int(np.floor(cx - p)) - half
                for xr in range(max(x0 // step, 0), min((x0 + 2 * half) // step + 1, nbx)):
                    changed = changed or changed_right[by, xr]
            if changed:
                full_halves[by, bx] = half
                counts[0] += 1
                continue
            if (
                cy - half < 0
                or cy + half >= height
                or cx - half < 2
                or cx + half >= width
                or (min_edges > 0 and not _has_edges(edges, cx, cy, half0, min_edges))
            ):
                counts[2] += 1  # unmatched in the full search too
                continue
            lo = np.inf
            hi = -np.inf
            agree = -1  # the neighbours whose previous disparity lies within margin of the block's
            for dy in range(max(by - 1, 0), min(by + 2, nby)):
                for dx in range(max(bx - 1, 0), min(bx + 2, nbx)):
                    q = prev[dy, dx]
                    if np.isfinite(q):
                        lo = min(lo, q)
                        hi = max(hi, q)
                        agree += abs(q - p) <= margin
            if agree < support:  # not on a surface with its neighbours (a lone match may be a wrong one)
                full_halves[by, bx] = half
                counts[0] += 1
                continue
            d0 = max(0, int(np.floor(lo)) - margin)
            d1 = int(np.ceil(hi)) + margin + 1
            if d1 - d0 < min_span:  # a whole SIMD pass over d costs what fewer disparities cost
                d0 = max(0, (d0 + d1 - min_span) // 2)
                d1 = d0 + min_span
            counts[1] += 1
            if d1 >= ndisp - 1 or d1 > cx - half + 1:
                full_halves[by, bx] = half
                counts[3] += 1
                continue
            best = _window_cost(left, right_rev, cx, cy, half, d0, d1, narrow, cost)
            value = _pick(cost[d0:d1], d1 - d0, uniqueness, subpixel)
            limit = poor_ratio * prev_cost[by, bx] + 2.0 * (2 * half + 1) * (2 * half + 1)
            if not np.isfinite(value) or (value < 1.0 and d0 > 0) or best > limit:
                full_halves[by, bx] = half
                counts[3] += 1
                continue
            out[by, bx] = d0 + value
            out_cost[by, bx] = best


@njit(cache=True)
def _merge_full(left, right_rev, step, full_halves, full_out, narrow, cost, out, out_cost):
    """The full search's blocks (``full_halves`` > 0) into ``out``; every matched block's cost at
    its disparity (the lowest over ±1 px) into ``out_cost`` where the narrow search left none."""
    height, width = left.shape
    nby, nbx = out.shape
    half0 = (step - 1) // 2
    for by in range(nby):
        cy = half0 + by * step
        for bx in range(nbx):
            half = full_halves[by, bx]
            if half > 0:
                out[by, bx] = full_out[by, bx]
            else:
                half = 0
            v = out[by, bx]
            if not np.isfinite(v) or np.isfinite(out_cost[by, bx]):
                continue
            if half == 0:
                continue
            cx = half0 + bx * step
            c = int(v + 0.5)
            d0 = max(0, c - 1)
            d1 = min(c + 2, cx - half + 1)
            if d1 <= d0 or cy - half < 0 or cy + half >= height or cx - half < 0 or cx + half >= width:
                continue
            out_cost[by, bx] = _window_cost(left, right_rev, cx, cy, half, d0, d1, narrow, cost)


@njit(cache=True)
def _changed_cells(now, before, step, threshold, peak, stop, columns, peaks, out):
    """out[by, bx] = True where ``now`` and ``before`` differ over the step×step cell (by, bx):
    their mean absolute difference above ``threshold`` or any pixel's above ``peak`` (grey
    levels: a small object entering a cell). Returns the number of changed cells, or stops once
    it exceeds ``stop`` (≥ 0; the rest of ``out`` unset). ``columns``, ``peaks``: uint16 / uint8
    buffers of at least nbx·step values (per column, over a row of cells)."""
    nby, nbx = out.shape
    n = nbx * step
    limit = threshold * step * step
    changed = 0
    for by in range(nby):
        col = columns[:n]
        top = peaks[:n]
        col[:] = 0
        top[:] = 0
        for y in range(by * step, (by + 1) * step):
            a = now[y, :n]
            b = before[y, :n]
            for x in range(n):  # uint8 |a - b| summed in uint16 and maxed: vectorises
                d = max(a[x], b[x]) - min(a[x], b[x])
                col[x] += np.uint16(d)
                top[x] = max(top[x], d)
        for bx in range(nbx):
            total = 0
            high = np.uint8(0)
            for x in range(bx * step, (bx + 1) * step):
                total += np.int64(col[x])
                high = max(high, top[x])
            out[by, bx] = total > limit or high > peak
            changed += out[by, bx]
        if changed > stop:
            return changed
    return changed
