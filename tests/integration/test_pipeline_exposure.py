"""The daemon's obstacles and sectors when the right camera exposes differently (issue 9).

Rendered floors of the three test rigs (tests/support/daemon_scenes.py: their calibration, table and the
floor fitted to it), upright textured boxes, the right view passed through another camera's gain,
gamma, offset, vignetting and white balance (`random_exposure`), both views degraded like
MJPEG webcams; processed by the daemon's `FrameProcessor` with the search range the daemon
derives from ``stereo.min_range_m``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.core.model import StereoPair
from service.daemon.processor import FrameProcessor
from service.fusion import depth
from service.sim import render
from service.sim.degrade import apply_exposure, degrade_webcam, random_exposure
from service.wire import messages
from tests.support import daemon_scenes as scenes
from tests.support import scene_cache

pytestmark = pytest.mark.slow


def _processor(setup: dict, *, cost: str = "xsobel", min_range_cm: float = 30.0, **options) -> FrameProcessor:
    rect = setup["calibration"].rectification()
    max_disparity = depth.search_range_px(
        focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, min_range_cm=min_range_cm, width=scenes.WIDTH
    )
    return FrameProcessor(
        setup["calibration"],
        classes=(scenes.BALL_CLASS,),
        geometry=setup["geometry"],
        table=setup["table"],
        max_disparity=max_disparity,
        stereo_options={"cost": cost, **options},
    )


def _box(x_cm: float, y_cm: float, *, seed: int, size_cm: float = 30.0) -> render.TexturedPlane:
    """An upright textured board standing on the floor, facing the robot."""
    return render.TexturedPlane(
        centre_cm=np.array([x_cm, y_cm, size_cm / 2]),
        normal=np.array([0.0, -1.0, 0.0]),
        axis_u=np.array([1.0, 0.0, 0.0]),
        size_cm=(size_cm, size_cm),
        seed=seed,
        texel_cm=0.5,
    )


def _pair(setup: dict, boxes, rng: np.random.Generator, *, exposure: bool) -> StereoPair:
    floor = render.Floor(style=setup["floor_style"], seed=5 + setup["index"])
    left = scene_cache.render(setup["left"], [floor, *boxes])  # rendered once (tests/support/scene_cache.py)
    right = scene_cache.render(setup["right"], [floor, *boxes])
    if exposure:
        right = apply_exposure(right, random_exposure(rng))
    return StereoPair(degrade_webcam(left, rng=rng), degrade_webcam(right, rng=rng), 0, 0, 0)


@pytest.mark.parametrize("rig_index", [0, 1, 2])
def test_obstacles_under_a_right_camera_exposure_change(rig_index):
    setup = scenes.rig(rig_index)
    processor = _processor(setup)
    rng = np.random.default_rng(100 + rig_index)
    phantoms, errors, boxes_seen = 0, [], 0
    for frame in range(10):
        truth = []
        if frame % 2:  # every other frame holds one or two boxes at 0.6-1.9 m
            for j in range(int(rng.integers(1, 3))):
                forward = rng.uniform(60.0, 190.0)
                truth.append((rng.uniform(-0.3, 0.3) * forward, forward))
        boxes = [_box(x, y, seed=10 * frame + j) for j, (x, y) in enumerate(truth)]
        result = processor.process(_pair(setup, boxes, rng, exposure=True))
        obstacles = [e for e in result.estimates if e.label == "obstacle"]
        matched = set()
        for x, y in truth:
            distance = math.hypot(x, y)
            near = [e for e in obstacles if abs(e.distance_m * 100.0 / distance - 1.0) < 0.2]
            if near:
                best = min(near, key=lambda e: abs(e.distance_m * 100.0 - distance))
                matched.add(id(best))
                errors.append(abs(best.distance_m * 100.0 / distance - 1.0))
                boxes_seen += 1
        phantoms += sum(1 for e in obstacles if id(e) not in matched)
        if not truth and result.scan is not None:
            # an empty floor: no sector reports an obstacle within the obstacles' 2 m, none too close
            # (the low rig 0, 6 cm baseline, does take far floor points at 2-5 m for obstacles, with
            # matched exposures too: the floor/obstacle split at 4-px disparities is issue 11's work)
            d = result.scan.distances_cm
            assert not np.any(np.isneginf(d)) and not np.any(d[np.isfinite(d)] < 200.0), d
    assert phantoms == 0
    assert boxes_seen >= 1 and float(np.median(errors)) <= 0.03


def test_plain_sad_is_what_breaks_under_the_exposure_change():
    """The same kind of frames with the paper's plain SAD: phantoms the test above would catch."""
    phantoms = {"xsobel": 0, "sad": 0}
    for rig_index in (0, 1, 2):
        setup = scenes.rig(rig_index)
        processors = {cost: _processor(setup, cost=cost) for cost in phantoms}
        rng = np.random.default_rng(200 + rig_index)
        for frame in range(4):
            forward = rng.uniform(60.0, 190.0)
            x = rng.uniform(-0.3, 0.3) * forward
            pair = _pair(setup, [_box(x, forward, seed=frame)], rng, exposure=True)
            for cost, processor in processors.items():
                obstacles = [e for e in processor.process(pair).estimates if e.label == "obstacle"]
                phantoms[cost] += sum(
                    1 for e in obstacles if abs(e.distance_m * 100.0 / math.hypot(x, forward) - 1.0) >= 0.2
                )
    assert phantoms["xsobel"] == 0
    assert phantoms["sad"] > 0, phantoms


