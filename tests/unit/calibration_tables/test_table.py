"""The adapted-scale floor table on rendered floor scenes (service/sim/render.py) with exact truth.

Scenes: 320×240 pinhole cameras 40-60 cm above the floor, pitched 15-25° down, up to ±2° of yaw
and roll, f 195-215 px (a ~75° webcam), webcam degradation (blur, noise, JPEG); the scale 2.0
ribbon from 65 cm; carpet and (dark) wood floors. Truth: known floor points projected with the
camera. Targets (the issue): mean relative error ≤ 1 % in each of 80-190, 200-300 and
310-410 cm, for floor points on and off the ribbon.
"""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import cv2
import numpy as np
import pytest

from calibration_tables.report import RANGES, Truth, evaluate
from calibration_tables.ribbon import RibbonSpec, load_ribbon
from calibration_tables.table import FloorTable, build_table, load_table, save_table, table_to_bytes
from service.core.errors import CalibrationError
from service.sim.degrade import degrade_webcam
from service.sim.render import Floor, Ribbon, TexturedPlane, render, stereo_rig
from tests.conftest import ROOT
from tests.support import scene_cache

SPEC = load_ribbon("scale2")
WIDTH, HEIGHT = 320, 240
DARK_WOOD_BGR = (60.0, 90.0, 120.0)  # the ribbon's white first stripe must contrast with the floor


def _camera(*, f_px=205.0, height=50.0, pitch=20.0, yaw=0.0, roll=0.0):
    left, _ = stereo_rig(
        f_px=f_px,
        baseline_cm=6.0,
        width=WIDTH,
        height=HEIGHT,
        camera_height_cm=height,
        pitch_deg=pitch,
        yaw_deg=yaw,
        roll_deg=roll,
    )
    return left


def _scene(camera, **scene):
    """`_render_scene`'s view, kept between runs (tests/support/scene_cache.py)."""
    code = ("service.sim.render", "service.sim.degrade", "calibration_tables.ribbon")
    return scene_cache.cached("table scene", (camera, scene), lambda: _render_scene(camera, **scene), code=code)


def _render_scene(
    camera, *, spec: RibbonSpec | None = SPEC, offset_cm=0.0, start_cm=None, seed=0, style="carpet", extra=()
):
    ribbon = None
    if spec is not None:
        d = spec.to_dict()
        if start_cm is not None:
            d["start_cm"] = start_cm
        ribbon = Ribbon.from_spec(d, offset_cm=offset_cm)
    floor = Floor(style=style, seed=seed, ribbon=ribbon, colour_bgr=DARK_WOOD_BGR if style == "wood" else None)
    clean = render(camera, [floor, *extra], supersample=2)
    return degrade_webcam(clean, rng=np.random.default_rng(seed))


def _truth_points(camera, *, seed, n=3000, lateral_cm=150.0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-lateral_cm, lateral_cm, n)
    Y = rng.uniform(70.0, 420.0, n)
    u, v, z = camera.project(np.column_stack([X, Y, np.zeros(n)]))
    ok = (z > 0) & (u >= 0) & (u <= WIDTH - 1) & (v >= 0) & (v <= HEIGHT - 1)
    return X[ok], Y[ok], u[ok], v[ok]


# Fixed-seed random poses over the whole range of the target.
_rng = np.random.default_rng(20260514)
POSES = [
    dict(
        f_px=float(_rng.uniform(195, 215)),
        height=float(_rng.uniform(40, 60)),
        pitch=float(_rng.uniform(15, 25)),
        yaw=float(_rng.uniform(-2, 2)),
        roll=float(_rng.uniform(-2, 2)),
        seed=i,
        style=("carpet", "wood")[i % 2],
    )
    for i in range(8)
]
# Plus the corners of the pose box (extreme height/pitch with the most yaw and roll).
POSES += [
    dict(f_px=205.0, height=40.0, pitch=25.0, yaw=2.0, roll=-2.0, seed=11, style="carpet"),
    dict(f_px=200.0, height=60.0, pitch=15.0, yaw=-2.0, roll=2.0, seed=12, style="wood"),
]
_cache: dict[int, tuple] = {}
_cache_plain: dict[str, np.ndarray] = {}
# The pose tables are built once per process (the caches above): under pytest-xdist (`make test`,
# `--dist loadgroup`) the module runs on one worker, so each is built once.
pytestmark = pytest.mark.xdist_group("tests/unit/calibration_tables/test_table.py")


