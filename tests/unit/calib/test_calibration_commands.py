"""``ranging calibrate``: bad input (exit 2, one message), the ROS camera_info import, the distance regression."""

from __future__ import annotations

import json
import subprocess

import cv2
import numpy as np
import pytest

from service.calib.calibration import StereoCalibration, ideal_calibration, load_calibration, save_calibration
from service.core.errors import CalibrationError
from tests.conftest import shared_path
from tests.support.calibration import reference_rig1, run_cli


# -- bad input ------------------------------------------------------------------------------------
def _no_traceback(proc: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in proc.stderr, proc.stderr


BAD_INPUT = [
    (
        ["calibrate", "stereo", "--pairs", "/nonexistent/dir", "--board", "7x6", "--square", "2", "--out", "x.yaml"],
        "not a folder",
    ),
    (
        ["calibrate", "stereo", "--pairs", "{tmp}", "--board", "7by6", "--square", "2", "--out", "{tmp}/x.yaml"],
        "COLSxROWS",
    ),
    (["calibrate", "stereo", "--pairs", "{tmp}", "--board", "7x6", "--square", "0", "--out", "{tmp}/x.yaml"], "square"),
    (
        ["calibrate", "stereo", "--pairs", "{tmp}", "--board", "7x6", "--square", "2", "--out", "{tmp}/x.yaml"],
        "no image pairs",
    ),
    (
        ["calibrate", "stereo", "--pairs", "{blank}", "--board", "7x6", "--square", "2", "--out", "{tmp}/x.yaml"],
        "not found",
    ),
    (
        [
            "calibrate",
            "stereo",
            "--left",
            "v4l2:/dev/video99",
            "--right",
            "v4l2:/dev/video98",
            "--board",
            "7x6",
            "--square",
            "2",
            "--out",
            "{tmp}/x.yaml",
        ],
        "cannot open",
    ),
    (
        [
            "calibrate",
            "stereo",
            "--left",
            "v4l2:/dev/video99",
            "--board",
            "7x6",
            "--square",
            "2",
            "--out",
            "{tmp}/x.yaml",
        ],
        "--right",
    ),
    (
        [
            "calibrate",
            "stereo",
            "--left",
            "usb:3",
            "--right",
            "usb:4",
            "--board",
            "7x6",
            "--square",
            "2",
            "--out",
            "{tmp}/x.yaml",
        ],
        "v4l2",
    ),
    (["calibrate", "ros", "{tmp}/none_l.yaml", "{tmp}/none_r.yaml", "--out", "{tmp}/x.yaml"], "not found"),
    (["calibrate", "regression", "--calibration", "{tmp}/none.yaml", "--samples", "{tmp}/s.csv"], "none.yaml"),
    (["calibrate", "regression", "--calibration", "{calib}", "--samples", "{tmp}/s.csv"], "s.csv"),
    (["calibrate", "regression", "--calibration", "{calib}", "--samples", "{badcsv}"], "bad.csv line 3"),
    (["calibrate", "regression", "--calibration", "{calib}", "--samples", "{badcsv}", "--orders", "x"], "--orders"),
    (["calibrate", "regression", "--calibration", "{corrupt}", "--samples", "{badcsv}"], "corrupt.yaml"),
]


@pytest.mark.parametrize("args, message", BAD_INPUT)
def test_cli_bad_input_exit_2_with_one_message(tmp_path, capsys, args, message):
    """In-process through service.cli.main.main (the same code path as the console script)."""
    from service.cli.main import main

    subs = _bad_input_files(tmp_path)
    code = main([a.format(**subs) for a in args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err and err.count("ranging: error:") == 1
    assert not (tmp_path / "x.yaml").exists()


@pytest.mark.system
@pytest.mark.parametrize("case", [0, 4, 11])
def test_cli_bad_input_exit_2_without_traceback_subprocess(tmp_path, case):
    args, message = BAD_INPUT[case]
    subs = _bad_input_files(tmp_path)
    proc = run_cli(*[a.format(**subs) for a in args])
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    _no_traceback(proc)
    assert message in proc.stderr


def _bad_input_files(tmp_path) -> dict:
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        for side in "LR":
            cv2.imwrite(str(blank / f"{i}_{side}.png"), np.full((48, 64), 120 + i, np.uint8))
    calib = save_calibration(ideal_calibration(f_px=300, baseline_cm=16, width=320, height=240), tmp_path / "c.yaml")
    (tmp_path / "bad.csv").write_text("disparity_px,distance_cm\n10,100\n5,abc\n")
    (tmp_path / "corrupt.yaml").write_text(calib.read_text()[:200])
    return {
        "tmp": str(tmp_path),
        "blank": str(blank),
        "calib": str(calib),
        "badcsv": str(tmp_path / "bad.csv"),
        "corrupt": str(tmp_path / "corrupt.yaml"),
    }


# -- ROS camera_info import ---------------------------------------------------------------------------
# A camera_info pair as ROS's camera_calibration writes it (values of a known rig: f = 420 px,
# 320x240, baseline 0.12 m, distortion, right camera turned 1° about y; rectified P from OpenCV).
def _ros_pair_of_known_rig() -> tuple[StereoCalibration, str, str]:
    from service.calib.ros import ros_camera_info_yaml

    m1 = np.array([[420.0, 0, 161.5], [0, 419.0, 118.25], [0, 0, 1]])
    m2 = np.array([[421.5, 0, 158.0], [0, 420.5, 121.0], [0, 0, 1]])
    rot = cv2.Rodrigues(np.array([0.002, np.radians(1.0), -0.003]))[0]
    t = -rot @ np.array([[12.0], [0.1], [0.05]])
    cal = StereoCalibration(
        image_size=(320, 240),
        M1=m1,
        D1=[[-0.12, 0.05, 0.001, -0.0005, 0.0]],
        M2=m2,
        D2=[[-0.11, 0.04, -0.0007, 0.0003, 0.0]],
        R=rot,
        T=t,
        units="cm",
    )
    return (
        cal,
        ros_camera_info_yaml(cal, "left", camera_name="narrow_stereo/left"),
        ros_camera_info_yaml(cal, "right", camera_name="narrow_stereo/right"),
    )


@pytest.mark.system
def test_ros_import_round_trip(tmp_path):
    cal, left_text, right_text = _ros_pair_of_known_rig()
    assert "projection_matrix:\n  rows: 3\n  cols: 4\n  data: [" in right_text
    assert "distortion_model: plumb_bob" in left_text
    (tmp_path / "left.yaml").write_text(left_text)
    (tmp_path / "right.yaml").write_text(right_text)
    out = tmp_path / "calib.yaml"
    proc = run_cli(
        "calibrate", "ros", str(tmp_path / "left.yaml"), str(tmp_path / "right.yaml"), "--out", str(out), "--json"
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["units"] == "cm" and summary["baseline"] == pytest.approx(cal.baseline, rel=1e-9)
    back = load_calibration(out)
    np.testing.assert_allclose(back.R, cal.R, atol=1e-12)
    np.testing.assert_allclose(back.T, cal.T, rtol=1e-9, atol=1e-12)
    for name in ("M1", "D1", "M2", "D2"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cal, name))
    a, b = back.rectification(), cal.rectification()
    assert a.focal_px == pytest.approx(b.focal_px) and a.baseline_cm == pytest.approx(b.baseline_cm, rel=1e-9)
    np.testing.assert_allclose(a.Q, b.Q, rtol=1e-9, atol=1e-12)
    # --units mm: T (and P2, Q) rescaled, geometry unchanged
    from service.cli.main import main

    assert (
        main(
            [
                "calibrate",
                "ros",
                str(tmp_path / "left.yaml"),
                str(tmp_path / "right.yaml"),
                "--out",
                str(tmp_path / "mm.yaml"),
                "--units",
                "mm",
            ]
        )
        == 0
    )
    mm = load_calibration(tmp_path / "mm.yaml")
    np.testing.assert_allclose(mm.T, 10 * cal.T, rtol=1e-9)
    assert mm.rectification().baseline_cm == pytest.approx(b.baseline_cm, rel=1e-9)


def test_ros_handwritten_file_in_metres(tmp_path):
    """A rectified camera_info pair (identity R, no distortion): baseline from P2[0,3] = -fx·B."""
    from service.calib.ros import calibration_from_ros, parse_ros_camera_info

    def info(name, tx):
        return (
            f"image_width: 640\nimage_height: 480\ncamera_name: {name}\n"
            "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n"
            "distortion_model: plumb_bob\n"
            "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\n"
            "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
            f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: [500, 0, 320, {tx}, 0, 500, 240, 0, 0, 0, 1, 0]\n"
        )

    cal = calibration_from_ros(parse_ros_camera_info(info("l", 0)), parse_ros_camera_info(info("r", -80.0)))
    np.testing.assert_allclose(cal.T.ravel(), [-16.0, 0.0, 0.0])  # 0.16 m → cm, stereoCalibrate sign
    assert cal.rectification().baseline_cm == pytest.approx(16.0) and cal.rectification().focal_px == 500.0
    with pytest.raises(CalibrationError, match="swapped"):
        calibration_from_ros(parse_ros_camera_info(info("r", -80.0)), parse_ros_camera_info(info("l", 0)))
    with pytest.raises(CalibrationError, match="no baseline"):
        calibration_from_ros(parse_ros_camera_info(info("l", 0)), parse_ros_camera_info(info("l", 0)))
    with pytest.raises(CalibrationError, match="here.yaml line 20: projection_matrix must have 12"):
        parse_ros_camera_info(info("l", 0).replace(", 0, 0, 1, 0]", ", 0, 1, 0]"), source="here.yaml")
    with pytest.raises(CalibrationError, match="equidistant"):
        parse_ros_camera_info(info("l", 0).replace("plumb_bob", "equidistant"))
    with pytest.raises(CalibrationError, match="image_width"):
        parse_ros_camera_info(info("l", 0).replace("image_width: 640\n", ""))


# A camera_info as a YAML library writes it (PyYAML's and ruamel's default block style: one number
# a line), with an anchor and an alias; OpenCV's FileStorage rejected it ("incorrect indentation").
BLOCK_STYLE = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo/left
camera_matrix:
  rows: 3
  cols: 3
  data:
  - 500.0
  - 0.0
  - 320.0
  - 0.0
  - 500.0
  - 240.0
  - 0.0
  - 0.0
  - 1.0
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: &identity
  - 1.0
  - 0.0
  - 0.0
  - 0.0
  - 1.0
  - 0.0
  - 0.0
  - 0.0
  - 1.0
projection_matrix:
  rows: 3
  cols: 4
  data: [500.0, 0.0, 320.0, 0.0, 0.0, 500.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def test_ros_block_style_file_with_an_anchor(tmp_path):
    from service.calib.ros import load_ros_camera_info

    path = tmp_path / "left.yaml"
    path.write_text(BLOCK_STYLE)
    info = load_ros_camera_info(path)
    np.testing.assert_array_equal(info["K"], [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_array_equal(info["R"], np.eye(3))
    assert info["P"][1, 2] == 240.0 and info["D"].shape == (1, 5) and info["camera_name"] == "narrow_stereo/left"
    # the same matrix given once, by an anchor, and used by an alias
    start = BLOCK_STYLE.index("rectification_matrix:")
    end = BLOCK_STYLE.index("projection_matrix:")
    identity = "identity: &I\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
    aliased = identity + BLOCK_STYLE[:start] + "rectification_matrix: *I\n" + BLOCK_STYLE[end:]
    np.testing.assert_array_equal(parse_info(aliased)["R"], np.eye(3))


def parse_info(text, source="left.yaml"):
    from service.calib.ros import parse_ros_camera_info

    return parse_ros_camera_info(text, source=source)


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("  - 240.0", "  - x", "left.yaml line 13: camera_matrix data[5] is not a number"),
        (
            "  - 1.0\nprojection_matrix",
            "projection_matrix",
            "left.yaml line 25: rectification_matrix must have 9 values",
        ),
        (
            "0.0, 0.0, 0.0, 0.0, 0.0]",
            "0.0, .nan, 0.0, 0.0, 0.0]",
            "left.yaml line 21: distortion_coefficients has non-fin",
        ),
        (
            "image_height: 480",
            "image_height: 480\nimage_height: 2",
            "left.yaml line 3: not a readable YAML file (found dup",
        ),
        (
            "0.0, 0.0, 0.0, 0.0, 0.0]",
            "0.0, 0.0, 0.0, 0.0, 0.0",
            "left.yaml line 22: not a readable YAML file (expected",
        ),
        ("image_width: 640", "image_width: -640", "left.yaml line 1: missing or bad image_width"),
        ("plumb_bob", "equidistant", "left.yaml line 17: distortion_model 'equidistant' is not supported"),
    ],
)
def test_ros_file_errors_name_the_file_and_line(old, new, message):
    assert old in BLOCK_STYLE
    with pytest.raises(CalibrationError) as caught:
        parse_info(BLOCK_STYLE.replace(old, new, 1))
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)


# -- ranging calibrate regression -------------------------------------------------------------------------
@pytest.mark.system
def test_cli_regression_from_csv_keeps_the_rest_of_the_file(tmp_path, capsys):
    cal, _ = reference_rig1()
    rect = cal.rectification()
    path = save_calibration(
        cal.replace(R1=rect.R1, R2=rect.R2, P1=rect.P1, P2=rect.P2, Q=rect.Q), tmp_path / "rig.yaml"
    )
    before = load_calibration(path)
    # samples: a rig whose true depth law is z = fB/(d - 1.5) (a disparity offset, as a small
    # residual rotation gives), measured with 0.05 px noise, several samples per distance
    rng = np.random.default_rng(5)
    fb = rect.focal_px * rect.baseline_cm
    distances = np.repeat(np.arange(50.0, 401.0, 25.0), 3)
    disparity = fb / distances + 1.5 + rng.normal(0, 0.05, distances.size)
    csv_path = tmp_path / "samples.csv"
    csv_path.write_text(
        "disparity_px,distance_cm\n" + "".join(f"{d:.4f},{z:g}\n" for d, z in zip(disparity, distances))
    )
    proc = run_cli("calibrate", "regression", "--calibration", str(path), "--samples", str(csv_path))
    assert proc.returncode == 0, proc.stderr
    assert "RMSE" in proc.stdout and "stored in" in proc.stdout
    after = load_calibration(path)
    for name in ("M1", "D1", "M2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"):
        np.testing.assert_array_equal(getattr(after, name), getattr(before, name))
    assert after.units == before.units and after.image_size == before.image_size
    from service.fusion.regression import DistanceRegression

    model = DistanceRegression.from_dict(after.regression)
    # the fitted model recovers the true law better than z = fB/d does
    test_d = fb / np.array([60.0, 150.0, 300.0]) + 1.5
    np.testing.assert_allclose(model.predict(test_d), [60.0, 150.0, 300.0], rtol=0.01)
    assert np.max(np.abs(fb / test_d / np.array([60.0, 150.0, 300.0]) - 1)) > 0.02
    # --out writes elsewhere and leaves the input alone; --json
    text = path.read_text()
    from service.cli.main import main

    assert (
        main(
            [
                "calibrate",
                "regression",
                "--calibration",
                str(path),
                "--samples",
                str(csv_path),
                "--out",
                str(tmp_path / "other.yaml"),
                "--json",
                "--orders",
                "1-3",
            ]
        )
        == 0
    )
    assert path.read_text() == text
    result = json.loads(capsys.readouterr().out)
    assert result["regression"]["order"] in (1, 2, 3) and result["report"]["rmse_cm"] < 5
    assert load_calibration(tmp_path / "other.yaml").regression["order"] == result["regression"]["order"]


@pytest.mark.system
def test_cli_regression_from_image_pairs(tmp_path, capsys):
    """A real textured image shifted by k px is a target at distance f·B/k."""
    scene = cv2.imread(str(shared_path("middlebury", "teddy", "left.png")), cv2.IMREAD_COLOR)
    h, w = 240, 320
    scene = scene[:h]
    f_px, baseline = 300.0, 16.0
    cal = ideal_calibration(f_px=f_px, baseline_cm=baseline, width=w, height=h)
    path = save_calibration(cal, tmp_path / "c.yaml")
    lines = ["left,right,distance_cm,x0,y0,x1,y1"]
    for k in (8, 10, 13, 16, 20, 25, 30, 36, 42):
        left = scene[:, 40 : 40 + w]  # a view where the scene is k px left of the left one's
        right = scene[:, 40 + k : 40 + k + w]
        cv2.imwrite(str(tmp_path / f"{k}_L.png"), left)
        cv2.imwrite(str(tmp_path / f"{k}_R.png"), right)
        lines.append(f"{k}_L.png,{k}_R.png,{f_px * baseline / k:.4f},100,60,220,180")
    (tmp_path / "samples.csv").write_text("\n".join(lines) + "\n")
    # (StereoBM: this tests the regression path, not the matcher; CBMA pays a JIT compile per process)
    proc = run_cli(
        "calibrate", "regression", "--calibration", str(path), "--samples", str(tmp_path), "--json", "--method", "bm"
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert len(result["report"]["rows"]) == 9
    assert result["report"]["max_rel_error_pct"] < 2.0
    stored = load_calibration(path)
    assert stored.regression["order"] == result["regression"]["order"]
    np.testing.assert_allclose(stored.regression["coefficients"], result["regression"]["coefficients"], rtol=1e-12)
    # a pair of the wrong size is refused naming the line
    cv2.imwrite(str(tmp_path / "big_L.png"), np.zeros((480, 640, 3), np.uint8))
    (tmp_path / "samples.csv").write_text(lines[0] + "\nbig_L.png,big_L.png,100,0,0,10,10\n")
    from service.cli.main import main

    assert (
        main(["calibrate", "regression", "--calibration", str(path), "--samples", str(tmp_path / "samples.csv")]) == 2
    )
    err = capsys.readouterr().err
    assert "line 2" in err and "640x480" in err
