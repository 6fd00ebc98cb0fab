"""The daemon's floor, obstacles and sectors end to end (issue 11): `FrameProcessor` runs on
rendered floors with upright textured boxes, with a known floor and with none (estimated).

The scenes are tests/support/floor_scenes.py's: 24 rigs (f 250–600 px, baselines 6–16 cm, heights
11–60 cm, pitch 0–35°, roll ±5°), each filmed for 30 pairs (1 s at 30 fps) cycling through its
layouts (one to three boxes 0.6–2 m away, side by side and one behind another, an empty floor),
each pair rendered with fresh webcam noise, blur and JPEG; the processor as the daemon builds it
(ideal calibration, the search range of ``stereo.min_range_m`` = 0.3 m, the default obstacle and
sector settings, no colour class). Two floors:

- ``mount``: the true pose given (what ``[rig] height_m / pitch_deg / roll_deg`` or a table give);
- ``estimate``: none given: the processor estimates the floor from the pairs themselves.

Targets: boxes ≥ 95 % found (those the block grid can see: `floor_scenes.detectable`; with the
floor estimated, over every pair from the first), distance to the nearest face median ≤ 2 % (3 %
estimated), p90 ≤ 5 %, bearing median ≤ 1.5°, at most one phantom per 40 pairs, none on an empty
floor; the estimated floor within 2 cm and 0.5° of the truth after 30 pairs; every sector holding
a box (`floor_scenes.holds_a_box`) reports its nearest face within 3 %, sectors with nothing in
them (`sector_truth`'s ``clear``, seen by both cameras) are clear (+inf), never a floor point.
Measured (2026-12-17, issue 11 session 5): known floor 954/979 found (97.4 %), distance median
0.27 %, p90 0.81 %, bearing 0.40°, 1 phantom in 720 pairs; estimated 938/979 over every pair
(95.8 %; the first pair's fit is used at once, ``warming_up`` until a second confirms it: 16 boxes
are in pairs without a floor, all on rig 7 whose floor is barely matchable — before: 899/979,
91.8 %, 49 boxes before the first floor), the same errors, floor within 0.37 cm and 0.33°;
sectors holding a box 3049/3049 (estimated 2998/2998) within 3 % (median 0.19 %; before 99.8 %),
clear sectors 96.2 % clear, 3.8 % unknown, 1 in 2058 measured.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np
import pytest

from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from calibration_tables.table import build_table
from service.calib.calibration import ideal_calibration
from service.core.geometry import RigGeometry
from service.core.model import StereoPair
from service.daemon.assemble import floor_geometry
from service.daemon.health import Health
from service.daemon.processor import FrameProcessor
from service.sim import render
from service.sim.degrade import degrade_webcam
from tests.support import floor_scenes as fs
from tests.support import scene_cache

# The scenes of tests/support/floor_scenes.py are rendered and matched once per process (its caches):
# under pytest-xdist (`make test`, `--dist loadgroup`) the modules using them share one worker.
pytestmark = pytest.mark.xdist_group("floor_scenes")

FRAMES = 30


@functools.lru_cache(maxsize=None)
def rig_layouts(index: int) -> tuple[dict, ...]:
    """The rig's layouts (`floor_scenes.KINDS`): boxes, their truth and the clean views."""
    setup = fs.rig_setup(index)
    rng = np.random.default_rng(2000 + index)
    out = []
    for k, kind in enumerate(fs.KINDS):
        boxes = fs.layout(setup, rng, kind, seed=100 * index + 10 * k + 5)
        if boxes is None:
            continue
        out.append(
            dict(
                kind=kind,
                boxes=boxes,
                truth=fs.box_truth(setup, boxes),
                views=(fs.render_view(setup, "left", boxes), fs.render_view(setup, "right", boxes)),
            )
        )
    return tuple(out)


def processor(index: int, mode: str, **options) -> FrameProcessor:
    p = fs.rig_params(index)
    calibration = ideal_calibration(f_px=p["f_px"], baseline_cm=p["baseline_cm"], width=fs.W, height=fs.H)
    geometry = None
    if mode == "mount":
        geometry = RigGeometry.from_rectification(
            calibration.rectification(),
            height_cm=p["camera_height_cm"],
            pitch_deg=p["pitch_deg"],
            roll_deg=p["roll_deg"],
        )
    options = {"geometry": geometry, "floor_source": "mount", **options}
    return FrameProcessor(calibration, classes=(), max_disparity=fs.search_range(p), **options)


@functools.lru_cache(maxsize=None)
def run_rig(index: int, mode: str) -> tuple[dict, ...]:
    """`FRAMES` pairs of the rig through a fresh processor: per pair its layout, the obstacle
    estimates, the sector scan and the floor in use (its status)."""
    return run_layouts(rig_layouts(index), processor(index, mode), seed=3000 + index)


