"""Temporal CBMA: at 30 fps consecutive pairs differ little, so a block the previous pair
matched is searched near its disparity there (and its neighbours') instead of over the whole range.

`TemporalState` holds the previous pair (its grey views, the block grid, each block's cost) and
plans each pair's search (`service.stereo.matcher.cbma_stages` with ``temporal=``): the full search
(`sad_kernels._cbma_blocks`, the single-pair matcher with its look past the range) on the first
pair, every ``full_every`` pairs, on a pair whose left view changed in more than ``mostly`` of its
cells (a turn, a cut: the plan would only cost), and per block where it was unmatched or too close
in the previous pair (so nothing the single-pair matcher measures is lost: an unmatched block is
not kept unmatched), where either view changed (over the block's cell, its window: the mean
absolute difference above ``change`` grey levels or a pixel's above ``peak``; a new object is
measured in the first pair it appears in), and where the narrow search cannot tell or its cost rose
(`temporal_kernels._temporal_blocks`); elsewhere the interval the block's and its neighbours'
previous disparities span ± ``margin`` px, for a block on a surface with its neighbours (at least
``support`` of the eight within ``margin`` of it before; a lone match may be a wrong one, which the
narrow search would keep over pairs where the single-pair matcher's errors come and go: without
this, a phantom obstacle on an empty floor of tests/unit/daemon/test_floor_obstacles.py). Blocks
the full search leaves unmatched whatever the costs (no Canny edge in the cell, outside the image)
are left so without a search.
Single-pair calls (``ranging disparity``, ``evaluate``) have no state.
"""

from __future__ import annotations

import numpy as np

from service.stereo.temporal_kernels import _changed_cells, _merge_full, _temporal_blocks

COUNTS = ("full", "narrow", "kept", "fallback")
MIN_SPAN = 16  # disparities a narrow search covers at least (one SIMD pass of the SAD kernel)


class TemporalState:
    """The previous pair's matching, for the next pair's narrow search (see the module docstring).

    ``counts``: blocks searched in full, narrowly (fallbacks included), kept unmatched, and
    narrow searches that fell back to the full one, since the start.
    """

    def __init__(
        self,
        *,
        full_every: int = 15,
        change: float = 6.0,
        peak: int = 40,
        margin: int = 2,
        poor_ratio: float = 1.5,
        mostly: float = 0.5,
        support: int = 2,
    ) -> None:
        if isinstance(full_every, bool) or not isinstance(full_every, (int, np.integer)) or full_every < 1:
            raise ValueError(f"full_every must be an integer >= 1 (pairs), got {full_every!r}")
        if not change > 0 or not poor_ratio >= 1 or not isinstance(margin, (int, np.integer)) or margin < 1:
            raise ValueError(
                f"change must be > 0, margin an integer >= 1, poor_ratio >= 1: {change}, {margin}, {poor_ratio}"
            )
        self.full_every, self.change, self.margin, self.poor_ratio = (
            int(full_every),
            float(change),
            int(margin),
            float(poor_ratio),
        )
        if not 0 <= mostly <= 1:
            raise ValueError(f"mostly must be a fraction in [0, 1], got {mostly!r}")
        self.mostly = float(mostly)
        if isinstance(support, bool) or not isinstance(support, (int, np.integer)) or not 0 <= support <= 8:
            raise ValueError(f"support must be an integer in 0..8 (neighbours), got {support!r}")
        self.support = int(support)
        self.peak = np.uint8(min(255, max(1, int(peak))))
        self._counts = np.zeros(len(COUNTS), np.int64)
        self._sums = None
        self.reset()

    @property
    def counts(self) -> dict:
        return dict(zip(COUNTS, self._counts.tolist()))

    def reset(self) -> None:
        """Forget the previous pair (the next one is searched in full)."""
        self.key = None
        self.left = self.right = self.grid = self.cost = None
        self.since_full = 0

    def _changed(self, now, before, step: int, nby: int, nbx: int, stop: int | None = None):
        """Bool (nby, nbx): the cells that changed (`temporal_kernels._changed_cells`); None when
        more than ``stop`` did."""
        if self._sums is None or self._sums.size < nbx * step:
            self._sums, self._peaks = np.empty(nbx * step, np.uint16), np.empty(nbx * step, np.uint8)
        out = np.empty((nby, nbx), np.bool_)
        limit = nby * nbx if stop is None else stop
        count = _changed_cells(now, before, step, self.change, self.peak, limit, self._sums, self._peaks, out)
        return None if count > limit else out

    def match(
        self,
        grey,
        views,
        right_rev,
        half_of,
        step,
        ndisp,
        full_search,
        *,
        edges,
        min_edges,
        uniqueness,
        subpixel,
        narrow,
        cost,
        out,
    ):
        """This pair's block grid into ``out`` (NaN no match, +inf too close).

        ``grey``: the grey (left, right) views (change detection); ``views``: the cost views the
        kernels match; ``full_search(halves, out)``: the single-pair search of the blocks whose
        half window in ``halves`` is > 0.
        """
        nby, nbx = out.shape
        key = (grey[0].shape, ndisp, step, half_of.tobytes())
        changed_l = moved = None
        if self.key == key and self.since_full + 1 < self.full_every:
            changed_l = self._changed(grey[0], self.left, step, nby, nbx, int(self.mostly * nby * nbx))
            moved = changed_l is None  # a turn, a cut: the full search, without the plan's cost
        if changed_l is None:
            full_search(half_of, out)
            self._counts[0] += int(np.count_nonzero(half_of > 0))
            self.since_full = 0
            self.cost = np.full((nby, nbx), np.nan, np.float32)
            full_halves = half_of
        else:
            self.since_full += 1
            changed_r = self._changed(grey[1], self.right, step, nby, nbx)
            full_halves = np.empty_like(half_of)
            out_cost = np.empty((nby, nbx), np.float32)
            _temporal_blocks(
                views[0], right_rev, half_of, step, ndisp, self.grid, self.cost, changed_l, changed_r,
                edges, min_edges, self.margin, self.poor_ratio, self.support, MIN_SPAN,
                uniqueness, subpixel, narrow, cost, out, out_cost, full_halves,
                self._counts,
            )  # fmt: skip
            self.cost = out_cost
            if full_halves.any():
                full_out = np.empty((nby, nbx), np.float32)
                full_search(full_halves, full_out)
            else:
                full_out = out
        if not moved:  # else no costs kept: the next pair searches in full where it has none (a turn goes on)
            if full_halves is half_of:
                full_out = out.copy()
            _merge_full(views[0], right_rev, step, full_halves, full_out, narrow, cost, out, self.cost)
        self.grid = out.copy()
        if self.left is None or self.left.shape != grey[0].shape:
            self.left, self.right = np.empty_like(grey[0]), np.empty_like(grey[1])
        np.copyto(self.left, grey[0])
        np.copyto(self.right, grey[1])
        self.key = key
