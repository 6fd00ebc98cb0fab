"""The calibration file, its rectification, and the ``ranging calibrate`` commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys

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
from tests.conftest import ROOT, shared_path

RIG1 = ("calibration", "rig1")


def reference_rig1() -> tuple[StereoCalibration, dict]:
    """The calibration published with rig1's images (T in mm)."""
    ref = json.loads((shared_path(*RIG1) / "reference-rig.json").read_text())
    cal = StereoCalibration(
        image_size=tuple(ref["res1"]),
        M1=ref["intrinsic1"],
        D1=ref["distCoeffs1"],
        M2=ref["intrinsic2"],
        D2=ref["distCoeffs2"],
        R=ref["R"],
        T=ref["T"],
        units="mm",
    )
    return cal, ref


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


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


# -- chessboard stereo calibration on rig1 ----------------------------------------------------------
from service.calib.chessboard import (  # noqa: E402
    Board,
    PairCorners,
    PairTaker,
    board_moved,
    calibrate_stereo,
    coverage_fraction,
    coverage_grid,
    find_corners,
    format_coverage,
    match_orientation,
    parse_board,
)

BOARD = Board(7, 6, 6.05, "cm")


def _rig1_image(name: str) -> np.ndarray:
    image = cv2.imread(str(shared_path(*RIG1, "pairs", name)), cv2.IMREAD_GRAYSCALE)
    assert image is not None, name
    return image


@pytest.fixture(scope="module")
def rig1_corners() -> list[PairCorners]:
    """Corners of the 30 rig1 pairs, detected once for the module."""
    pairs = []
    for i in range(30):
        cl = find_corners(_rig1_image(f"{i}_L.png"), BOARD.pattern_size)
        cr = find_corners(_rig1_image(f"{i}_R.png"), BOARD.pattern_size)
        assert cl is not None and cr is not None, f"pair {i}"
        pairs.append(PairCorners(str(i), cl, match_orientation(cl, cr)))
    return pairs


def _assert_matches_reference(cal: StereoCalibration, rms: float, *, fx_rel: float = 0.01) -> None:
    _, ref = reference_rig1()
    ref_baseline_cm = np.linalg.norm(ref["T"]) / 10.0
    assert rms <= 0.5
    assert cal.units == "cm"
    assert cal.baseline == pytest.approx(ref_baseline_cm, rel=0.01)
    assert cal.M1[0, 0] == pytest.approx(ref["intrinsic1"][0][0], rel=fx_rel)
    assert cal.M1[1, 1] == pytest.approx(ref["intrinsic1"][1][1], rel=fx_rel)
    assert cal.M2[0, 0] == pytest.approx(ref["intrinsic2"][0][0], rel=fx_rel)
    assert cal.T[0, 0] < 0  # right camera to the right
    assert cal.rectification().baseline_cm == pytest.approx(ref_baseline_cm, rel=0.01)


def test_rig1_stereo_calibration_meets_target(rig1_corners):
    fit = calibrate_stereo(rig1_corners, BOARD, (1280, 720))
    _assert_matches_reference(fit.calibration, fit.rms_px)
    assert len(fit.pairs_used) == 30 and not fit.pairs_dropped
    assert not fit.poorly_constrained and fit.coverage > 0.5
    assert set(fit.per_pair_px) == {str(i) for i in range(30)}
    assert all(0 < max(e) < 0.5 for e in fit.per_pair_px.values())
    # rectification stored in the result agrees with the stereoRectify of the same R, T
    cal = fit.calibration
    assert cal.P2 is not None and cal.P2[0, 3] < 0


