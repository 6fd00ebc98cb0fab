"""`service.daemon.health.percentile` (the status's latency and skew) is numpy's percentile to the bit."""

from __future__ import annotations

import math

import numpy as np

from service.daemon.health import percentile


def test_the_status_percentiles_equal_numpys_bit_for_bit():
    rng = np.random.default_rng(20)
    for trial in range(3000):
        n = int(rng.integers(1, 80))
        kind = trial % 4
        if kind == 0:  # latencies, ms
            values = list(rng.gamma(2.0, 1.7, n))
        elif kind == 1:  # skews (ms) from integer ns, repeated values
            values = [int(x) / 1e6 for x in rng.integers(-3, 4, n) * 1_000_000]
        elif kind == 2:  # ints, as a list of a window's counts
            values = [int(x) for x in rng.integers(0, 9, n)]
        else:  # wide range
            values = list(rng.normal(0, 1, n) * 10.0 ** rng.integers(-6, 7, n))
        for q in (50, 95, 0, 100, 5, 99.9, float(rng.uniform(0, 100))):
            expected = float(np.percentile(np.asarray(values, np.float64), q))
            got = percentile(values, q)
            assert type(got) is float
            assert got == expected or (math.isnan(got) and math.isnan(expected)), (values, q, got, expected)


def test_none_without_values_and_nan_with_a_nan():
    assert percentile([], 50) is None
    assert math.isnan(percentile([1.0, float("nan"), 2.0], 50))
    assert math.isnan(float(np.percentile([1.0, float("nan"), 2.0], 50)))
