"""The calibration file (OpenCV YAML: round trips, every way a file can be broken) and its rectification."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.calib.calibration import (
    StereoCalibration,
    calibration_to_yaml,
    check_image_size,
    ideal_calibration,
    load_calibration,
    parse_calibration,
    rectify_pair,
    save_calibration,
)
from service.core.errors import CalibrationError
from tests.conftest import shared_path
from tests.support.calibration import RIG1, reference_rig1


# -- file format ----------------------------------------------------------------------------------
def test_ideal_round_trip_exact(tmp_path):
    cal = ideal_calibration(f_px=401.25, baseline_cm=16.0, width=320, height=240)
    path = save_calibration(cal, tmp_path / "calib.yaml")
    back = load_calibration(path)
    assert back.image_size == (320, 240) and back.units == "cm"
    for name in ("M1", "D1", "M2", "D2", "R", "T"):
        assert np.array_equal(getattr(back, name), getattr(cal, name)), name
    # the file holds the documented nodes, T with the stereoCalibrate sign
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("image_size").mat().tolist() == [[320, 240]]
    assert fs.getNode("T").mat().ravel().tolist() == [-16.0, 0.0, 0.0]
    assert fs.getNode("units").string() == "cm"
    fs.release()
    assert not list(tmp_path.glob(".*tmp")), "temp file left behind"


def test_real_rig_round_trip_with_rectification_and_regression(tmp_path):
    cal, _ = reference_rig1()
    rect = cal.rectification()
    regression = {
        "kind": "polynomial",
        "order": 3,
        "coefficients": [1e-3, -0.25, 31.5, 7.0],
        "rmse_cm": 1.75,
        "cv_rmse_cm": {"1": 4.0, "2": 2.0},
        "n_samples": 12,
    }
    full = cal.replace(R1=rect.R1, R2=rect.R2, P1=rect.P1, P2=rect.P2, Q=rect.Q, regression=regression)
    back = load_calibration(save_calibration(full, tmp_path / "rig.yaml"))
    assert back.units == "mm"
    for name in ("M1", "D1", "M2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"):
        assert np.array_equal(getattr(back, name), getattr(full, name)), name
    assert back.regression == regression
    rb = back.rectification()
    assert rb.focal_px == rect.focal_px and rb.baseline_cm == pytest.approx(rect.baseline_cm, rel=1e-12)


def test_ideal_rectification_is_exact_identity():
    cal = ideal_calibration(f_px=300.0, baseline_cm=12.0, width=320, height=240, cx=150.25, cy=118.0)
    rect = cal.rectification()
    assert rect.identity and rect.focal_px == 300.0 and rect.baseline_cm == 12.0
    assert (rect.cx, rect.cy) == (150.25, 118.0)
    rng = np.random.default_rng(3)
    left = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    out_l, out_r = rectify_pair(cal, left, right)
    assert np.array_equal(out_l, left) and np.array_equal(out_r, right)
    assert cal.rectification() is rect  # cached


@pytest.mark.parametrize("baseline_cm", [6.0, 16.0, 30.0])
def test_T_sign_convention_by_projection(baseline_cm):
    """A point seen by both cameras: the rectified disparity is positive and gives its depth."""
    f = 700.0
    m1 = np.array([[f, 0, 640.0], [0, f, 360.0], [0, 0, 1]])
    m2 = np.array([[f * 1.01, 0, 630.0], [0, f * 1.01, 350.0], [0, 0, 1]])
    d1 = np.array([[-0.05, 0.02, 0.001, -0.0005, 0.0]])
    d2 = np.array([[0.03, -0.01, -0.0008, 0.0004, 0.0]])
    rot, _ = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))
    # right camera baseline_cm to the right of the left one (its centre at +B on the left's x axis)
    centre_right = np.array([[baseline_cm], [0.3], [-0.2]])
    t = -rot @ centre_right
    assert t[0, 0] < 0
    cal = StereoCalibration(image_size=(1280, 720), M1=m1, D1=d1, M2=m2, D2=d2, R=rot, T=t)
    rect = cal.rectification()
    assert rect.baseline_cm == pytest.approx(np.linalg.norm(centre_right), rel=1e-9)
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-40, 40, 50), rng.uniform(-20, 20, 50), rng.uniform(60, 400, 50)])
    uv_l, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), m1, d1)
    uv_r, _ = cv2.projectPoints(pts, cv2.Rodrigues(rot)[0], t, m2, d2)
    rl = cv2.undistortPoints(uv_l, m1, d1, R=rect.R1, P=rect.P1).reshape(-1, 2)
    rr = cv2.undistortPoints(uv_r, m2, d2, R=rect.R2, P=rect.P2).reshape(-1, 2)
    np.testing.assert_allclose(rl[:, 1], rr[:, 1], atol=1e-3)  # same rows
    disparity = rl[:, 0] - rr[:, 0]
    assert np.all(disparity > 0)
    z_rect = (rect.R1 @ pts.T)[2]
    np.testing.assert_allclose(rect.focal_px * rect.baseline_cm / disparity, z_rect, rtol=1e-4)


def test_reference_rig1_rectification():
    cal, ref = reference_rig1()
    rect = cal.rectification()
    assert rect.baseline_cm == pytest.approx(np.linalg.norm(ref["T"]) / 10.0, rel=1e-9)
    assert rect.maps1[0].dtype == np.int16 and rect.maps1[0].shape == (720, 1280, 2)
    pairs = shared_path(*RIG1, "pairs")
    left = cv2.imread(str(pairs / "0_L.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(pairs / "0_R.png"), cv2.IMREAD_GRAYSCALE)
    out_l, out_r = rectify_pair(cal, left, right)
    assert out_l.shape == left.shape and out_l.dtype == np.uint8
    # after rectification the board's corners lie on the same rows in both views
    found_l, cl = cv2.findChessboardCorners(out_l, (7, 6))
    found_r, cr = cv2.findChessboardCorners(out_r, (7, 6))
    assert found_l and found_r
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    cl = cv2.cornerSubPix(out_l, cl, (11, 11), (-1, -1), crit).reshape(-1, 2)
    cr = cv2.cornerSubPix(out_r, cr, (11, 11), (-1, -1), crit).reshape(-1, 2)
    assert np.median(np.abs(cl[:, 1] - cr[:, 1])) < 0.5
    assert np.all(cl[:, 0] - cr[:, 0] > 0)


def test_image_size_mismatch_is_refused(tmp_path):
    cal = load_calibration(
        save_calibration(ideal_calibration(f_px=300, baseline_cm=16, width=320, height=240), tmp_path / "c.yaml")
    )
    image = np.zeros((480, 640), np.uint8)
    with pytest.raises(CalibrationError, match=r"640x480 .*c\.yaml is for 320x240"):
        check_image_size(cal, image)
    with pytest.raises(CalibrationError, match="640x480"):
        rectify_pair(cal, image, image)
    with pytest.raises(ValueError, match="equal shape"):
        rectify_pair(cal, np.zeros((240, 320), np.uint8), np.zeros((240, 321), np.uint8))


def _good_text() -> str:
    return calibration_to_yaml(
        ideal_calibration(f_px=300, baseline_cm=16, width=320, height=240).replace(
            regression={"kind": "polynomial", "coefficients": [1.0, 2.0]}
        )
    )


def test_missing_and_empty_and_binary_files_named(tmp_path):
    with pytest.raises(CalibrationError, match="nope.yaml.*not found"):
        load_calibration(tmp_path / "nope.yaml")
    (tmp_path / "empty.yaml").write_text("")
    with pytest.raises(CalibrationError, match="empty.yaml.*empty"):
        load_calibration(tmp_path / "empty.yaml")
    (tmp_path / "bin.yaml").write_bytes(bytes(range(256)))
    with pytest.raises(CalibrationError, match="bin.yaml"):
        load_calibration(tmp_path / "bin.yaml")
    with pytest.raises(CalibrationError, match="folder"):
        load_calibration(tmp_path)


def test_every_truncation_is_refused(tmp_path):
    text = _good_text()
    path = tmp_path / "cut.yaml"
    loaded = []
    for n in range(0, len(text) - 1, 3):
        path.write_text(text[:n])
        try:
            load_calibration(path)
            loaded.append(n)
        except CalibrationError as exc:
            assert "cut.yaml" in str(exc)
    assert not loaded, f"truncated at {loaded} and still loaded"


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace("T: !!opencv-matrix", "Tx: !!opencv-matrix"), "missing node.*T"),
        (lambda t: t.replace("data: [ -16., 0., 0. ]", "data: [ -16., 0. ]"), "T"),
        (lambda t: t.replace("data: [ -16., 0., 0. ]", "data: [ -16., .nan, 0. ]"), "T has non-finite"),
        (lambda t: t.replace("data: [ -16., 0., 0. ]", "data: [ -16., .inf, 0. ]"), "T has non-finite"),
        (lambda t: t.replace("data: [ 320, 240 ]", "data: [ 320 ]").replace("cols: 2", "cols: 1", 1), "image_size"),
        (lambda t: t.replace("dt: i", "dt: d").replace("data: [ 320, 240 ]", "data: [ 320.5, 240. ]"), "image_size"),
        (lambda t: t.replace("units: cm", "units: furlong"), "units"),
        (lambda t: t.replace("units: cm", "units: 3"), "units"),
        (
            lambda t: t.replace(
                "D1: !!opencv-matrix\n   rows: 1\n   cols: 5", "D1: !!opencv-matrix\n   rows: 2\n   cols: 3"
            ).replace("data: [ 0., 0., 0., 0., 0. ]", "data: [ 0., 0., 0., 0., 0., 0. ]", 1),
            "D1 must hold",
        ),
        (
            lambda t: t.replace(
                "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 300.",
                "   rows: 1\n   cols: 9\n   dt: d\n   data: [ 300.",
                1,
            ),
            "M1 must be",
        ),
        (lambda t: t.replace("M2: !!opencv-matrix\n   rows: 3", "M2: !!opencv-matrix\nrows: 3"), "corrupt.yaml"),
        (lambda t: t + "garbage: [ 1, 2\n", "broken calibration file \\(line 4[0-9]: "),
        (lambda t: "%YAML:1.0\n---\n- 1\n- 2\n", "corrupt.yaml"),
        (lambda t: "just some words\n", "corrupt.yaml"),
        (
            lambda t: t.replace(
                "R: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1.",
                "R: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 2.",
            ),
            "R is not a rotation",
        ),
        (lambda t: t.replace("data: [ -16., 0., 0. ]", "data: [ 0., 0., 0. ]"), "T is zero"),
    ],
)
def test_corrupt_files_refused_naming_the_file(tmp_path, edit, message):
    text = _good_text()
    bad = edit(text)
    assert bad != text
    path = tmp_path / "corrupt.yaml"
    path.write_text(bad)
    with pytest.raises(CalibrationError, match=message) as info:
        load_calibration(path)
    assert "corrupt.yaml" in str(info.value)


def test_column_distortion_vector_accepted(tmp_path):
    text = _good_text().replace(
        "D1: !!opencv-matrix\n   rows: 1\n   cols: 5", "D1: !!opencv-matrix\n   rows: 5\n   cols: 1"
    )
    (tmp_path / "c.yaml").write_text(text)
    assert load_calibration(tmp_path / "c.yaml").D1.shape == (1, 5)


@pytest.mark.parametrize(
    "size_text",
    [
        "image_size: [ 320, 240 ]",
        "image_size: !!opencv-matrix\n   rows: 1\n   cols: 2\n   dt: d\n   data: [ 320., 240. ]",
    ],
)
def test_image_size_as_sequence_or_integral_reals(tmp_path, size_text):
    text = _good_text().replace(
        "image_size: !!opencv-matrix\n   rows: 1\n   cols: 2\n   dt: i\n   data: [ 320, 240 ]", size_text
    )
    assert size_text in text
    (tmp_path / "c.yaml").write_text(text)
    assert load_calibration(tmp_path / "c.yaml").image_size == (320, 240)


def test_swapped_cameras_refused():
    cal = ideal_calibration(f_px=300, baseline_cm=16, width=320, height=240)
    swapped = cal.replace(T=np.array([16.0, 0, 0]))
    with pytest.raises(CalibrationError, match="swapped"):
        swapped.rectification()


def test_save_is_atomic_and_keeps_old_file_on_bad_input(tmp_path):
    path = tmp_path / "c.yaml"
    save_calibration(ideal_calibration(f_px=300, baseline_cm=16, width=320, height=240), path)
    before = path.read_bytes()
    cal = ideal_calibration(f_px=300, baseline_cm=16, width=320, height=240)
    with pytest.raises((ValueError, TypeError)):
        save_calibration(cal.replace(regression={"bad key": 1}), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml"]


def test_parse_from_text_names_source():
    with pytest.raises(CalibrationError, match="somewhere"):
        parse_calibration("%YAML:1.0\n---\na: 1\n", source="somewhere")
