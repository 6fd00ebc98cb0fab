"""`FrameProcessor`: the per-pair work on arrays (no I/O), and its `FrameResult`.

Per pair: rectification with the calibration's cached maps, the disparity (CBMA by default), the
floor (`service.daemon.floor_watch`: the table's, a known mount's or the sim's, checked against
the pair's own estimate from the block grid, or that estimate alone), colour detections (counted
per class: `service.daemon.colour_counts`), separate obstacles from the block grid's points above
the floor (`service.daemon.obstacles`), stereo/table fusion, the sector scan of the same points;
the ``range`` query is answered on the latest result.

Hot path: one colour conversion per view (grey for the matcher — none when the camera delivered
its Y plane and the rig needs no rectification —, HSV of the left view for the colour classes,
only around the tracked objects between full passes (`service.daemon.colour_inputs`); the right
view's HSV only in the rectangle the balls' epipolar strips cover), maps computed once; the
floor's disparity and rays are computed at the matched blocks only (the estimated floor
changes, an H×W table would be rebuilt each time); the rim match, the floor-table lookups, the
floor fit, the obstacle clustering and the sector scan are compiled kernels
(`service.fusion.kernels`, `floor_kernels`, `sector_kernels`, `service.detect.obstacle_kernels`),
loaded in `FrameProcessor.warm_up`; per-object geometry is plain float arithmetic.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from service.calib.calibration import StereoCalibration, rectify_left, rectify_pair, right_maps_with_row_offset
from service.core.model import Detection, ObjectEstimate, StereoPair
from service.daemon import obstacles as obstacles_mod
from service.daemon import query
from service.daemon.colour_counts import ColourCounts
from service.daemon.colour_inputs import ColourInputs, delivered_yuyv
from service.daemon.floor_watch import FloorWatch
from service.daemon.markers import UNSCANNED, MarkerStage
from service.daemon.motion import MotionSettings, SkewCompensation, motion_status
from service.daemon.tracker import Tracker
from service.detect import colour as detect_mod
from service.detect import obstacles as detect_obstacles
from service.detect.classes import DEFAULT_CLASSES
from service.fusion import estimate as fusion
from service.fusion import sectors
from service.stereo import matcher as stereo
from service.stereo.fused import block_points
from service.stereo.interpolation import LazyMap, measured_mask
from service.stereo.rows import row_misalignment
from service.stereo.temporal import TemporalState

# Obstacle class id on the serial link; colour classes are numbered from 1 in config order.
OBSTACLE_CLASS_ID = detect_mod.OBSTACLE_CLASS_ID
ROW_CHECK_MIN_BLOCKS = 8  # fewer blocks with a distinct row minimum: too little texture to tell
CBMA_METHODS = ("cbma", "cbma-adaptive")


@dataclass(frozen=True)
class FrameResult:
    """What one pair gave (an immutable snapshot; the queryable reads the latest one)."""

    pair: StereoPair
    estimates: tuple[ObjectEstimate, ...]
    scan: sectors.SectorScan | None
    dense: LazyMap  # the dense map, made when first read (`disparity`)
    detections: tuple[Detection, ...] = ()
    timings_ms: dict = field(default_factory=dict)
    left_grey: np.ndarray | None = field(default=None, repr=False)  # rectified views (range queries)
    right_grey: np.ndarray | None = field(default=None, repr=False)
    # the matcher's block grid (NaN: no match) and its layout; range queries measure only the
    # cells of matched blocks (CBMA's dense map is filled in between them)
    block_grid: np.ndarray | None = field(default=None, repr=False)
    block_step: int = 0
    block_half: int = 0

    disparity = property(lambda self: self.dense(), doc="float32 H×W, px, NaN invalid (left rectified view)")

    def measured(self) -> np.ndarray | None:
        """Bool H×W: pixels inside the cell of a matched block (None: every valid pixel counts)."""
        if self.block_grid is None:
            return None
        return measured_mask(self.block_grid, step=self.block_step, half=self.block_half, shape=self.left_grey.shape)


class FrameProcessor:
    """Per-pair processing on arrays (see the module docstring).

    Parameters
    ----------
    calibration : StereoCalibration
        The rig's calibration (rectification maps are computed once and cached there).
    classes : sequence of ColourClass
        Colour classes to detect.
    geometry : RigGeometry, optional
        The left rectified camera's pose over the floor, when known (from the table, a known
        mount or the sim); without, the floor is estimated from the pairs (`floor_estimate`).
        Needed for floor coordinates, the table path, obstacles and sectors.
    table : optional
        A floor table with ``lookup(u, v) -> cm`` (NaN outside its field).
    method, max_disparity, window : matcher settings (`service.stereo.matcher.disparity`).
    obstacles : bool
        Run the disparity obstacle detector (once a floor is known).
    obstacle_max_distance_cm, obstacle_min_area_px : float, int
        Farthest obstacle (its nearest face, cm) and smallest (image px; at least four blocks).
    obstacle_min_height_m, obstacle_max_height_m : float
        The height band above the floor of obstacles and of the sectors' points, m.
    sector_count : int
    sector_max_distance_cm : float
    floor_source : str, optional
        Where ``geometry`` comes from: ``table``, ``mount`` or ``sim`` (default: ``table`` with a
        table, else ``mount``); the status says so.
    floor_estimate : bool
        Estimate the floor from the pairs (the floor itself without ``geometry``, its check with).
    floor_moved_height_cm, floor_moved_angle_deg : float
        The check's tolerances: beyond, ``floor.moved`` (the status goes degraded).
    stereo_options : dict, optional
        Further matcher options (`service.stereo.matcher.disparity`).
    row_check_frames : int
        Measure the rows' misalignment every this many pairs (0: never).
    row_compensation : bool
        Shift the right view's maps by the measured misalignment.
    temporal : bool
        CBMA near the previous pair's disparities (`service.stereo.temporal`; the daemon: on).
    colour_scan_every : int
        Colour detection over the whole left view every this many pairs, in windows around the
        tracked objects between (`service.daemon.colour_inputs`; 1: every pair in full, the default;
        the daemon: ``detect.colour_scan_every``).
    colour_chroma : bool
        With a YUYV pair, the colour read again from it with each pixel's chroma interpolated, only
        where it is read (`service.daemon.colour_inputs`; the daemon: ``detect.colour_chroma``).
    """

    def __init__(
        self,
        calibration: StereoCalibration,
        *,
        classes=DEFAULT_CLASSES,
        geometry: fusion.RigGeometry | None = None,
        table=None,
        method: str = "cbma",
        max_disparity: int = 64,
        window: int = 13,
        obstacles: bool = True,
        obstacle_max_distance_cm: float = 200.0,
        obstacle_min_area_px: int = 150,
        obstacle_min_height_m: float = 0.05,
        obstacle_max_height_m: float = 1.5,
        sector_count: int = 16,
        sector_max_distance_cm: float = 500.0,
        stereo_options: dict | None = None,
        row_check_frames: int = 30,
        row_compensation: bool = False,
        floor_source: str | None = None,
        floor_estimate: bool = True,
        floor_moved_height_cm: float = 4.0,
        floor_moved_angle_deg: float = 1.5,
        temporal: bool = False,
        motion: MotionSettings | None = None,  # the motion over the skew removed: `service.daemon.motion` (None: off)
        markers: dict | None = None,  # fiducial markers: `service.daemon.markers.MarkerStage`'s options (None: off)
        colour_scan_every: int = 1,  # colour: the whole view every N pairs, tracked windows between
        colour_chroma: bool = False,  # colour: YUYV chroma interpolated where read (`colour_inputs`)
    ) -> None:
        self.calibration = calibration
        self.rect = calibration.rectification()
        self.width, self.height = calibration.image_size
        self.shape = (self.height, self.width)
        self.classes = tuple(classes)
        self.class_by_label = {c.label: c for c in self.classes}
        self.class_ids = {c.label: int(c.class_id) for c in self.classes}
        self.class_ids["obstacle"] = OBSTACLE_CLASS_ID
        self.floor = FloorWatch(
            self.rect,
            self.shape,
            fixed=geometry,
            source=floor_source or ("table" if table is not None else "mount"),
            estimate=floor_estimate,
            moved_height_cm=floor_moved_height_cm,
            moved_angle_deg=floor_moved_angle_deg,
        )
        self.table = table
        self.method = method
        self.max_disparity = int(min(max_disparity, self.width - 1))
        self.markers = MarkerStage(markers, self.rect, self.max_disparity, self.class_ids)
        self.window = int(window)
        self.stereo_options = dict(stereo_options or {})
        # Per pair only the block grid feeds obstacles and sectors, so CBMA's per-pixel refinement
        # of discontinuities is left to the range queries, which recompute the latest pair's dense
        # map with it on demand.
        self._hot_options = dict(self.stereo_options)
        if method in CBMA_METHODS and "refine" not in self.stereo_options:
            self._hot_options["refine"] = False
        self._queries = query.QueryMaps(
            method=method,
            max_disparity=self.max_disparity,
            window=self.window,
            hot_options=self._hot_options,
            query_options=dict(self.stereo_options),
        )
        self._obstacles_on = bool(obstacles)
        self.obstacle_min_area_px = int(obstacle_min_area_px)
        self.sector_count = int(sector_count)
        self.sector_max_distance_cm = float(sector_max_distance_cm)
        step = max(4, self.window if method in CBMA_METHODS else self.window // 2)  # the block grid's spacing
        self.obstacle_settings = obstacles_mod.ObstacleSettings(
            min_height_m=float(obstacle_min_height_m),
            max_height_m=float(obstacle_max_height_m),
            max_distance_cm=float(obstacle_max_distance_cm),
            sector_max_distance_cm=self.sector_max_distance_cm,
            min_points=max(4, math.ceil(self.obstacle_min_area_px / float(step * step))),
        )
        self.tracker = Tracker()
        self.obstacle_tracker = detect_obstacles.ObstacleTracker()
        self._obstacle_tracks = None
        self._ids = obstacles_mod.PublishedIds()
        self.colour_counts = ColourCounts(self.classes)
        self.sector_first = self.sector_step = None
        self._layout_geometry = None
        self._sector_layout()
        self.latest: FrameResult | None = None
        self.colour = ColourInputs(
            self.classes, self.rect, self.shape, scan_every=colour_scan_every, chroma=colour_chroma
        )
        # rectification drift watch: rows measured every row_check_frames pairs (0: never)
        self.row_check_frames = int(row_check_frames)
        self.row_compensation = bool(row_compensation)
        self.row_error_px: float | None = None  # smoothed total vertical misalignment, px
        self.row_compensation_px = 0.0  # applied to the right view's maps
        self._right_maps = None
        self._pairs_since_row_check = None
        self.temporal = TemporalState() if temporal and method in CBMA_METHODS else None
        self.motion = None if motion is None else SkewCompensation(motion, self.rect, (self.width, self.height))

    @property
    def geometry(self):
        """The floor in use (`FloorWatch.geometry`: fixed, or the latest estimate; None: none yet)."""
        return self.floor.geometry

    @property
    def obstacles(self) -> bool:
        """Whether obstacles are detected now: switched on, and a floor is known."""
        return self._obstacles_on and self.floor.geometry is not None

    def _sector_layout(self) -> None:
        """The sectors' (first bearing, step) of the floor in use, recomputed when it changes."""
        g = self.floor.geometry
        if g is not self._layout_geometry:
            self._layout_geometry = g
            if g is None:
                self.sector_first = self.sector_step = None
            else:
                self.sector_first, self.sector_step = sectors.sector_layout(g, self.shape, self.sector_count)

    def status(self) -> dict:
        """The processor's parts of the status message: ``floor`` (`FloorWatch.status`), ``colours``
        (`ColourCounts.status`) and, [motion] on, ``motion`` (`SkewCompensation.status_part`)."""
        return {"floor": self.floor.status(), "colours": self.colour_counts.status(), **motion_status(self.motion)}

    def warm_up(self) -> None:
        """Process one synthetic pair so one-off costs (the matcher's JIT code load, caches) are paid
        before the daemon reports ready, not on the first camera frame."""
        fusion.warm_kernels(self.table)  # the rim match's kernels (the synthetic pair below has no ball)
        detect_mod.warm_kernels()  # the ball geometry's kernels, likewise (else loaded on the first balls, after READY)
        detect_obstacles.warm_kernels(), sectors.warm_kernels()  # the clustering's, the sectors' spans
        self.floor.warm_up()  # the floor fit's (the synthetic pair below is a wall)
        rng = np.random.default_rng(0)
        left = cv2.GaussianBlur(rng.integers(0, 256, (self.height, self.width, 3), dtype=np.uint8), (5, 5), 1.0)
        right = np.roll(left, -4, axis=1)
        for _ in range(1 if self.temporal is None else 2):  # a second pair: temporal CBMA's kernels
            result = self.process(StereoPair(left, right, 0, 0, 0))
        self._queries.dense(result)  # the range query's kernels too (else loaded by the first query)
        self.latest = None
        self.tracker = Tracker()
        self._obstacle_tracks, self._ids = None, obstacles_mod.PublishedIds()
        self.colour_counts.reset()
        self.colour.reset()
        self.floor.reset()
        self.markers.reset()
        self._sector_layout()
        self.row_error_px, self._pairs_since_row_check = None, None  # the synthetic pair's rows say nothing
        if self.temporal is not None:
            self.temporal.reset()

    # -- per pair ---------------------------------------------------------------------------

    def process(self, pair: StereoPair) -> FrameResult:
        """Rectify, match, detect, measure one pair (raises ValueError for a malformed pair)."""
        t0 = time.perf_counter()
        left, right = self._rectify(pair)
        colour = left.ndim == 3
        if colour and pair.grey is not None and left is pair.left and right is pair.right:  # an identity rig
            left_grey, right_grey = pair.grey  # the camera's Y planes (YUYV)
        elif colour:
            left_grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
            right_grey = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        else:
            left_grey, right_grey = left, right
        right, right_grey = SkewCompensation.applied(self.motion, pair, left_grey, right, right_grey, self.geometry)
        t1 = time.perf_counter()
        dense, grid, near, step, half = self._disparity(left_grey, right_grey)
        self._watch_rows(left_grey, right_grey, grid, step, half)
        pu, pv, pd = block_points(grid, step, half)  # the measured blocks' centres and disparities
        t2 = time.perf_counter()
        if self.floor.update(pu, pv, pd):
            self._sector_layout()
        geometry = self.floor.geometry
        limits = dict(shape=self.shape, max_disparity=self.max_disparity)  # of the too-close blocks
        near_cells = obstacles_mod.too_close_cells(near, step, half, geometry=geometry, **limits)
        t_floor = time.perf_counter()

        self.colour_counts.start()
        dets, inputs = (
            ([], [])
            if not (colour and self.classes)
            else self.colour.inputs(
                left, right, dense, geometry, self.colour_counts, pair.frame, delivered_yuyv(pair, left, right)
            )
        )
        found, points, labels = [], None, None
        if geometry is not None:  # the obstacle points, their components, the objects and the sectors' points
            points = obstacles_mod.grid_points(pu, pv, pd, geometry, self.shape, self.obstacle_settings)
            labels = obstacles_mod.cluster(points, geometry, step=step)
            below = obstacles_mod.below_band(pu, pv, pd, geometry, self.shape, self.obstacle_settings)
            surface = obstacles_mod.surfaces(
                points, labels, geometry, step=step, settings=self.obstacle_settings, below=below
            )
            if self.obstacles:
                found = obstacles_mod.grid_obstacles(
                    points,
                    labels,
                    surface,
                    dets,
                    geometry,
                    step=step,
                    shape=self.shape,
                    settings=self.obstacle_settings,
                )
            points, labels = obstacles_mod.subset(points, surface), labels[surface]
        near_inputs = obstacles_mod.too_close_objects(near_cells, step, half, **limits) if self.obstacles else []
        marks = self.markers.detect(left_grey, right_grey)
        t3 = time.perf_counter()

        estimates = SkewCompensation.flagged(self.motion, self._estimates(inputs, near_inputs, found, marks))
        scan = self._sector_scan(points, labels, near_cells, step, half, estimates)
        t4 = time.perf_counter()
        result = FrameResult(
            pair=pair,
            estimates=tuple(estimates),
            scan=scan,
            dense=dense,
            detections=tuple(dets),
            left_grey=left_grey,
            right_grey=right_grey,
            block_grid=grid if self.method in CBMA_METHODS else None,
            block_step=step,
            block_half=half,
            timings_ms={
                "rectify": 1e3 * (t1 - t0),
                "disparity": 1e3 * (t2 - t1),
                "floor": 1e3 * (t_floor - t2),
                "detect": 1e3 * (t3 - t_floor),
                "fuse": 1e3 * (t4 - t3),
            },
        )
        self.latest = result
        return result

    def _rectify(self, pair: StereoPair) -> tuple[np.ndarray, np.ndarray]:
        if self._right_maps is None:
            return rectify_pair(self.calibration, pair.left, pair.right)
        if pair.left.shape != pair.right.shape:
            raise ValueError(f"left and right differ in shape: {pair.left.shape} vs {pair.right.shape}")
        return rectify_left(self.calibration, pair.left), cv2.remap(pair.right, *self._right_maps, cv2.INTER_LINEAR)

    def _disparity(self, left_grey: np.ndarray, right_grey: np.ndarray):
        """Dense map, the matcher's block grid (measured values, NaN invalid), its too-close blocks and
        its pixel layout (step, half).

        CBMA gives its own grid (`service.stereo.matcher.CbmaResult`); OpenCV's matchers give a map
        only: it is sampled on a grid, and they cannot tell "too close".
        """
        if self.method in CBMA_METHODS:
            left_grey, right_grey = stereo.validate_pair(
                left_grey, right_grey, max_disparity=self.max_disparity, window=self.window
            )
            st = stereo.cbma_stages(
                left_grey,
                right_grey,
                max_disparity=self.max_disparity,
                window=self.window,
                adaptive=self.method == "cbma-adaptive",
                keep=False,  # the map and the measured grid only: no copies of the other stages
                temporal=self.temporal,
                lazy=True,  # the dense map only where something reads it
                **self._hot_options,
            )
            return st.later, st.filtered, st.near, int(st.step), int(st.half)
        dense = stereo.disparity(
            left_grey,
            right_grey,
            method=self.method,
            max_disparity=self.max_disparity,
            window=self.window,
            **self._hot_options,
        )
        step = max(4, self.window // 2)
        half = step // 2
        grid = dense[half::step, half::step]
        return LazyMap(array=dense), grid, np.zeros(grid.shape, bool), step, half

    def _watch_rows(
        self, left_grey: np.ndarray, right_grey: np.ndarray, grid: np.ndarray, step: int, half: int
    ) -> None:
        """Every ``row_check_frames`` pairs (and on the first), measure the rows' misalignment on
        the matched blocks, smooth it (half the old value, half the new) and, with
        ``row_compensation``, move the right view's maps by it (whole rows and fractions)."""
        if self.row_check_frames <= 0:
            return
        if self._pairs_since_row_check is not None and self._pairs_since_row_check + 1 < self.row_check_frames:
            self._pairs_since_row_check += 1
            return
        self._pairs_since_row_check = 0
        residual, blocks = row_misalignment(
            left_grey, right_grey, grid, step=step, half=half, window=max(5, self.window | 1)
        )
        if blocks < ROW_CHECK_MIN_BLOCKS:
            return  # too little texture to tell: keep the last estimate
        total = self.row_compensation_px + residual
        self.row_error_px = total if self.row_error_px is None else 0.5 * (self.row_error_px + total)
        if self.row_compensation:
            target = round(self.row_error_px, 1)
            if abs(target - self.row_compensation_px) >= 0.1:
                self.row_compensation_px = target
                self._right_maps = right_maps_with_row_offset(self.calibration, target) if target else None

    # -- estimates and the sector scan ----------------------------------------------------------

    def _estimates(self, inputs: list, near_inputs: list, found: list, marks=()) -> list[ObjectEstimate]:
        """Each object's estimate, nearest first: the colour objects' and the too-close obstacles'
        through the fusion (ids from `Tracker`, the too-close ones flagged), the obstacles'
        (`found`, `service.detect.obstacles.Obstacle`) from their points (ids from
        `ObstacleTracker`), the markers'; published ids unique over all (`obstacles.PublishedIds`)."""
        inputs = inputs + near_inputs
        items = [
            (i.detection.label, i.detection.u, i.detection.v, 0.5 * max(8, i.detection.bbox[2] - i.detection.bbox[0]))
            for i in inputs
        ]
        ids = self.tracker.assign(items)
        estimates = []
        first_near = len(inputs) - len(near_inputs)
        for index, (object_id, inp) in enumerate(zip(ids, inputs)):
            est = fusion.estimate_object(
                inp,
                object_id=self._ids.get("t", object_id),
                geometry=self.geometry,
                focal_px=self.rect.focal_px,
                baseline_cm=self.rect.baseline_cm,
                cx=self.rect.cx,
                cy=self.rect.cy,
                table=self.table,
            )
            if est is None:
                continue
            if index >= first_near:
                est = dataclasses.replace(est, too_close=True, source="stereo")
            else:
                self.colour_counts.add(est.label, "published")
            estimates.append(est)
        self.colour_counts.finish()
        if found or (self._obstacle_tracks is not None and self._obstacle_tracks.tracks):
            self._obstacle_tracks, found = self.obstacle_tracker.update(self._obstacle_tracks, found)
            for ob in found:
                estimates.append(
                    obstacles_mod.obstacle_estimate(ob, self.geometry, object_id=self._ids.get("o", ob.id))
                )
        estimates += self.markers.estimates(marks, self.geometry, self._ids)
        self._ids.next_pair()
        estimates.sort(key=lambda e: e.distance_m)
        return estimates

    def _sector_scan(self, points, labels, near_cells, step: int, half: int, estimates) -> sectors.SectorScan | None:
        """The sector scan of the obstacle points (``labels``: their components), the matched blocks,
        the too-close blocks and the colour objects (None: no floor yet)."""
        if self.geometry is None or points is None:
            return None
        return obstacles_mod.scan(
            points,
            labels,
            near_cells,
            geometry=self.geometry,
            step=step,
            half=half,
            first_bearing_rad=self.sector_first,
            step_rad=self.sector_step,
            count=self.sector_count,
            max_distance_cm=self.sector_max_distance_cm,
            extra=[
                (e.distance_m * 100.0, e.bearing_rad) for e in estimates if not e.too_close and e.label not in UNSCANNED
            ],
        )

    # -- the range queryable (service.daemon.query) --------------------------------------------

    def range_query(self, parameters: str) -> dict:
        """Answer ``u=…;v=…`` or ``roi=x0,y0,x1,y1`` on the latest frame (ValueError if malformed)."""
        result = self.latest
        if result is None:
            raise ValueError("no frame processed yet")
        where = dict(rect=self.rect, geometry=self.geometry, max_disparity=self.max_disparity)
        return query.answer(result, parameters, self._queries.dense, **where)  # the full-option map, once a pair