def _pose_table(i: int):
    if i not in _cache:
        p = POSES[i]
        cam = _camera(f_px=p["f_px"], height=p["height"], pitch=p["pitch"], yaw=p["yaw"], roll=p["roll"])
        image = _scene(cam, seed=p["seed"], style=p["style"])
        _cache[i] = (cam, image, build_table([image], SPEC, camera_id=f"pose{i}"))
    return _cache[i]


def _errors(table: FloorTable, camera, *, seed: int):
    X, Y, u, v = _truth_points(camera, seed=seed)
    _, _, d = table.lookup_many(u, v)
    true = np.hypot(X, Y)
    return X, true, d, np.abs(d - true) / true


@pytest.mark.parametrize(
    "i",
    range(len(POSES)),
    ids=lambda i: "pose{}-h{height:.0f}-p{pitch:.0f}-y{yaw:+.1f}-r{roll:+.1f}-{style}".format(i, **POSES[i]),
)
def test_mean_relative_error_below_1pct_per_range_on_and_off_the_ribbon(i):
    cam, _, table = _pose_table(i)
    X, true, d, rel = _errors(table, cam, seed=100 + i)
    inside = np.isfinite(d)
    on = np.abs(X) <= SPEC.width_cm / 2
    for name, lo, hi in RANGES:
        in_range = inside & (true >= lo) & (true <= hi)
        for where, mask in (("on the ribbon", in_range & on), ("off the ribbon", in_range & ~on)):
            if mask.sum() >= 10:
                assert 100 * rel[mask].mean() <= 1.0, f"{name} range {where}: {100 * rel[mask].mean():.2f}%"
    # The short range is always covered, on and off the ribbon.
    short = inside & (true >= 80) & (true <= 190)
    assert (short & on).sum() >= 10 and (short & ~on).sum() >= 100


def test_the_field_covers_all_three_ranges_in_most_poses():
    covered = []
    for i in range(len(POSES)):
        cam, _, table = _pose_table(i)
        _, true, d, _ = _errors(table, cam, seed=100 + i)
        covered.append(all((np.isfinite(d) & (true >= lo) & (true <= hi)).sum() >= 20 for _, lo, hi in RANGES))
    # Low, steeply pitched cameras cannot resolve the 20 cm stripes past ~300 cm at 320×240; their
    # table stops where the fit's predicted error passes 0.4 % instead of extrapolating.
    assert sum(covered) >= 0.5 * len(POSES), covered


def test_points_outside_the_field_are_reported_outside_not_extrapolated():
    cam, _, table = _pose_table(0)
    # Far beside the ribbon, nearer than the ribbon's near end, above the horizon, outside the image.
    far_side = cam.project(np.array([[table.header["field"]["lateral_cm"][1] + 40.0, 150.0, 0.0]]))
    near = cam.project(np.array([[0.0, SPEC.start_cm - 8.0, 0.0]]))
    for u, v in (
        (far_side[0][0], far_side[1][0]),
        (near[0][0], near[1][0]),
        (160.0, 2.0),
        (-3.0, 120.0),
        (160.0, 250.0),
    ):
        assert table.lookup(float(u), float(v)) is None
        forward, lateral, distance = table.lookup_many(np.array([u]), np.array([v]))
        assert np.isnan(distance[0]) and np.isnan(forward[0]) and np.isnan(lateral[0])


def test_lookup_is_sub_pixel_and_matches_lookup_many():
    cam, _, table = _pose_table(0)
    X, Y, u, v = _truth_points(cam, seed=5, n=200, lateral_cm=20.0)
    forward, lateral, distance = table.lookup_many(u, v)
    for k in range(0, len(u), 17):
        hit = table.lookup(float(u[k]), float(v[k]))
        if np.isfinite(distance[k]):
            assert hit == pytest.approx((forward[k], lateral[k], distance[k]))
    # Sub-pixel: half a row nearer the horizon reads a larger forward distance than the pixel centre.
    fu, _, _ = table.lookup(160.0, 150.0)
    fh, _, _ = table.lookup(160.0, 149.5)
    assert fh > fu