@pytest.mark.parametrize("subset", ["even", "odd", "first-half", "second-half"])
def test_rig1_calibration_stable_across_pair_subsets(rig1_corners, subset):
    """Half of the poses give the same rig: the baseline within 1%; fx, which half the poses
    constrain less (pairs 0-11 are near-parallel sweeps), within 2.5%."""
    index = {"even": range(0, 30, 2), "odd": range(1, 30, 2), "first-half": range(15), "second-half": range(15, 30)}[
        subset
    ]
    fit = calibrate_stereo([rig1_corners[i] for i in index], BOARD, (1280, 720))
    _assert_matches_reference(fit.calibration, fit.rms_px, fx_rel=0.025)
    if subset == "first-half":  # mostly fronto-parallel sweeps: flagged for the user
        assert fit.poorly_constrained


def test_mismatched_pair_is_dropped_and_refit(rig1_corners):
    """A pair whose views show different poses (an unsynchronised grab) is a gross outlier."""
    pairs = list(rig1_corners)
    pairs[7] = PairCorners("7", pairs[7].left, pairs[8].right)
    pairs[20] = PairCorners("20", pairs[20].left, pairs[3].right)
    fit = calibrate_stereo(pairs, BOARD, (1280, 720))
    assert set(fit.pairs_dropped) == {"7", "20"}
    assert len(fit.pairs_used) == 28
    _assert_matches_reference(fit.calibration, fit.rms_px)


def test_too_few_pairs_refused(rig1_corners):
    with pytest.raises(CalibrationError, match="at least 5"):
        calibrate_stereo(rig1_corners[:3], BOARD, (1280, 720))


def test_downscaled_detection_refined_at_full_resolution():
    """Detecting on a small copy then refining gives the full-resolution corners."""
    for name in ("0_L.png", "13_R.png", "25_L.png"):
        image = _rig1_image(name)
        fast = find_corners(image, BOARD.pattern_size)
        full = find_corners(image, BOARD.pattern_size, max_side=4096)
        assert fast is not None and full is not None
        assert np.max(np.linalg.norm(fast - full, axis=1)) < 0.05


def test_no_board_found_and_colour_input():
    image = _rig1_image("0_L.png")
    blank = np.full_like(image, 128)
    assert find_corners(blank, BOARD.pattern_size) is None
    colour = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    np.testing.assert_allclose(
        find_corners(colour, BOARD.pattern_size), find_corners(image, BOARD.pattern_size), atol=1e-4
    )
    with pytest.raises(ValueError, match="uint8"):
        find_corners(image.astype(np.float32), BOARD.pattern_size)


def test_board_parsing_and_validation():
    assert parse_board("7x6") == (7, 6) and parse_board(" 9X6 ") == (9, 6)
    for bad in ("7", "7x", "x6", "7by6", "-7x6"):
        with pytest.raises(ValueError, match="COLSxROWS"):
            parse_board(bad)
    with pytest.raises(ValueError, match="differ"):
        Board(6, 6, 2.5)
    with pytest.raises(ValueError, match="square"):
        Board(7, 6, 0.0)
    obj = Board(7, 6, 2.0).object_points()
    assert obj.shape == (42, 3) and obj[1].tolist() == [2.0, 0.0, 0.0] and obj[7].tolist() == [0.0, 2.0, 0.0]


def test_match_orientation_reverses_a_flipped_view(rig1_corners):
    pair = rig1_corners[4]
    assert match_orientation(pair.left, pair.right) is pair.right
    np.testing.assert_array_equal(match_orientation(pair.left, pair.right[::-1]), pair.right)


# -- live mode: the pure parts, fed with rig1 ---------------------------------------------------------
def test_pair_taker_needs_still_board_and_new_pose(rig1_corners):
    taker = PairTaker((1280, 720))
    p0, p1 = rig1_corners[0], rig1_corners[1]
    assert not taker.offer(p0.left, p0.right)  # first sight: not yet known to be still
    assert taker.offer(p0.left + 0.3, p0.right - 0.3)  # still → taken
    assert not taker.offer(p0.left, p0.right)  # same pose again: not taken
    assert not taker.offer(p1.left, p1.right)  # new pose but moving (jumped since last frame)
    assert not taker.offer(p1.left, None)  # lost in the right view
    assert not taker.offer(p1.left, p1.right)
    assert taker.offer(p1.left, p1.right)  # still now, and moved since pair 0
    assert len(taker.taken) == 2


