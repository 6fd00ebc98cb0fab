"""Colour detection in tracked windows between full-frame passes (`service.daemon.colour_inputs`).

On the rendered rigs of tests/unit/daemon/test_pipeline.py and on the demo's sim, a processor
searching windows between full passes (``colour_scan_every`` 8) gives the detections and
estimates of one searching the whole view every pair; a full pass every pair is the processor as
before; a ball entering the view away from the tracked ones is found by the next full pass; a lost
track, a ball near a window's side and a dropped frame make the same pair searched in full.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from service.core.config import load_config
from service.core.model import StereoPair
from service.daemon.assemble import assemble
from service.daemon.colour_inputs import ColourInputs, hsv_into, merged
from service.daemon.processor import FrameProcessor
from service.detect import colour as detect_mod
from tests.support import daemon_scenes as scenes


def _processor(setup, scan_every: int) -> FrameProcessor:
    return scenes.processor(setup, colour_scan_every=scan_every)


def _track(setup, rng, n: int, frames: int) -> list[list[np.ndarray]]:
    """``frames`` positions of ``n`` balls, each rolling on a straight line between two places in view."""
    ends = [scenes.ball_positions(setup["left"], rng, right=setup["right"], n=2) for _ in range(n)]
    return [[a + (b - a) * (k / (frames - 1)) for a, b in ends] for k in range(frames)]


def _same_detections(a, b, tol: float = 1e-6) -> None:
    assert len(a) == len(b)
    for da, db in zip(sorted(a, key=lambda d: d.u), sorted(b, key=lambda d: d.u)):
        assert da.label == db.label and da.bbox == db.bbox
        assert abs(da.u - db.u) <= tol and abs(da.v - db.v) <= tol and abs(da.contact_v - db.contact_v) <= tol


def _same_outputs(windowed, full, views) -> int:
    """Both processors on each (left, right) of ``views`` (pair k is frame k): the same detections
    and balls; returns how many detections the full passes made."""
    balls = 0
    for k, (left, right) in enumerate(views):
        a = windowed.process(StereoPair(left, right, 0, 0, k))
        b = full.process(StereoPair(left, right, 0, 0, k))
        _same_detections(a.detections, b.detections)
        _same_balls(a.estimates, b.estimates)
        balls += len(b.detections)
    return balls


def _same_balls(a, b, rel: float = 1e-6) -> None:
    balls_a = sorted((e for e in a if e.label == "ball"), key=lambda e: e.u)
    balls_b = sorted((e for e in b if e.label == "ball"), key=lambda e: e.u)
    assert len(balls_a) == len(balls_b)
    for ea, eb in zip(balls_a, balls_b):
        assert ea.distance_m == pytest.approx(eb.distance_m, rel=rel)
        assert ea.bearing_rad == pytest.approx(eb.bearing_rad, abs=1e-6)


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_windows_give_the_full_passes_detections_on_the_rendered_rigs(rig_index):
    setup = scenes.rig(rig_index)
    rng = np.random.default_rng(300 + rig_index)
    windowed, full = _processor(setup, 8), _processor(setup, 1)
    views = (scenes.render_pair(setup, centres, rng) for centres in _track(setup, rng, 2, 12))
    balls = _same_outputs(windowed, full, views)
    assert balls >= 18
    assert full.colour.passes == {"full": 12, "windowed": 0, "unsure": 0}
    p = windowed.colour.passes
    assert p["full"] + p["windowed"] == 12 and p["windowed"] >= 6, p


def test_one_pair_in_eight_is_searched_in_full_and_scan_every_1_searches_all():
    setup = scenes.rig(0)
    rng = np.random.default_rng(310)
    centre = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=1)
    left, right = scenes.render_pair(setup, centre, rng)
    proc = _processor(setup, 8)
    for k in range(17):
        proc.process(StereoPair(left, right, 0, 0, k))
    assert proc.colour.passes == {"full": 3, "windowed": 14, "unsure": 0}  # pairs 0, 8 and 16 in full
    one = _processor(setup, 1)
    for k in range(5):
        one.process(StereoPair(left, right, 0, 0, k))
    assert one.colour.passes == {"full": 5, "windowed": 0, "unsure": 0}


def test_a_ball_entering_away_from_the_tracked_one_is_found_by_the_next_full_pass():
    setup = scenes.rig(1)
    rng = np.random.default_rng(320)
    while True:  # two balls far apart in the image
        a, b = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=2)
        ba, bb = (scenes.sphere_bbox(setup["left"], c, scenes.RADIUS_CM) for c in (a, b))
        if ba[0] > bb[1] + 60 or bb[0] > ba[1] + 60:  # (x0, x1, y0, y1): 60 px between them
            break
    scan_every, enters = 6, 3
    proc, full = _processor(setup, scan_every), _processor(setup, 1)
    found_at = None
    for k in range(14):
        centres = [a] if k < enters else [a, b]
        left, right = scenes.render_pair(setup, centres, rng)
        got = proc.process(StereoPair(left, right, 0, 0, k))
        ref = full.process(StereoPair(left, right, 0, 0, k))
        assert len(ref.detections) == len(centres)
        if found_at is None and len(got.detections) == 2:
            found_at = k
        if found_at is not None:
            _same_detections(got.detections, ref.detections)
    assert found_at == scan_every  # pairs 3, 4, 5 miss it: found by the full pass of pair 6, 3 pairs late


def test_a_lost_track_a_dropped_frame_and_a_ball_at_a_windows_side_give_a_full_pass():
    setup = scenes.rig(0)
    rng = np.random.default_rng(330)
    a, b = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=2)
    two = scenes.render_pair(setup, [a, b], rng)
    one = scenes.render_pair(setup, [a], rng)
    proc = _processor(setup, 8)
    proc.process(StereoPair(*two, 0, 0, 0))
    proc.process(StereoPair(*two, 0, 0, 1))
    assert proc.colour.passes == {"full": 1, "windowed": 1, "unsure": 0}
    got = proc.process(StereoPair(*one, 0, 0, 2))  # ball b gone: the windows are redone in full
    assert proc.colour.passes == {"full": 2, "windowed": 1, "unsure": 1}
    assert len(got.detections) == 1
    for k in range(3, 11):  # after a loss, 8 pairs in full (b may come back)
        proc.process(StereoPair(*one, 0, 0, k))
    assert proc.colour.passes == {"full": 10, "windowed": 1, "unsure": 1}
    proc.process(StereoPair(*one, 0, 0, 11))
    assert proc.colour.passes["windowed"] == 2
    proc.process(StereoPair(*one, 0, 0, 13))  # frame 12 dropped: a full pass, no windows tried
    assert proc.colour.passes == {"full": 11, "windowed": 2, "unsure": 1}

    # a ball that jumps to a window's side (within the windows' reach, not inside their margin)
    colour = ColourInputs((scenes.BALL_CLASS,), setup["calibration"].rectification(), (240, 320), scan_every=8)
    image = np.zeros((240, 320, 3), np.uint8)
    image[:] = (90, 90, 90)

    for k, cx in enumerate((100, 100, 124)):
        frame = image.copy()
        cv2.circle(frame, (cx, 120), 10, scenes.BALL_BGR, thickness=-1)
        found, _ = colour.detect(frame, k)
        assert len(found) == 1
    # the window of pair 2: the bbox (90..111) grown by 12 (no motion between pairs 0 and 1) = 78..123;
    # the ball at 114..135 is cut by its side: redone in full
    assert colour.passes == {"full": 2, "windowed": 1, "unsure": 1}


def test_windows_covering_the_image_give_detect_colours_whole_view_result():
    rng = np.random.default_rng(340)
    image = np.full((240, 320, 3), 80, np.uint8)

    for _ in range(6):
        cv2.circle(image, (int(rng.integers(10, 310)), int(rng.integers(10, 230))), 12, scenes.BALL_BGR, -1)
    image = cv2.add(image, rng.integers(0, 12, image.shape, dtype=np.uint8))
    whole = detect_mod.detect_colour(image, (scenes.BALL_CLASS,))
    assert len(whole) >= 4
    _same_detections(detect_mod.detect_colour(image, (scenes.BALL_CLASS,), windows=[(0, 0, 320, 240)]), whole, 0.0)
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    wins = merged([(d.bbox[0] - 8, d.bbox[1] - 8, d.bbox[2] + 8, d.bbox[3] + 8) for d in whole])
    wins = [(max(0, x0), max(0, y0), min(320, x1), min(240, y1)) for x0, y0, x1, y1 in wins]
    _same_detections(detect_mod.detect_colour(image, (scenes.BALL_CLASS,), hsv=hsv, windows=wins), whole, 0.0)
    assert merged([(0, 0, 10, 10), (5, 5, 20, 20), (30, 30, 40, 40), (19, 0, 31, 2)]) == [
        (0, 0, 31, 20),
        (30, 30, 40, 40),
    ]


def test_windows_on_the_demos_sim_give_the_full_passes_estimates():
    parts = assemble(load_config(None, ["serial.url=loop://"], demo=True))
    settings = dataclasses.replace(parts.settings, colour_scan_every=8)
    windowed = dataclasses.replace(parts, settings=settings).processor()
    full = dataclasses.replace(parts, settings=dataclasses.replace(settings, colour_scan_every=1)).processor()
    balls = _same_outputs(windowed, full, (parts.sim.pair(k)[:2] for k in range(48)))
    assert balls >= 80
    p = windowed.colour.passes
    assert p["full"] + p["windowed"] == 48 and p["windowed"] >= 30, p
    # between full passes the balls' rim match searched near their disparity of the pair before
    assert windowed.colour.rim_searches["near"] >= 50, windowed.colour.rim_searches
    assert full.colour.rim_searches == {"near": 0, "whole": balls}


def _demo_yuyv_pairs(n: int):
    from service.sim.source import SimSource

    parts = assemble(load_config(None, ["serial.url=loop://"], demo=True))
    source = SimSource(parts.sim, fps=0, store=None, pixel_format="yuyv")
    pairs = [source.read(5.0) for _ in range(n)]
    source.close()
    assert all(p.yuyv is not None for p in pairs)

    def processor(scan_every: int, chroma: bool) -> FrameProcessor:
        settings = dataclasses.replace(parts.settings, colour_scan_every=scan_every, colour_chroma=chroma)
        return dataclasses.replace(parts, settings=settings).processor()

    return pairs, processor


def _errors(result, truth) -> list[float]:
    balls = [e for e in result.estimates if e.label == "ball"]
    return [min(abs(e.distance_m - t.distance_m) / t.distance_m for e in balls) for t in truth if balls]


def test_interpolated_chroma_on_the_demos_yuyv_pairs():
    from service.daemon.colour_inputs import delivered_yuyv

    pairs, processor = _demo_yuyv_pairs(60)
    ways = {(1, False): processor(1, False), (1, True): processor(1, True), (8, True): processor(8, True)}
    moved = 0
    for pair in pairs:
        got = {w: p.process(pair) for w, p in ways.items()}
        _same_detections(got[8, True].detections, got[1, True].detections)  # windows: as the full pass
        _same_balls(got[8, True].estimates, got[1, True].estimates)
        moved += any(abs(a.u - b.u) > 1e-3 for a, b in zip(got[1, True].detections, got[1, False].detections))
    assert moved >= 40  # the colour read again: the balls' circles move
    assert ways[8, True].colour.passes["windowed"] >= 40
    # a pair without YUYV, or views not as delivered (rectified, warped): the colour as it is
    plain = dataclasses.replace(pairs[0], yuyv=None)
    a, b = processor(1, True).process(plain), processor(1, False).process(plain)
    _same_detections(a.detections, b.detections, 0.0)
    assert delivered_yuyv(pairs[0], pairs[0].left, pairs[0].right.copy()) == (pairs[0].yuyv[0], None)
    assert delivered_yuyv(plain, plain.left, plain.right) is None


@pytest.mark.slow
def test_interpolated_chroma_lowers_the_demos_distance_error_over_its_loop():
    pairs, processor = _demo_yuyv_pairs(600)  # the demo's whole 20 s loop, 1200 ball sightings
    ways = {False: processor(8, False), True: processor(8, True)}
    errors = {w: [] for w in ways}
    for pair in pairs:
        for w, p in ways.items():
            errors[w] += _errors(p.process(pair), pair.truth)
    assert len(errors[False]) == len(errors[True]) == 1200
    # measured: median 0.466 → 0.106 %, p90 1.14 → 1.05 % (before the balls' centre depth from their
    # outlines, 0.664 → 0.604 %; a 90-pair stretch alone can go either way)
    assert np.median(errors[False]) <= 0.006  # issue 20: the demo's error median ≤ 0.6 % (chroma off)
    assert np.median(errors[True]) < np.median(errors[False]) - 0.0004
    assert np.percentile(errors[True], 90) < np.percentile(errors[False], 90)


def test_when_the_view_pans_a_ball_entering_from_the_side_it_brings_in_is_found_at_once():
    setup = scenes.rig(0)
    rect = setup["calibration"].rectification()
    colour, full = (ColourInputs((scenes.BALL_CLASS,), rect, (240, 320), scan_every=n) for n in (8, 1))
    counts = []
    for k in range(8):  # ball A drifts right 6 px a pair (the camera turning left); B comes in on the left at 3
        frame = np.full((240, 320, 3), 90, np.uint8)
        cv2.circle(frame, (100 + 6 * k, 120), 12, scenes.BALL_BGR, thickness=-1)
        if k >= 3:
            cv2.circle(frame, (-6 + 6 * (k - 3), 60), 12, scenes.BALL_BGR, thickness=-1)
        found, _ = colour.detect(frame, k)
        _same_detections(found, full.detect(frame, k)[0])
        counts.append(len(found))
    assert counts[0] == 1 and counts[-1] == 2
    assert colour.passes["full"] == 1 and colour.passes["windowed"] == 7, colour.passes  # B found in the band


def test_hsv_into_equals_opencv_in_the_rectangle_only():
    """`colour_inputs.hsv_into` (one-row conversion of a copy) writes OpenCV's HSV of the rectangle
    and nothing else: narrow bands, windows, one pixel, an empty rectangle."""
    rng = np.random.default_rng(4)
    bgr = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    rects = ((0, 0, 40, 240), (280, 0, 320, 240), (17, 33, 150, 161), (5, 5, 6, 6), (0, 0, 320, 240), (9, 9, 9, 20))
    for x0, y0, x1, y1 in rects:
        out = np.full_like(bgr, 7)
        hsv_into(bgr, out, x0, y0, x1, y1)
        np.testing.assert_array_equal(out[y0:y1, x0:x1], expected[y0:y1, x0:x1])
        outside = np.ones(bgr.shape[:2], bool)
        outside[y0:y1, x0:x1] = False
        assert (out[outside] == 7).all()


def test_rim_matches_read_the_right_views_hsv_only_where_converted():
    """The right view's HSV is converted lazily, per rim search (`ColourInputs._right_strip`): every
    rim match equals `fusion.rim_disparity` on both whole views' HSV, near and whole searches."""
    from service.daemon import colour_inputs

    pairs, processor = _demo_yuyv_pairs(60)
    proc = processor(8, False)
    whole = {}
    calls = []
    rim_disparity = colour_inputs.fusion.rim_disparity

    def checked(left_hsv, right_hsv, det, klass, **kw):
        got = rim_disparity(left_hsv, right_hsv, det, klass, **kw)
        expected = rim_disparity(whole["left"], whole["right"], det, klass, **kw)
        calls.append(kw)
        np.testing.assert_array_equal(np.array(got), np.array(expected))
        return got

    inputs = proc.colour.inputs

    def watched(left, right, *args, **kwargs):
        whole["left"], whole["right"] = cv2.cvtColor(left, cv2.COLOR_BGR2HSV), cv2.cvtColor(right, cv2.COLOR_BGR2HSV)
        return inputs(left, right, *args, **kwargs)

    proc.colour.inputs = watched
    colour_inputs.fusion.rim_disparity = checked
    try:
        for pair in pairs:
            proc.process(pair)
    finally:
        colour_inputs.fusion.rim_disparity = rim_disparity
    assert len(calls) >= 110 and proc.colour.rim_searches["near"] >= 60 and proc.colour.rim_searches["whole"] >= 10
