"""`service.daemon.obstacles.grid_points_and_below`: one pass over the blocks gives exactly
`grid_points` and `below_band` (every field, bit for bit)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.core.geometry import RigGeometry
from service.daemon import obstacles

SHAPE = (240, 320)


def _same(a, b) -> None:
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), field.name


@pytest.mark.parametrize("min_height_m", [0.05, 0.0, 0.3])
def test_the_split_pass_equals_the_two_calls(min_height_m):
    rng = np.random.default_rng(5)
    settings = obstacles.ObstacleSettings(min_height_m=min_height_m, max_height_m=1.5)
    counts = np.zeros(2, int)
    for geometry in (
        RigGeometry(293.0, 159.5, 119.5, 12.0, 38.0, 14.0, 0.0),
        RigGeometry(300.0, 160.0, 120.0, 7.0, 25.0, 24.0, 2.0),
    ):
        gy, gx = np.mgrid[0:18, 0:24]
        pu = (6 + 13 * gx).ravel().astype(np.float32)
        pv = (6 + 13 * gy).ravel().astype(np.float32)
        floor = obstacles.floor_disparity_at(geometry, pu, pv).astype(np.float32)
        for _ in range(5):
            pd = (floor + rng.choice([0.0, 0.5, 2.0, 6.0, 15.0], pu.size) + rng.normal(0, 0.3, pu.size)).astype(
                np.float32
            )
            pd[rng.random(pu.size) < 0.1] = np.nan
            want = (
                obstacles.grid_points(pu, pv, pd, geometry, SHAPE, settings),
                obstacles.below_band(pu, pv, pd, geometry, SHAPE, settings) if min_height_m > 0 else None,
            )
            if min_height_m <= 0:
                with pytest.raises(ValueError):
                    obstacles.grid_points_and_below(pu, pv, pd, geometry, SHAPE, settings)
                continue
            got = obstacles.grid_points_and_below(pu, pv, pd, geometry, SHAPE, settings)
            counts += np.array([want[0].count, want[1].count])
            _same(got[0], want[0])
            _same(got[1], want[1])
    assert min_height_m <= 0 or counts.all()  # both sets held points
