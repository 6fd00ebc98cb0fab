"""Chessboard pairs on a fresh clone (issue 19 item 3): ``ranging sim chessboard`` renders pairs through
the rig of calibration_tables/examples; ``calibrate stereo`` on them recovers its known f and baseline,
and ``setup --pairs`` on them with the sample ribbon photo gives the README's figures. ``setup`` names a
missing or empty pairs folder in one line before any step. Real processes."""

from __future__ import annotations

import json

import pytest

from service.calib.calibration import load_calibration
from tests.support.faultkit import ROOT, run_cli

pytestmark = pytest.mark.system

EXAMPLES = ROOT / "calibration_tables" / "examples"
F_TOLERANCE = 0.01  # the rendered rig's figures within 1 % (README, step 2a)
BASELINE_TOLERANCE = 0.01


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "pairs"
    proc = run_cli(["sim", "chessboard", "--out", str(out)], timeout_s=300)
    assert proc.returncode == 0, proc.stderr
    assert f"wrote 24 pairs to {out}" in proc.stdout and "fx 230.00 px" in proc.stdout
    assert len(list(out.glob("*_L.png"))) == len(list(out.glob("*_R.png"))) == 24
    return out


def test_calibrating_the_rendered_pairs_recovers_the_known_rig(pairs, tmp_path):
    proc = run_cli(
        ["calibrate", "stereo", "--pairs", str(pairs), "--board", "7x6", "--square", "6.05"]
        + ["--out", str(tmp_path / "rig.yaml"), "--json"],
        timeout_s=300,
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    truth = load_calibration(pairs / "truth.yaml")
    assert got["rms_px"] < 0.3 and len(got["pairs_used"]) >= 20
    assert got["fx"] == pytest.approx(truth.M1[0, 0], rel=F_TOLERANCE)
    assert got["fx_right"] == pytest.approx(truth.M2[0, 0], rel=F_TOLERANCE)
    assert got["baseline"] == pytest.approx(truth.baseline, rel=BASELINE_TOLERANCE)
    fitted = load_calibration(tmp_path / "rig.yaml")
    assert fitted.D1.ravel()[0] == pytest.approx(truth.D1.ravel()[0], abs=0.02)  # the barrel distortion, k1


def test_setup_on_the_rendered_pairs_and_the_sample_photo_gives_the_readme_figures(pairs, tmp_path):
    out = tmp_path / "robot"
    proc = run_cli(
        ["setup", "--pairs", str(pairs), "--square", "6.05", "--ribbon-photo", str(EXAMPLES / "ribbon_left_raw.png")]
        + ["--truth", str(EXAMPLES / "truth_raw.csv"), "--out-dir", str(out)],
        timeout_s=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "1/3 calibration: chessboard pairs in" in proc.stdout and "3/3 report: " in proc.stdout
    rows = {line.split()[0]: line.split() for line in (out / "report.txt").read_text().splitlines() if line}
    means = [float(rows[name][3].rstrip("%")) for name in ("short", "middle", "long")]
    assert all(m < 1.0 for m in means), means  # README: under 1 % in every range (exact calibration: 0.26/0.42/0.74)
    assert all(rows[name][-1] == "0" for name in ("short", "middle", "long"))  # no truth point outside the table


@pytest.mark.parametrize("make", ["missing", "empty", "no pairs"])
def test_setup_names_a_missing_or_empty_pairs_folder_before_any_step(tmp_path, make):
    folder = tmp_path / "pairs"
    if make != "missing":
        folder.mkdir()
    if make == "no pairs":
        (folder / "notes.txt").write_text("chessboard photos go here\n")
        (folder / "0_L.png").write_bytes(b"")  # a left view without its right
    proc = run_cli(
        ["setup", "--pairs", str(folder), "--square", "6.05", "--ribbon-photo", str(EXAMPLES / "ribbon_left_raw.png")]
        + ["--out-dir", str(tmp_path / "robot")]
    )
    assert proc.returncode == 2 and proc.stdout == "", (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"ranging: error: --pairs {folder}: "), proc.stderr
    assert ("not a folder" if make == "missing" else "no image pairs") in lines[0]
    assert not (tmp_path / "robot").exists()


def test_setup_without_pairs_or_calibration_points_at_the_renderer(tmp_path):
    proc = run_cli(
        ["setup", "--square", "6.05", "--ribbon-photo", str(EXAMPLES / "ribbon_left_raw.png")]
        + ["--out-dir", str(tmp_path / "robot")]
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--pairs DIR" in proc.stderr and "ranging sim chessboard --out DIR" in proc.stderr


def test_sim_chessboard_refuses_a_folder_with_pairs_and_a_bad_count(pairs, tmp_path):
    again = run_cli(["sim", "chessboard", "--out", str(pairs)])
    assert again.returncode == 2 and "already holds image pairs" in again.stderr
    zero = run_cli(["sim", "chessboard", "--out", str(tmp_path / "x"), "--count", "0"])
    assert zero.returncode == 2 and "--count 0: must be 1 to 200" in zero.stderr
    assert not (tmp_path / "x").exists()


def test_setup_needs_no_pairs_when_the_out_dir_has_rig_yaml(tmp_path):
    out = tmp_path / "robot"
    out.mkdir()
    (out / "rig.yaml").write_bytes((EXAMPLES / "rig.yaml").read_bytes())
    proc = run_cli(["setup", "--ribbon-photo", str(EXAMPLES / "ribbon_left_raw.png"), "--out-dir", str(out)])
    assert proc.returncode == 0, proc.stderr
    assert f"1/2 calibration: {out / 'rig.yaml'} exists, skipped (delete it to calibrate again)" in proc.stdout
    assert (out / "left_320x240.npz").is_file()
