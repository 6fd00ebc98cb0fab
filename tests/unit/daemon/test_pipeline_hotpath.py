"""FrameProcessor's shortcuts give what the plain computation gives, on rendered rigs.

The right view's HSV is converted only in the rectangle the balls' rim matches read
(`ColourInputs._right_hsv`); the estimates must equal those from a full conversion. The dense
map is made only when read (`cbma_stages(lazy=True)`): the same map as made at once.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.core.model import StereoPair
from service.daemon.processor import FrameProcessor
from tests.support import daemon_scenes as scenes


def _processor(setup) -> FrameProcessor:
    return scenes.processor(setup)


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_partial_right_hsv_gives_the_full_conversions_estimates(rig_index):
    setup = scenes.rig(rig_index)
    rng = np.random.default_rng(70 + rig_index)
    fast, full = _processor(setup), _processor(setup)
    full.colour._right_hsv = lambda right, dets, ranges: cv2.cvtColor(right, cv2.COLOR_BGR2HSV)  # the reference
    compared = 0
    for k in range(8):
        centres = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=1 + k % 3)
        left, right = scenes.render_pair(setup, centres, rng)
        a = fast.process(StereoPair(left, right, 0, 0, k))
        b = full.process(StereoPair(left, right, 0, 0, k))
        balls_a = [e for e in a.estimates if e.label == "ball"]
        balls_b = [e for e in b.estimates if e.label == "ball"]
        assert balls_a == balls_b
        compared += len(balls_a)
    assert compared >= 10


def test_right_hsv_covers_what_the_rim_match_reads():
    setup = scenes.rig(1)
    proc = _processor(setup)
    rng = np.random.default_rng(71)
    right = rng.integers(0, 256, (scenes.HEIGHT, scenes.WIDTH, 3), dtype=np.uint8)
    full = cv2.cvtColor(right, cv2.COLOR_BGR2HSV)
    from service.core.model import Detection

    for _ in range(50):
        dets, ranges = [], []
        for _ in range(int(rng.integers(1, 4))):
            x0, y0 = int(rng.integers(0, 300)), int(rng.integers(0, 220))
            x1, y1 = min(320, x0 + int(rng.integers(3, 120))), min(240, y0 + int(rng.integers(3, 120)))
            dets.append(
                Detection(label="ball", bbox=(x0, y0, x1, y1), u=0.5 * (x0 + x1), v=0.5 * (y0 + y1), contact_v=y1)
            )
            lo = int(rng.integers(0, 60))
            ranges.append((lo, lo + int(rng.integers(3, 100))))
        buf = proc.colour._right_hsv(right, dets, ranges).copy()
        for det, (lo, hi) in zip(dets, ranges):
            # rim_disparity's ROI (margin 3) and strip: columns x0 - d_hi + 1 .. x1 - d_lo
            x0, y0, x1, y1 = det.bbox
            x0, y0, x1, y1 = max(0, x0 - 3), max(0, y0 - 3), min(320, x1 + 3), min(240, y1 + 3)
            d_lo, d_hi = max(0, lo - 1), min(hi, x0 + 1)
            if d_hi - d_lo < 3:
                continue
            np.testing.assert_array_equal(buf[y0:y1, x0 - d_hi + 1 : x1 - d_lo], full[y0:y1, x0 - d_hi + 1 : x1 - d_lo])


@pytest.mark.parametrize("options", [{"refine": False}, {}, {"fill": False}])
def test_the_lazy_dense_map_is_the_one_made_at_once(options):
    from service.stereo import matcher as stereo
    from service.stereo.temporal import TemporalState

    setup = scenes.rig(0)
    rng = np.random.default_rng(72)
    eager_state, lazy_state = TemporalState(), TemporalState()
    for k in range(4):  # temporal CBMA over a sequence: the later pairs search narrowly
        centres = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=2)
        left, right = (cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) for v in scenes.render_pair(setup, centres, rng))
        kw = dict(max_disparity=64, window=13, keep=False, **options)
        eager = stereo.cbma_stages(left, right, temporal=eager_state, **kw)
        lazy = stereo.cbma_stages(left, right, temporal=lazy_state, lazy=True, **kw)
        assert lazy.disparity is None
        np.testing.assert_array_equal(lazy.filtered, eager.filtered)
        np.testing.assert_array_equal(lazy.near, eager.near)
        stereo.cbma_stages(right, left, max_disparity=64, window=13, keep=False)  # reuses the buffers
        made = lazy.later()
        assert np.isfinite(made).mean() > 0.3
        np.testing.assert_array_equal(made, eager.disparity)
        assert lazy.later() is made  # made once