def run_layouts(layouts, proc: FrameProcessor, *, seed: int, frames: int = FRAMES) -> tuple[dict, ...]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(frames):
        k = i % len(layouts)
        left, right = (degrade_webcam(v, rng=rng) for v in layouts[k]["views"])
        result = proc.process(StereoPair(left, right, 0, 0, i))
        out.append(
            dict(
                layout=k,
                obstacles=[e for e in result.estimates if e.label == "obstacle" and not e.too_close],
                too_close=[e for e in result.estimates if e.too_close],
                scan=result.scan,
                floor=proc.floor.status(),
                geometry=proc.geometry,
            )
        )
    return tuple(out)


@functools.lru_cache(maxsize=None)
def evaluate(mode: str) -> dict:
    """Found, phantoms, errors over all rigs' pairs."""
    r = dict(frames=0, expected=0, found=0, phantoms=0, empty_frames=0, empty_found=0, no_floor=0)
    errors = dict(distance=[], bearing=[], width=[], height=[])
    for index in range(len(fs.RIGS)):
        layouts = rig_layouts(index)
        for frame in run_rig(index, mode):
            r["frames"] += 1
            lay = layouts[frame["layout"]]
            found = frame["obstacles"]
            used = set()
            for t in lay["truth"]:
                if not fs.detectable(t):
                    continue
                r["expected"] += 1  # every pair counts, those before the first floor too
                r["no_floor"] += frame["geometry"] is None
                cands = [
                    (abs(100.0 * e.distance_m / t["distance_cm"] - 1), j)
                    for j, e in enumerate(found)
                    if j not in used and fs.object_matches(e, t)
                ]
                if cands:
                    err, j = min(cands)
                    used.add(j)
                    e = found[j]
                    r["found"] += 1
                    errors["distance"].append(err)
                    errors["bearing"].append(abs(math.degrees(e.bearing_rad) - t["bearing_deg"]))
                    errors["width"].append(e.width_m * 100.0 / t["width_cm"] - 1)
                    errors["height"].append(e.height_m * 100.0 / t["height_cm"] - 1)
            rest = [e for j, e in enumerate(found) if j not in used]
            r["phantoms"] += sum(not fs.object_near_a_box(e, lay["boxes"]) for e in rest)
            r["phantoms"] += len(frame["too_close"])  # nothing stands within the minimum range here
            if lay["kind"] == "empty":
                r["empty_frames"] += 1
                r["empty_found"] += len(found)
    r.update({k: np.array(v) for k, v in errors.items()})
    return r


def summary(r: dict) -> str:
    return (
        f"{r['found']}/{r['expected']} found ({r['no_floor']} in pairs without a floor), {r['phantoms']} phantoms in "
        f"{r['frames']} pairs, {r['empty_found']} on {r['empty_frames']} empty floors; distance median "
        f"{100 * np.median(r['distance']):.2f} % p90 {100 * np.percentile(r['distance'], 90):.2f} %, bearing median "
        f"{np.median(r['bearing']):.2f}°, width median {100 * np.median(r['width']):+.1f} %, height median "
        f"{100 * np.median(r['height']):+.1f} %"
    )


def check(r: dict, *, median_rel: float) -> None:
    assert r["expected"] >= 400, summary(r)  # the set holds what it is meant to
    assert r["found"] >= 0.95 * r["expected"], summary(r)
    assert np.median(r["distance"]) <= median_rel, summary(r)
    assert np.percentile(r["distance"], 90) <= 0.05, summary(r)
    assert np.median(r["bearing"]) <= 1.5, summary(r)
    assert r["phantoms"] <= r["frames"] / 40, summary(r)
    assert r["empty_frames"] >= 50 and r["empty_found"] == 0, summary(r)


@pytest.mark.slow
def test_boxes_are_found_apart_on_a_known_floor():
    """The issue's targets with a known floor: ≥ 95 % found, distance median ≤ 2 %, p90 ≤ 5 %,
    bearing median ≤ 1.5°, at most one phantom per 40 pairs, nothing on an empty floor."""
    r = evaluate("mount")
    print(summary(r))
    check(r, median_rel=0.02)


@pytest.mark.slow
def test_boxes_are_found_apart_with_no_table_the_floor_estimated():
    """No table, no mount: the floor from the pairs. The issue asks ≥ 95 % and median ≤ 3 %; p90,
    bearing and phantoms as with a known floor. Over every pair from the first: a pair without a
    floor yet finds nothing, its boxes count as missed (`no_floor`: how many)."""
    r = evaluate("estimate")
    print(summary(r))
    check(r, median_rel=0.03)


