"""The simulated robot turning now and then, its right camera a skew after the left (service/sim/turning.py).

Known answers: the turned views against direct ray casts of the turned rig; the schedule's yaw and
rate against each other; the truth in the turned frame keeps its distances; a still rig is
exactly the rig of before (same frames, same store keys); the source stamps each view at its own
capture time; through the daemon's processor the turning sim's balls measure as standing still.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.core.model import TruthObject
from service.sim import render
from service.sim.rig import SimRig
from service.sim.source import SimSource
from service.sim.turning import TurnedViews, TurnSchedule, turned_truth


def test_the_schedule_wiggles_now_and_then_and_its_rate_is_the_yaws_derivative():
    s = TurnSchedule(2.5)
    assert s.yaw(0.0) == s.yaw(1.9) == s.rate(1.0) == 0.0  # still before the first episode
    assert s.yaw(2.0 + s.episode_s) == pytest.approx(0.0, abs=1e-12)  # back at 0 after each
    assert s.yaw(5.0) == 0.0 and s.rate(5.0) == 0.0
    ts = np.linspace(2.0, 2.0 + s.episode_s, 401)
    yaws = np.array([s.yaw(t) for t in ts])
    assert np.abs(yaws).max() == pytest.approx(s.max_yaw_rad, rel=1e-3)
    assert s.max_yaw_rad == pytest.approx(2.5 * 0.5 / (2 * math.pi))
    rates = np.array([s.rate(t) for t in ts[1:-1]])
    numeric = (yaws[2:] - yaws[:-2]) / (ts[2] - ts[0])
    assert np.allclose(rates, numeric, atol=0.01)
    assert max(rates) == pytest.approx(2.5, rel=1e-3)
    assert s.yaw(8.0 + 0.125) == pytest.approx(s.yaw(2.0 + 0.125))  # every 6 s
    with pytest.raises(ValueError):
        TurnSchedule(-1.0)


def test_turned_views_are_the_turned_rigs_ray_casts():
    """Left and right views of a floor-only scene from the rig turned by ±0.15 rad: the homography
    of the wide render against a direct ray cast of `stereo_rig(yaw_deg=…)`."""
    left, right = render.stereo_rig(f_px=300.0, baseline_cm=12.0, camera_height_cm=40.0, pitch_deg=20.0)
    floor = [render.Floor(style="carpet", seed=3)]
    views = TurnedViews((left, right), floor, max_yaw_rad=0.2, supersample=1, blur_sigma=0.7, contact_shadows=0.0)
    for yaw in (0.15, -0.15):
        direct = render.stereo_rig(
            f_px=300.0, baseline_cm=12.0, camera_height_cm=40.0, pitch_deg=20.0, yaw_deg=math.degrees(yaw)
        )
        for k in (0, 1):
            cam = views.camera(k, yaw)
            assert np.allclose(cam.position_cm, direct[k].position_cm)
            assert np.allclose(cam.world_to_camera, direct[k].world_to_camera)
            got = views.render(k, yaw, []).astype(float)
            want = render.render(direct[k], floor, supersample=1).astype(float)
            want = cv2.GaussianBlur(want, (0, 0), 0.7)
            # the same texture in the same place: differences are the resampling's, not a shift
            assert np.mean(np.abs(got - want)) < 6.0, (yaw, k, np.mean(np.abs(got - want)))
            shifted = np.mean(np.abs(got[:, 2:] - want[:, :-2]))
            assert np.mean(np.abs(got - want)) < 0.6 * shifted


def test_the_truth_turns_with_the_rig_and_keeps_its_distances():
    truth = (TruthObject(1, "ball", 2.0, 0.0, 200.0, 10.0),)
    (t,) = turned_truth(truth, 0.1)  # turned left: a ball straight ahead is now to the right
    assert (
        t.distance_m == 2.0
        and t.x_cm == pytest.approx(200 * math.sin(0.1))
        and t.y_cm == pytest.approx(200 * math.cos(0.1))
    )


@pytest.mark.slow
def test_a_still_rig_is_the_rig_of_before_and_a_turning_one_stamps_each_view():
    still = SimRig(supersample=1, balls=1)
    assert "turn_rate_rad_s" not in still.frames_key and still.schedule is None and still.skew_ns == 0
    assert still.yaws(100) == (0.0, 0.0)
    turning = SimRig(supersample=1, balls=1, turn_rate_rad_s=2.5, skew_ms=-8.0)
    assert '"skew_ms": -8.0' in turning.frames_key
    for a, b in zip(still.pair(10)[:2], turning.pair(10)[:2]):  # before the first turn: the same views
        assert np.array_equal(a, b)
    k = round(2.125 * turning.fps)  # a quarter period into the first wiggle: turning fastest... and
    yl, yr = turning.yaws(k)
    assert yl != 0.0 and yr != yl
    left, right, truth = turning.pair(k)
    assert left.shape == (240, 320, 3) and not np.array_equal(left, still.pair(k)[0])
    assert truth[0].distance_m == still.truth(k)[0].distance_m
    source = SimSource(turning, fps=0)
    try:
        pairs = [source.read(5.0) for _ in range(3)]
    finally:
        source.close()
    for p in pairs:
        assert p.skew_ns == -8_000_000 and p.right_ns - p.left_ns == -8_000_000 and p.stamp_ns == p.left_ns
    assert pairs[1].left_ns - pairs[0].left_ns == round(1e9 / 30)  # the scene's times, not the replay's
    assert source.status()["skew_ms"] == -8.0
