"""``ranging measure`` end to end: rendered pairs written as PNG, a calibration file, a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench import bench_depth as target
from service.calib.calibration import ideal_calibration, load_calibration, save_calibration
from service.cli import main as cli
from service.core.geometry import PinholeCamera
from service.fusion.regression import fit_distance_regression
from service.sim import render as rd
from service.sim.degrade import degrade_webcam
from service.sim.textures import procedural_texture

ROOT = Path(__file__).resolve().parents[2]
F_PX, B_CM, W, H = target.F_PX, target.BASELINE_CM, target.WIDTH, target.HEIGHT
KEYS = {"depth_cm", "range_cm", "disparity_px", "confidence", "too_close", "nearest_cm"}


def ranging(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service", *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A board at 150 cm, right of centre, rendered full-frame and degraded like a webcam."""
    folder = tmp_path_factory.mktemp("measure")
    case = target.BoardCase(
        distance_cm=150.0,
        seed=4242,
        u_c=210.0,
        v_c=100.0,
        roi_half_px=20,
        board_cm=(50.0, 40.0),
        texel_cm=0.3,
        row_shift_px=0.3,
        measurable=True,
    )
    left, right, roi, top = target.render_case(case)
    assert top == 0
    cv2.imwrite(str(folder / "left.png"), left)
    cv2.imwrite(str(folder / "right.png"), right)
    cal = ideal_calibration(f_px=F_PX, baseline_cm=B_CM, width=W, height=H)
    save_calibration(cal, folder / "rig.yaml")
    return {"dir": folder, "case": case, "roi": ",".join(map(str, roi)), "roi_tuple": roi}


