"""A ball's centre from its outlines (`service.fusion.estimate._sphere_depth`), against the exact
pinhole image of a sphere: the outline is the conic (p·C)² = |p|²(|C|² − R²), p = (u − cx, v − cy, f)."""

from __future__ import annotations

import math

import numpy as np

from service.core.model import Detection
from service.fusion import estimate as fusion


def _outline_centre(centre, radius, f):
    """Image centre (px from the principal point) and mean semi-axis of a sphere's outline (exact)."""
    x, y, z = centre
    k = x * x + y * y + z * z - radius * radius
    a, b, c = x * x - k, x * y, y * y - k  # (u x + v y + f z)² − k (u² + v² + f²) = 0
    m = np.array([[a, b], [b, c]])
    uc, vc = np.linalg.solve(m, -f * z * np.array([x, y]))
    const = (f * z) ** 2 - k * f * f + f * z * (x * uc + y * vc)  # the conic about its centre: −(q·M·q) = const
    axes = np.sqrt(const / -np.linalg.eigvalsh(m))
    return uc, vc, float(np.sqrt(axes.prod()))


def test_the_centre_depth_from_the_outlines_disparity_is_exact():
    rng = np.random.default_rng(31)
    ratios = []
    f, baseline = 586.0, 16.0
    for trial in range(300):
        radius = float(rng.uniform(2.0, 15.0))
        z = float(rng.uniform(4.0 * radius, 120.0 * radius))
        centre = (float(rng.uniform(-0.4, 0.4) * z), float(rng.uniform(-0.3, 0.3) * z), z)
        ul, vl, r_px = _outline_centre(centre, radius, f)
        ur, _, _ = _outline_centre((centre[0] - baseline, centre[1], z), radius, f)
        det = Detection(label="ball", bbox=(0, 0, 1, 1), u=ul + 160.0, v=vl + 120.0, contact_v=vl + 120.0 + r_px)
        known = trial % 2 == 0
        inputs = fusion.ObjectInputs(det, radius_cm=radius if known else None, disparity_px=ul - ur, sigma_d_px=0.2)
        est = fusion.estimate_object(
            inputs, object_id=trial, geometry=None, focal_px=f, baseline_cm=baseline, cx=160.0, cy=120.0
        )
        truth = math.hypot(centre[2], centre[0])  # no geometry: forward = z, lateral = x
        uncorrected = math.hypot(f * baseline / (ul - ur), centre[0])
        if known:  # exact but for rounding
            assert abs(est.stereo_m * 100.0 - truth) <= 1e-9 * truth
        else:  # from the outline's image radius (its mean semi-axis): most of the bias removed
            ratios.append(abs(est.stereo_m * 100.0 - truth) / abs(uncorrected - truth))
        assert uncorrected < truth  # what the outlines alone give: short
    assert max(ratios) <= 0.2 and np.median(ratios) <= 0.05
