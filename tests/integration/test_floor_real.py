"""The floor estimator on camera-captured pairs (issue 11): two KITTI road scenes, a car's stereo
rig 1.65 m above the road with near-zero pitch (Geiger et al., "Vision meets Robotics: The KITTI
Dataset", IJRR 2013: the colour and grey cameras 1.65 m up).

Scenes (../shared/data/kitti, skipped without it): 2015-000005_10 (calib.txt: f = 721.54 px,
B = 0.5327 m; sparse LiDAR disparity disp.png / 256) and 2012-000000_10 (disp.npy, float px;
1226 × 370, no calib file: KITTI's 2011_09_30 rectification of that size, P_rect_02 / P_rect_03:
f = 707.09 px, cx 601.89, cy 183.11, B = 380.35 / 707.09 = 0.5379 m). Both pairs are used at half
size (621 × 188, 613 × 185; f, cx, cy scaled), near the daemon's image sizes, with its 13-px block
grid; the daemon's functions throughout: `FloorWatch` (the daemon's fit settings, one pair: the
provisional floor, ``warming_up``) and `FrameProcessor` (CBMA block grid → floor → obstacles).

- (a) the ground truth sampled on the block grid: height 159.9 / 162.8 cm, pitch −0.62° / 0.71°,
  roll 2.03° / 0.57° (2015 / 2012; on every 4th pixel: 162.0 / 162.9 cm, −0.56° / 0.72°,
  1.83° / 0.62°). Asserted: height within 8 cm (5 %) of 1.65 m, |pitch| and |roll| ≤ 2.5° —
  the nominal mount against a loaded car on a cambered, not quite planar road.
- (b) CBMA (the daemon's block grid, search range for 3 m): on 2012 178 cm (+8 %), pitch 1.6°,
  roll 0.2°, 28 of 451 blocks on the plane; on 2015 no floor (2–8 blocks fit any plane: the
  asphalt between the parked cars is nearly blank to the edge-based matcher): the estimator
  says *no floor*, not a wrong one. The +8 % on 2012 is the matcher's: against the ground truth
  its road blocks scatter by 0.56 px (MAD) and read high in the far rows (+0.4…1.1 px at 6–8 px),
  which flattens the plane (a wider inlier band makes it worse: 180–182 cm); not what the fit can
  undo. Asserted: either no floor, or height within 15 cm (9 %) and |pitch|, |roll| ≤ 2.5°; at
  least one of the two scenes gives a floor.
- Obstacles on that floor (2012, objects out to 20 m): none of the obstacle points lies on the
  road the LiDAR sees (blocks whose ground-truth disparity is on the ground truth's floor) —
  measured 0 of 87 such blocks; asserted ≤ 5 %.

The matcher is being tuned (speed); its exact disparities may move: the bounds hold margins.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.calib.calibration import ideal_calibration
from service.core.model import StereoPair
from service.daemon import obstacles as obstacles_mod
from service.daemon.floor_watch import FloorWatch
from service.daemon.processor import FrameProcessor
from service.fusion import floor as fl
from service.fusion.depth import search_range_px
from tests.conftest import shared_path

KITTI_HEIGHT_CM = 165.0
SCALE = 0.5
STEP, HALF = 13, 6  # the daemon's block grid (CBMA's window 13)
# scene → rectified left camera (px) and baseline (cm) at full size
SCENES = {
    "2015-000005_10": dict(f=721.5377, cx=609.5593, cy=172.854, baseline_cm=53.27),
    "2012-000000_10": dict(f=707.0912, cx=601.8873, cy=183.1104, baseline_cm=53.79),
}


def _calib_2015(folder) -> dict:
    """f, cx, cy and B from KITTI 2015's calib.txt (P_rect_02, P_rect_03)."""
    rows = {}
    lines = (folder / "calib.txt").read_text().splitlines()
    for k, line in enumerate(lines):
        if line.strip().rstrip(":") in ("P_rect_02", "P_rect_03"):
            rows[line.strip().rstrip(":")] = [float(x) for x in " ".join(lines[k + 1 : k + 4]).split()]
    p2, p3 = rows["P_rect_02"], rows["P_rect_03"]
    return dict(f=p2[0], cx=p2[2], cy=p2[6], baseline_cm=100.0 * (p2[3] - p3[3]) / p2[0])