@pytest.mark.system
def test_measure_json_on_rendered_board(scene):
    d = scene["dir"]
    out = ranging(
        "measure",
        "--calibration",
        d / "rig.yaml",
        d / "left.png",
        d / "right.png",
        "--roi",
        scene["roi"],
        "--method",
        "cbma",
        "--max-disparity",
        "80",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert set(result) == KEYS
    case = scene["case"]
    assert result["depth_cm"] == pytest.approx(case.distance_cm, rel=0.01)
    assert result["disparity_px"] == pytest.approx(case.disparity_px, abs=0.3)
    # the ROI centre ray is off-axis: range = depth · |(u−cx, v−cy, f)| / f
    x0, y0, x1, y1 = scene["roi_tuple"]
    uc, vc = (x0 + x1 - 1) / 2, (y0 + y1 - 1) / 2
    scale = np.sqrt(1 + ((uc - target.CX) / F_PX) ** 2 + ((vc - target.CY) / F_PX) ** 2)
    assert result["range_cm"] == pytest.approx(result["depth_cm"] * scale, rel=1e-9)
    assert 0.5 < result["confidence"] <= 1.0


@pytest.mark.system
def test_measure_text_output_and_bm(scene):
    d = scene["dir"]
    out = ranging(
        "measure",
        "--calibration",
        d / "rig.yaml",
        d / "left.png",
        d / "right.png",
        "--roi",
        scene["roi"],
        "--method",
        "bm",
        "--max-disparity",
        "80",
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("depth ") and "z = f·B/d" in out.stdout
    depth = float(out.stdout.split()[1])
    assert depth == pytest.approx(150.0, rel=0.01)


@pytest.mark.system
def test_measure_uses_the_stored_regression(scene, tmp_path):
    d = scene["dir"]
    # a regression fitted to a rig whose matcher reads 1.5 px too much
    z = np.repeat(np.arange(60.0, 401.0, 20.0), 3)
    disp = F_PX * B_CM / z + 1.5 + np.random.default_rng(0).normal(0, 0.03, z.size)
    reg = fit_distance_regression(disp, z)
    cal = load_calibration(d / "rig.yaml").replace(regression=reg.to_dict())
    save_calibration(cal, tmp_path / "rig-reg.yaml")
    common = [
        "measure",
        d / "left.png",
        d / "right.png",
        "--roi",
        scene["roi"],
        "--max-disparity",
        "80",
        "--json",
        "--method",
        "bm",
    ]
    with_reg = json.loads(ranging(*common, "--calibration", tmp_path / "rig-reg.yaml").stdout)
    bare = json.loads(ranging(*common, "--calibration", tmp_path / "rig-reg.yaml", "--no-regression").stdout)
    assert with_reg["disparity_px"] == bare["disparity_px"]
    assert with_reg["depth_cm"] == pytest.approx(float(reg.predict(bare["disparity_px"])), rel=1e-9)
    assert with_reg["depth_cm"] > bare["depth_cm"] * 1.015  # the 1.5 px offset taken out (~2.4 % at 150 cm)


@pytest.mark.system
def test_measure_rectifies_a_rotated_rig(tmp_path):
    # right camera yawed 1.5° and rolled 0.5° relative to the left: raw rows do not match;
    # the calibration's rectification must bring the board back to its true distance
    left_cam, right_cam = rd.stereo_rig(f_px=F_PX, baseline_cm=B_CM, width=W, height=H, pitch_deg=0.0)
    turn = cv2.Rodrigues(np.radians([0.0, 1.5, 0.5]))[0]  # in the right camera's own frame
    w2c_right = turn @ right_cam.world_to_camera
    right_cam = PinholeCamera(F_PX, right_cam.cx, right_cam.cy, W, H, right_cam.position_cm, w2c_right)
    distance = 120.0
    board = rd.board_facing(left_cam, distance, (80.0, 60.0), offset_cm=(12.0, 0.0), seed=99, texel_cm=0.3)
    rng = np.random.default_rng(3)
    left = degrade_webcam(rd.render(left_cam, [board]), rng=rng)
    right = degrade_webcam(rd.render(right_cam, [board]), rng=rng)
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    k = np.array([[F_PX, 0, left_cam.cx], [0, F_PX, left_cam.cy], [0, 0, 1.0]])
    rot = w2c_right @ left_cam.world_to_camera.T  # X_right = R X_left + T
    t = w2c_right @ (left_cam.position_cm - right_cam.position_cm)
    base = ideal_calibration(f_px=F_PX, baseline_cm=B_CM, width=W, height=H)
    cal = base.replace(M1=k, M2=k.copy(), R=rot, T=t.reshape(3, 1))
    save_calibration(cal, tmp_path / "rot.yaml")
    common = [
        "measure",
        "--calibration",
        tmp_path / "rot.yaml",
        tmp_path / "l.png",
        tmp_path / "r.png",
        "--roi",
        "170,90,230,150",
        "--max-disparity",
        "112",
        "--json",
    ]
    result = json.loads(ranging(*common).stdout)
    # depth of the board plane along the *rectified* axis, which is turned by < 1° from the left one
    assert result["depth_cm"] == pytest.approx(distance, rel=0.01)
    assert result["confidence"] > 0.5


@pytest.mark.system
def test_measure_nothing_valid_exits_1(tmp_path):
    grey = np.full((H, W, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "l.png"), grey)
    cv2.imwrite(str(tmp_path / "r.png"), grey)
    save_calibration(ideal_calibration(f_px=F_PX, baseline_cm=B_CM, width=W, height=H), tmp_path / "c.yaml")
    out = ranging(
        "measure",
        "--calibration",
        tmp_path / "c.yaml",
        tmp_path / "l.png",
        tmp_path / "r.png",
        "--roi",
        "100,100,140,140",
        "--method",
        "bm",
        "--json",
    )
    assert out.returncode == 1
    result = json.loads(out.stdout)
    assert result.pop("nearest_cm") > 0
    assert result == {"depth_cm": None, "range_cm": None, "disparity_px": None, "confidence": 0.0, "too_close": False}
    assert "no valid disparity" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.system
def test_measure_board_at_30_cm_exits_1_with_nulls(tmp_path):
    # 30 cm: d ≈ 313 px, only 7 columns common to both 320-px views: no block can match there.
    # Exit 1 and all-null JSON (confidence 0); --dense shows the interpolated map's wrong answer.
    case = target.board_cases((30,), poses=1, seed=7)[0]
    assert not case.measurable
    left, right, roi, top = target.render_case(case)
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    save_calibration(ideal_calibration(f_px=F_PX, baseline_cm=B_CM, width=W, height=H), tmp_path / "c.yaml")
    common = [
        "measure",
        "--calibration",
        tmp_path / "c.yaml",
        tmp_path / "l.png",
        tmp_path / "r.png",
        "--roi",
        ",".join(map(str, roi)),
        "--max-disparity",
        "319",
        "--json",
    ]
    out = ranging(*common)
    assert out.returncode == 1, out.stderr
    result = json.loads(out.stdout)
    assert result.pop("nearest_cm") > 0
    assert result == {"depth_cm": None, "range_cm": None, "disparity_px": None, "confidence": 0.0, "too_close": False}
    assert "nothing in it was matched" in out.stderr and "Traceback" not in out.stderr
    dense = ranging(*common, "--dense")
    assert dense.returncode == 0, dense.stderr
    assert abs(json.loads(dense.stdout)["depth_cm"] / 30.0 - 1) > 0.1  # the fault fill=False removes


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, scene):
    folder = tmp_path_factory.mktemp("bad")
    (folder / "notimage.png").write_text("hello")
    cv2.imwrite(str(folder / "small.png"), np.zeros((120, 160, 3), np.uint8))
    text = (scene["dir"] / "rig.yaml").read_text()
    (folder / "truncated.yaml").write_text(text[: len(text) // 2])
    save_calibration(ideal_calibration(f_px=F_PX, baseline_cm=B_CM, width=640, height=480), folder / "vga.yaml")
    return folder


@pytest.mark.parametrize(
    "change, message",
    [
        ({"--roi": "0,0,400,100"}, "outside the 320x240 image"),
        ({"--roi": "50,50,40,60"}, "empty or outside"),
        ({"--roi": "1,2,3"}, "x0,y0,x1,y1"),
        ({"--roi": "a,b,c,d"}, "x0,y0,x1,y1"),
        ({"right": "missing.png"}, "no such file"),
        ({"right": "BAD/notimage.png"}, "not a readable image"),
        ({"right": "BAD/small.png"}, "is 320x240 but right image"),
        ({"left": "BAD/small.png", "right": "BAD/small.png"}, "is 160x120 but"),
        ({"--calibration": "BAD/truncated.yaml"}, "truncated.yaml"),
        ({"--calibration": "BAD/vga.yaml"}, "for 640x480 images"),
        ({"--calibration": "nope.yaml"}, "calibration file not found"),
        ({"--max-disparity": "400"}, "max_disparity"),
    ],
)
def test_measure_bad_input_one_message_exit_2(scene, bad_files, change, message, capsys):
    # in-process through service.cli.main.main (the same dispatcher and error handling as the console
    # script; the subprocess tests below check the no-traceback behaviour of the real process)
    d = scene["dir"]
    args = {
        "--calibration": str(d / "rig.yaml"),
        "left": str(d / "left.png"),
        "right": str(d / "right.png"),
        "--roi": scene["roi"],
        "--max-disparity": "64",
    }
    for key, value in change.items():
        args[key] = value.replace("BAD", str(bad_files)) if "BAD" in value else value
    argv = [
        "measure",
        "--calibration",
        args["--calibration"],
        args["left"],
        args["right"],
        "--roi",
        args["--roi"],
        "--max-disparity",
        args["--max-disparity"],
        "--method",
        "bm",
        "--json",
    ]
    assert cli.main(argv) == 2
    out = capsys.readouterr()
    assert out.out == ""
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ranging: error:"), out.err
    assert message in lines[0]


@pytest.mark.system
@pytest.mark.parametrize("roi, calibration", [("0,0,400,100", "rig.yaml"), ("10,10,50,50", "BAD/truncated.yaml")])
def test_measure_bad_input_subprocess_no_traceback(scene, bad_files, roi, calibration):
    d = scene["dir"]
    calibration = calibration.replace("BAD", str(bad_files)) if "BAD" in calibration else d / calibration
    out = ranging(
        "measure",
        "--calibration",
        calibration,
        d / "left.png",
        d / "right.png",
        "--roi",
        roi,
        "--method",
        "bm",
        "--json",
    )
    assert out.returncode == 2 and out.stdout == ""
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and out.stderr.startswith("ranging: error:")


@pytest.mark.system
def test_measure_usage_errors_exit_2(scene):
    d = scene["dir"]
    out = ranging("measure", d / "left.png", d / "right.png", "--roi", "0,0,10,10")  # no --calibration
    assert out.returncode == 2 and "--calibration" in out.stderr and "Traceback" not in out.stderr
    out = ranging(
        "measure",
        "--calibration",
        d / "rig.yaml",
        d / "left.png",
        d / "right.png",
        "--roi",
        "0,0,10,10",
        "--method",
        "magic",
    )
    assert out.returncode == 2 and "invalid choice" in out.stderr


# -- near targets (issue 9): never reported far ------------------------------------------------

NEAR_F_PX = 293.0  # the rig: f ≈ 293 px, B = 16 cm, 320×240; 0.3 m ↔ 156 px


def _near_board_pair(tmp_path: Path, distance_cm: float, *, u_c: float, seed: int) -> tuple[Path, Path, str]:
    """A textured board at ``distance_cm`` in front of a wall, both views webcam-degraded; the ROI inside it."""
    left_cam, right_cam = rd.stereo_rig(f_px=NEAR_F_PX, baseline_cm=B_CM, width=W, height=H, pitch_deg=0.0)
    cx, cy = left_cam.cx, left_cam.cy
    z = distance_cm
    board = rd.board_facing(
        left_cam, z, (40.0, 30.0), offset_cm=((u_c - cx) * z / NEAR_F_PX, 0.0), seed=seed, texel_cm=0.2
    )
    c2w = left_cam.camera_to_world
    wall = rd.TexturedPlane(
        centre_cm=left_cam.position_cm + 300.0 * c2w[:, 2],
        normal=-c2w[:, 2],
        axis_u=c2w[:, 0],
        size_cm=None,
        texture=procedural_texture((256, 256), seed=seed + 1),
        texel_cm=1.0,
    )
    rng = np.random.default_rng(seed)
    left = degrade_webcam(rd.render(left_cam, [board, wall]), rng=rng)
    right = degrade_webcam(rd.render(right_cam, [board, wall]), rng=rng, row_shift_px=0.3)
    cv2.imwrite(str(tmp_path / f"l{distance_cm:.0f}.png"), left)
    cv2.imwrite(str(tmp_path / f"r{distance_cm:.0f}.png"), right)
    calib = tmp_path / "near.yaml"
    save_calibration(ideal_calibration(f_px=NEAR_F_PX, baseline_cm=B_CM, width=W, height=H), calib)
    roi = f"{int(u_c) - 12},{int(cy) - 12},{int(u_c) + 13},{int(cy) + 13}"
    return tmp_path / f"l{distance_cm:.0f}.png", tmp_path / f"r{distance_cm:.0f}.png", roi


@pytest.mark.system
@pytest.mark.parametrize("distance_cm", [20.0, 24.0, 28.0])
def test_measure_board_nearer_than_the_range_is_too_close(tmp_path, distance_cm):
    # the default search covers 0.3 m (159 disparities here); a nearer board gets no distance
    left, right, roi = _near_board_pair(tmp_path, distance_cm, u_c=270.0, seed=int(distance_cm))
    out = ranging("measure", "--calibration", tmp_path / "near.yaml", left, right, "--roi", roi, "--json")
    assert out.returncode == 1, out.stderr
    result = json.loads(out.stdout)
    assert result["too_close"] is True and result["depth_cm"] is None and result["range_cm"] is None
    assert result["nearest_cm"] == pytest.approx(NEAR_F_PX * B_CM / 157, abs=0.1)
    assert "too close" in out.stderr and "Traceback" not in out.stderr
    text = ranging("measure", "--calibration", tmp_path / "near.yaml", left, right, "--roi", roi)
    assert text.returncode == 1 and text.stdout.startswith("too close:")


@pytest.mark.system
@pytest.mark.parametrize("distance_cm", [30.0, 45.0, 74.0])
def test_measure_near_board_within_the_default_range(tmp_path, distance_cm):
    # the failures: 30 cm answered 74 cm, 45 cm answered 170 cm with a bare 64-disparity search
    left, right, roi = _near_board_pair(tmp_path, distance_cm, u_c=250.0, seed=int(distance_cm))
    out = ranging("measure", "--calibration", tmp_path / "near.yaml", left, right, "--roi", roi, "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["too_close"] is False
    assert result["depth_cm"] == pytest.approx(distance_cm, rel=0.01)
