"""``ranging setup --left URL --right URL``: the set-up on the cameras, run here on recordings.

No camera is attached to the build machine: the same `open_capture` path reads ``file:`` image
sequences (``DIR/%d_L.png``). The chessboard steps use the 30 real pairs of
``../shared/data/calibration/rig1`` (skipped without it); the ribbon grab uses the vendored sample
photo of ``calibration_tables/examples`` with its exact calibration.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.cli.setup_live import board_disparity, swapped_by_calibration
from tests.conftest import SHARED_DATA

ROOT = Path(__file__).resolve().parents[2]
RIG1 = SHARED_DATA / "calibration" / "rig1" / "pairs"
EXAMPLES = ROOT / "calibration_tables" / "examples"

pytestmark = pytest.mark.system


def ranging(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service", *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def _rig1():
    if not RIG1.is_dir():
        pytest.skip(f"{RIG1} absent (../shared/data is in CI, not in a user's clone)")
    return RIG1


def test_live_setup_on_a_recording_checks_the_cameras_calibrates_and_resumes(tmp_path):
    pairs = _rig1()
    out = tmp_path / "robot"
    args = [
        "setup",
        "--left",
        f"file:{pairs}/%d_L.png",
        "--right",
        f"file:{pairs}/%d_R.png",
        "--square",
        "6.05",
        "--board",
        "7x6",
        "--count",
        "10",
        "--out-dir",
        out,
        "--ribbon-photo",
        pairs / "0_L.png",
    ]
    first = ranging(*args)
    # the chessboard photo holds no ribbon: the table step stops with one line, after the calibration
    assert first.returncode == 2, first.stderr
    assert "too few stripe edges" in first.stderr and "Traceback" not in first.stderr
    cameras = (out / "cameras.txt").read_text()
    assert "1280x720" in cameras and "left/right: as given" in cameras
    assert len(list((out / "pairs").glob("*_L.png"))) == 10 and len(list((out / "pairs").glob("*_R.png"))) == 10
    from service.calib.calibration import load_calibration

    cal = load_calibration(out / "rig.yaml")
    assert cal.rectification().baseline_cm == pytest.approx(8.0, rel=0.03)  # rig1: 80.2 mm published
    assert not swapped_by_calibration(cal.T)
    again = ranging(*args)
    assert "rig.yaml exists, skipped" in again.stdout


def test_live_setup_refuses_exchanged_cameras(tmp_path):
    pairs = _rig1()
    out = tmp_path / "robot"
    run = ranging(
        "setup",
        "--left",
        f"file:{pairs}/%d_R.png",
        "--right",
        f"file:{pairs}/%d_L.png",
        "--square",
        "6.05",
        "--count",
        "10",
        "--out-dir",
        out,
    )
    assert run.returncode == 2
    assert "swap --left and --right" in run.stderr and "Traceback" not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
    assert not (out / "rig.yaml").exists()


def test_board_disparity_sign():
    pairs = _rig1()
    left = cv2.imread(str(pairs / "0_L.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(pairs / "0_R.png"), cv2.IMREAD_GRAYSCALE)
    shift = board_disparity(left, right, (7, 6))
    assert shift is not None and shift > 0
    assert board_disparity(right, left, (7, 6)) == pytest.approx(-shift)
    assert board_disparity(np.zeros_like(left), right, (7, 6)) is None
    assert swapped_by_calibration(np.array([7.9, 0.0, 0.0])) and not swapped_by_calibration(np.array([-7.9, 0, 0]))


def test_live_setup_grabs_the_ribbon_through_the_left_camera(tmp_path):
    """With the calibration done (rig.yaml there: the step is skipped) and no --ribbon-photo, the
    ribbon is grabbed from the left camera, kept, and the table built from it through the
    calibration: the sample photo's expected figures."""
    rec = tmp_path / "rec"
    rec.mkdir()
    photo = cv2.imread(str(EXAMPLES / "ribbon_left_raw.png"), cv2.IMREAD_COLOR)
    for k in range(3):
        cv2.imwrite(str(rec / f"{k}_L.png"), photo)
        cv2.imwrite(str(rec / f"{k}_R.png"), photo)
    out = tmp_path / "robot"
    out.mkdir()
    shutil.copy(EXAMPLES / "rig.yaml", out / "rig.yaml")
    run = ranging("setup", "--left", f"file:{rec}/%d_L.png", "--right", f"file:{rec}/%d_R.png", "--out-dir", out)
    assert run.returncode == 0, run.stderr
    assert "no chessboard in both views" in (out / "cameras.txt").read_text()
    assert "rig.yaml exists, skipped" in run.stdout and "ribbon photo: grabbed" in run.stdout
    grabbed = cv2.imread(str(out / "ribbon_left_raw.png"), cv2.IMREAD_COLOR)
    assert np.array_equal(grabbed, photo)
    table = out / "left_320x240.npz"
    lookup = ranging("table", "lookup", table, "--point", "160,150", "--json")
    assert lookup.returncode == 0, lookup.stderr
    expected = json.loads((EXAMPLES / "expected.json").read_text())["lookup_rectified_px"][0]
    assert json.loads(lookup.stdout)["points"][0]["distance_cm"] == pytest.approx(expected["distance_cm"], abs=0.05)


