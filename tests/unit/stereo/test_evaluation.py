"""Evaluation: metrics, scene loading, and the `ranging disparity` / `ranging evaluate` CLI."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from service.cli.stereo import decode_pfm, encode_pfm, parse_windows
from service.stereo import evaluation
from tests.conftest import ROOT, VENDORED, shared_path

TSUKUBA = VENDORED / "middlebury" / "tsukuba"


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr
    errors = [line for line in lines if line.startswith("ranging: error:")]
    assert len(errors) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in errors[0], errors[0]


# -- metrics -----------------------------------------------------------------------------------


def test_metrics_by_hand():
    truth = np.array([[10.0, 10.0, 10.0, 10.0], [10.0, 10.0, np.nan, 10.0]], np.float32)
    disp = np.array([[10.5, 12.0, np.nan, 9.0], [10.0, 7.0, 3.0, 11.0]], np.float32)
    m = evaluation.metrics(disp, truth)
    # evaluated: 7 pixels with truth; bad: 12 (2 px off), NaN (invalid), 7 (3 px off) → 3
    assert m["pixels"] == 7
    assert m["bad1"] == pytest.approx(100 * 3 / 7)
    assert m["density"] == pytest.approx(100 * 6 / 7)
    errors = np.array([0.5, 2.0, -1.0, 0.0, -3.0, 1.0])  # the valid evaluated ones
    assert m["mae"] == pytest.approx(np.mean(np.abs(errors)))
    assert m["mse"] == pytest.approx(np.mean(errors**2))
    assert m["mad"] == pytest.approx(np.median(np.abs(errors - np.median(errors))))
    masked = evaluation.metrics(disp, truth, np.array([[True, False, False, False], [True, False, False, False]]))
    assert masked["pixels"] == 2 and masked["bad1"] == 0.0


def test_metrics_bad_input():
    with pytest.raises(ValueError, match="disparity is"):
        evaluation.metrics(np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="no pixel to evaluate"):
        evaluation.metrics(np.zeros((2, 2)), np.full((2, 2), np.nan))
    all_invalid = evaluation.metrics(np.full((2, 2), np.nan), np.ones((2, 2)))
    assert all_invalid["bad1"] == 100.0 and all_invalid["density"] == 0.0 and math.isnan(all_invalid["mae"])


# -- scenes ------------------------------------------------------------------------------------


def test_load_vendored_tsukuba():
    scene = evaluation.load_scene(TSUKUBA)
    assert scene.name == "tsukuba" and scene.left.shape == (288, 384) and scene.max_disparity == 16
    assert scene.masked and int(scene.mask.sum()) == 85438  # nonocc.png ∩ known truth
    assert np.nanmin(scene.truth) == 5.0 and np.nanmax(scene.truth) == 14.0
    assert "Scharstein" in scene.cite


@pytest.mark.shared
def test_load_motorcycle_float_truth():
    scene = evaluation.load_scene(shared_path("middlebury", "motorcycle-2014q"))
    assert not scene.masked and scene.truth.dtype == np.float32
    assert np.isnan(scene.truth).any() and scene.mask.sum() == np.isfinite(scene.truth).sum()


def test_scene_errors_name_the_file(tmp_path):
    scene = tmp_path / "broken"
    shutil.copytree(TSUKUBA, scene)
    (scene / "scene.toml").write_text("gt_scale = [\n")
    with pytest.raises(ValueError, match=r"broken/scene.toml: not valid TOML"):
        evaluation.load_scene(scene)
    (scene / "scene.toml").write_text("gt_scale = 16\n")
    with pytest.raises(ValueError, match=r"scene.toml: missing max_disparity"):
        evaluation.load_scene(scene)
    (scene / "scene.toml").write_text("gt_scale = 0\nmax_disparity = 16\n")
    with pytest.raises(ValueError, match=r"gt_scale must be a positive number, got 0"):
        evaluation.load_scene(scene)
    (scene / "scene.toml").write_text("gt_scale = 16\nmax_disparity = 16\n")
    (scene / "disp.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"broken/disp.png: no such file"):
        evaluation.load_scene(scene)
    cv2.imwrite(str(scene / "disp.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match=r"disp.png: ground truth is 10x10 but the images are 384x288"):
        evaluation.load_scene(scene)
    (scene / "left.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=r"left.png: not a readable image"):
        evaluation.load_scene(scene)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: not a scene folder"):
        evaluation.find_scenes([tmp_path / "empty"])
    assert evaluation.find_scenes([VENDORED / "middlebury"]) == [TSUKUBA]


def test_evaluate_runs_the_baselines_in_the_same_run():
    scene = evaluation.load_scene(TSUKUBA)
    seen = []
    report = evaluation.evaluate([scene], windows=(9, 13), progress=lambda message, first: seen.append(message))
    rows = {(r["method"], r["window"]): r for r in report["rows"]}
    assert set(rows) == {("cbma", 9), ("cbma", 13), ("bm", 9), ("bm", 13), ("sgbm", 5)}
    assert rows[("bm", 13)]["bad1"] == pytest.approx(12.40, abs=0.05)
    assert rows[("sgbm", 5)]["bad1"] == pytest.approx(5.17, abs=0.05)
    assert rows[("cbma", 13)]["bad1"] < rows[("bm", 13)]["bad1"]
    assert all(r["ms_per_pair"] > 0 and r["scenes"][0]["scene"] == "tsukuba" for r in rows.values())
    assert len(seen) == 5
    text = evaluation.format_report(report)
    assert "bad>1px %" in text and "sgbm" in text


def test_parse_windows():
    assert parse_windows("3,5, 13") == (3, 5, 13)
    assert parse_windows(None)[0] == 3 and parse_windows(None)[-1] == 27
    for bad, message in (("4", "4 is not an odd window"), ("x", "'x' is not an integer"), ("1", "1 is not")):
        with pytest.raises(ValueError, match=message):
            parse_windows(bad)


def test_pfm_round_trip():
    disp = np.array([[1.5, np.nan], [3.25, 4.0], [0.0, 7.0]], np.float32)
    data = encode_pfm(disp)
    # read by hand as the PFM spec lays it out: "Pf", width height, scale < 0 = little endian,
    # then the rows bottom first
    kind, size, scale, body = data.split(b"\n", 3)
    assert (kind, size, float(scale)) == (b"Pf", b"2 3", -1.0)
    by_hand = np.frombuffer(body, "<f4").reshape(3, 2)[::-1]
    np.testing.assert_array_equal(by_hand, np.where(np.isnan(disp), np.inf, disp))
    back = decode_pfm(data)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back[np.isfinite(disp)], disp[np.isfinite(disp)])
    assert np.isinf(back[0, 1])


def test_pfm_of_either_byte_order_reads_alike():
    """OpenCV's reader: scale > 0 is big endian, < 0 little endian (the PFM spec); bottom row first."""
    disp = np.array([[1.5, np.inf, 2.0], [3.25, 4.0, 60.125]], np.float32)
    for scale, order in ((b"1.0", ">f4"), (b"-1.0", "<f4")):
        data = b"Pf\n3 2\n" + scale + b"\n" + np.ascontiguousarray(disp[::-1]).astype(order).tobytes()
        np.testing.assert_array_equal(decode_pfm(data), disp)
    for bad in (b"PF\n1 1\n-1.0\n" + bytes(12), b"P5\n1 1\n255\n\x00", b"", b"Pf\n2 2\n-1.0\n"):
        with pytest.raises(ValueError, match="not a one-channel PFM"):
            decode_pfm(bad)