@pytest.mark.slow
def test_the_floor_is_estimated_within_2_cm_and_half_a_degree_within_a_second():
    """Every rig has its floor within 1 s (30 pairs): from the first pair (its fit used at once,
    ``warming_up`` until a second agrees) on all but a rig whose floor the matcher barely sees;
    then within 2 cm and 0.5° of the truth."""
    errors, first = [], []
    for index in range(len(fs.RIGS)):
        p = fs.rig_params(index)
        frames = run_rig(index, "estimate")
        first.append(next((k for k, f in enumerate(frames) if f["geometry"] is not None), FRAMES))
        if first[-1] == 0:
            assert frames[0]["floor"]["state"] == "warming_up", frames[0]["floor"]
        last = frames[-1]
        g = last["geometry"]
        assert g is not None, (index, last["floor"])
        errors.append((abs(g.height_cm - p["camera_height_cm"]), abs(g.pitch_deg - p["pitch_deg"])))
        assert last["floor"]["source"] == "estimate" and last["floor"]["state"] in ("converged", "held", "settling")
        assert last["floor"]["height_cm"] == pytest.approx(g.height_cm, abs=0.01)
    errors = np.array(errors)
    print("first floor at pairs", first, "height error max %.2f cm, pitch error max %.3f°" % tuple(errors.max(axis=0)))
    assert max(first) < FRAMES and sum(k > 0 for k in first) <= 1, first
    assert errors[:, 0].max() <= 2.0 and errors[:, 1].max() <= 0.5, errors


# --------------------------------------------------------------------------------------------
# sectors


@functools.lru_cache(maxsize=None)
def layout_cast(index: int, layout: int) -> dict:
    """`floor_scenes.ray_cast` of one rig's layout (both floors' sector layouts bin the same cast)."""
    return fs.ray_cast(fs.rig_setup(index), rig_layouts(index)[layout]["boxes"])


@functools.lru_cache(maxsize=None)
def sector_results(mode: str) -> dict:
    """Over all rigs' pairs: the sectors holding a box (true nearest face, value) and the clear
    sectors seen by both cameras (values)."""
    held, clear = [], []
    for index in range(len(fs.RIGS)):
        layouts = rig_layouts(index)
        truths = {}
        for frame in run_rig(index, mode):
            scan = frame["scan"]
            if scan is None:
                continue
            key = (frame["layout"], round(scan.first_bearing_rad, 4), round(scan.step_rad, 5))
            if key not in truths:
                truths[key] = fs.sector_truth(
                    fs.rig_setup(index),
                    layouts[key[0]]["boxes"],
                    first_rad=scan.first_bearing_rad,
                    step_rad=scan.step_rad,
                    count=scan.count,
                    cast=layout_cast(index, key[0]),
                )
            truth = truths[key]
            d = scan.distances_cm
            holds = fs.holds_a_box(truth)
            held += list(zip(truth["nearest_cm"][holds], d[holds]))
            clear += list(d[truth["clear"] & (truth["stereo"] >= 0.5)])
    held = np.array(held)
    return dict(truth=held[:, 0], value=held[:, 1], clear=np.array(clear))


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mount", "estimate"])
def test_sectors_holding_a_box_report_its_nearest_face_within_3_percent(mode):
    """Every one of them (`floor_scenes.holds_a_box`), in every pair that has a floor."""
    r = sector_results(mode)
    with np.errstate(invalid="ignore"):
        err = np.abs(r["value"] / r["truth"] - 1)
    text = (
        f"{len(err)} sectors: {100 * np.mean(err <= 0.03):.2f} % within 3 %, median {100 * np.nanmedian(err):.2f} %, "
        f"{np.sum(np.isposinf(r['value']))} clear, {np.sum(np.isnan(r['value']))} unknown, "
        f"{np.sum(np.isneginf(r['value']))} too close"
    )
    print(text)
    assert len(err) >= 2000, text
    assert np.all(err <= 0.03) and np.nanmedian(err) <= 0.005, text
    # a box is never reported clear, unknown or too close
    assert np.all(np.isfinite(r["value"])), text


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mount", "estimate"])
def test_sectors_with_nothing_in_them_are_clear_never_a_floor_point(mode):
    values = sector_results(mode)["clear"]
    text = (
        f"{values.size} sectors: {100 * np.mean(np.isposinf(values)):.2f} % clear, "
        f"{100 * np.mean(np.isnan(values)):.2f} % unknown, {np.sum(np.isfinite(values))} measured, "
        f"{np.sum(np.isneginf(values))} too close"
    )
    print(text)
    assert values.size >= 1500, text
    assert np.mean(np.isposinf(values)) >= 0.95, text
    assert np.sum(np.isfinite(values) | np.isneginf(values)) <= 0.002 * values.size, text


