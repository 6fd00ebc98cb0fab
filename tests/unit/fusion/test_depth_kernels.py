"""`service.fusion.depth.measure_roi`'s helpers against the numpy calls they replace, exactly."""

from __future__ import annotations

import math

import numpy as np


def test_measure_roi_helpers_equal_numpy():
    """`measure_roi`'s band counts (`fusion.kernels.band_counts`) and medians of sorted arrays
    (`depth._sorted_median`) give exactly numpy's searchsorted differences and np.median."""
    from service.fusion import depth as depth_mod
    from service.fusion.kernels import band_counts

    rng = np.random.default_rng(21)
    for trial in range(300):
        values = np.sort(rng.normal(rng.uniform(1, 100), rng.uniform(0.01, 20), int(rng.integers(1, 400))))
        values = values.astype(np.float32)
        if trial % 3 == 0:
            values = np.round(values)  # ties
        centres = rng.choice(values, int(rng.integers(1, 60)))
        if trial % 2 == 0:
            centres.sort()
        half = np.maximum(1.0, rng.uniform(0.001, 0.5) * centres).astype(np.float32)
        lo, hi = centres - half, centres + half
        expected = np.searchsorted(values, hi, side="right") - np.searchsorted(values, lo, side="left")
        np.testing.assert_array_equal(band_counts(values, lo, hi), expected)
        median = np.median(values)
        assert depth_mod._sorted_median(values) == float(median)
        got = depth_mod._sorted_median(values, scalar=True)
        assert type(got) is type(median) and got == median
    assert math.isnan(depth_mod._sorted_median(np.zeros(0, np.float32)))
