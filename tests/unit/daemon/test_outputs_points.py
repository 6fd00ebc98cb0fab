"""`Outputs.points`: the measured points of a processed pair, for CBMA's block grid and for an
OpenCV matcher's map, at most ``ros2.max_points``."""

from __future__ import annotations

import numpy as np
import pytest

from service.calib.calibration import ideal_calibration, save_calibration
from service.core.config import load_config
from service.core.model import StereoPair
from service.daemon.assemble import assemble
from service.daemon.outputs import Outputs
from service.sim.render import board_facing, stereo_rig
from tests.support import scene_cache

F, B, W, H = 300.0, 10.0, 320, 240


@pytest.mark.parametrize("method, cap", [("cbma", 5000), ("bm", 5000), ("cbma", 50)])
def test_a_wall_gives_its_depth(tmp_path, method, cap):
    save_calibration(ideal_calibration(f_px=F, baseline_cm=B, width=W, height=H), tmp_path / "cal.yaml")
    config = load_config(
        None,
        [
            f"calibration={tmp_path / 'cal.yaml'}",
            "cameras.left=file:/nonexistent",
            "cameras.right=",
            f"stereo.method={method}",
            f"ros2.max_points={cap}",
        ],
    )
    parts = assemble(config)
    processor = parts.processor()
    left, right = stereo_rig(f_px=F, baseline_cm=B, width=W, height=H, pitch_deg=0.0)
    wall = board_facing(left, 150.0, (400.0, 300.0), seed=3, texel_cm=0.5)
    pair = StereoPair(scene_cache.render(left, [wall]), scene_cache.render(right, [wall]), 1, 1, 0)
    result = processor.process(pair)
    outputs = Outputs(config)
    outputs.open(parts, processor)  # every output off: nothing opened, the calibration kept
    pts = outputs.points(result)
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and 30 <= len(pts) <= cap
    assert np.median(np.abs(pts[:, 2] - 1.5)) < 0.01 and np.percentile(np.abs(pts[:, 2] - 1.5), 95) < 0.05