# --------------------------------------------------------------------------------------------
# with a floor table: the check, and a camera knocked since the table


TABLE_RIG = 19  # 463 px, 11.1 cm baseline, 49.9 cm high, pitched 17.6°


@functools.lru_cache(maxsize=None)
def rig_table(index: int):
    """A floor table built as `ranging table build` does, from a rendered view of the ribbon."""
    left = fs.rig_setup(index)["left"]
    spec = load_ribbon(PACKAGE_DIR / "scale2.toml")
    start = max(spec.start_cm, fs.nearest_floor_cm(left) + 5.0)
    ribbon = render.Ribbon.from_spec(spec.to_dict(), start_cm=start)
    view = scene_cache.render(left, [render.Floor(style="carpet", seed=11, ribbon=ribbon)], supersample=3)
    return build_table([view], spec, starts_cm=[start], camera_id=f"rig{index}")


def table_processor(index: int) -> FrameProcessor:
    p = fs.rig_params(index)
    calibration = ideal_calibration(f_px=p["f_px"], baseline_cm=p["baseline_cm"], width=fs.W, height=fs.H)
    table = rig_table(index)
    geometry, source = floor_geometry(table, calibration.rectification())
    assert source == "table"
    return FrameProcessor(
        calibration, classes=(), geometry=geometry, table=table, max_disparity=fs.search_range(p), floor_source=source
    )


def knocked_layouts(index: int, **pose) -> tuple[dict, ...]:
    """The rig's layouts filmed by its camera moved to ``pose`` (e.g. pitched further down)."""
    setup = fs.setup_for({**fs.rig_params(index), **pose}, index)
    return tuple(
        dict(lay, views=(fs.render_view(setup, "left", lay["boxes"]), fs.render_view(setup, "right", lay["boxes"])))
        for lay in rig_layouts(index)
    )


def assess(floor: dict) -> tuple[str, str]:
    """The daemon's state and detail with every other part healthy and this floor status."""
    health = Health(row_error_max_px=1.0, simulated=True)
    now = time.monotonic_ns()
    health.published(now, now, 0)
    return health.assess({"state": "ok"}, {"state": "alone"}, None, floor=floor)[:2]


@pytest.mark.slow
def test_with_a_table_the_floor_is_checked_and_a_knocked_camera_is_reported_degraded():
    # the camera as when the table was built: the estimate agrees, nothing to report
    frames = run_layouts(rig_layouts(TABLE_RIG), table_processor(TABLE_RIG), seed=5)
    floor = frames[-1]["floor"]
    assert floor["source"] == "table" and floor["state"] == "converged" and not floor["moved"], floor
    assert floor["estimate"]["height_cm"] == pytest.approx(floor["height_cm"], abs=2.0), floor
    assert assess(floor) == ("ok", "running")
    # knocked 3° further down: within a second the status says the floor moved, and what to do
    frames = run_layouts(knocked_layouts(TABLE_RIG, pitch_deg=20.6), table_processor(TABLE_RIG), seed=6)
    moved = [k for k, f in enumerate(frames) if f["floor"]["moved"]]
    assert moved and moved[0] < FRAMES and all(f["floor"]["moved"] for f in frames[moved[0] :]), moved
    floor = frames[-1]["floor"]
    assert floor["estimate"]["pitch_deg"] == pytest.approx(20.6, abs=0.5), floor
    state, detail = assess(floor)
    assert state == "degraded" and detail.startswith("floor moved: the pair shows the camera"), detail
    assert "pitch 20." in detail and "ranging table build" in detail, detail
    # the obstacles keep the table's floor meanwhile: they are still found
    assert sum(len(f["obstacles"]) for f in frames) >= 20


@pytest.mark.slow
def test_a_known_mount_is_checked_like_a_table():
    frames = run_layouts(rig_layouts(TABLE_RIG), processor(TABLE_RIG, "mount"), seed=7)
    assert frames[-1]["floor"]["source"] == "mount" and not frames[-1]["floor"]["moved"]
    frames = run_layouts(knocked_layouts(TABLE_RIG, camera_height_cm=43.0), processor(TABLE_RIG, "mount"), seed=8)
    floor = frames[-1]["floor"]
    assert floor["moved"] and floor["estimate"]["height_cm"] == pytest.approx(43.0, abs=1.5), floor
    state, detail = assess(floor)
    assert state == "degraded" and "correct rig.height_m" in detail, detail
