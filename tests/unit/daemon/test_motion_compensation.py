"""The daemon's motion compensation (issue 18): `FrameProcessor` with ``[motion]`` on renders of a
rig turning in place, its right camera a skew apart (tests/support/turning_scenes.py).

- Standing still, or the views taken together, or ``source = "off"``: the processor's outputs are
  bit-identical to a processor without motion compensation.
- Turning at 1.2 and 2.5 rad/s with the views 12 ms apart (both signs; the right view through a
  second webcam's exposure on half the cases): the issue's targets on a reduced set (two rigs, two
  layouts): boxes found ≥ 95 %, distance median ≤ 3 %, p90 ≤ 8 %; balls median ≤ 2 %, p90 ≤ 5 %.
  Without compensation the same pairs are far off (the test would notice a no-op).
- A pair whose motion is not known (the first, after a blank view) is flagged, never silently off.
bench/bench_motion.py measures the full set.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from service.core.config import load_config
from service.daemon.motion import MotionSettings
from service.wire import messages
from tests.support import daemon_scenes as ds
from tests.support import turning_scenes as ts


@functools.lru_cache(maxsize=None)
def box_case(index: int, seed: int, kind: str, yaw_rate: float, skew_s: float, exposure: bool = False):
    boxes, truth = ts.box_layout(index, seed, kind)
    pairs = ts.pairs(
        index, ts.box_primitives(boxes), yaw_rate_rad_s=yaw_rate, skew_s=skew_s, seed=seed, exposure=exposure
    )
    return pairs, truth


def run(pairs, processor):
    results = [processor.process(p) for p in pairs]
    return results[-1]


def same(a, b) -> None:
    np.testing.assert_array_equal(a.disparity, b.disparity)
    np.testing.assert_array_equal(a.block_grid, b.block_grid)
    assert a.estimates == b.estimates
    assert a.scan is not None and np.array_equal(a.scan.distances_cm, b.scan.distances_cm, equal_nan=True)


@pytest.mark.parametrize("yaw_rate, skew_s", [(0.0, 0.012), (0.0, -0.016), (2.5, 0.0)])
def test_standing_still_or_views_taken_together_are_bit_identical_to_no_compensation(yaw_rate, skew_s):
    pairs, _ = box_case(0, 101, "side", yaw_rate, skew_s)
    on, off = ts.processor(0, motion=True), ts.processor(0, motion=False)
    same(run(pairs, on), run(pairs, off))
    # nothing compensated; only the first pair, skewed with no previous view, is flagged
    assert on.motion.counts == {"compensated": 0, "flagged": int(skew_s != 0)}
    assert on.motion.last.state == ("ok" if skew_s else "unskewed")  # unskewed pairs: no estimate at all


def test_motion_off_in_the_config_gives_no_compensation():
    assert MotionSettings.from_config(load_config(overrides=["motion.source=off"]).motion) is None
    settings = MotionSettings.from_config(load_config().motion)
    assert settings == MotionSettings()  # the defaults are the documented ones
    with pytest.raises(Exception, match="motion.source"):
        load_config(overrides=["motion.source=imu"])


@pytest.mark.parametrize("skew_s", [0.012, -0.012])
def test_a_turning_robot_measures_as_standing_still_both_signs(skew_s):
    """2.5 rad/s, the views 12 ms apart either way: the box's distance as standing still."""
    pairs, truth = box_case(0, 101, "side", 2.5, skew_s)
    still, _ = box_case(0, 101, "side", 0.0, 0.0)
    proc = ts.processor(0, motion=True)
    on = run(pairs, proc)
    off = run(pairs, ts.processor(0, motion=False))
    ref = run(still, ts.processor(0, motion=False))
    e_on, e_off, e_ref = (ts.box_errors(r.estimates, truth) for r in (on, off, ref))
    assert e_ref[1] == e_ref[0] > 0
    assert e_on[1] == e_on[0] and max(e_on[2]) <= max(e_ref[2]) + 0.03, (e_on, e_ref)
    assert e_off[1] < e_off[0] or min(e_off[2]) > 0.05, e_off  # uncompensated: lost or > 5 % off
    # turning left (ω > 0) slides the scene right: a later right view (skew > 0) shows it further right
    shift = proc.motion.last.shift_px[0]
    assert np.sign(shift) == np.sign(skew_s) and abs(shift) == pytest.approx(733 * 0.012, rel=0.08)


@pytest.mark.slow
def test_turning_rigs_meet_the_issues_targets_on_a_reduced_set():
    """Rigs 0 and 1, 1.2 and 2.5 rad/s, ±12 ms, two layouts, the right view's exposure changed on
    half: boxes found ≥ 95 %, median ≤ 3 %, p90 ≤ 8 %; uncompensated median above 5 %."""
    agg = {True: [0, 0, []], False: [0, 0, []]}
    n = 0
    for index in (0, 1):
        for seed, kind in ((101, "side"), (102, "three")):
            if ts.box_layout(index, seed, kind) is None:
                continue
            for yaw_rate in (1.2, 2.5):
                for skew_s in (0.012, -0.012):
                    n += 1
                    pairs, truth = box_case(index, seed, kind, yaw_rate, skew_s, exposure=n % 2 == 0)
                    for motion in (True, False):
                        e, f, errs = ts.box_errors(run(pairs, ts.processor(index, motion=motion)).estimates, truth)
                        agg[motion][0] += e
                        agg[motion][1] += f
                        agg[motion][2] += errs
    expected, found, errs = agg[True]
    text = f"{found}/{expected} found, median {100 * np.median(errs):.2f} %, p90 {100 * np.percentile(errs, 90):.2f} %"
    assert expected >= 30, text
    assert found >= 0.95 * expected, text
    assert np.median(errs) <= 0.03 and np.percentile(errs, 90) <= 0.08, text
    _, found_off, errs_off = agg[False]
    assert found_off < 0.95 * expected or np.median(errs_off) > 0.05, (found_off, np.median(errs_off))


