"""The floor table from a ribbon photo *as grabbed* (issue 13, item 1): ``ranging table build PHOTO
--calibration CALIB`` rectifies the photo through the calibration, so the table is in the rectified
left frame the daemon measures in.

Rendered rig of two distorting webcams (service/sim/raw_rig.py: k1 ≈ −0.27, right camera
turned < 1°); the CLI runs as a real subprocess, the recording is read by the real FileSource and
processed by the daemon's FrameProcessor.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration_tables.report import Truth, evaluate
from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from calibration_tables.table import load_table
from service.calib.calibration import rectify_left, rectify_left_points, save_calibration
from service.cli import table_accuracy_raw as raw_accuracy
from service.sim import raw_rig as sim_raw

ROOT = Path(__file__).resolve().parents[3]
RANGING = str(Path(sys.executable).with_name("ranging"))
EXAMPLES = ROOT / "calibration_tables" / "examples"


def ranging(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([RANGING, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def rig():
    return sim_raw.raw_rig()


@pytest.fixture(scope="module")
def photos(rig, tmp_path_factory):
    """The ribbon as the raw left camera grabs it, and as the rectified camera would see it."""
    folder = tmp_path_factory.mktemp("raw_photo")
    spec = load_ribbon(PACKAGE_DIR / "scale2.toml").to_dict()
    start = max(65.0, sim_raw.nearest_floor_cm(rig.rectified_left) + 5.0)
    raw = sim_raw.ribbon_photo(rig.left, spec, start_cm=start, rng=np.random.default_rng(5))
    cv2.imwrite(str(folder / "raw.png"), raw)
    save_calibration(rig.calibration, folder / "rig.yaml")
    return folder, raw, start


def _truth_rectified(rig) -> Truth:
    """Floor points 80–410 cm, ±60 cm, at their pixels in the rectified left view."""
    pts = np.array([[x, y, 0.0] for y in np.arange(80.0, 411.0, 10.0) for x in (-60.0, -30.0, 0.0, 30.0, 60.0)])
    u, v, z = rig.rectified_left.project(pts)
    ok = (z > 0) & (u > 1) & (u < rig.left.width - 2) & (v > 1) & (v < rig.left.height - 2)
    return Truth(u[ok], v[ok], np.hypot(pts[ok, 0], pts[ok, 1]))


def test_rectified_points_match_the_rectified_camera(rig):
    pts = np.array([[30.0, 150.0, 0.0], [-50.0, 300.0, 0.0], [-90.0, 120.0, 0.0], [0.0, 400.0, 0.0]])
    u, v, _ = rig.left.project(pts)
    got = rectify_left_points(rig.calibration, np.column_stack([u, v]))
    u2, v2, _ = rig.rectified_left.project(pts)
    np.testing.assert_allclose(got, np.column_stack([u2, v2]), atol=1e-4)


@pytest.mark.system
def test_build_from_the_raw_photo_rectifies_it(rig, photos, tmp_path):
    folder, raw, start = photos
    out = tmp_path / "t.npz"
    proc = ranging(
        "table",
        "build",
        folder / "raw.png",
        "--ribbon",
        "scale2",
        "--calibration",
        folder / "rig.yaml",
        "--out",
        out,
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["rectified_by"] == str(folder / "rig.yaml")
    assert summary["model"] == "pinhole-known-intrinsics"  # the rectified photo fits the rectified camera
    assert "ignoring them" not in proc.stderr
    table = load_table(out, image_size=(320, 240))
    assert table.header["rectified_by"] == str(folder / "rig.yaml")
    # distances at floor points seen in the rectified frame: as good as a table from a rectified photo
    result = evaluate(table, _truth_rectified(rig))
    means = [r["mean_rel_error_pct"] for r in result["ranges"]]
    assert means[0] < 0.5 and means[1] < 0.8 and means[2] < 1.2, means
    # the same image through rectify_left gives the same table (the CLI rectified it, once)
    from calibration_tables.table import build_table

    r = rig.calibration.rectification()
    direct = build_table(
        [rectify_left(rig.calibration, raw)],
        load_ribbon(PACKAGE_DIR / "scale2.toml"),
        intrinsics={"f_px": r.focal_px, "cx": r.cx, "cy": r.cy},
    )
    np.testing.assert_allclose(
        table.homography / table.homography[2, 2], direct.homography / direct.homography[2, 2], rtol=1e-9, atol=1e-9
    )


@pytest.mark.system
def test_rectified_flag_keeps_the_photo_as_is_and_the_fit_says_it_does_not_match(rig, photos, tmp_path):
    folder, _, _ = photos
    proc = ranging(
        "table",
        "build",
        folder / "raw.png",
        "--ribbon",
        "scale2",
        "--calibration",
        folder / "rig.yaml",
        "--rectified",
        "--out",
        tmp_path / "t.npz",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["rectified_by"] is None
    # a raw photo is not in the rectified frame: the known intrinsics do not fit it, and the builder says so
    assert "ignoring them" in proc.stderr


@pytest.mark.system
def test_photo_of_another_size_than_the_calibration_is_refused(photos, tmp_path):
    folder, raw, _ = photos
    cv2.imwrite(str(tmp_path / "small.png"), cv2.resize(raw, (160, 120)))
    proc = ranging(
        "table",
        "build",
        tmp_path / "small.png",
        "--ribbon",
        "scale2",
        "--calibration",
        folder / "rig.yaml",
        "--out",
        tmp_path / "t.npz",
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "small.png is 160x120" in lines[0] and "rig.yaml is for 320x240" in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.system
def test_report_maps_raw_truth_points_through_the_calibration(rig, photos, tmp_path):
    folder, _, _ = photos
    ranging(
        "table",
        "build",
        folder / "raw.png",
        "--ribbon",
        "scale2",
        "--calibration",
        folder / "rig.yaml",
        "--out",
        tmp_path / "t.npz",
    )
    truth = _truth_rectified(rig)
    pts = np.array([[x, y, 0.0] for y in np.arange(80.0, 411.0, 10.0) for x in (-60.0, -30.0, 0.0, 30.0, 60.0)])
    u, v, z = rig.left.project(pts)
    ok = (z > 0) & (u > 1) & (u < 318) & (v > 1) & (v < 238)
    rows = ["u,v,distance_cm"] + [
        f"{a:.4f},{b:.4f},{np.hypot(p[0], p[1]):.4f}" for a, b, p in zip(u[ok], v[ok], pts[ok])
    ]
    (tmp_path / "truth.csv").write_text("\n".join(rows) + "\n")
    raw_report = ranging(
        "table",
        "report",
        tmp_path / "t.npz",
        "--truth",
        tmp_path / "truth.csv",
        "--calibration",
        folder / "rig.yaml",
        "--plot",
        tmp_path / "e.png",
        "--json",
    )
    assert raw_report.returncode == 0, raw_report.stderr
    plain = ranging(
        "table",
        "report",
        tmp_path / "t.npz",
        "--truth",
        tmp_path / "truth.csv",
        "--plot",
        tmp_path / "e2.png",
        "--json",
    )
    mapped = json.loads(raw_report.stdout)["overall"]["mean_rel_error_pct"]
    unmapped = json.loads(plain.stdout)["overall"]["mean_rel_error_pct"]
    direct = evaluate(load_table(tmp_path / "t.npz"), truth)["overall"]["mean_rel_error_pct"]
    assert mapped == pytest.approx(direct, abs=0.01)
    assert unmapped > 2 * mapped  # raw pixels read in the rectified frame are off


@pytest.mark.system
def test_the_shipped_example_builds_with_its_expected_figures(tmp_path):
    expected = json.loads((EXAMPLES / "expected.json").read_text())
    proc = ranging(
        "table",
        "build",
        EXAMPLES / "ribbon_left_raw.png",
        "--ribbon",
        "scale2",
        "--calibration",
        EXAMPLES / "rig.yaml",
        "--camera-id",
        "left",
        "--out",
        tmp_path / "left_320x240.npz",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    build = expected["build"]
    assert got["model"] == build["model"]
    assert sum(i["edges_used"] for i in got["images"]) == build["edges_used"]
    assert got["rms_px"] == pytest.approx(build["rms_px"], abs=0.02)
    assert got["field"]["forward_cm"] == build["field"]["forward_cm"]
    assert abs(got["field"]["valid_pixels"] - build["field"]["valid_pixels"]) <= 0.01 * build["field"]["valid_pixels"]
    report = ranging(
        "table",
        "report",
        tmp_path / "left_320x240.npz",
        EXAMPLES / "ribbon_left_raw.png",
        "--truth",
        EXAMPLES / "truth_raw.csv",
        "--calibration",
        EXAMPLES / "rig.yaml",
        "--plot",
        tmp_path / "e.png",
        "--json",
    )
    assert report.returncode == 0, report.stderr
    ranges = json.loads(report.stdout)["ranges"]
    for got_r, exp_r in zip(ranges, expected["report"]["ranges"]):
        assert got_r["points"] == exp_r["points"] and got_r["outside"] == exp_r["outside"]
        assert got_r["mean_rel_error_pct"] == pytest.approx(exp_r["mean_rel_error_pct"], abs=0.05)
        assert got_r["mean_rel_error_pct"] < 1.0  # and the figures themselves are good


@pytest.mark.system
@pytest.mark.slow
def test_raw_frame_path_meets_the_targets_and_matches_the_rectified_path(tmp_path):
    """Issue 13's target: raw ribbon photo + raw recording through the calibration: median ≤ 2 %,
    p90 ≤ 5 %, and within 0.5 points of the fully rectified path (median; p90 within 1 point on
    this 16-frame sample)."""
    scene = raw_accuracy.write_scene(tmp_path, frames=16, seed=1)
    p = scene["paths"]
    results = {}
    for key, photo, calib, rec in (
        ("raw", p["ribbon_raw"], p["calibration_raw"], p["recording_raw"]),
        ("rectified", p["ribbon_rectified"], p["calibration_rectified"], p["recording_rectified"]),
    ):
        table = tmp_path / f"table_{key}.npz"
        proc = ranging("table", "build", photo, "--ribbon", "scale2", "--calibration", calib, "--out", table, "--json")
        assert proc.returncode == 0, proc.stderr
        results[key] = raw_accuracy.ball_errors(calib, table, rec, scene["truth"])
    raw, rect = results["raw"], results["rectified"]
    assert raw["detected"] == raw["frames"] and rect["detected"] == rect["frames"]
    assert raw["median_pct"] <= 2.0 and raw["p90_pct"] <= 5.0, results
    assert abs(raw["median_pct"] - rect["median_pct"]) <= 0.5, results
    assert abs(raw["p90_pct"] - rect["p90_pct"]) <= 1.0, results
