"""The ``range`` queryable's point queries (issue 19 item 5): a distance where the pair measured one
near the point (the nearest matched block within one block step), else a reason in the reply — no
matched block within N px, too close — and a pixel outside the image refused naming the image.
On rendered pairs of a rig with a floor table (tests/support/daemon_scenes.py)."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.model import StereoPair
from service.daemon.query import search_px
from tests.support import daemon_scenes as scenes
from tests.unit.daemon.test_pipeline import _processor

OLD_FIELDS = {"frame", "stamp_ns", "query", "u", "v", "depth_m", "range_m", "distance_m", "disparity_px", "confidence"}


@pytest.fixture(scope="module")
def floor_frame():
    setup = scenes.rig(1)
    proc = _processor(setup["calibration"], setup["table"])
    rng = np.random.default_rng(4)
    left, right = scenes.render_pair(setup, [np.array([10.0, 200.0, scenes.RADIUS_CM])], rng)
    result = proc.process(StereoPair(left, right, 0, 0, 3))
    return setup, proc, result


def _unmatched_pixels(result, *, near: bool):
    """Pixels whose 5x5 neighbourhood holds no matched pixel, with (near) or without a matched one within
    one block step."""
    measured = result.measured() & np.isfinite(result.disparity)
    radius = search_px(result)
    height, width = measured.shape
    out = []
    for v in range(10, height - 10, 3):
        for u in range(10, width - 10, 3):
            if measured[v - 2 : v + 3, u - 2 : u + 3].any():
                continue
            ys, xs = np.nonzero(measured[max(0, v - radius) : v + radius + 1, max(0, u - radius) : u + radius + 1])
            d = np.hypot(xs + max(0, u - radius) - u, ys + max(0, v - radius) - v)
            if (d.size and d.min() <= radius) == near:
                out.append((u, v))
    return out


def test_a_point_between_matched_blocks_takes_the_nearest_block_s_distance(floor_frame):
    setup, proc, result = floor_frame
    pixels = [(u, v) for u, v in _unmatched_pixels(result, near=True) if v > 120]  # on the floor
    assert len(pixels) >= 5
    table = setup["table"]
    errors = []
    for u, v in pixels[:: max(1, len(pixels) // 20)]:
        reply = proc.range_query(f"u={u};v={v}")
        assert OLD_FIELDS <= set(reply)
        assert reply["reason"] is None and reply["too_close"] is False, reply
        at = (reply["measured_u"], reply["measured_v"])
        assert at != (u, v) and np.hypot(at[0] - u, at[1] - v) <= search_px(result)
        truth = table.lookup(*at)
        if truth is not None and reply["distance_m"] is not None:
            errors.append(abs(reply["distance_m"] * 100.0 - truth[2]) / truth[2])
    assert errors and float(np.median(errors)) < 0.05, errors  # the floor's distance at the block measured


def test_a_point_with_a_match_of_its_own_is_measured_there(floor_frame):
    _, proc, result = floor_frame
    measured = result.measured() & np.isfinite(result.disparity)
    v, u = (int(x) for x in np.argwhere(measured[130:, :])[len(np.argwhere(measured[130:, :])) // 2])
    reply = proc.range_query(f"u={u};v={v + 130}")
    assert reply["distance_m"] is not None and reply["reason"] is None
    assert (reply["measured_u"], reply["measured_v"]) == (u, v + 130)


def test_a_point_far_from_any_matched_block_says_so(floor_frame):
    _, proc, result = floor_frame
    blank = np.full((240, 320, 3), 128, np.uint8)  # a blank wall: nothing matches anywhere
    with pytest.warns(RuntimeWarning, match="blank"):
        proc.process(StereoPair(blank, blank.copy(), 0, 0, 4))
        reply = proc.range_query("u=160;v=150")
    assert OLD_FIELDS <= set(reply) and reply["frame"] == 4
    assert reply["distance_m"] is None and reply["depth_m"] is None and reply["confidence"] == 0.0
    assert reply["reason"] == f"no matched block within {search_px(result)} px (too little texture there)"
    assert reply["measured_u"] is None and reply["too_close"] is False
    roi = proc.range_query("roi=100,100,140,140")
    assert roi["reason"] == "no matched block in the rectangle (too little texture there)"


def test_a_point_nearer_than_the_search_range_is_too_close():
    setup = scenes.rig(1)
    proc = _processor(setup["calibration"], setup["table"])
    rng = np.random.default_rng(9)
    texture = rng.integers(0, 256, (240, 480), dtype=np.uint8)
    texture = np.repeat(texture[:, ::2], 2, axis=1)  # 2-px texels: edges for the matcher
    shift = proc.max_disparity + 30  # a wall nearer than the nearest distance the search reaches
    left = np.ascontiguousarray(texture[:, :320])
    right = np.ascontiguousarray(texture[:, shift : shift + 320])  # left(x) = right(x - shift)
    proc.process(StereoPair(left, right, 0, 0, 5))
    reply = proc.range_query("u=200;v=120")
    assert reply["too_close"] is True and reply["distance_m"] is None, reply
    rect = setup["calibration"].rectification()
    nearest_m = rect.focal_px * rect.baseline_cm / proc.max_disparity / 100.0
    assert (
        reply["reason"]
        == f"too close: nearer than the nearest distance this rig measures ({nearest_m:.2f} m, the search range)"
    )


def test_a_point_outside_the_image_is_refused_naming_the_image(floor_frame):
    _, proc, _ = floor_frame
    with pytest.raises(ValueError, match=r"pixel u=320, v=10 is outside the 320×240 image"):
        proc.range_query("u=320;v=10")