@pytest.mark.slow
def test_colour_balls_on_a_turning_robot():
    """Two orange balls at 0.6–2.5 m, 2.5 rad/s, ±12 ms: median ≤ 2 %, p90 ≤ 5 %, all found."""
    errs, expected, found = [], 0, 0
    for seed in (201, 202, 203):
        centres = ts.ball_layout(0, seed)
        for skew_s in (0.012, -0.012):
            pairs = ts.pairs(0, ts.ball_primitives(centres), yaw_rate_rad_s=2.5, skew_s=skew_s, seed=seed)
            result = run(pairs, ts.processor(0, motion=True, classes=(ds.BALL_CLASS,)))
            e, f, err = ts.ball_errors(result.estimates, centres)
            expected, found, errs = expected + e, found + f, errs + err
    text = f"{found}/{expected}, median {100 * np.median(errs):.2f} %, p90 {100 * np.percentile(errs, 90):.2f} %"
    assert found == expected, text
    assert np.median(errs) <= 0.02 and np.percentile(errs, 90) <= 0.05, text


def test_a_pair_whose_motion_is_not_known_is_flagged():
    """The first pair (no previous view) and the pair after a blank view, 12 ms skewed: their objects
    carry ``motion_flagged`` and half the confidence; the status counts them; an unskewed pair is not
    flagged whatever the estimate."""
    pairs, _ = box_case(0, 101, "side", 1.2, 0.012)
    on, off = ts.processor(0, motion=True), ts.processor(0, motion=False)
    first_on, first_off = on.process(pairs[0]), off.process(pairs[0])
    assert on.motion.last.state == "first" and on.motion.last.flagged
    assert first_on.estimates and all(e.motion_flagged for e in first_on.estimates)
    assert [e.confidence for e in first_on.estimates] == [0.5 * e.confidence for e in first_off.estimates]
    entry = messages.object_entry(first_on.estimates[0])
    assert entry["motion_flagged"] is True
    assert "motion_flagged" not in messages.object_entry(first_off.estimates[0])
    second = on.process(pairs[1])
    assert not any(e.motion_flagged for e in second.estimates) and on.motion.last.state == "ok"
    blank = dataclasses.replace(pairs[0], left=np.full_like(pairs[0].left, 90), left_ns=pairs[1].left_ns + 33_000_000)
    on.process(blank)
    assert on.motion.last.state == "blank" and on.motion.last.flagged
    status = on.status()["motion"]
    assert status["flagged"] == 2 and status["compensated"] == 1 and status["states"]["blank"] == 1
    unskewed = dataclasses.replace(pairs[0], skew_ns=0, left_ns=blank.left_ns + 33_000_000)
    on.process(unskewed)
    assert on.motion.last.state == "unskewed" and not on.motion.last.flagged


def test_the_status_reports_the_motion():
    pairs, _ = box_case(0, 101, "side", 2.5, -0.012)
    on = ts.processor(0, motion=True)
    run(pairs, on)
    part = on.status()["motion"]
    assert part["source"] == "image" and part["state"] == "ok"
    assert 650 < part["motion_px_s"][0] < 800  # f·ω = 733 px/s
    assert part["skew_compensation_px"] == pytest.approx(-0.012 * part["motion_px_s"][0], abs=0.01)
    message = messages.status_message(
        stamp_ns=1,
        state="ok",
        detail="",
        fps=30.0,
        latency_ms=1.0,
        latency_p95_ms=1.0,
        skew_ms=-12.0,
        serial={},
        cameras={},
        counters={"frames": 1, "dropped": 0, "bad_serial_frames": 0},
        **on.status(),
    )
    assert message["motion_px_s"] == part["motion_px_s"] and message["motion"]["flagged"] == 1  # the first pair
    assert message["skew_compensation_px"] == part["skew_compensation_px"]


def test_a_yaw_rate_from_the_robot_compensates_like_the_images():
    """``source = "zenoh"``: the robot's yaw rate (× the window's f) gives the same box distance; no
    recent rate: flagged."""
    pairs, truth = box_case(0, 101, "side", 2.5, 0.012)
    proc = ts.processor(0, motion=True)
    proc.motion.settings = dataclasses.replace(proc.motion.settings, source="zenoh")
    proc.process(pairs[0])
    assert proc.motion.last.state == "no_rate" and proc.motion.last.flagged
    proc.motion.yaw_rate(2.5)
    result = proc.process(pairs[1])
    assert proc.motion.last.state == "ok" and proc.motion.last.shift_px[0] > 8.0
    e, f, errs = ts.box_errors(result.estimates, truth)
    assert f == e > 0 and max(errs) < 0.03
    with pytest.raises(ValueError):
        proc.motion.yaw_rate(float("nan"))
