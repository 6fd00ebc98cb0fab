"""Messages for the wrong file in the wrong place (issue 13, item 8): one line on stderr naming the
file and what to do, exit code 2, no numpy/OpenCV internals. Real ``ranging`` processes."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.system

ROOT = Path(__file__).resolve().parents[2]
RANGING = str(Path(sys.executable).with_name("ranging"))
EXAMPLES = ROOT / "calibration_tables" / "examples"
INTERNALS = ("allow_pickle", "pickle", "persistence", ".cpp", "OpenCV(", "Traceback", "error: (-")


def ranging(*args) -> subprocess.CompletedProcess:
    return subprocess.run([RANGING, *map(str, args)], capture_output=True, text=True, timeout=120)


def one_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    # progress lines ("calibrate: 2/2 pairs read ...") are not errors
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not re.match(r"calibrate: \d+/\d+ pairs read", ln)]
    assert len(lines) == 1, proc.stderr
    for word in INTERNALS:
        assert word not in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("files")
    assert (
        ranging(
            "calibrate",
            "ideal",
            "--size",
            "320x240",
            "--focal-px",
            "220",
            "--baseline-cm",
            "8",
            "--out",
            d / "rig.yaml",
        ).returncode
        == 0
    )
    proc = ranging(
        "table",
        "build",
        EXAMPLES / "ribbon_left_raw.png",
        "--ribbon",
        "scale2",
        "--calibration",
        EXAMPLES / "rig.yaml",
        "--out",
        d / "table.npz",
    )
    assert proc.returncode == 0, proc.stderr
    return d


def test_a_calibration_yaml_given_as_the_table(files):
    line = one_line(ranging("table", "lookup", files / "rig.yaml", "--point", "160,150"))
    assert str(files / "rig.yaml") in line
    assert "is a calibration file (YAML), not a floor table" in line and "ranging table build" in line


def test_a_table_given_as_the_calibration(files):
    line = one_line(
        ranging(
            "table",
            "build",
            EXAMPLES / "ribbon_left_raw.png",
            "--ribbon",
            "scale2",
            "--calibration",
            files / "table.npz",
            "--out",
            files / "other.npz",
        )
    )
    assert str(files / "table.npz") in line
    assert "not a calibration file" in line and "YAML file `ranging calibrate` writes" in line
    line = one_line(
        ranging(
            "measure",
            "--calibration",
            files / "table.npz",
            EXAMPLES / "ribbon_left_raw.png",
            EXAMPLES / "ribbon_left_raw.png",
            "--roi",
            "1,1,5,5",
        )
    )
    assert str(files / "table.npz") in line and "not a calibration file" in line


@pytest.mark.parametrize("fraction", [0.03, 0.15, 0.3, 0.5, 0.7, 0.9, 0.97])
def test_a_truncated_calibration_names_the_file_not_the_parser(files, tmp_path, fraction):
    data = (files / "rig.yaml").read_bytes()
    cut = tmp_path / "cut.yaml"
    cut.write_bytes(data[: int(len(data) * fraction)])
    line = one_line(
        ranging(
            "table",
            "build",
            EXAMPLES / "ribbon_left_raw.png",
            "--ribbon",
            "scale2",
            "--calibration",
            cut,
            "--out",
            tmp_path / "t.npz",
        )
    )
    assert str(cut) in line
    assert "truncated" in line and "ranging calibrate" in line, line


def test_a_folder_of_unreadable_pairs(tmp_path):
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    for n in range(3):
        for side in "LR":
            (pairs / f"{n}_{side}.png").write_bytes(b"not a png at all\n" * n)
    line = one_line(
        ranging(
            "calibrate", "stereo", "--pairs", pairs, "--board", "7x6", "--square", "2.5", "--out", tmp_path / "o.yaml"
        )
    )
    assert f"6 files in {pairs} could not be read as images" in line, line
    assert "board not found" not in line and "was not found" not in line


def test_some_unreadable_and_the_rest_without_a_board(tmp_path):
    import cv2
    import numpy as np

    pairs = tmp_path / "pairs"
    pairs.mkdir()
    blank = np.full((240, 320), 128, np.uint8)
    cv2.imwrite(str(pairs / "0_L.png"), blank)
    cv2.imwrite(str(pairs / "0_R.png"), blank)
    (pairs / "1_L.png").write_bytes(b"")
    (pairs / "1_R.png").write_bytes(b"")
    line = one_line(
        ranging(
            "calibrate", "stereo", "--pairs", pairs, "--board", "7x6", "--square", "2.5", "--out", tmp_path / "o.yaml"
        )
    )
    assert "2 files in" in line and "could not be read as images" in line
    assert "in the 2 others the board (7x6 inner corners) was not found" in line
