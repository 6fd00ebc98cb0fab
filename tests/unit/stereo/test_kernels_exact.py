"""The matcher's faster kernels give what the plain arithmetic gives (issue 20: half the matcher's
CPU, single-pair results unchanged): the 5x5 Gaussian against cv2.GaussianBlur, the block SAD
computed in whole 32-disparity chunks against numpy's sums, the minimum's pick against a plain
scan (first minimum, second beyond ±1 px, the sub-pixel fit)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.stereo.kernels import _fill_grid, _gauss5_sigma1
from service.stereo.sad_kernels import D_CHUNK, _block_costs, _block_costs_narrow, _pick


@pytest.mark.parametrize("shape", [(5, 5), (6, 7), (31, 17), (240, 320), (121, 163)])
def test_the_gaussian_is_opencvs_bit_for_bit(shape):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    images = [
        rng.integers(0, 256, shape, dtype=np.uint8),
        np.where(rng.random(shape) < 0.5, 0, 255).astype(np.uint8),  # the extremes: no overflow
        np.full(shape, 255, np.uint8),
        cv2.GaussianBlur(rng.integers(0, 256, shape, dtype=np.uint8), (3, 3), 0),
    ]
    for image in images:
        rows, out = np.empty(shape, np.uint16), np.empty(shape, np.uint8)
        _gauss5_sigma1(image, rows, out)
        assert np.array_equal(out, cv2.GaussianBlur(image, (5, 5), 1.0))


def sad_reference(left, right, cx, cy, half, d0, d1, rows=None):
    """SAD of the window at (cx, cy) (only its ``rows``, offsets from the top, if given) for d0..d1-1."""
    rows = range(2 * half + 1) if rows is None else rows
    sums = np.zeros(d1 - d0, np.int64)
    for row in rows:
        y = cy - half + row
        for x in range(cx - half, cx + half + 1):
            sums += np.abs(int(left[y, x]) - right[y, x - np.arange(d0, d1)].astype(np.int64))
    return sums


@pytest.mark.parametrize("narrow", [True, False])
@pytest.mark.parametrize("half", [6, 4])
def test_the_block_costs_in_whole_chunks_are_the_sads(narrow, half):
    rng = np.random.default_rng(half)
    height, width, reach = 40, 260, 200
    top = 63 if narrow else 256
    left = rng.integers(0, top, (height, width), dtype=np.uint8)
    right = rng.integers(0, top, (height, width), dtype=np.uint8)
    right_rev = np.zeros((height, width + reach + 4 + D_CHUNK), np.uint8)  # the matcher's workspace layout
    right_rev[:, :width] = right[:, ::-1]
    cx, cy = 240, 20
    kernel = _block_costs_narrow if narrow else _block_costs
    for d0, d1 in [(0, 1), (0, 31), (0, 32), (0, 33), (0, 159), (0, 160), (5, 21), (159, 200), (120, 200), (100, 171)]:
        cost = np.full(reach + D_CHUNK, 7, np.uint16)
        kernel(left, right_rev, cx, cy, half, d0, d1, cost)
        assert np.array_equal(cost[d0:d1], sad_reference(left, right, cx, cy, half, d0, d1)), (d0, d1)
        if d1 - d0 > 8:  # the sampled rows of the look past the range, added in two passes
            kernel(left, right_rev, cx, cy, half, d0, d1, cost, 4)
            kernel(left, right_rev, cx, cy, half, d0, d1, cost, 4, 2, False)
            rows = sad_reference(left, right, cx, cy, half, d0, d1, range(0, 2 * half + 1, 2))
            assert np.array_equal(cost[d0:d1], rows), (d0, d1)


def pick_reference(cost, nd, uniqueness, subpixel):
    view = [int(c) for c in cost[:nd]]
    best_cost = min(view)
    best = view.index(best_cost)
    if best == nd - 1:
        return np.inf
    rest = [c for d, c in enumerate(view) if abs(d - best) > 1]
    second = min(rest) if rest else np.inf
    if second * 100.0 <= best_cost * (100.0 + uniqueness):
        return np.nan
    value = float(best)
    if subpixel == 1 and 0 < best < nd - 1:
        cm, cp = view[best - 1], view[best + 1]
        slope = max(cm, cp) - best_cost
        if slope > 0:
            value += 0.5 * (cm - cp) / slope
    return value


@pytest.mark.parametrize("dtype", [np.uint16, np.uint32])
def test_the_pick_is_the_first_minimum_of_a_plain_scan(dtype):
    rng = np.random.default_rng(5)
    for k in range(400):
        nd = int(rng.choice([3, 4, 5, 17, 64, 159, 160, 300]))
        cost = rng.integers(800, 1000 if k % 3 else 802, nd + 40).astype(dtype)  # ties in a third
        if k % 2:
            cost[rng.integers(0, nd, 2)] = rng.integers(100, 120)
        if dtype == np.uint32 and k % 5 == 0:
            cost[:nd] += np.uint32(200000)  # costs past 16 bits
        got, want = _pick(cost, nd, 10.0, 1), pick_reference(cost, nd, 10.0, 1)
        assert got == want or (np.isnan(got) and np.isnan(want)), (k, nd, got, want)


def fill_reference(grid):
    """Ring by ring: every NaN block with a valid 8-neighbour takes their mean (float64 sum, in
    row order), all of a ring from the grid the ring before left."""
    grid = grid.copy()
    if np.isnan(grid).all():
        return None
    while np.isnan(grid).any():
        before = grid.copy()
        for by, bx in zip(*np.nonzero(np.isnan(before))):
            near = [float(v) for v in before[max(by - 1, 0) : by + 2, max(bx - 1, 0) : bx + 2].ravel()]
            near = [v for v in near if not np.isnan(v)]
            if near:
                total = 0.0
                for v in near:
                    total += v
                grid[by, bx] = np.float32(total / len(near))
    return grid


def test_the_grid_fill_visits_only_the_missing_blocks_and_fills_as_ring_by_ring():
    rng = np.random.default_rng(11)
    for k in range(300):
        shape = tuple(int(n) for n in rng.integers(1, 25, 2))
        grid = rng.normal(50.0, 20.0, shape).astype(np.float32)
        grid[rng.random(shape) < rng.random()] = np.nan
        if k % 10 == 0:
            grid[:, : shape[1] // 2] = np.nan  # a wide unmatched strip: many rings
        want = fill_reference(grid)
        got = grid.copy()
        assert _fill_grid(got) == (want is not None)
        assert np.array_equal(got, grid if want is None else want, equal_nan=True), k


@pytest.mark.parametrize("seed", range(4))
def test_the_rows_costs_are_the_one_window_at_a_time_oracles_bit_for_bit(seed):
    from service.stereo.kernels import _row_offset_costs
    from tests.oracles.rows_reference import row_offset_costs_reference

    rng = np.random.default_rng(seed)
    shape = (240, 320)
    grey = cv2.GaussianBlur(rng.integers(0, 256, shape, dtype=np.uint8), (5, 5), 1.0)
    left = grey.astype(np.float32)
    whole = np.roll(grey, (1, -7), axis=(0, 1)).astype(np.float32)  # whole levels (the first pass)
    moved = cv2.warpAffine(whole, np.float32([[1, 0, 0], [0, 1, -0.37]]), shape[::-1], flags=cv2.INTER_LINEAR)
    n = 64
    half, radius = (6, 3) if seed % 2 == 0 else (2, 1 + seed)
    # block centres anywhere the left window fits, some whose right windows leave the view (+inf)
    cys = rng.integers(half, shape[0] - half, n).astype(np.int64)
    cxs = rng.integers(half, shape[1] - half, n).astype(np.int64)
    ds = rng.integers(0, 40, n).astype(np.int64)
    for right in (whole, moved):
        got = np.empty((n, 2 * radius + 1))
        want = np.empty((n, 2 * radius + 1))
        _row_offset_costs(left, right, cys, cxs, ds, half, radius, got)
        row_offset_costs_reference(left, right, cys, cxs, ds, half, radius, want)
        assert np.isinf(want).any() and np.isfinite(want).any()
        assert got.tobytes() == want.tobytes()