def test_more_images_widen_the_field_and_keep_it_accurate():
    p = POSES[0]
    cam = _camera(f_px=p["f_px"], height=p["height"], pitch=p["pitch"], yaw=p["yaw"], roll=p["roll"])
    centre = _pose_table(0)[1]
    left = _scene(cam, offset_cm=-70.0, start_cm=120.0, seed=21)
    right = _scene(cam, offset_cm=70.0, start_cm=120.0, seed=22)
    one = _pose_table(0)[2]
    three = build_table([centre, left, right], SPEC, offsets_cm=[0.0, -70.0, 70.0], starts_cm=[None, 120.0, 120.0])
    assert three.valid.sum() > 1.2 * one.valid.sum()
    lo, hi = three.header["field"]["lateral_cm"]
    assert lo < one.header["field"]["lateral_cm"][0] and hi > one.header["field"]["lateral_cm"][1]
    X, true, d, rel = _errors(three, cam, seed=7)
    inside = np.isfinite(d)
    far_off = inside & (np.abs(X) > 60)
    assert far_off.sum() >= 100 and 100 * rel[far_off].mean() <= 1.0
    for _, a, b in RANGES:
        sel = inside & (true >= a) & (true <= b)
        if sel.sum() >= 10:
            assert 100 * rel[sel].mean() <= 1.0
    # The side ribbons' far stripes are too thin to resolve at 320×240: they widen the short and
    # middle range; the long range stays where the centre ribbon's fit reaches.
    for _, a, b in RANGES[:2]:
        assert (inside & (true >= a) & (true <= b) & (np.abs(X) > 60)).sum() >= 50


def _cover_stripe(index: int) -> TexturedPlane:
    """White paper lying on stripe ``index`` (merging it with its white neighbours)."""
    y0, y1 = SPEC.edges_cm[index], SPEC.edges_cm[index + 1]
    return TexturedPlane(
        centre_cm=np.array([0.0, (y0 + y1) / 2, 0.05]),
        normal=np.array([0.0, 0.0, 1.0]),
        axis_u=np.array([1.0, 0.0, 0.0]),
        size_cm=(SPEC.width_cm + 0.5, y1 - y0),
        texture=np.full((4, 4, 3), 235, np.uint8),
    )


@pytest.mark.parametrize("index", [15, 29])  # a 5 cm stripe at 140 cm, a 10 cm stripe at 225 cm
def test_a_merged_stripe_never_shifts_the_scale(index):
    assert SPEC.colour(index) == "black"
    cam = _camera()
    clean = build_table([_scene(cam, seed=31)], SPEC)
    merged_image = _scene(cam, seed=31, extra=[_cover_stripe(index)])
    merged = build_table([merged_image], SPEC)
    used = set(merged.edges[:, 1].astype(int))
    assert index not in used and index + 1 not in used  # the merged stripe's two edges are skipped
    assert max(used) > index + 1  # and edges beyond it are still assigned, with their own indices
    X, Y, u, v = _truth_points(cam, seed=8)
    _, _, d_clean = clean.lookup_many(u, v)
    _, _, d_merged = merged.lookup_many(u, v)
    true = np.hypot(X, Y)
    both = np.isfinite(d_clean) & np.isfinite(d_merged)
    assert both.sum() > 500
    # The same scale: a one-stripe shift would move the far field by 5-10 cm (several %).
    assert np.max(np.abs(d_merged[both] - d_clean[both]) / true[both]) < 0.01
    assert np.mean(np.abs(d_merged[both] - true[both]) / true[both]) < 0.01


def test_near_end_out_of_view_is_refused():
    near = RibbonSpec(start_cm=30.0, width_cm=SPEC.width_cm, first=SPEC.first, stripes_cm=SPEC.stripes_cm)
    image = _scene(_camera(), spec=near, seed=41)  # the ribbon runs off the bottom of the image
    with pytest.raises(CalibrationError, match="near end of the ribbon not in view") as info:
        build_table([image], near, sources=["image ribbon_low.png"])
    assert "ribbon_low.png" in str(info.value)


def test_near_end_below_the_image_is_refused_when_the_camera_looks_up():
    image = _scene(_camera(pitch=6.0), seed=42)
    with pytest.raises(CalibrationError, match="near end of the ribbon not in view"):
        build_table([image], SPEC)


@pytest.mark.parametrize("case", ["no ribbon", "short ribbon"])
def test_too_few_edges_are_refused(case):
    cam = _camera()
    if case == "no ribbon":
        image = _scene(cam, spec=None, seed=43)
        spec = SPEC
    else:
        spec = RibbonSpec(start_cm=65.0, width_cm=15.0, first="white", stripes_cm=(5.0, 5.0, 5.0))
        image = _scene(cam, spec=spec, seed=44)
    with pytest.raises(CalibrationError, match="too few stripe edges") as info:
        build_table([image], spec, sources=["image floor.png"])
    assert "floor.png" in str(info.value)


# ---------------------------------------------------------------------------------------------
# The file format


