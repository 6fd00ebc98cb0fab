"""What the daemon says about the floor, its obstacles, its sectors and its colour classes (issue 11):
the messages' new fields, the per-class counters and the log line naming the key to change."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from firmware_link import framing as fr
from service.core.model import ObjectEstimate, StereoPair
from service.daemon.obstacles import ObstacleEstimate, PublishedIds
from service.daemon.processor import FrameProcessor
from service.wire import messages
from tests.support import daemon_scenes as scenes


def _estimate(**kw) -> ObjectEstimate:
    base = dict(id=1, label="ball", distance_m=1.2, bearing_rad=0.1, forward_m=1.19, lateral_m=0.12, u=160.0, v=120.0)
    return ObjectEstimate(**{**base, "confidence": 0.9, "source": "stereo", **kw})


def test_an_obstacle_carries_its_size_other_objects_do_not():
    ball = messages.object_entry(_estimate())
    assert set(ball) == set(messages.OBJECT_KEYS)
    box = ObstacleEstimate(**dataclasses.asdict(_estimate(label="obstacle")), width_m=0.3141, height_m=0.25)
    entry = messages.object_entry(box)
    assert set(entry) == set(messages.OBJECT_KEYS) | {"width_m", "height_m"}
    assert (entry["width_m"], entry["height_m"]) == (0.314, 0.25)


def test_sectors_measured_clear_too_close_and_unknown_on_zenoh_and_serial():
    distances = [120.0, math.inf, -math.inf, math.nan, 1e6]
    m = messages.sectors_message(
        seq=1, frame=2, stamp_ns=3, first_bearing_rad=-0.5, step_rad=0.25, distances_cm=distances
    )
    assert m["distances_m"][:4] == [1.2, math.inf, -math.inf, None]
    _, _, mm = messages.serial_sectors(-0.5, 0.25, distances)
    assert mm == [1200, messages.SERIAL_CLEAR_MM, messages.SERIAL_TOO_CLOSE_MM, messages.SERIAL_UNKNOWN_MM, 65535]
    assert messages.SERIAL_CLEAR_MM == 65535  # "nothing nearer than 65.5 m", also what an old controller reads
    fr.pack_sectors(0, 1, mm)  # a valid payload


def test_the_status_carries_the_floor_and_the_colour_counters():
    floor = {"source": "estimate", "state": "converged", "height_cm": 30.1, "moved": False}
    colours = {"ball": {"blobs": 3, "implausible": 2, "no_stereo": 0, "published": 1}}
    m = messages.status_message(
        stamp_ns=1,
        state="ok",
        detail="running",
        fps=30.0,
        latency_ms=None,
        latency_p95_ms=None,
        skew_ms=None,
        serial={},
        cameras={},
        counters={"frames": 1, "dropped": 0, "bad_serial_frames": 0},
        floor=floor,
        colours=colours,
    )
    assert m["floor"] == floor and m["colours"] == colours


def test_published_ids_are_unique_over_both_trackers_and_stable():
    ids = PublishedIds(memory=3)
    a, b = ids.get("t", 1), ids.get("o", 1)
    assert a != b
    ids.next_pair()
    assert ids.get("o", 1) == b and ids.get("t", 1) == a and ids.get("o", 2) not in (a, b)
    for _ in range(4):
        ids.next_pair()
    assert ids.get("o", 1) not in (a, b)  # forgotten after `memory` pairs: a new id


def _processor(setup, classes=(scenes.BALL_CLASS,)) -> FrameProcessor:
    p = setup["params"]
    return FrameProcessor(
        setup["calibration"],
        classes=classes,
        geometry=setup["geometry"],
        table=setup["table"],
        max_disparity=min(160, int(p["f_px"] * p["baseline_cm"] / 60.0) + 2),
    )


def test_a_ball_of_another_size_is_counted_rejected_and_the_key_named_once(caplog):
    setup = scenes.rig(1)
    proc = _processor(setup)  # the class says 8 cm; the ball is 20 cm
    rng = np.random.default_rng(12)
    centre = np.array([0.0, 220.0, 20.0])
    with caplog.at_level(logging.WARNING, logger="service.daemon.colour_counts"):
        for k in range(3):
            left, right = scenes.render_pair(setup, [centre], rng, radius_cm=20.0)
            result = proc.process(StereoPair(left, right, 0, 0, k))
            assert not [e for e in result.estimates if e.label == "ball"]
    counts = proc.status()["colours"]["ball"]
    assert counts["blobs"] == 3 and counts["implausible"] == 3 and counts["published"] == 0, counts
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1, lines
    assert "detect.colours[0].radius_cm" in lines[0] and "--set detect.colours.0.radius_cm=" in lines[0], lines
    guess = float(lines[0].split("radius_cm=")[1].rstrip(")"))
    assert guess == pytest.approx(20.0, rel=0.25), lines  # what the ball's size says its radius is


def test_a_ball_the_right_camera_does_not_see_is_counted_without_a_stereo_match(caplog):
    setup = scenes.rig(1)
    proc = FrameProcessor(setup["calibration"], classes=(scenes.BALL_CLASS,), max_disparity=96)  # no table, no floor
    rng = np.random.default_rng(13)
    left, _ = scenes.render_pair(setup, [np.array([0.0, 200.0, scenes.RADIUS_CM])], rng)
    with caplog.at_level(logging.WARNING, logger="service.daemon.colour_counts"):
        proc.process(StereoPair(left, np.full_like(left, 128), 0, 0, 0))
    counts = proc.status()["colours"]["ball"]
    assert counts["blobs"] == 1 and counts["no_stereo"] == 1 and counts["published"] == 0, counts
    assert any("without a stereo match" in r.getMessage() for r in caplog.records)


def test_a_ball_that_is_measured_is_counted_published():
    setup = scenes.rig(1)
    proc = _processor(setup)
    rng = np.random.default_rng(14)
    left, right = scenes.render_pair(setup, [np.array([10.0, 180.0, scenes.RADIUS_CM])], rng)
    proc.process(StereoPair(left, right, 0, 0, 0))
    assert proc.status()["colours"]["ball"] == {"blobs": 1, "implausible": 0, "no_stereo": 0, "published": 1}
    floor = proc.status()["floor"]
    assert floor["source"] == "table" and floor["height_cm"] == pytest.approx(
        setup["params"]["camera_height_cm"], abs=1
    )
