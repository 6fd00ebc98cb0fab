"""`service.fusion.sectors.sector_scan_spans`: the sector scan with spans in one compiled pass gives
`sector_scan`'s distances bit for bit (measured, clear, too close, unknown), on random points,
spans, groups, objects, seen and too-close bearings; a bad object bearing takes `sector_scan`'s error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.fusion import sectors


def _case(rng):
    n = int(rng.integers(0, 300))
    X = rng.normal(0.0, 80.0, n)
    Y = rng.uniform(-20.0, 600.0, n)
    bearing = np.arctan2(X, Y)
    half = rng.uniform(0.0, 0.08, n)
    ends = np.concatenate((bearing - half, bearing + half))
    if n and rng.random() < 0.5:  # either end first
        ends = np.concatenate((ends[n:], ends[:n]))
    groups = rng.integers(0, max(1, n // 10 + 1), n).astype(np.int64)
    extra = [(float(rng.uniform(20, 700)), float(rng.uniform(-1.2, 1.2))) for _ in range(rng.integers(0, 4))]
    if rng.random() < 0.3:
        extra.append((math.inf, 0.1))
    seen = rng.uniform(-0.9, 0.9, int(rng.integers(0, 400))) if rng.random() < 0.8 else None
    near = rng.uniform(-0.9, 0.9, int(rng.integers(0, 30))) if rng.random() < 0.4 else None
    return X, Y, ends, groups, extra, seen, near


def test_the_fused_scan_is_sector_scan_bit_for_bit():
    rng = np.random.default_rng(16)
    kinds = set()
    for _ in range(400):
        X, Y, ends, groups, extra, seen, near = _case(rng)
        count = int(rng.integers(1, 24))
        layout = dict(first_bearing_rad=-0.6, step_rad=1.2 / count, count=count, max_distance_cm=500.0)
        n = X.size
        want = sectors.sector_scan(
            X, Y, **layout, extra=extra, too_close_bearings=near, seen_bearings=seen,
            spans_rad=(ends[:n], ends[n:]), groups=groups,
        )  # fmt: skip
        got = sectors.sector_scan_spans(
            X, Y, ends, groups, **layout, extra=extra, too_close_bearings=near, seen_bearings=seen
        )
        assert (got.first_bearing_rad, got.step_rad) == (want.first_bearing_rad, want.step_rad)
        assert got.distances_cm.dtype == want.distances_cm.dtype
        assert np.array_equal(got.distances_cm, want.distances_cm, equal_nan=True)
        d = want.distances_cm
        kinds |= {"nan"} if np.isnan(d).any() else set()
        kinds |= {"clear"} if np.isposinf(d).any() else set()
        kinds |= {"near"} if np.isneginf(d).any() else set()
        kinds |= {"measured"} if np.isfinite(d).any() else set()
    assert kinds == {"nan", "clear", "near", "measured"}


def test_a_bad_object_bearing_or_layout_fails_as_sector_scan_does():
    X, Y = np.array([10.0, 12.0]), np.array([100.0, 101.0])
    ends = np.array([0.0, 0.01, 0.1, 0.12])
    groups = np.zeros(2, np.int64)
    layout = dict(first_bearing_rad=-0.5, step_rad=0.1, count=10, max_distance_cm=500.0)
    with pytest.raises(ValueError):
        sectors.sector_scan_spans(X, Y, ends, groups, **layout, extra=[(100.0, math.nan)])
    with pytest.raises(ValueError, match="step_rad"):
        sectors.sector_scan_spans(X, Y, ends, groups, **{**layout, "step_rad": 0.0})
    with pytest.raises(ValueError, match="non-negative"):
        sectors.sector_scan_spans(X, Y, ends, -groups - 1, **layout)