def test_save_load_round_trip(tmp_path):
    _, _, table = _pose_table(0)
    path = tmp_path / "t.npz"
    save_table(table, path)
    loaded = load_table(path, image_size=(WIDTH, HEIGHT))
    assert loaded.image_size == (WIDTH, HEIGHT) and loaded.camera_id == "pose0" and loaded.ribbon == SPEC
    assert loaded.header["version"] == 1 and loaded.header["format"] == "ranging-floor-table"
    assert len(loaded.header["sha256"]) == 64 and loaded.header["created"]
    np.testing.assert_array_equal(loaded.forward_cm, table.forward_cm)
    np.testing.assert_array_equal(loaded.valid, table.valid)
    np.testing.assert_array_equal(loaded.edges, table.edges)
    assert loaded.lookup(160.0, 150.0) == table.lookup(160.0, 150.0)


def test_truncated_or_corrupt_files_are_refused_naming_the_file(tmp_path):
    _, _, table = _pose_table(0)
    data = table_to_bytes(table)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    flipped = tmp_path / "flipped.npz"
    corrupt = bytearray(data)
    corrupt[len(corrupt) // 3] ^= 0xFF
    flipped.write_bytes(bytes(corrupt))
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a table at all")
    for path in (truncated, flipped, garbage):
        with pytest.raises(CalibrationError) as info:
            load_table(path)
        assert str(path) in str(info.value)


def test_edited_arrays_fail_the_checksum(tmp_path):
    _, _, table = _pose_table(0)
    good = tmp_path / "good.npz"
    save_table(table, good)
    with np.load(good) as npz:
        arrays = {name: npz[name] for name in npz.files}
    arrays["forward_cm"] = arrays["forward_cm"] * np.float32(1.05)  # a consistent zip with a wrong table
    edited = tmp_path / "edited.npz"
    np.savez(edited, **arrays)
    with pytest.raises(CalibrationError, match="checksum") as info:
        load_table(edited)
    assert str(edited) in str(info.value)


def test_a_table_for_another_image_size_is_refused(tmp_path):
    _, _, table = _pose_table(0)
    path = tmp_path / "t.npz"
    save_table(table, path)
    with pytest.raises(CalibrationError, match="320x240 images, not 640x480") as info:
        load_table(path, image_size=(640, 480))
    assert str(path) in str(info.value)


def test_unsupported_version_is_refused(tmp_path):
    _, _, table = _pose_table(0)
    good = tmp_path / "good.npz"
    save_table(table, good)
    with np.load(good) as npz:
        arrays = {name: npz[name] for name in npz.files}
    header = json.loads(arrays["header"].tobytes())
    header["version"] = 99
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    future = tmp_path / "future.npz"
    np.savez(future, **arrays)
    with pytest.raises(CalibrationError, match="version 99"):
        load_table(future)


def test_a_failed_write_leaves_the_previous_table_intact(tmp_path):
    _, _, table = _pose_table(0)
    path = tmp_path / "t.npz"
    save_table(table, path)
    before = path.read_bytes()
    broken = FloorTable(**{**table.__dict__, "header": {**table.header, "bad": object()}})  # not JSON-serialisable
    with pytest.raises(TypeError):
        save_table(broken, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]  # no temp file left behind
    assert zipfile.is_zipfile(path) and load_table(path).lookup(160.0, 150.0) == table.lookup(160.0, 150.0)


# ---------------------------------------------------------------------------------------------
# CLI (python -m service ...)


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "service", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


@pytest.mark.system
def test_cli_build_lookup_report(tmp_path):
    cam, image, _ = _pose_table(0)
    img_path = tmp_path / "ribbon.png"
    cv2.imwrite(str(img_path), image)
    table_path = tmp_path / "floor.npz"
    result = _run(
        "table",
        "build",
        f"{img_path}@0",
        "--ribbon",
        "scale2",
        "--out",
        str(table_path),
        "--camera-id",
        "left",
        "--json",
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["table"] == str(table_path) and summary["image_size"] == [WIDTH, HEIGHT]
    # lookup: a point on the floor 200 cm ahead, one above the horizon.
    u, v, _ = cam.project(np.array([[10.0, 200.0, 0.0]]))
    result = _run("table", "lookup", str(table_path), "--point", f"{u[0]:.3f},{v[0]:.3f}", "--point", "160,1", "--json")
    assert result.returncode == 0, result.stderr
    points = json.loads(result.stdout)["points"]
    assert set(points[0]) >= {"u", "v", "distance_cm", "forward_cm", "lateral_cm"}
    assert points[0]["distance_cm"] == pytest.approx(np.hypot(10.0, 200.0), rel=0.01)
    assert points[1]["outside"] is True and points[1]["distance_cm"] is None
    # report: truth CSV of projected floor points.
    X, Y, tu, tv = _truth_points(cam, seed=9, n=400, lateral_cm=60.0)
    truth = tmp_path / "truth.csv"
    truth.write_text(
        "u,v,distance_cm\n" + "".join(f"{a:.3f},{b:.3f},{np.hypot(x, y):.3f}\n" for a, b, x, y in zip(tu, tv, X, Y))
    )
    plot = tmp_path / "errors.png"
    result = _run(
        "table", "report", str(table_path), str(img_path), "--truth", str(truth), "--plot", str(plot), "--json"
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert [r["range"] for r in report["ranges"]] == ["short", "middle", "long"]
    assert report["ranges"][0]["points"] > 20 and report["ranges"][0]["mean_rel_error_pct"] <= 1.0
    png = cv2.imread(str(plot))
    assert png is not None and png.shape[0] > 100 and png.std() > 10


@pytest.mark.system
@pytest.mark.parametrize(
    "args, needle",
    [
        (["table", "build", "{tmp}/missing.png", "--ribbon", "scale2", "--out", "{tmp}/t.npz"], "missing.png"),
        (["table", "build", "{tmp}/plain.png", "--ribbon", "scale2", "--out", "{tmp}/t.npz"], "plain.png"),
        (["table", "build", "{tmp}/plain.png@left", "--ribbon", "scale2"], "IMAGE@OFFSET"),
        (["table", "lookup", "{tmp}/garbage.npz", "--point", "1,2"], "garbage.npz"),
        (["table", "lookup", "{tmp}/garbage.npz", "--point", "1;2"], "--point"),
        (["table", "report", "{tmp}/garbage.npz", "--truth", "{tmp}/none.csv"], "garbage.npz"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, args, needle):
    if "plain" not in _cache_plain:
        _cache_plain["plain"] = _scene(_camera(), spec=None, seed=45)
    cv2.imwrite(str(tmp_path / "plain.png"), _cache_plain["plain"])
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04 truncated")
    result = _run(*[a.format(tmp=tmp_path) for a in args])
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in result.stderr


def test_report_counts_errors_per_range():
    cam, _, table = _pose_table(0)
    X, Y, u, v = _truth_points(cam, seed=10, n=600, lateral_cm=40.0)
    result = evaluate(table, Truth(u, v, np.hypot(X, Y)))
    for r in result["ranges"]:
        sel = (np.hypot(X, Y) >= r["from_cm"]) & (np.hypot(X, Y) <= r["to_cm"])
        assert r["points"] + r["outside"] == sel.sum()


def test_known_intrinsics_pin_down_the_far_field():
    # A pose whose one-ribbon fit alone stops short of the long range (see the coverage test).
    cam, image, alone = _pose_table(4)
    known = build_table([image], SPEC, intrinsics={"f_px": cam.f_px, "cx": cam.cx, "cy": cam.cy})
    assert known.header["fit"]["model"] == "pinhole-known-intrinsics"
    assert known.valid.sum() > alone.valid.sum()
    X, true, d, rel = _errors(known, cam, seed=104)
    on = np.abs(X) <= SPEC.width_cm / 2
    for name, lo, hi in RANGES:
        sel = np.isfinite(d) & (true >= lo) & (true <= hi)
        assert sel.sum() >= 20, name
        for mask in (sel & on, sel & ~on):
            if mask.sum() >= 10:
                assert 100 * rel[mask].mean() <= 1.0, name


@pytest.mark.system
def test_cli_build_with_a_stereo_calibration(tmp_path):
    from service.calib.calibration import ideal_calibration, save_calibration

    cam, image, _ = _pose_table(4)
    calib = tmp_path / "rig.yaml"
    save_calibration(
        ideal_calibration(f_px=cam.f_px, baseline_cm=6.0, width=WIDTH, height=HEIGHT, cx=cam.cx, cy=cam.cy), calib
    )
    cv2.imwrite(str(tmp_path / "ribbon.png"), image)
    out = tmp_path / "t.npz"
    result = _run(
        "table",
        "build",
        str(tmp_path / "ribbon.png"),
        "--ribbon",
        "scale2",
        "--out",
        str(out),
        "--calibration",
        str(calib),
        "--json",
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["model"] == "pinhole-known-intrinsics"
    assert load_table(out).header["fit"]["camera"]["f_px"] == pytest.approx(cam.f_px)
