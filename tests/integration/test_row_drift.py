"""Rectification drift watch (issue 9): a knocked camera shows as a row offset between the views.

`service.stereo.rows.row_misalignment` on real pairs whose right view is shifted by known fractions of a row,
the compensation through `calibration.right_maps_with_row_offset`, and the real daemon on a
``file:`` recording of a shifted rig: its status goes degraded with ``row_error_px``.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest

from service.calib.calibration import ideal_calibration, right_maps_with_row_offset, save_calibration
from service.core.config import load_config
from service.daemon.loop import Daemon
from service.stereo import evaluation
from service.stereo import matcher as stereo
from service.stereo.rows import row_misalignment
from tests.conftest import SHARED_DATA
from tests.support.faultkit import free_port, router

ROOT = Path(__file__).resolve().parents[2]
SHARED = SHARED_DATA
SCENES = [ROOT / "tests" / "data" / "middlebury" / "tsukuba"] + [
    SHARED / name for name in ("middlebury/cones", "middlebury/venus", "eth3d/playground", "kitti/2012-000000_10")
]


def _shift_rows(image: np.ndarray, offset_px: float) -> np.ndarray:
    """``image`` moved down by ``offset_px`` rows (bilinear): a point at row y goes to y + offset."""
    matrix = np.float32([[1, 0, 0], [0, 1, offset_px]])
    return cv2.warpAffine(
        image, matrix, (image.shape[1], image.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def _scene(path: Path):
    if not path.is_dir():
        pytest.skip(f"{path} absent (../shared/data is in CI, not in a user's clone)")
    return evaluation.load_scene(path)


def _measure(scene, right: np.ndarray) -> float:
    stages = stereo.cbma_stages(scene.left, right, max_disparity=evaluation.search_range(scene, "cbma"), window=13)
    offset, blocks = row_misalignment(scene.left, right, stages.filtered, step=stages.step, half=stages.half)
    assert blocks >= 8
    return offset


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.name)
def test_row_misalignment_of_real_pairs(path):
    scene = _scene(path)
    base = _measure(scene, scene.right)  # the dataset's own residual (KITTI's is a few tenths)
    assert abs(base) < 0.4
    for offset in (0.5, 1.0):
        assert _measure(scene, _shift_rows(scene.right, offset)) - base == pytest.approx(offset, abs=0.25)
    # larger offsets are under-read (fewer blocks match), but in the right direction and past 1 px:
    # the compensation converges on them in two checks (next test)
    assert _measure(scene, _shift_rows(scene.right, 1.5)) - base > 0.6
    assert _measure(scene, _shift_rows(scene.right, -1.5)) - base < -0.6


@pytest.mark.parametrize("path", SCENES[:3], ids=lambda p: p.name)
def test_compensation_brings_the_bad_pixels_back(path):
    """A right view 1.5 rows off, measured and compensated as the daemon does (two checks)."""
    scene = _scene(path)
    height, width = scene.left.shape
    calibration = ideal_calibration(f_px=500.0, baseline_cm=10.0, width=width, height=height)
    shifted = _shift_rows(scene.right, 1.5)
    ndisp = evaluation.search_range(scene, "cbma")
    reference = evaluation.metrics(
        stereo.disparity(scene.left, scene.right, max_disparity=ndisp), scene.truth, scene.mask
    )["bad1"]
    broken = evaluation.metrics(stereo.disparity(scene.left, shifted, max_disparity=ndisp), scene.truth, scene.mask)[
        "bad1"
    ]
    compensation = 0.0
    right = shifted
    for _ in range(2):
        compensation += _measure(scene, right)
        right = cv2.remap(shifted, *right_maps_with_row_offset(calibration, round(compensation, 1)), cv2.INTER_LINEAR)
    fixed = evaluation.metrics(stereo.disparity(scene.left, right, max_disparity=ndisp), scene.truth, scene.mask)[
        "bad1"
    ]
    assert compensation == pytest.approx(1.5, abs=0.2)
    assert fixed <= reference + 1.0, (reference, broken, fixed)
    assert broken > reference + 1.0  # the shift did matter: the check is not vacuous


@pytest.mark.system
@pytest.mark.slow
@pytest.mark.parametrize("compensate", [False, True])
def test_daemon_reports_a_shifted_right_camera(tmp_path, compensate):
    """The real daemon on a 30 fps replay of Cones with the right view 1.5 rows low: degraded
    within 2 s, ``row_error_px`` in the status; with compensation on, the offset is applied."""
    scene = _scene(SCENES[1])
    rec = tmp_path / "rec"
    rec.mkdir()
    left = cv2.resize(scene.left, (320, 240), interpolation=cv2.INTER_AREA)
    right = _shift_rows(cv2.resize(scene.right, (320, 240), interpolation=cv2.INTER_AREA), 1.5)
    for k in range(4):
        cv2.imwrite(str(rec / f"{k:06d}_L.png"), left)
        cv2.imwrite(str(rec / f"{k:06d}_R.png"), right)
    save_calibration(ideal_calibration(f_px=300.0, baseline_cm=10.0, width=320, height=240), tmp_path / "cal.yaml")
    port = free_port()
    statuses: list[tuple[float, dict]] = []
    session = router(port)
    try:
        sub = session.declare_subscriber(
            "ranging/rd/status", lambda s: statuses.append((time.monotonic(), msgpack.unpackb(s.payload.to_bytes())))
        )
        config = load_config(
            None,
            [
                "robot_id=rd",
                f"cameras.left=file:{rec}",
                "cameras.right=",
                "cameras.fps=30",
                "cameras.loop=true",
                f"calibration={tmp_path / 'cal.yaml'}",
                "zenoh.mode=client",
                f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
                "zenoh.multicast_scouting=false",
                "stereo.max_disparity=64",
                f"stereo.row_compensation={str(compensate).lower()}",
            ],
        )
        daemon = Daemon(config)
        daemon.setup()
        thread = threading.Thread(target=daemon.run, kwargs={"install_signals": False}, daemon=True)
        started = time.monotonic()
        thread.start()
        try:
            time.sleep(3.5)
        finally:
            daemon.request_stop()
            thread.join(timeout=5.0)
            sub.undeclare()
    finally:
        session.close()
    measured = [(t, m) for t, m in statuses if m.get("row_error_px") is not None]
    assert measured, statuses
    degraded = [t - started for t, m in measured if m["state"] == "degraded" and "rows misaligned" in m["detail"]]
    assert degraded and degraded[0] <= 2.0, [(round(t - started, 2), m["state"], m["detail"]) for t, m in measured]
    last = measured[-1][1]
    assert last["row_error_px"] == pytest.approx(1.5, abs=0.35)
    if compensate:
        assert last["stereo"]["row_compensation_px"] == pytest.approx(1.5, abs=0.35)
        assert "compensated" in last["detail"]
    else:
        assert last["stereo"]["row_compensation_px"] == 0.0 and "row_compensation" in last["detail"]