def test_pair_taker_over_a_sequence(rig1_corners):
    """Each rig1 pose held for 3 frames: every pose far enough from those taken is taken once."""
    taker = PairTaker((1280, 720), min_move_fraction=0.05)
    taken_names = []
    for pair in rig1_corners:
        for _ in range(3):
            if taker.offer(pair.left, pair.right):
                taken_names.append(pair.name)
    assert len(taken_names) == len(set(taken_names)) >= 10
    diag = np.hypot(1280, 720)
    taken = [p.left for p in rig1_corners if p.name in taken_names]
    for i, a in enumerate(taken):
        for b in taken[:i]:
            assert board_moved(b, a, min_fraction=0.05, image_size=(1280, 720))
    for pair in rig1_corners:  # a pose not taken is near one that was
        if pair.name not in taken_names:
            assert any(
                np.mean(np.linalg.norm(pair.left - t, axis=1)) <= 0.05 * diag
                or np.mean(np.linalg.norm(pair.left - t[::-1], axis=1)) <= 0.05 * diag
                for t in taken
            )


def test_coverage_grid_counts_corners(rig1_corners):
    grid = coverage_grid([rig1_corners[0].left], (1280, 720), cols=8, rows=6)
    assert grid.shape == (6, 8) and grid.sum() == 42
    c = rig1_corners[0].left
    u, v = int((c[0, 0] + 0.5) * 8 / 1280), int((c[0, 1] + 0.5) * 6 / 720)
    assert grid[v, u] >= 1
    full = coverage_grid([p.left for p in rig1_corners], (1280, 720))
    assert full.sum() == 30 * 42 and coverage_fraction(full) > coverage_fraction(grid)
    text = format_coverage(full, title="left")
    lines = text.splitlines()
    assert lines[0] == "left" and lines[1] == "+--------+" and len(lines) == 1 + 6 + 2 + 1
    assert f"{coverage_fraction(full) * 100:.0f}% of the image covered" in text
    # corners outside the image are not counted
    assert coverage_grid([np.array([[-5.0, 10.0], [1280.0, 10.0], [10.0, 10.0]])], (1280, 720)).sum() == 1