def load(name: str) -> dict:
    """The scene at `SCALE`: views, ground-truth disparity (NaN: none), rectified camera."""
    folder = shared_path("kitti", name)
    cam = dict(SCENES[name])
    if name.startswith("2015"):
        cam = _calib_2015(folder)
        assert cam["f"] == pytest.approx(SCENES[name]["f"]) and cam["baseline_cm"] == pytest.approx(53.27, abs=0.01)
        gt = cv2.imread(str(folder / "disp.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
    else:
        gt = np.load(folder / "disp.npy").astype(np.float32)
    left = cv2.imread(str(folder / "left.png"))
    right = cv2.imread(str(folder / "right.png"))
    height, width = left.shape[:2]
    w, h = round(width * SCALE), round(height * SCALE)
    s = w / width
    gt = np.where(gt > 0, gt, 0.0)
    gt_small = cv2.resize(gt, (w, h), interpolation=cv2.INTER_NEAREST) * s
    gt_small[~(gt_small > 0)] = np.nan
    return dict(
        left=cv2.resize(left, (w, h), interpolation=cv2.INTER_AREA),
        right=cv2.resize(right, (w, h), interpolation=cv2.INTER_AREA),
        gt=gt_small,
        f=cam["f"] * s,
        cx=(cam["cx"] + 0.5) * s - 0.5,
        cy=(cam["cy"] + 0.5) * s - 0.5,
        baseline_cm=cam["baseline_cm"],
        shape=(h, w),
    )


def calibration(scene: dict):
    h, w = scene["shape"]
    return ideal_calibration(
        f_px=scene["f"], baseline_cm=scene["baseline_cm"], width=w, height=h, cx=scene["cx"], cy=scene["cy"]
    )


def floor_from_points(scene: dict, u, v, d) -> tuple[fl.FloorEstimate | None, dict]:
    """The daemon's `FloorWatch` on one pair's points: the floor it would use, and its status."""
    watch = FloorWatch(calibration(scene).rectification(), scene["shape"])
    watch.update(u, v, d)
    return watch.track.floor, watch.status()


def processor(scene: dict) -> FrameProcessor:
    """The daemon's per-pair processing for a car: search range for 3 m, objects out to 20 m."""
    fmax = search_range_px(
        focal_px=scene["f"], baseline_cm=scene["baseline_cm"], min_range_cm=300.0, width=scene["shape"][1]
    )
    return FrameProcessor(
        calibration(scene),
        classes=(),
        max_disparity=fmax,
        obstacle_max_distance_cm=2000.0,
        sector_max_distance_cm=3000.0,
    )


def describe(floor) -> str:
    if floor is None:
        return "no floor"
    pose = f"h {floor.height_cm:.1f} cm, pitch {floor.pitch_deg:.2f}°, roll {floor.roll_deg:.2f}°"
    return f"{pose}, {floor.inliers}/{floor.points} on the plane"


@pytest.mark.parametrize("name", sorted(SCENES))
def test_the_floor_of_a_real_road_from_its_ground_truth_disparity(name):
    scene = load(name)
    u, v, d = fl.points_from_disparity(scene["gt"], stride_px=STEP, offset_px=HALF)
    floor, status = floor_from_points(scene, u, v, d)
    print(name, "ground truth:", describe(floor), status["state"])
    assert floor is not None and status["state"] == "warming_up" and status["source"] == "estimate", status
    assert abs(floor.height_cm - KITTI_HEIGHT_CM) <= 8.0, describe(floor)
    assert abs(floor.pitch_deg) <= 2.5 and abs(floor.roll_deg) <= 2.5, describe(floor)


@pytest.fixture(scope="module")
def cbma_runs() -> dict:
    """Per scene: the processor after the pair, and its result."""
    out = {}
    for name in sorted(SCENES):
        scene = load(name)
        proc = processor(scene)
        result = proc.process(StereoPair(scene["left"], scene["right"], 0, 0, 0))
        out[name] = dict(scene=scene, proc=proc, result=result, floor=proc.floor.track.floor)
    return out


def test_the_floor_of_a_real_road_from_cbma_is_right_or_not_there(cbma_runs):
    floors = {}
    for name, run in sorted(cbma_runs.items()):
        floor = run["floor"]
        print(name, "CBMA:", describe(floor), run["proc"].floor.status()["state"])
        floors[name] = floor
        if floor is None:
            assert run["proc"].geometry is None
            continue
        assert abs(floor.height_cm - KITTI_HEIGHT_CM) <= 15.0, describe(floor)
        assert abs(floor.pitch_deg) <= 2.5 and abs(floor.roll_deg) <= 2.5, describe(floor)
    assert any(f is not None for f in floors.values()), floors


def test_no_obstacle_point_on_the_road_the_lidar_sees(cbma_runs):
    checked = 0
    for name, run in sorted(cbma_runs.items()):
        proc, result, scene = run["proc"], run["result"], run["scene"]
        if proc.geometry is None:
            continue
        grid, step, half = result.block_grid, result.block_step, result.block_half
        gy, gx = np.nonzero(np.isfinite(grid) & (grid > 0))
        pu, pv = (half + gx * step).astype(np.float32), (half + gy * step).astype(np.float32)
        pd = grid[gy, gx].astype(np.float32)
        settings = proc.obstacle_settings
        points = obstacles_mod.grid_points(pu, pv, pd, proc.geometry, proc.shape, settings)
        labels = obstacles_mod.cluster(points, proc.geometry, step=step)
        below = obstacles_mod.below_band(pu, pv, pd, proc.geometry, proc.shape, settings)
        surface = obstacles_mod.surfaces(points, labels, proc.geometry, step=step, settings=settings, below=below)
        # the road by the LiDAR: blocks whose ground truth lies on the ground truth's own floor
        ug, vg, dg = fl.points_from_disparity(scene["gt"], stride_px=4)
        truth = fl.fit_floor(
            ug, vg, dg, focal_px=scene["f"], cx=scene["cx"], cy=scene["cy"], baseline_cm=scene["baseline_cm"]
        )
        a, b, c = truth.plane
        gt_at = scene["gt"][pv.astype(int), pu.astype(int)]
        on_plane = a * (pu - scene["cx"]) + b * (pv - scene["cy"]) + c
        road = np.abs(gt_at - on_plane) <= 0.5 + 0.02 * on_plane
        obstacle = np.zeros(pu.size, bool)
        obstacle[points.index[surface]] = True
        print(
            name,
            f"{road.sum()} road blocks, {np.sum(obstacle & road)} of them obstacle points; "
            f"{len([e for e in result.estimates if e.label == 'obstacle'])} obstacles:",
            [(round(e.distance_m, 1), round(math.degrees(e.bearing_rad), 1)) for e in result.estimates],
        )
        assert road.sum() >= 30, road.sum()
        assert np.sum(obstacle & road) <= 0.05 * road.sum()
        checked += 1
    assert checked