# -- CLI ---------------------------------------------------------------------------------------


@pytest.mark.system
def test_cli_evaluate_json_on_the_vendored_scene():
    proc = run_cli("evaluate", str(VENDORED / "middlebury"), "--windows", "13", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    rows = {r["method"]: r for r in report["rows"]}
    assert rows["bm"]["bad1"] == pytest.approx(12.40, abs=0.05)
    assert rows["cbma"]["bad1"] <= 11.24 and rows["cbma"]["density"] == 100.0
    assert "evaluate:" in proc.stderr  # progress on stderr, the report alone on stdout


@pytest.mark.system
def test_cli_evaluate_text_table():
    proc = run_cli("evaluate", str(TSUKUBA), "--windows", "11,13", "--method", "cbma-adaptive")
    assert proc.returncode == 0, proc.stderr
    assert "bad>1px %" in proc.stdout and "cbma-adaptive" in proc.stdout and "sgbm" in proc.stdout
    # in a log (stderr a pipe): one progress line per job, no terminal codes
    lines = proc.stderr.splitlines()
    assert lines[0] == "evaluate: 1 scene(s) loaded" and len(lines) >= 4, proc.stderr
    assert all(line.startswith("evaluate: [") for line in lines[1:]) and "\x1b" not in proc.stderr


def test_progress_line_on_a_terminal_and_in_a_log():
    """service.cli.progress.Progress, the CLI's one progress line, on a real pseudo-terminal and a file."""
    import io
    import os
    import pty
    import select
    import time

    from service.cli.progress import Progress

    master, slave = pty.openpty()
    expected = "\r\x1b[Ka\r\x1b[Kb\r\x1b[K"
    with open(slave, "w", closefd=True) as terminal:
        line = Progress(terminal, every=0)
        line.update("a")
        line.update("b")
        line.done(clear=True)
        shown, deadline = b"", time.monotonic() + 10.0
        while len(shown) < len(expected) and time.monotonic() < deadline:  # the pty hands it over in pieces
            if select.select([master], [], [], 0.5)[0]:
                shown += os.read(master, 1024)
    os.close(master)
    assert shown.decode() == expected
    log = io.StringIO()
    line = Progress(log, every=0)
    for text, force in (("a", True), ("b", False), ("c", True)):
        line.update(text, force=force)
    line.done(clear=True)
    assert log.getvalue() == "a\nc\n"
    log = io.StringIO()
    line = Progress(log)  # every 5th update in a log
    for k in range(11):
        line.update(str(k))
    assert log.getvalue() == "4\n9\n"


@pytest.mark.system
@pytest.mark.parametrize("suffix", [".npy", ".pfm", ".png"])
def test_cli_disparity_writes_each_format(tmp_path, suffix):
    out = tmp_path / f"d{suffix}"
    proc = run_cli(
        "disparity", str(TSUKUBA / "left.png"), str(TSUKUBA / "right.png"), "--max-disparity", "16", "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and out.is_file()
    if suffix == ".npy":
        disp = np.load(out)
        assert disp.dtype == np.float32 and disp.shape == (288, 384)
        scene = evaluation.load_scene(TSUKUBA)
        assert evaluation.metrics(disp, scene.truth, scene.mask)["bad1"] <= 11.24
    elif suffix == ".pfm":
        disp = decode_pfm(out.read_bytes())
        assert disp.shape == (288, 384) and 4.0 < np.median(disp) < 15.0
    else:
        image = cv2.imread(str(out), cv2.IMREAD_COLOR)
        assert image.shape == (288, 384, 3) and image.std() > 10


@pytest.mark.system
def test_cli_disparity_bad_input(tmp_path, capsys):
    left, right = str(TSUKUBA / "left.png"), str(TSUKUBA / "right.png")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((20, 30), np.uint8))
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.zeros((288, 384), np.uint16))
    cases = [
        (
            ("disparity", left, str(tmp_path / "none.png"), "--out", str(tmp_path / "o.npy")),
            ["none.png", "no such file"],
        ),
        (("disparity", left, right, "--out", str(tmp_path / "o.jpg")), ["o.jpg", "unknown format .jpg"]),
        (("disparity", left, str(small), "--out", str(tmp_path / "o.npy")), ["384x288", "30x20"]),
        (("disparity", left, str(deep), "--out", str(tmp_path / "o.npy")), ["deep.png", "must be 8-bit"]),
        (("disparity", left, right, "--window", "12", "--out", str(tmp_path / "o.npy")), ["window must be an odd"]),
        (
            ("disparity", left, right, "--max-disparity", "384", "--out", str(tmp_path / "o.npy")),
            ["max_disparity (384)"],
        ),
        (("evaluate", str(tmp_path)), ["not a scene folder"]),
        (("evaluate", str(tmp_path / "missing")), ["missing", "no such scene folder"]),
        (("evaluate", str(TSUKUBA), "--windows", "4"), ["--windows: 4 is not an odd window"]),
    ]
    from service.cli.main import main

    for number, (args, fragments) in enumerate(cases):
        if number in (0, 4, 6):  # through the console entry point: exit code, stderr, no traceback
            assert_one_line_error(run_cli(*args), *fragments)
        else:  # the same code path in-process (each interpreter start costs ~1 s)
            code = main(list(args))
            err = capsys.readouterr().err
            assert_one_line_error(subprocess.CompletedProcess(args, code, "", err), *fragments)
    assert not (tmp_path / "o.npy").exists() and not (tmp_path / "o.jpg").exists()


def test_default_scenes_fall_back_to_the_vendored_ones(monkeypatch, tmp_path):
    """In a user's clone (no ../shared) `ranging evaluate` with no SCENE_DIR runs on tests/data."""
    monkeypatch.setattr(evaluation, "SHARED_MIDDLEBURY", tmp_path / "absent")
    assert evaluation.default_scene_dirs() == [TSUKUBA]
    monkeypatch.setattr(evaluation, "VENDORED_MIDDLEBURY", tmp_path / "absent-too")
    with pytest.raises(FileNotFoundError, match="no scenes in"):
        evaluation.default_scene_dirs()


@pytest.mark.shared
def test_default_scenes_are_all_of_shared_middlebury():
    assert len(evaluation.default_scene_dirs()) == len(evaluation.find_scenes([shared_path("middlebury")])) == 11