# -- ranging calibrate stereo (subprocess) ----------------------------------------------------------
def _no_traceback(proc: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in proc.stderr, proc.stderr


@pytest.mark.system
def test_cli_stereo_pairs_with_skips(tmp_path):
    """A folder mixing both naming schemes, a pair without the board, an unmatched image."""
    src = shared_path(*RIG1, "pairs")
    folder = tmp_path / "pairs"
    folder.mkdir()
    names = [0, 3, 6, 9, 13, 16, 19, 22, 25, 28]
    for n in names[:5]:
        (folder / f"{n}_L.png").symlink_to(src / f"{n}_L.png")
        (folder / f"{n}_R.png").symlink_to(src / f"{n}_R.png")
    for n in names[5:]:
        (folder / f"left_{n}.png").symlink_to(src / f"{n}_L.png")
        (folder / f"right_{n}.png").symlink_to(src / f"{n}_R.png")
    # pair 99: a real scene without a chessboard, at the rig's size
    scene = cv2.imread(str(shared_path("middlebury", "teddy", "left.png")), cv2.IMREAD_GRAYSCALE)
    scene = cv2.resize(scene, (1280, 720))
    cv2.imwrite(str(folder / "99_L.png"), scene)
    cv2.imwrite(str(folder / "99_R.png"), scene)
    (folder / "100_L.png").symlink_to(src / "1_L.png")  # no right image
    (folder / "notes.txt").write_text("not an image\n")
    out = tmp_path / "rig1.yaml"
    proc = run_cli(
        "calibrate", "stereo", "--pairs", str(folder), "--board", "7x6", "--square", "6.05", "--out", str(out), "--json"
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    for key in ("rms_px", "pairs_used", "pairs_skipped", "baseline", "units", "fx", "fy"):
        assert key in result
    assert sorted(result["pairs_used"], key=int) == [str(n) for n in names]
    assert set(result["pairs_skipped"]) == {"99", "100"}
    assert "board not found" in result["pairs_skipped"]["99"] and "no right" in result["pairs_skipped"]["100"]
    assert result["units"] == "cm" and result["rms_px"] <= 0.5
    assert "pairs read" in proc.stderr  # progress display
    cal = load_calibration(out)
    assert cal.baseline == pytest.approx(result["baseline"])
    _assert_matches_reference(cal, result["rms_px"], fx_rel=0.025)


def test_square_in_mm_gives_T_in_mm(rig1_corners):
    fit_cm = calibrate_stereo(rig1_corners, BOARD, (1280, 720))
    fit_mm = calibrate_stereo(rig1_corners, Board(7, 6, 60.5, "mm"), (1280, 720))
    cal, mm = fit_cm.calibration, fit_mm.calibration
    assert mm.units == "mm" and mm.baseline == pytest.approx(10 * cal.baseline, rel=1e-5)
    assert mm.rectification().baseline_cm == pytest.approx(cal.rectification().baseline_cm, rel=1e-5)
    assert mm.M1[0, 0] == pytest.approx(cal.M1[0, 0], rel=1e-5)


def test_cli_stereo_text_report(tmp_path, capsys):
    from service.cli.main import main

    src = shared_path(*RIG1, "pairs")
    folder = tmp_path / "pairs"
    folder.mkdir()
    for n in (0, 6, 13, 17, 18, 24):
        for side in "LR":
            (folder / f"{n}_{side}.png").symlink_to(src / f"{n}_{side}.png")
    (folder / "7_L.png").symlink_to(src / "7_L.png")
    assert (
        main(
            [
                "calibrate",
                "stereo",
                "--pairs",
                str(folder),
                "--board",
                "7x6",
                "--square",
                "6.05",
                "--out",
                str(tmp_path / "c.yaml"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "stereo RMS" in out and "per-pair RMS" in out and "skipped: 7: no right image" in out
    assert f"wrote {tmp_path / 'c.yaml'}" in out


@pytest.mark.system
def test_cli_live_mode_from_a_recording(tmp_path):
    """Live mode end to end, its cameras replaced by rig1 played as an image sequence."""
    src = shared_path(*RIG1, "pairs")
    saved = tmp_path / "taken"
    out = tmp_path / "live.yaml"
    proc = run_cli(
        "calibrate",
        "stereo",
        "--left",
        f"file:{src}/%d_L.png",
        "--right",
        f"file:{src}/%d_R.png",
        "--board",
        "7x6",
        "--square",
        "6.05",
        "--still-px",
        "0",
        "--count",
        "12",
        "--save-pairs",
        str(saved),
        "--out",
        str(out),
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert len(result["pairs_used"]) + len(result["pairs_dropped"]) == 12
    assert "% of the image covered" in proc.stderr and "pair 12/12 taken" in proc.stderr
    assert len(list(saved.glob("*_L.png"))) == 12 and len(list(saved.glob("*_R.png"))) == 12
    assert result["rms_px"] <= 0.5
    assert load_calibration(out).baseline == pytest.approx(8.0167, rel=0.01)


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
    with pytest.raises(CalibrationError, match="here.yaml: projection_matrix must have 12"):
        parse_ros_camera_info(info("l", 0).replace(", 0, 0, 1, 0]", ", 0, 1, 0]"), source="here.yaml")
    with pytest.raises(CalibrationError, match="equidistant"):
        parse_ros_camera_info(info("l", 0).replace("plumb_bob", "equidistant"))
    with pytest.raises(CalibrationError, match="image_width"):
        parse_ros_camera_info(info("l", 0).replace("image_width: 640\n", ""))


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