@pytest.mark.parametrize("told_cm, fails", [(120.0, False), (100.0, True)])
def test_live_setup_ends_with_a_known_distance_check(tmp_path, told_cm, fails):
    """The last step measures a target the user puts at a known distance: a rendered textured
    board 120 cm ahead of an ideal rig (f = 293 px, B = 16 cm); told 120 cm the set-up passes, told
    100 cm (20 % off) it fails with exit 1 and says so. Calibration and table exist: skipped."""
    from service.calib.calibration import ideal_calibration, save_calibration
    from service.sim import render as rd
    from service.sim.degrade import degrade_webcam

    left_cam, right_cam = rd.stereo_rig(f_px=293.0, baseline_cm=16.0, width=320, height=240, pitch_deg=0.0)
    board = rd.board_facing(left_cam, 120.0, (80.0, 60.0), seed=5, texel_cm=0.4)
    rng = np.random.default_rng(5)
    rec = tmp_path / "rec"
    rec.mkdir()
    left = degrade_webcam(rd.render(left_cam, [board]), rng=rng)
    right = degrade_webcam(rd.render(right_cam, [board]), rng=rng)
    for k in range(2):
        cv2.imwrite(str(rec / f"{k}_L.png"), left)
        cv2.imwrite(str(rec / f"{k}_R.png"), right)
    out = tmp_path / "robot"
    out.mkdir()
    save_calibration(ideal_calibration(f_px=293.0, baseline_cm=16.0, width=320, height=240), out / "rig.yaml")
    build = ranging(
        "table",
        "build",
        EXAMPLES / "ribbon_left_raw.png",
        "--ribbon",
        "scale2",
        "--calibration",
        EXAMPLES / "rig.yaml",
        "--out",
        out / "left_320x240.npz",
    )
    assert build.returncode == 0, build.stderr
    run = ranging(
        "setup",
        "--left",
        f"file:{rec}/%d_L.png",
        "--right",
        f"file:{rec}/%d_R.png",
        "--out-dir",
        out,
        "--check-distance-cm",
        told_cm,
    )
    assert "table: " in run.stdout and "exists, skipped" in run.stdout
    measured = re.search(r"check: the target measures ([0-9.]+) cm", run.stdout)
    assert measured, run.stdout + run.stderr
    assert float(measured.group(1)) == pytest.approx(120.0, rel=0.01)
    if fails:
        assert run.returncode == 1 and "check failed" in run.stderr and "Traceback" not in run.stderr
    else:
        assert run.returncode == 0, run.stderr
