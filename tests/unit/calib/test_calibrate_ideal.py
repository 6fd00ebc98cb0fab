"""``ranging calibrate ideal`` (issue 13, item 6): a calibration for a pair that is already rectified,
from numbers or from a dataset's calibration file; and the ``--square`` unit check of
``calibrate stereo``. Real processes; dataset files from tests/data/dataset_calib and ../shared/data."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.calib.calibration import load_calibration, rectify_pair
from service.stereo import matcher as stereo
from tests.conftest import VENDORED, shared_path

pytestmark = pytest.mark.system

RANGING = str(Path(sys.executable).with_name("ranging"))
CALIBS = VENDORED / "dataset_calib"


def ranging(*args) -> subprocess.CompletedProcess:
    return subprocess.run([RANGING, *map(str, args)], capture_output=True, text=True, timeout=120)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not ln.startswith("usage:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_from_numbers_gives_an_identity_rig(tmp_path):
    out = tmp_path / "rig.yaml"
    proc = ranging(
        "calibrate", "ideal", "--size", "320x240", "--focal-px", "420", "--baseline-cm", "10", "--out", out, "--json"
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["identity"] and summary["doffs_px"] == 0
    cal = load_calibration(out)
    rect = cal.rectification()
    assert cal.image_size == (320, 240) and rect.identity
    assert rect.focal_px == 420 and rect.baseline_cm == pytest.approx(10) and (rect.cx, rect.cy) == (159.5, 119.5)
    image = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    left, right = rectify_pair(cal, image, image)
    assert left is image and right is image  # passed through, no resampling


def test_principal_point_is_kept(tmp_path):
    out = tmp_path / "rig.yaml"
    proc = ranging(
        "calibrate",
        "ideal",
        "--size",
        "320x240",
        "--focal-px",
        "300",
        "--baseline-cm",
        "6",
        "--cx",
        "158.25",
        "--cy",
        "121",
        "--out",
        out,
    )
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and "baseline 6 cm" in proc.stdout
    rect = load_calibration(out).rectification()
    assert (rect.cx, rect.cy) == (158.25, 121.0)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--size", "320", "--focal-px", "300", "--baseline-cm", "6"], ["--size '320'", "WIDTHxHEIGHT"]),
        (["--size", "320x240", "--focal-px", "-3", "--baseline-cm", "6"], ["--focal-px -3", "positive"]),
        (["--size", "320x240", "--focal-px", "300", "--baseline-cm", "0"], ["--baseline-cm 0", "positive"]),
        (["--size", "320x240", "--focal-px", "300"], ["needs --baseline-cm"]),
        (
            ["--size", "320x240", "--focal-px", "300", "--baseline-cm", "6", "--cx", "400"],
            ["--cx 400", "inside the image"],
        ),
        (["--from", "nonexistent.txt"], ["--from nonexistent.txt", "no such file"]),
        (["--from", str(CALIBS / "eth3d_terrace_calib.txt"), "--focal-px", "3"], ["drop --focal-px"]),
        (
            ["--from", str(CALIBS / "eth3d_terrace_calib.txt"), "--size", "320x240"],
            ["not a uniform scaling", "713x434"],
        ),
    ],
)
def test_bad_values_get_one_line(tmp_path, args, words):
    line = one_error_line(ranging("calibrate", "ideal", *args, "--out", tmp_path / "x.yaml"))
    for w in words:
        assert w in line, line
    assert not (tmp_path / "x.yaml").exists()


def test_a_file_that_is_no_dataset_calibration_is_named(tmp_path):
    (tmp_path / "notes.txt").write_text("hello\nworld\n")
    line = one_error_line(ranging("calibrate", "ideal", "--from", tmp_path / "notes.txt", "--out", tmp_path / "x.yaml"))
    assert "notes.txt" in line and "Middlebury" in line and "KITTI" in line


def test_eth3d_calib_txt(tmp_path):
    out = tmp_path / "eth3d.yaml"
    proc = ranging("calibrate", "ideal", "--from", CALIBS / "eth3d_terrace_calib.txt", "--out", out, "--json")
    assert proc.returncode == 0, proc.stderr
    rect = load_calibration(out).rectification()
    assert rect.identity
    assert load_calibration(out).image_size == (713, 434)
    assert (rect.focal_px, rect.cx, rect.cy) == (711.499, 376.135, 227.447)
    assert rect.baseline_cm == pytest.approx(5.99432)
    assert json.loads(proc.stdout)["from"] == f"ETH3D {CALIBS / 'eth3d_terrace_calib.txt'}"  # not "middlebury"


def test_middlebury_calib_txt_with_doffs_shifts_the_right_view(tmp_path):
    out = tmp_path / "sword.yaml"
    proc = ranging("calibrate", "ideal", "--from", CALIBS / "middlebury_sword_calib.txt", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "+515.172 px" in proc.stdout
    assert f"(Middlebury 2014 {CALIBS / 'middlebury_sword_calib.txt'})" in proc.stdout
    cal = load_calibration(out)
    rect = cal.rectification()
    assert cal.image_size == (2884, 1956) and not rect.identity
    assert (rect.focal_px, rect.cx, rect.cy) == (7125.31, 2290.766, 946.763)
    assert rect.baseline_cm == pytest.approx(16.9748)
    # the rectified right view is the raw one moved left by doffs columns (whole number here: 515 -> 515.172)
    small = tmp_path / "small.yaml"
    assert (
        ranging(
            "calibrate", "ideal", "--from", CALIBS / "middlebury_sword_calib.txt", "--size", "721x489", "--out", small
        ).returncode
        == 0
    )
    cal = load_calibration(small)
    doffs = cal.M2[0, 2] - cal.M1[0, 2]
    assert doffs == pytest.approx((2805.938 + 0.5) / 4 - (2290.766 + 0.5) / 4)
    ramp = np.tile(np.arange(721, dtype=np.float32), (489, 1))
    image = np.clip(ramp / 3, 0, 255).astype(np.uint8)
    _, right = rectify_pair(cal, image, image)
    u = np.arange(10, 400)
    np.testing.assert_allclose(right[100, u].astype(float), np.clip((u + doffs) / 3, 0, 255), atol=1.0)


@pytest.mark.shared
def test_middlebury_disparity_after_rectification_is_f_b_over_z(tmp_path):
    """Motorcycle (Middlebury 2014, 4x down): with doffs folded into the rectification the matched
    disparity is the ground truth + doffs, i.e. f·B/z."""
    scene = shared_path("middlebury", "motorcycle-2014q")
    info = tomllib.loads((scene / "scene.toml").read_text())
    left = cv2.imread(str(scene / "left.png"))
    right = cv2.imread(str(scene / "right.png"))
    h, w = left.shape[:2]
    f, cx, doffs = info["focal_px"], info["cx_left"], info["doffs_px"]
    (tmp_path / "calib.txt").write_text(
        f"cam0=[{f} 0 {cx}; 0 {f} {(h - 1) / 2}; 0 0 1]\ncam1=[{f} 0 {cx + doffs}; 0 {f} {(h - 1) / 2}; 0 0 1]\n"
        f"doffs={doffs}\nbaseline={info['baseline_mm']}\nwidth={w}\nheight={h}\n"
    )
    out = tmp_path / "moto.yaml"
    assert ranging("calibrate", "ideal", "--from", tmp_path / "calib.txt", "--out", out).returncode == 0
    cal = load_calibration(out)
    rect = cal.rectification()
    assert rect.baseline_cm == pytest.approx(info["baseline_mm"] / 10)
    gt = np.load(scene / "disp.npy")
    left_rect, right_rect = rectify_pair(cal, left, right)
    grey = lambda im: cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)  # noqa: E731
    d = stereo.disparity(grey(left_rect), grey(right_rect), method="sgbm", max_disparity=128, window=5)
    ok = np.isfinite(gt) & np.isfinite(d)
    assert np.median(np.abs(d[ok] - (gt[ok] + doffs))) < 0.5
    assert np.median(np.abs(d[ok] - gt[ok])) > 0.8 * doffs  # without the shift it would be doffs off


@pytest.mark.shared
def test_kitti_calib(tmp_path):
    calib = shared_path("kitti", "2015-000005_10", "calib.txt")
    scene = calib.parent
    info = tomllib.loads((scene / "scene.toml").read_text())
    line = one_error_line(ranging("calibrate", "ideal", "--from", calib, "--out", tmp_path / "k.yaml"))
    assert "does not state the image size" in line and "--size" in line
    height, width = cv2.imread(str(scene / "left.png")).shape[:2]
    proc = ranging(
        "calibrate", "ideal", "--from", calib, "--size", f"{width}x{height}", "--out", tmp_path / "k.yaml", "--json"
    )
    assert proc.returncode == 0, proc.stderr
    rect = load_calibration(tmp_path / "k.yaml").rectification()
    assert rect.identity
    assert rect.focal_px == pytest.approx(info["focal_px"])
    assert rect.baseline_cm == pytest.approx(100 * info["baseline_m"], abs=0.01)


# -- calibrate stereo: the square's unit ---------------------------------------------------------------
@pytest.mark.parametrize(
    "square, units, words",
    [
        ("60.5", "cm", ["--square 60.5 cm", "over 20 cm", "--square 6.05", "--units mm", "--force"]),
        ("6.05", "m", ["--square 6.05 m", "over 20 cm", "--units mm"]),
        ("0.0605", "cm", ["--square 0.0605 cm", "under 5 mm", "--force"]),
        ("-2", "cm", ["--square -2", "positive"]),
    ],
)
def test_implausible_square_is_refused_before_any_work(tmp_path, square, units, words):
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    line = one_error_line(
        ranging(
            "calibrate",
            "stereo",
            "--pairs",
            pairs,
            "--board",
            "7x6",
            "--square",
            square,
            "--units",
            units,
            "--out",
            tmp_path / "o.yaml",
        )
    )
    for w in words:
        assert w in line, line


@pytest.mark.shared
def test_square_in_mm_typed_as_cm_on_real_pairs(tmp_path):
    """rig1's squares are 60.5 mm: typed as 60.5 with the default unit (cm) the command stops at once,
    before reading the 60 images, instead of writing a baseline ten times too long."""
    pairs = shared_path("calibration", "rig1", "pairs")
    line = one_error_line(
        ranging(
            "calibrate", "stereo", "--pairs", pairs, "--board", "7x6", "--square", "60.5", "--out", tmp_path / "o.yaml"
        )
    )
    assert "--square 60.5 cm" in line and "--units mm" in line
    assert not (tmp_path / "o.yaml").exists()
