"""Temporal CBMA (`service.stereo.temporal`) against the single-pair matcher on rendered sequences
(textured boards before a wall): forward motion, turning, boards entering the view at 0.4-2 m, a
sudden cut; per-pair bad pixels against the renderer's true disparity, entering objects measured
in their first pair, no block the single-pair matcher measures lost; and dataset pairs of
../shared/data (Middlebury teddy, ETH3D playground, KITTI 2012) made sequences: the same pair
with fresh camera noise, then its crop moving a pixel a pair."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.sim.render import board_facing, stereo_rig
from service.stereo import evaluation
from service.stereo.matcher import cbma_stages
from service.stereo.temporal import TemporalState
from tests.conftest import shared_path
from tests.support import scene_cache

F_PX, BASELINE_CM, NDISP = 293.0, 16.0, 160  # the demo's rig and search range
HOT = dict(max_disparity=NDISP, window=13, keep=False, refine=False)  # the daemon's per-pair call


def true_disparity(camera, primitives) -> np.ndarray:
    """f·B/z of the nearest surface along each pixel's ray (NaN: nothing hit)."""
    dirs = camera.rays().reshape(-1, 3)
    nearest = np.full(len(dirs), np.inf)
    for prim in primitives:
        nearest = np.minimum(nearest, prim.intersect(camera.position_cm, dirs))
    z = nearest * (dirs @ camera.world_to_camera[2])  # depth along the optical axis
    d = F_PX * BASELINE_CM / z
    return np.where(np.isfinite(d), d, np.nan).reshape(camera.height, camera.width).astype(np.float32)


def frame(cams, primitives, rng):
    """Grey views with camera noise (σ 2) and the left view's true disparity."""
    views = []
    for cam in cams:
        grey = scene_cache.render(cam, primitives, supersample=1).mean(axis=2)  # rendered once
        views.append(np.clip(grey + rng.normal(0.0, 2.0, grey.shape), 0, 255).astype(np.uint8))
    return views[0], views[1], true_disparity(cams[0], primitives)


def rig(*, forward_cm=0.0, yaw_deg=0.0):
    cams = stereo_rig(f_px=F_PX, baseline_cm=BASELINE_CM, camera_height_cm=30.0, pitch_deg=15.0, yaw_deg=yaw_deg)
    shift = np.array([0.0, forward_cm, 0.0])
    return tuple(dataclasses.replace(c, position_cm=c.position_cm + shift) for c in cams)


def wall(seed):
    """A textured wall 4 m ahead filling the view (the rendered floor's fine texture aliases at
    one ray a pixel: unmatchable for any matcher, so no reference)."""
    return board_facing(rig()[0], 400.0, (1200.0, 900.0), seed=seed, texel_cm=1.0)


def boards(cams, seed, depths=(120.0, 250.0)):
    return [
        board_facing(
            cams[0], depth, (60.0, 40.0), offset_cm=(-50.0 + 60.0 * k, -10.0), seed=seed + k, texel_cm=depth / 100.0
        )
        for k, depth in enumerate(depths)
    ]


def sequence(kind: str, n: int = 8):
    """(left, right, truth, entering-object mask or None) per pair."""
    rng = np.random.default_rng(7)
    out = []
    for k in range(n):
        if kind == "forward":  # 3 cm a pair: 0.9 m/s at 30 fps
            cams = rig(forward_cm=3.0 * k)
            scene = [wall(1), *boards(rig(), 10)]
        elif kind == "turning":  # 1° a pair: 30°/s
            cams = rig(yaw_deg=1.0 * k)
            scene = [wall(2), *boards(rig(), 20)]
        elif kind == "cut":  # another place from pair 4 on
            cams = rig()
            scene = [wall(3), *boards(cams, 30)] if k < 4 else [wall(4), *boards(cams, 40, (90.0, 180.0))]
        else:  # boards entering at 0.4, 1 and 2 m at pair 4
            cams = rig()
            scene = [wall(5), *boards(cams, 50, (300.0,))]
        entering = None
        if kind == "entering" and k >= 4:
            new = [
                board_facing(cams[0], depth, (14.0 * depth / 100.0 + 6.0, 12.0 * depth / 100.0 + 5.0),
                             offset_cm=(x * depth / 100.0, y * depth / 100.0), seed=60 + j,
                             texel_cm=1.5 * depth / 100.0)
                for j, (depth, x, y) in enumerate(((40.0, 27.3, -5.0), (100.0, -3.0, 25.0), (200.0, -37.5, -5.0)))
            ]  # fmt: skip
            scene = scene + new
            entering = new
        left, right, truth = frame(cams, scene, rng)
        if entering is not None:  # each new board where it is seen (not behind another)
            entering = [np.abs(truth - true_disparity(cams[0], [b])) < 0.01 for b in entering]
        out.append((left, right, truth, entering))
    return out


def bad_percent(disparity, truth) -> float:
    valid = np.isfinite(truth) & (truth < NDISP - 2)
    est = np.where(np.isfinite(disparity), disparity, -100.0)  # unknown counts as bad
    return 100.0 * float(np.mean(np.abs(est[valid] - truth[valid]) > 1.0))


@pytest.fixture(scope="module", params=["forward", "turning", "entering", "cut"])
def seq(request):
    return request.param, sequence(request.param)


