"""``ranging setup`` from files (issue 13's guided path, the file-based half): calibrate stereo ->
table build -> table report, each step skipped when its output exists. Real processes."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from calibration_tables.table import load_table
from service.calib.calibration import load_calibration
from tests.conftest import shared_path

pytestmark = pytest.mark.system

ROOT = Path(__file__).resolve().parents[2]
RANGING = str(Path(sys.executable).with_name("ranging"))
EXAMPLES = ROOT / "calibration_tables" / "examples"


def ranging(*args) -> subprocess.CompletedProcess:
    return subprocess.run([RANGING, *map(str, args)], capture_output=True, text=True, timeout=300)


def test_setup_resumes_and_skips_done_steps(tmp_path):
    out = tmp_path / "robot"
    out.mkdir()
    shutil.copy(EXAMPLES / "rig.yaml", out / "rig.yaml")  # step 1 already done (e.g. an earlier run)
    args = (
        "setup",
        "--pairs",
        tmp_path / "no-pairs-needed",
        "--ribbon-photo",
        EXAMPLES / "ribbon_left_raw.png",
        "--truth",
        EXAMPLES / "truth_raw.csv",
        "--out-dir",
        out,
    )
    first = ranging(*args)
    assert first.returncode == 0, first.stderr
    assert "1/3 calibration: " in first.stdout and "exists, skipped" in first.stdout
    assert "2/3 table: " in first.stdout and "3/3 report: " in first.stdout
    table = load_table(out / "left_320x240.npz", image_size=(320, 240))
    assert table.header["rectified_by"] == str(out / "rig.yaml")
    assert "long     310-410 cm" in (out / "report.txt").read_text()
    assert (out / "errors.png").stat().st_size > 0
    stamp = (out / "left_320x240.npz").stat().st_mtime_ns
    second = ranging(*args)
    assert second.returncode == 0, second.stderr
    assert second.stdout.count("exists, skipped") == 3
    assert (out / "left_320x240.npz").stat().st_mtime_ns == stamp
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left


def test_setup_without_square_when_calibration_is_needed(tmp_path):
    proc = ranging(
        "setup",
        "--pairs",
        tmp_path,
        "--ribbon-photo",
        EXAMPLES / "ribbon_left_raw.png",
        "--out-dir",
        tmp_path / "robot",
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "ranging: error: --square is needed to calibrate (the side of one chessboard square, in --units)"
    ]


@pytest.mark.slow
@pytest.mark.shared
def test_setup_calibrates_then_stops_on_a_photo_of_another_camera_and_resumes(tmp_path):
    """rig1's real pairs (1280x720) calibrate; the 320x240 sample photo is refused at step 2 with one
    line, and the calibration is kept: the next run skips it."""
    pairs = shared_path("calibration", "rig1", "pairs")
    out = tmp_path / "robot"
    args = (
        "setup",
        "--pairs",
        pairs,
        "--board",
        "7x6",
        "--square",
        "6.05",
        "--ribbon-photo",
        EXAMPLES / "ribbon_left_raw.png",
        "--out-dir",
        out,
    )
    first = ranging(*args)
    assert first.returncode == 2
    errors = [ln for ln in first.stderr.splitlines() if ln.startswith("ranging: error:")]
    assert len(errors) == 1 and "is 320x240" in errors[0] and "1280x720" in errors[0], first.stderr
    assert load_calibration(out / "rig.yaml").image_size == (1280, 720)
    assert not (out / "left_1280x720.npz").exists()
    second = ranging(*args)
    assert second.returncode == 2 and "1/2 calibration: " in second.stdout and "exists, skipped" in second.stdout
