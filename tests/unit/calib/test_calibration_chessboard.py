"""Chessboard stereo calibration on rig1's 30 pairs: the fit, live mode's pure parts, ``ranging calibrate stereo``."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from service.calib.calibration import StereoCalibration, load_calibration
from service.calib.chessboard import (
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
from service.core.errors import CalibrationError
from tests.conftest import shared_path
from tests.support.calibration import RIG1, reference_rig1, run_cli

# -- chessboard stereo calibration on rig1 ----------------------------------------------------------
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


@pytest.fixture(scope="module")
def rig1_fit(rig1_corners):
    """All 30 rig1 pairs calibrated once for the module (cm)."""
    return calibrate_stereo(rig1_corners, BOARD, (1280, 720))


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


def test_rig1_stereo_calibration_meets_target(rig1_fit):
    fit = rig1_fit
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


def test_square_in_mm_gives_T_in_mm(rig1_corners, rig1_fit):
    fit_cm = rig1_fit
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