@pytest.mark.parametrize("rig_index", [0, 1])
def test_a_box_nearer_than_the_minimum_range_is_too_close(rig_index):
    """A tall board straight ahead at 22 cm (the minimum range is 30 cm): a too-close obstacle,
    the sector ahead -inf, the serial link's 1 mm. (Rig 2, 16 cm baseline at f = 586 px, has no
    common field at 22 cm: d = 427 px > the width.) Known limit: the strip of the board that
    only the left camera sees can still give a few random matches, i.e. an extra obstacle
    beyond the range beside the too-close one; the sector scan keeps the too-close value."""
    setup = scenes.rig(rig_index)
    processor = _processor(setup)
    rect = setup["calibration"].rectification()
    nearest_m = (
        depth.nearest_measurable_cm(processor.max_disparity, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm)
        / 100.0
    )
    rng = np.random.default_rng(rig_index)
    forward = 22.0  # a board 80 cm tall standing on the floor: its upper part is in view
    board = render.TexturedPlane(
        centre_cm=np.array([0.0, forward, 40.0]),
        normal=np.array([0.0, -1.0, 0.0]),
        axis_u=np.array([1.0, 0.0, 0.0]),
        size_cm=(30.0, 80.0),
        seed=3,
        texel_cm=0.25,
    )
    result = processor.process(_pair(setup, [board], rng, exposure=True))
    close = [e for e in result.estimates if e.too_close]
    assert close, [(e.label, e.distance_m) for e in result.estimates]
    assert all(e.distance_m <= nearest_m * 1.1 for e in close)
    scan = result.scan
    bearings = scan.first_bearing_rad + np.arange(scan.count) * scan.step_rad
    # the board spans bearings up to atan(15 / 22) ≈ 0.6 rad; the sectors on the right half of
    # the view (the left camera's columns the right camera sees too) read too close
    centre = int(np.argmin(np.abs(bearings - 0.2)))
    assert np.isneginf(scan.distances_cm[centre]), scan.distances_cm
    _, _, wire = messages.serial_sectors(scan.first_bearing_rad, scan.step_rad, scan.distances_cm.tolist())
    assert wire[centre] == messages.SERIAL_TOO_CLOSE_MM
    rows = messages.serial_objects(close, processor.class_ids)
    assert all(row[2] == messages.SERIAL_TOO_CLOSE_MM for row in rows)
    published = messages.sectors_message(
        seq=0,
        frame=0,
        stamp_ns=0,
        first_bearing_rad=scan.first_bearing_rad,
        step_rad=scan.step_rad,
        distances_cm=scan.distances_cm.tolist(),
    )
    assert published["distances_m"][centre] == -math.inf