def test_temporal_bad_pixels_stay_within_half_a_point_of_the_single_pair_matcher(seq):
    kind, pairs = seq
    state = TemporalState()
    for k, (left, right, truth, _) in enumerate(pairs):
        single = bad_percent(cbma_stages(left, right, **HOT).disparity, truth)
        temporal = bad_percent(cbma_stages(left, right, temporal=state, **HOT).disparity, truth)
        assert temporal <= single + 0.5, (kind, k, temporal, single, state.counts)
    assert state.counts["narrow"] > 0 or kind in ("forward", "turning")  # a still view is searched narrowly


def measured(result) -> np.ndarray:
    """Bool block grid: the blocks a run measured (a disparity or too close)."""
    return np.isfinite(result.filtered) | result.near


def test_no_block_the_single_pair_matcher_measures_is_lost(seq):
    kind, pairs = seq
    state = TemporalState()
    for k, (left, right, _, _) in enumerate(pairs):
        single = measured(cbma_stages(left, right, **HOT))
        temporal = measured(cbma_stages(left, right, temporal=state, **HOT))
        assert not np.any(single & ~temporal), (kind, k, int(np.sum(single & ~temporal)), state.counts)


@pytest.mark.shared
@pytest.mark.parametrize("scene", ["middlebury/teddy", "eth3d/playground", "kitti/2012-000000_10"])
def test_a_dataset_pair_made_a_sequence_matches_as_the_single_pair_matcher(scene):
    """Four pairs of the same 320×240 crop with fresh noise (σ 2: the narrow search), then four
    with the crop moved 1 px right and down a pair (every textured cell changes)."""
    data = evaluation.load_scene(shared_path(scene))
    rng = np.random.default_rng(3)
    h, w = data.left.shape
    x0, y0 = (w - 320) // 2, (h - 240) // 2
    ndisp = max(64, data.max_disparity + 4)
    hot = dict(HOT, max_disparity=ndisp)
    state = TemporalState()
    for k in range(8):
        dx = dy = max(0, k - 3)
        crop = np.s_[y0 + dy : y0 + dy + 240, x0 + dx : x0 + dx + 320]
        noisy = [v[crop] + rng.normal(0.0, 2.0, (240, 320)) for v in (data.left, data.right)]
        left, right = (np.clip(v, 0, 255).astype(np.uint8) for v in noisy)
        single = cbma_stages(left, right, **hot)
        temporal = cbma_stages(left, right, temporal=state, **hot)
        truth, mask = data.truth[crop], data.mask[crop]
        bad = [evaluation.metrics(r.disparity, truth, mask, bad_px=data.bad_px)["bad1"] for r in (single, temporal)]
        assert bad[1] <= bad[0] + 0.5, (scene, k, bad, state.counts)
        assert not np.any(measured(single) & ~measured(temporal)), (scene, k, state.counts)
    assert state.counts["narrow"] > 100, state.counts  # the still pairs were searched narrowly


def test_every_entering_object_is_measured_in_its_first_pair():
    pairs = sequence("entering")
    state = TemporalState()
    for k, (left, right, truth, entering) in enumerate(pairs):
        result = cbma_stages(left, right, temporal=state, **HOT)
        if k < 4:
            continue
        single = cbma_stages(left, right, **HOT)
        for mask, depth in zip(entering, (40.0, 100.0, 200.0)):
            d_true = F_PX * BASELINE_CM / depth
            got = result.disparity[mask]
            ok = np.isfinite(got) & (np.abs(got - truth[mask]) <= 1.0)
            ok_single = np.isfinite(single.disparity[mask]) & (np.abs(single.disparity[mask] - truth[mask]) <= 1.0)
            assert ok.mean() >= ok_single.mean() - 0.02, (k, depth, ok.mean(), ok_single.mean())
            assert ok.mean() > 0.4 and abs(np.nanmedian(got) - d_true) < 1.5, (k, depth, ok.mean())
    assert state.counts["narrow"] > 0 and state.counts["full"] > 0


def test_a_still_view_is_searched_narrowly_and_the_state_resets():
    pairs = sequence("cut")[:4]
    state = TemporalState(full_every=100)
    for left, right, _, _ in pairs:
        cbma_stages(left, right, temporal=state, **HOT)
    counts = state.counts
    assert counts["narrow"] > 2 * counts["fallback"] and counts["narrow"] > 100
    state.reset()
    before = state.counts["full"]
    cbma_stages(pairs[0][0], pairs[0][1], temporal=state, **HOT)
    assert state.counts["full"] > before  # the first pair after a reset: a full search
    with pytest.raises(ValueError, match="full_every"):
        TemporalState(full_every=0)


def test_the_daemon_matches_temporally_when_switched_on():
    from service.core.config import load_config
    from service.daemon.assemble import processor_settings

    on = processor_settings(load_config(None, ["stereo.temporal=true"]), 64)
    off = processor_settings(load_config(None, []), 64)  # the default (README: why)
    assert on.temporal is True and off.temporal is False
    from service.calib.calibration import ideal_calibration
    from service.daemon.processor import FrameProcessor

    calibration = ideal_calibration(f_px=F_PX, baseline_cm=BASELINE_CM, width=320, height=240)
    assert isinstance(FrameProcessor(calibration, **on.kwargs()).temporal, TemporalState)
    assert FrameProcessor(calibration, **off.kwargs()).temporal is None
    assert FrameProcessor(calibration).temporal is None  # a bare processor: single pairs, as before
