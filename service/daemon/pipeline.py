"""The daemon's wiring: per pair rectify → CBMA → detections → distances → publish.

Two parts:

- `FrameProcessor`: the per-pair work on arrays (no I/O): rectification with the calibration's
  cached maps, the disparity (CBMA by default), colour detections, obstacles from disparity,
  stereo/table fusion, the sector scan, and the ``range`` query on the latest result.
- `Daemon`: frame source, Zenoh, serial link, systemd notifications, signals, the 1 Hz status.
  It runs the processor on each pair in the main thread; Zenoh and the serial link have their own
  threads (the queryable is answered from the latest result, an immutable snapshot).

Hot path: one colour conversion per view (grey for the matcher, HSV of the left view for the
colour classes; the right view's HSV only in the rectangle the balls' epipolar strips cover), maps
computed once, per-pixel ray and floor-disparity tables cached in the geometry; the rim match,
the floor-table lookups and the sector scan are compiled kernels (`service.fusion.kernels`,
`service.fusion.sector_kernels`), loaded in `FrameProcessor.warm_up`; per-object geometry is plain float
arithmetic. The daemon runs OpenCV single-threaded (see `Daemon.setup`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import signal
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from service.calib.calibration import StereoCalibration, rectify_left, rectify_pair, right_maps_with_row_offset
from service.core.model import Detection, ObjectEstimate, StereoPair
from service.detect import colour as detect_mod
from service.detect.colour import ColourClass
from service.fusion import estimate as fusion
from service.fusion import sectors
from service.fusion.depth import measure_roi, parse_roi
from service.io.memory import drop_library_text, release_free_memory
from service.sim.build import make_sim, sim_table
from service.stereo import matcher as stereo

log = logging.getLogger(__name__)

# Obstacle class id on the serial link; colour classes are numbered from 1 in config order.
OBSTACLE_CLASS_ID = detect_mod.OBSTACLE_CLASS_ID


def colour_classes_from_config(colours) -> tuple[ColourClass, ...]:
    """`service.core.config.ColourClass` entries → detector classes (class ids 1, 2, … in order)."""
    out = []
    for index, c in enumerate(colours):
        out.append(
            ColourClass(
                label=c.label,
                hsv_ranges=((tuple(c.hsv_low), tuple(c.hsv_high)),),
                min_area_px=int(c.min_area_px),
                kind=c.kind,
                class_id=index + 1,
                radius_cm=float(c.radius_cm) if c.radius_cm and c.radius_cm > 0 else None,
            )
        )
    return tuple(out)


@dataclass(frozen=True)
class FrameResult:
    """What one pair gave (an immutable snapshot; the queryable reads the latest one)."""

    pair: StereoPair
    estimates: tuple[ObjectEstimate, ...]
    scan: sectors.SectorScan | None
    disparity: np.ndarray  # float32 H×W, px, NaN invalid (left rectified view)
    detections: tuple[Detection, ...] = ()
    timings_ms: dict = field(default_factory=dict)
    left_grey: np.ndarray | None = field(default=None, repr=False)  # rectified views (range queries)
    right_grey: np.ndarray | None = field(default=None, repr=False)
    # the matcher's block grid (NaN: no match) and its layout; range queries measure only the
    # cells of matched blocks (CBMA's dense map is filled in between them)
    block_grid: np.ndarray | None = field(default=None, repr=False)
    block_step: int = 0
    block_half: int = 0

    def measured(self) -> np.ndarray | None:
        """Bool H×W: pixels inside the cell of a matched block (None: every valid pixel counts)."""
        if self.block_grid is None:
            return None
        return stereo.measured_mask(
            self.block_grid, step=self.block_step, half=self.block_half, shape=self.disparity.shape
        )


class _Tracker:
    """Stable object ids: a detection takes the id of the nearest same-label object of the previous
    frame (image distance below a gate), else a new id."""

    def __init__(self) -> None:
        self._next = 1
        self._prev: list[tuple[str, float, float, float, int]] = []  # label, u, v, gate, id

    def assign(self, items: list[tuple[str, float, float, float]]) -> list[int]:
        ids = [0] * len(items)
        free = list(self._prev)
        pairs = []
        for i, (label, u, v, gate) in enumerate(items):
            for j, (plabel, pu, pv, pgate, pid) in enumerate(free):
                if plabel == label:
                    dist = math.hypot(u - pu, v - pv)
                    if dist <= max(gate, pgate):
                        pairs.append((dist, i, j))
        pairs.sort()
        used_i, used_j = set(), set()
        for dist, i, j in pairs:
            if i in used_i or j in used_j:
                continue
            ids[i] = free[j][4]
            used_i.add(i)
            used_j.add(j)
        for i in range(len(items)):
            if ids[i] == 0:
                ids[i] = self._next
                self._next = self._next % 0xFFFF + 1
        self._prev = [(label, u, v, gate, ids[i]) for i, (label, u, v, gate) in enumerate(items)]
        return ids


def parse_range_parameters(text: str, shape: tuple[int, int]) -> tuple[str, tuple[int, int, int, int], float, float]:
    """Parse the ``range`` query: ``u=…;v=…`` (a pixel) or ``roi=x0,y0,x1,y1``.

    Returns ``(kind, roi, u, v)`` with the ROI clipped to a 5×5 window around a pixel query.
    Raises ValueError naming the problem (malformed, unknown key, out of the image).
    """
    height, width = shape
    if not isinstance(text, str) or not text.strip():
        raise ValueError("range query needs parameters: u=…;v=… or roi=x0,y0,x1,y1")
    params: dict[str, str] = {}
    for part in re.split(r"[;&]", text.strip()):
        if not part:
            continue
        if "=" not in part:
            raise ValueError(f"malformed range parameter {part!r}: expected key=value")
        key, value = part.split("=", 1)
        key = key.strip()
        if key in params:
            raise ValueError(f"range parameter {key!r} given twice")
        params[key] = value.strip()
    keys = set(params)
    if keys == {"u", "v"}:
        try:
            u, v = float(params["u"]), float(params["v"])
        except ValueError:
            raise ValueError(f"u and v must be numbers, got u={params['u']!r}, v={params['v']!r}") from None
        if not (math.isfinite(u) and math.isfinite(v)):
            raise ValueError(f"u and v must be finite, got u={params['u']!r}, v={params['v']!r}")
        if not (0 <= u <= width - 1 and 0 <= v <= height - 1):
            raise ValueError(
                f"pixel u={u:g}, v={v:g} is outside the {width}×{height} image "
                f"(0 ≤ u ≤ {width - 1}, 0 ≤ v ≤ {height - 1})"
            )
        ui, vi = int(round(u)), int(round(v))
        roi = (max(0, ui - 2), max(0, vi - 2), min(width, ui + 3), min(height, vi + 3))
        return "pixel", roi, u, v
    if keys == {"roi"}:
        x0, y0, x1, y1 = parse_roi(params["roi"])
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ValueError(
                f"roi {x0},{y0},{x1},{y1} is empty or outside the {width}×{height} image "
                f"(0 ≤ x0 < x1 ≤ {width}, 0 ≤ y0 < y1 ≤ {height})"
            )
        return "roi", (x0, y0, x1, y1), 0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1)
    raise ValueError(f"range query takes u=…;v=… or roi=x0,y0,x1,y1, got keys {', '.join(sorted(keys)) or 'none'}")


ROW_CHECK_MIN_BLOCKS = 8  # fewer blocks with a distinct row minimum: too little texture to tell


def _ranging_command() -> str:
    """How to call ``ranging`` from a shell: the bare name when it is on PATH, else this venv's."""
    import shutil
    import sys

    here = os.path.join(os.path.dirname(sys.executable), "ranging")
    on_path = shutil.which("ranging")
    if on_path and os.path.realpath(on_path) == os.path.realpath(here):
        return "ranging"
    return os.path.relpath(here) if os.path.exists(here) else "ranging"


def stereo_search_range(stereo_config, rect, width: int) -> int:
    """Disparities the daemon searches: ``stereo.max_disparity`` when set, else what reaches
    ``stereo.min_range_m`` with this calibration (logged, with a warning when the image is too
    narrow for it: nearer objects are then reported too close from a larger distance)."""
    from service.fusion import depth

    if stereo_config.max_disparity:
        max_disparity = int(min(stereo_config.max_disparity, width - 1))
    else:
        max_disparity = depth.search_range_px(
            focal_px=rect.focal_px,
            baseline_cm=rect.baseline_cm,
            min_range_cm=100.0 * stereo_config.min_range_m,
            width=width,
        )
    nearest_m = depth.nearest_measurable_cm(max_disparity, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm) / 100.0
    log.info(
        "stereo search: %d disparities, nearest distance measured %.2f m; nearer is reported too close",
        max_disparity,
        nearest_m,
    )
    if nearest_m > stereo_config.min_range_m * 1.01:
        log.warning(
            "stereo.min_range_m = %.2f m is out of reach of this rig at %d px wide (f·B = %.0f px·cm): "
            "objects nearer than %.2f m are reported too close",
            stereo_config.min_range_m,
            width,
            rect.focal_px * rect.baseline_cm,
            nearest_m,
        )
    return max_disparity


class FrameProcessor:
    """Per-pair processing on arrays (see the module docstring).

    Parameters
    ----------
    calibration : StereoCalibration
        The rig's calibration (rectification maps are computed once and cached there).
    classes : sequence of ColourClass
        Colour classes to detect.
    geometry : fusion.RigGeometry, optional
        The left rectified camera's pose over the floor (needed for floor coordinates, the table
        path, obstacles and sectors).
    table : optional
        A floor table with ``lookup(u, v) -> cm`` (NaN outside its field).
    method, max_disparity, window : matcher settings (`service.stereo.matcher.disparity`).
    obstacles : bool
        Run the disparity obstacle detector.
    obstacle_max_distance_cm, obstacle_min_area_px : float, int
    sector_count : int
    sector_max_distance_cm : float
    """

    def __init__(
        self,
        calibration: StereoCalibration,
        *,
        classes=detect_mod.DEFAULT_CLASSES,
        geometry: fusion.RigGeometry | None = None,
        table=None,
        method: str = "cbma",
        max_disparity: int = 64,
        window: int = 13,
        obstacles: bool = True,
        obstacle_max_distance_cm: float = 200.0,
        obstacle_min_area_px: int = 150,
        sector_count: int = 16,
        sector_max_distance_cm: float = 500.0,
        stereo_options: dict | None = None,
        row_check_frames: int = 30,
        row_compensation: bool = False,
    ) -> None:
        self.calibration = calibration
        self.rect = calibration.rectification()
        self.width, self.height = calibration.image_size
        self.classes = tuple(classes)
        self.class_by_label = {c.label: c for c in self.classes}
        self.class_ids = {c.label: int(c.class_id) for c in self.classes}
        self.class_ids["obstacle"] = OBSTACLE_CLASS_ID
        self.geometry = geometry
        self.table = table
        self.method = method
        self.max_disparity = int(min(max_disparity, self.width - 1))
        self.window = int(window)
        self.stereo_options = dict(stereo_options or {})
        # Per pair only the block grid feeds obstacles and sectors, so CBMA's per-pixel refinement
        # of discontinuities (an addition to the paper, ~1/3 of its time) is left to the range
        # queries, which recompute the latest pair's dense map with it on demand.
        self._hot_options = dict(self.stereo_options)
        self._query_options = dict(self.stereo_options)
        if (
            method in ("cbma", "cbma-adaptive")
            and "refine" in getattr(stereo, "CBMA_DEFAULTS", {})
            and "refine" not in self.stereo_options
        ):
            self._hot_options["refine"] = False
        self._query_cache: tuple[FrameResult, np.ndarray] | None = None
        self._query_lock = threading.Lock()
        self.obstacles = bool(obstacles) and geometry is not None
        self.obstacle_min_disparity = self.rect.focal_px * self.rect.baseline_cm / float(obstacle_max_distance_cm)
        self.obstacle_min_area_px = int(obstacle_min_area_px)
        self.sector_count = int(sector_count)
        self.sector_max_distance_cm = float(sector_max_distance_cm)
        self.tracker = _Tracker()
        shape = (self.height, self.width)
        if geometry is not None:
            self.sector_first, self.sector_step = sectors.sector_layout(geometry, shape, self.sector_count)
            geometry.floor_disparity(shape)  # warm the caches now, not on the first frame
            geometry.pixel_tables(shape)
        else:
            self.sector_first = self.sector_step = None
        self.latest: FrameResult | None = None
        # rectification drift watch: rows measured every row_check_frames pairs (0: never)
        self.row_check_frames = int(row_check_frames)
        self.row_compensation = bool(row_compensation)
        self.row_error_px: float | None = None  # smoothed total vertical misalignment, px
        self.row_compensation_px = 0.0  # applied to the right view's maps
        self._right_maps = None
        self._pairs_since_row_check = None

    # -- per pair ---------------------------------------------------------------------------

    def _rectify(self, pair: StereoPair) -> tuple[np.ndarray, np.ndarray]:
        if self._right_maps is None:
            return rectify_pair(self.calibration, pair.left, pair.right)
        if pair.left.shape != pair.right.shape:
            raise ValueError(f"left and right differ in shape: {pair.left.shape} vs {pair.right.shape}")
        return rectify_left(self.calibration, pair.left), cv2.remap(pair.right, *self._right_maps, cv2.INTER_LINEAR)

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
        residual, blocks = stereo.row_misalignment(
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

    def _disparity(self, left_grey: np.ndarray, right_grey: np.ndarray):
        """Dense map, the matcher's block grid (measured values, NaN invalid), its too-close blocks and
        its pixel layout (step, half)."""
        if self.method in ("cbma", "cbma-adaptive"):
            left_grey, right_grey = stereo.validate_pair(
                left_grey, right_grey, max_disparity=self.max_disparity, window=self.window
            )
            st = stereo.cbma_stages(
                left_grey,
                right_grey,
                max_disparity=self.max_disparity,
                window=self.window,
                adaptive=self.method == "cbma-adaptive",
                **self._hot_options,
            )
            return st["disparity"], st["filtered"], st["near"], int(st["step"]), int(st["half"])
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
        return dense, grid, np.zeros(grid.shape, bool), step, half  # OpenCV's matchers cannot tell "too close"

    def _ball_disparity_range(self, det: Detection, colour_class: ColourClass) -> tuple[int, int]:
        """Disparities where the object can be: around the floor model's prediction, else everything."""
        top = self.width // 2
        g = self.geometry
        if g is not None and colour_class.kind == "ball" and colour_class.radius_cm:
            centre = g.plane_point_at(float(det.u), float(det.v), float(colour_class.radius_cm))
            if centre is not None:
                _, _, z = g.world_to_pixel_point(*centre)
                if z > 0:
                    d = g.focal_px * g.baseline_cm / z
                    return max(0, int(d / 1.35) - 1), min(top, int(math.ceil(d * 1.35)) + 2)
        return 0, top

    def warm_up(self) -> None:
        """Process one synthetic pair so one-off costs (the matcher's JIT code load, caches) are paid
        before the daemon reports ready, not on the first camera frame."""
        fusion.warm_kernels(self.table)  # the rim match's kernels (the synthetic pair below has no ball)
        detect_mod.warm_kernels()  # the ball geometry's kernels, likewise (else loaded on the first balls, after READY)
        rng = np.random.default_rng(0)
        left = cv2.GaussianBlur(rng.integers(0, 256, (self.height, self.width, 3), dtype=np.uint8), (5, 5), 1.0)
        right = np.roll(left, -4, axis=1)
        result = self.process(StereoPair(left, right, 0, 0, 0))
        self._query_map(result)  # the range query's kernels too (a first query took seconds on a cold cache)
        self.latest = None
        self.tracker = _Tracker()
        self.row_error_px, self._pairs_since_row_check = None, None  # the synthetic pair's rows say nothing

    def _plausible(self, det: Detection) -> bool:
        """A ball of known radius on the floor must look its size where it is (rejects specks of a
        colour-cast floor, and reflections): image radius within 0.6–1.6× the expected."""
        klass = self.class_by_label[det.label]
        g = self.geometry
        if g is None or klass.kind != "ball" or not klass.radius_cm:
            return True
        r = float(klass.radius_cm)
        centre = g.plane_point_at(float(det.u), float(det.v), r)
        if centre is None:
            return False
        dz = centre[2] - float(g.height_cm)  # from the camera's centre
        dist = math.sqrt(centre[0] * centre[0] + centre[1] * centre[1] + dz * dz)
        if dist <= r:
            return False
        expected = g.focal_px * r / math.sqrt(dist * dist - r * r)
        measured = det.contact_v - det.v  # detect_colour: a ball's contact_v is v + its radius
        return 0.6 * expected <= measured <= 1.6 * expected

    def process(self, pair: StereoPair) -> FrameResult:
        """Rectify, match, detect, measure one pair (raises ValueError for a malformed pair)."""
        t0 = time.perf_counter()
        left, right = self._rectify(pair)
        colour = left.ndim == 3
        if colour:
            left_grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
            right_grey = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        else:
            left_grey, right_grey = left, right
        t1 = time.perf_counter()
        dense, grid, near, step, half = self._disparity(left_grey, right_grey)
        self._watch_rows(left_grey, right_grey, grid, step, half)
        near_cells = self._too_close_cells(near, step, half)
        gy, gx = np.nonzero(np.isfinite(grid) & (grid > 0))
        pu = (half + gx * step).astype(np.float32)
        pv = (half + gy * step).astype(np.float32)
        pd = grid[gy, gx].astype(np.float32)
        t2 = time.perf_counter()

        inputs: list[fusion.ObjectInputs] = []
        dets: list[Detection] = []
        if colour and self.classes:
            left_hsv = cv2.cvtColor(left, cv2.COLOR_BGR2HSV)
            dets = detect_mod.detect_colour(left, self.classes, hsv=left_hsv)
            dets = [det for det in dets if self._plausible(det)]
            # balls: disparity search ranges first, then the right view's HSV where they read it
            ranges = [
                self._ball_disparity_range(det, self.class_by_label[det.label])
                if self.class_by_label[det.label].kind == "ball"
                else None
                for det in dets
            ]
            right_hsv = self._right_hsv(right, dets, ranges) if any(r is not None for r in ranges) else None
            for det, search in zip(dets, ranges):
                klass = self.class_by_label[det.label]
                d = math.nan
                sigma_d = fusion.SIGMA_D_MAP_PX
                if klass.kind == "ball":
                    lo, hi = search
                    d, quality = fusion.rim_disparity(
                        left_hsv, right_hsv, det, klass, min_disparity=lo, max_disparity=hi
                    )
                    rows = max(1.0, det.bbox[3] - det.bbox[1])
                    sigma_d = max(0.12, 1.2 / math.sqrt(2.0 * rows))
                if not math.isfinite(d):
                    m = measure_roi(
                        dense,
                        det.bbox,
                        focal_px=self.rect.focal_px,
                        baseline_cm=self.rect.baseline_cm,
                        cx=self.rect.cx,
                        cy=self.rect.cy,
                    )
                    d = m.disparity_px
                    sigma_d = max(fusion.SIGMA_D_MAP_PX, m.spread_px)
                inputs.append(
                    fusion.ObjectInputs(
                        det,
                        kind=klass.kind,
                        radius_cm=klass.radius_cm,
                        on_floor=klass.on_floor,
                        disparity_px=d,
                        sigma_d_px=sigma_d,
                        detection_quality=det.score,
                    )
                )
        if self.obstacles and pd.size:
            inputs.extend(self._obstacles(grid, step, half, dets))
        near_inputs = self._too_close_objects(near_cells, step, half) if self.obstacles else []
        t3 = time.perf_counter()

        inputs += near_inputs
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
                object_id=object_id,
                geometry=self.geometry,
                focal_px=self.rect.focal_px,
                baseline_cm=self.rect.baseline_cm,
                cx=self.rect.cx,
                cy=self.rect.cy,
                table=self.table,
            )
            if est is not None:
                estimates.append(
                    dataclasses.replace(est, too_close=True, source="stereo") if index >= first_near else est
                )
        estimates.sort(key=lambda e: e.distance_m)

        scan = None
        if self.geometry is not None:
            X, Y, _ = sectors.obstacle_points(pu, pv, pd, self.geometry, (self.height, self.width))
            near_bearings = None
            if near_cells[0].size:
                dx, dy, _ = self.geometry.pixel_tables((self.height, self.width))
                rows, cols = half + near_cells[0] * step, half + near_cells[1] * step
                near_bearings = np.arctan2(dx[rows, cols], dy[rows, cols])
            scan = sectors.sector_scan(
                X,
                Y,
                first_bearing_rad=self.sector_first,
                step_rad=self.sector_step,
                count=self.sector_count,
                max_distance_cm=self.sector_max_distance_cm,
                extra=[(e.distance_m * 100.0, e.bearing_rad) for e in estimates if not e.too_close],
                too_close_bearings=near_bearings,
            )
        t4 = time.perf_counter()
        result = FrameResult(
            pair=pair,
            estimates=tuple(estimates),
            scan=scan,
            disparity=dense,
            detections=tuple(dets),
            left_grey=left_grey,
            right_grey=right_grey,
            block_grid=grid if self.method in ("cbma", "cbma-adaptive") else None,
            block_step=step,
            block_half=half,
            timings_ms={
                "rectify": 1e3 * (t1 - t0),
                "disparity": 1e3 * (t2 - t1),
                "detect": 1e3 * (t3 - t2),
                "fuse": 1e3 * (t4 - t3),
            },
        )
        self.latest = result
        return result

    def _right_hsv(self, right: np.ndarray, dets: list[Detection], ranges) -> np.ndarray:
        """HSV of the right view, converted only in the rectangle the balls' epipolar strips read
        (rows: their bboxes plus `fusion.rim_disparity`'s margin; columns: from the leftmost
        bbox less the margin and its largest searched disparity to the rightmost bbox plus the
        margin); elsewhere stale. ``ranges``: (min, max) disparity per detection, None for
        non-balls. A buffer reused every pair: valid until the next call."""
        margin = 4  # rim_disparity's margin_px (3) + 1
        balls = [(d.bbox, r[1]) for d, r in zip(dets, ranges) if r is not None]
        lo = max(0, min(b[1] for b, _ in balls) - margin)
        hi = min(self.height, max(b[3] for b, _ in balls) + margin)
        # rim_disparity reads right columns x0 - d_hi + 1 .. x1 - d_lo with d_hi <= max disparity
        c0 = max(0, min(b[0] - margin - int(d_max) for b, d_max in balls))
        c1 = min(self.width, max(b[2] for b, _ in balls) + margin)
        buf = getattr(self, "_right_hsv_buf", None)
        if buf is None or buf.shape != right.shape:
            buf = self._right_hsv_buf = np.empty_like(right)
        if hi > lo and c1 > c0:
            cv2.cvtColor(right[lo:hi, c0:c1], cv2.COLOR_BGR2HSV, dst=buf[lo:hi, c0:c1])
        return buf

    def _too_close_cells(self, near: np.ndarray, step: int, half: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the blocks nearer than the search range, less those where the bare floor
        itself is that near (a steeply pitched camera sees the floor at its feet nearer than the range)."""
        if not near.any():
            return np.empty(0, np.int64), np.empty(0, np.int64)
        rows, cols = np.nonzero(near)
        if self.geometry is not None:
            floor = self.geometry.floor_disparity((self.height, self.width))
            v = np.clip(half + rows * step, 0, self.height - 1)
            u = np.clip(half + cols * step, 0, self.width - 1)
            with np.errstate(invalid="ignore"):
                keep = ~(floor[v, u] >= self.max_disparity - 2)
            rows, cols = rows[keep], cols[keep]
        return rows, cols

    def _too_close_objects(
        self, cells: tuple[np.ndarray, np.ndarray], step: int, half: int
    ) -> list[fusion.ObjectInputs]:
        """One obstacle per 8-connected group of ≥ 2 too-close blocks, at the nearest measured
        distance (an upper bound: the estimates are flagged ``too_close``)."""
        rows, cols = cells
        if rows.size < 2:
            return []
        grid = np.zeros((rows.max() + 1, cols.max() + 1), np.uint8)
        grid[rows, cols] = 1
        count, labels, stats, centroids = cv2.connectedComponentsWithStats(grid, connectivity=8)
        out = []
        for k in range(1, count):
            gx0, gy0, gw, gh, area = (int(x) for x in stats[k])
            if area < 2:
                continue
            bbox = (
                max(0, half + gx0 * step - step // 2),
                max(0, half + gy0 * step - step // 2),
                min(self.width, half + (gx0 + gw - 1) * step + step // 2 + 1),
                min(self.height, half + (gy0 + gh - 1) * step + step // 2 + 1),
            )
            det = Detection(
                label="obstacle",
                bbox=bbox,
                u=half + float(centroids[k][0]) * step,
                v=half + float(centroids[k][1]) * step,
                contact_v=float(bbox[3] - 1),
                mask=None,
                score=1.0,
            )
            out.append(
                fusion.ObjectInputs(
                    det,
                    kind="obstacle",
                    on_floor=False,
                    disparity_px=float(self.max_disparity - 2),
                    sigma_d_px=fusion.SIGMA_D_MAP_PX,
                    detection_quality=1.0,
                )
            )
        return out

    def _obstacles(self, grid: np.ndarray, step: int, half: int, dets: list[Detection]) -> list[fusion.ObjectInputs]:
        """Obstacles from the matcher's block grid: cells above the floor, close, connected."""
        g = self.geometry
        nby, nbx = grid.shape
        key = (nby, nbx, step, half)
        if getattr(self, "_grid_floor_key", None) != key:  # floor disparity at the cell centres (cached)
            floor = g.floor_disparity((self.height, self.width))
            rows = np.clip(half + np.arange(nby) * step, 0, self.height - 1)
            cols = np.clip(half + np.arange(nbx) * step, 0, self.width - 1)
            self._grid_floor = floor[np.ix_(rows, cols)]
            self._grid_floor_key = key
        with np.errstate(invalid="ignore"):
            above = grid > self._grid_floor + np.maximum(1.0, 0.08 * grid)
        cand = np.where(above, grid, np.nan).astype(np.float32)
        for det in dets:  # colour objects are measured on their own
            x0, y0, x1, y1 = det.bbox
            c0, c1 = max(0, (x0 - half) // step), min(nbx, (x1 - half) // step + 2)
            r0, r1 = max(0, (y0 - half) // step), min(nby, (y1 - half) // step + 2)
            cand[r0:r1, c0:c1] = np.nan
        min_cells = max(2, int(math.ceil(self.obstacle_min_area_px / float(step * step))))
        regions = detect_mod.detect_obstacles(
            cand,
            min_disparity=self.obstacle_min_disparity,
            tolerance_px=max(1.0, 0.1 * self.obstacle_min_disparity),
            min_points=min_cells,
            join_px=3,
        )
        out = []
        for det in regions:
            values = cand[det.bbox[1] : det.bbox[3], det.bbox[0] : det.bbox[2]][det.mask]
            gx0, gy0, gx1, gy1 = det.bbox  # grid cells → pixels (cell k covers half + k·step ± step/2)
            bbox = (
                max(0, half + gx0 * step - step // 2),
                max(0, half + gy0 * step - step // 2),
                min(self.width, half + (gx1 - 1) * step + step // 2 + 1),
                min(self.height, half + (gy1 - 1) * step + step // 2 + 1),
            )
            pix = Detection(
                label="obstacle",
                bbox=bbox,
                u=half + det.u * step,
                v=half + det.v * step,
                contact_v=float(bbox[3] - 1),
                mask=None,
                score=det.score,
            )
            out.append(
                fusion.ObjectInputs(
                    pix,
                    kind="obstacle",
                    on_floor=False,
                    disparity_px=float(np.median(values)),
                    sigma_d_px=fusion.SIGMA_D_MAP_PX,
                    detection_quality=det.score,
                )
            )
        return out

    # -- the range queryable ---------------------------------------------------------------

    def _query_map(self, result: FrameResult) -> np.ndarray:
        """The dense disparity of ``result``'s pair with the full options (computed once per pair)."""
        if self._hot_options == self._query_options or result.left_grey is None:
            return result.disparity
        with self._query_lock:
            cached = self._query_cache
            if cached is not None and cached[0] is result:
                return cached[1]
            first = self._query_cache is None
            dense = stereo.disparity(
                result.left_grey,
                result.right_grey,
                method=self.method,
                max_disparity=self.max_disparity,
                window=self.window,
                **self._query_options,
            )
            self._query_cache = (result, dense)
            if first:  # the refinement kernel was loaded just now (LLVM ran again)
                drop_library_text("libllvmlite")
            return dense

    def range_query(self, parameters: str) -> dict:
        """Answer ``u=…;v=…`` or ``roi=x0,y0,x1,y1`` on the latest frame (ValueError if malformed)."""
        from service.daemon.messages import range_reply

        result = self.latest
        if result is None:
            raise ValueError("no frame processed yet")
        kind, roi, u, v = parse_range_parameters(parameters, result.disparity.shape)
        # the hot-path grid is the query map's too: the two option sets differ only in `refine`,
        # which changes values near discontinuities, not which blocks matched
        m = measure_roi(
            self._query_map(result),
            roi,
            focal_px=self.rect.focal_px,
            baseline_cm=self.rect.baseline_cm,
            cx=self.rect.cx,
            cy=self.rect.cy,
            measured_mask=result.measured(),
        )
        ground = math.nan
        if self.geometry is not None and math.isfinite(m.depth_cm):
            cam = np.array(
                [
                    (u - self.rect.cx) * m.depth_cm / self.rect.focal_px,
                    (v - self.rect.cy) * m.depth_cm / self.rect.focal_px,
                    m.depth_cm,
                ]
            )
            p = self.geometry.camera_to_world(cam)
            ground = math.hypot(float(p[0]), float(p[1]))
        return range_reply(
            frame=result.pair.frame,
            stamp_ns=result.pair.stamp_ns,
            query=parameters,
            u=u,
            v=v,
            distance={
                "depth_cm": m.depth_cm,
                "range_cm": m.range_cm,
                "ground_cm": ground,
                "disparity_px": m.disparity_px,
                "confidence": m.confidence,
            },
        )


# ============================================================================================
# The daemon


def _percentile(values, q: float) -> float | None:
    if not values:
        return None
    return float(np.percentile(np.asarray(values, np.float64), q))


# systemd start timeout granted to each set-up step (EXTEND_TIMEOUT_USEC): the unit's
# TimeoutStartSec covers a normal start; a first start compiles the kernels (~25 s on a 2-core
# x86, several times that on a small ARM board) or renders the sim's loop.
STEP_ALLOWANCE_S = 300.0


class Daemon:
    """``ranging serve``: source → processor → Zenoh + serial, status at 1 Hz, systemd, signals.

    Parameters
    ----------
    config : service.core.config.Config
    announce : callable, optional
        Called with lines for the user (the CLI prints them): endpoints, the demo's serial pty.
    env : mapping, optional
        Environment for sd_notify (default os.environ).
    """

    def __init__(self, config, *, announce=None, env=None) -> None:
        self.config = config
        self.announce = announce or (lambda line: log.info("%s", line))
        self.env = env
        self._stop = threading.Event()
        self.source = self.zenoh = self.link = self.relay = None
        self.sim = None
        self.processor: FrameProcessor | None = None
        self.counts = {"frames": 0, "dropped": 0, "bad_frames": 0, "skew_dropped": 0, "published": 0, "errors": 0}
        self._window: list[tuple[float, float, float]] = []  # (mono_s, latency_ms, skew_ms) of the last second
        self._window_drops = {"skew": 0, "overload": 0}
        self._last_source_skipped = 0
        self._last_overload = 0
        self._last_skew_lost = 0
        self._last_link_dropped = 0
        self._last_pair_s = None
        self._started_s = time.monotonic()
        self.seq = 0
        self.state = "ok"
        self.detail = "starting"
        self._last_error = ""
        self._last_warn_s = 0.0
        self.status_sent = 0
        self.setup_timings_s: dict[str, float] = {}

    # -- set-up -----------------------------------------------------------------------------

    def setup(self) -> None:
        """Load calibration and table, open the source, Zenoh and the serial link (RangingError on failure)."""
        from calibration_tables.table import load_table
        from firmware_link.link import SerialLink
        from service.calib.calibration import load_calibration
        from service.io import cameras as camera
        from service.io import systemd
        from service.io.zenoh_io import ZenohOutput

        cfg = self.config
        # One OpenCV thread: its worker pool busy-waits (sched_yield) between parallel jobs, which on
        # 320×240 images cost ~0.4 ms of CPU per pair (~30k yields/s, the demo) and saved the main
        # thread nothing measurable. The pipeline is single-threaded by design (numba kernels too).
        cv2.setNumThreads(1)
        size = (cfg.cameras.width, cfg.cameras.height)
        is_sim = cfg.cameras.left.startswith("sim:")
        phases = self.setup_timings_s  # phase → seconds (logged; the benchmark reports them)
        clock = [time.perf_counter()]

        def phase(name: str) -> None:
            now = time.perf_counter()
            phases[name] = now - clock[0]
            clock[0] = now

        def next_step(text: str) -> None:  # systemd: more time for this step, and what it is
            systemd.starting(text, allow_s=STEP_ALLOWANCE_S, env=self.env)

        if is_sim:
            next_step("building the simulated rig")
            self.sim = make_sim(cfg)
            phase("sim")
        next_step("loading the calibration and the floor table")
        if cfg.calibration:
            calibration = load_calibration(cfg.calibration)
        elif self.sim is not None:
            calibration = self.sim.calibration()
        else:
            from service.core.errors import ConfigError

            raise ConfigError(
                "calibration: a calibration file is needed for camera and file: sources "
                "(`ranging calibrate stereo`), e.g. --set calibration=/etc/ranging/calibration.yaml"
            )
        if tuple(calibration.image_size) != size:
            from service.core.errors import CalibrationError

            raise CalibrationError(
                f"{cfg.calibration or 'the sim calibration'} is for "
                f"{calibration.image_size[0]}x{calibration.image_size[1]} images, "
                f"cameras are {size[0]}x{size[1]}"
            )
        rect = calibration.rectification()
        table = None
        if cfg.table:
            table = load_table(cfg.table, image_size=size)
        elif self.sim is not None:
            from service.core.errors import CalibrationError

            try:
                table = sim_table(self.sim)
            except CalibrationError as exc:  # the demo runs on, stereo only
                log.warning("no floor table for the sim (%s): stereo distances only", exc)
        phase("calibration+table")
        geometry = None
        if table is not None:
            geometry, rms = fusion.geometry_from_table(
                table,
                focal_px=rect.focal_px,
                cx=rect.cx,
                cy=rect.cy,
                baseline_cm=rect.baseline_cm,
                rect_rotation=None if rect.identity else rect.R1,
            )
            log.info(
                "floor from the table: camera %.1f cm high, pitch %.2f°, roll %.2f° (rms %.2f %%)",
                geometry.height_cm,
                geometry.pitch_deg,
                geometry.roll_deg,
                100 * rms,
            )
            if rms > 0.05:
                log.warning(
                    "the table does not fit a flat floor seen by this calibration (rms %.1f %%): "
                    "floor coordinates are approximate",
                    100 * rms,
                )
        pose = getattr(self.sim, "pose", None) if self.sim is not None else None
        if geometry is None and pose:  # the sim knows its own pose
            geometry = fusion.RigGeometry.from_rectification(
                rect,
                height_cm=pose["camera_height_cm"],
                pitch_deg=pose["pitch_deg"],
                roll_deg=pose.get("roll_deg", 0.0),
            )
        classes = colour_classes_from_config(cfg.detect.colours)
        if self.sim is not None:  # the sim knows its balls' size
            classes = tuple(
                dataclasses.replace(c, radius_cm=float(self.sim.radius_cm)) if c.kind == "ball" else c for c in classes
            )
        max_disparity = stereo_search_range(cfg.stereo, rect, size[0])
        self.processor = FrameProcessor(
            calibration,
            classes=classes,
            geometry=geometry,
            table=table,
            method=cfg.stereo.method,
            max_disparity=max_disparity,
            window=cfg.stereo.window,
            stereo_options={"cost": cfg.stereo.cost} if cfg.stereo.method.startswith("cbma") else None,
            row_check_frames=cfg.stereo.row_check_frames,
            row_compensation=cfg.stereo.row_compensation,
            obstacles=cfg.detect.obstacles.enabled,
            obstacle_max_distance_cm=100.0 * cfg.detect.obstacles.max_distance_m,
            obstacle_min_area_px=cfg.detect.obstacles.min_area_px,
            sector_count=cfg.sectors.count,
            sector_max_distance_cm=100.0 * cfg.sectors.max_distance_m,
        )
        self.has_table = table is not None
        phase("processor")
        next_step("loading the matcher's kernels (compiled once on a first start)")
        self.processor.warm_up()
        phase("warm-up")
        next_step("opening the frame source (the sim renders its loop once on a first start)")
        self.source = camera.open_pair_source(cfg.cameras, sim=self.sim, sim_config=cfg.sim)
        phase("source")
        next_step("opening the Zenoh session")
        self.zenoh = ZenohOutput(cfg.zenoh, cfg.robot_id, self._range_handler)
        phase("zenoh")
        url = cfg.serial.url
        if not url and cfg.demo:
            from service.io.pty_relay import PtyRelay

            self.relay = PtyRelay()
            url = self.relay.service_path
            self.announce(f"serial: {self.relay.user_path} (pseudo-terminal; frames per firmware_link/PROTOCOL.md)")
        if url:
            self.link = SerialLink(url, cfg.serial.baud, queue_frames=cfg.serial.queue_frames)
            self.link.start()
        phase("serial")
        release_free_memory()
        freed = drop_library_text("libllvmlite")  # the kernels are loaded (warm-up): LLVM is idle from now on
        log.info("JIT compiler pages handed back: %d MB", freed)
        log.info("set-up: %s", ", ".join(f"{k} {1e3 * v:.0f} ms" for k, v in phases.items()))
        endpoints = ", ".join(cfg.zenoh.listen) or "zenoh defaults"
        self.announce(
            f"zenoh: {cfg.zenoh.mode} on {endpoints}; keys ranging/{cfg.robot_id}/objects|sectors|status"
            + ("|sim/truth" if self.sim is not None else "")
        )
        if cfg.zenoh.listen:
            self.announce(f"watch: {_ranging_command()} listen --robot {cfg.robot_id} --connect {cfg.zenoh.listen[0]}")

    def _range_handler(self, parameters: str) -> dict:
        if self.processor is None:
            raise ValueError("not ready")
        return self.processor.range_query(parameters)

    # -- the loop ---------------------------------------------------------------------------

    def request_stop(self, *_args) -> None:
        """Ask the loop to stop (signal handlers call this)."""
        self._stop.set()

    def run(self, *, duration_s: float | None = None, install_signals: bool = True) -> int:
        """Run until SIGTERM/SIGINT (or ``duration_s``); returns the exit code (0)."""
        from service.io import systemd

        if install_signals:
            signal.signal(signal.SIGTERM, self.request_stop)
            signal.signal(signal.SIGINT, self.request_stop)
        if self.processor is None:
            self.setup()
        self._started_s = time.monotonic()
        notifier = systemd.Notifier(env=self.env)
        systemd.ready(env=self.env)
        systemd.status("running: waiting for the first pair", env=self.env)
        end_s = None if duration_s is None else time.monotonic() + float(duration_s)
        next_status_s = time.monotonic()
        period_s = 1.0 / float(self.config.status_hz)
        max_skew_ns = int(self.config.cameras.max_skew_ms * 1e6)
        try:
            while not self._stop.is_set():
                now_s = time.monotonic()
                if end_s is not None and now_s >= end_s:
                    break
                if now_s >= next_status_s:
                    self._status(now_s, notify=True)
                    next_status_s = max(next_status_s + period_s, now_s + 0.5 * period_s)
                pair = self.source.read(timeout_s=min(0.1, max(0.0, next_status_s - now_s)))
                if pair is None:
                    # no pair for 0.7 s while reported ok: say so now, not at the next tick
                    last = self._last_pair_s if self._last_pair_s is not None else self._started_s
                    if (
                        self.state == "ok"
                        and time.monotonic() - last > 0.7
                        and time.monotonic() - self._started_s > 1.5
                    ):
                        self._status(time.monotonic(), notify=True)
                        next_status_s = time.monotonic() + period_s
                    continue
                if max_skew_ns and pair.skew_ns > max_skew_ns:
                    self.counts["dropped"] += 1
                    self.counts["skew_dropped"] += 1
                    self._window_drops["skew"] += 1
                    continue
                first = self.counts["frames"] == 0
                self._handle(pair)
                if notifier.period_s is not None:
                    notifier.ping()
                else:
                    systemd.watchdog(env=self.env)
                if first and self.counts["frames"] == 1:
                    # the first pair is through: say so now (healthy), not up to a second later
                    self._status(time.monotonic(), notify=True)
                    next_status_s = time.monotonic() + period_s
        finally:
            self._shutdown()
        return 0

    def _handle(self, pair: StereoPair) -> None:
        from service.daemon import messages

        try:
            result = self.processor.process(pair)
        except Exception as exc:  # one bad frame never stops the service: count, log (rate-limited), go on
            self.counts["bad_frames"] += 1
            self.counts["dropped"] += 1
            self._last_error = f"frame {pair.frame}: {exc}"
            now = time.monotonic()
            if now - self._last_warn_s > 5.0:
                self._last_warn_s = now
                log.warning("dropped a bad pair: %s", self._last_error, exc_info=log.isEnabledFor(logging.DEBUG))
            return
        seq = self.seq
        self.seq += 1
        objects = messages.objects_message(seq=seq, frame=pair.frame, stamp_ns=pair.stamp_ns, objects=result.estimates)
        self.zenoh.publish_objects(objects)
        if result.scan is not None:
            self.zenoh.publish_sectors(
                messages.sectors_message(
                    seq=seq,
                    frame=pair.frame,
                    stamp_ns=pair.stamp_ns,
                    first_bearing_rad=result.scan.first_bearing_rad,
                    step_rad=result.scan.step_rad,
                    distances_cm=result.scan.distances_cm.tolist(),
                )
            )
        if pair.truth is not None:
            self.zenoh.publish_truth(messages.truth_message(seq=seq, truth=pair.truth))
        if self.link is not None:
            t_ms = (pair.mono_ns // 1_000_000) & 0xFFFFFFFF
            self.link.send_objects(messages.serial_objects(result.estimates, self.processor.class_ids), t_ms)
            if result.scan is not None:
                self.link.send_sectors(
                    *messages.serial_sectors(
                        result.scan.first_bearing_rad, result.scan.step_rad, result.scan.distances_cm.tolist()
                    ),
                    t_ms,
                )
        done_ns = time.monotonic_ns()
        if self.counts["frames"] == 0:
            release_free_memory()  # after the first pair's one-off allocations (JIT code load, caches)
            drop_library_text("libllvmlite")
        self.counts["frames"] += 1
        self.counts["published"] += 1
        self._last_pair_s = done_ns / 1e9
        self._window.append((done_ns / 1e9, (done_ns - pair.mono_ns) / 1e6, pair.skew_ns / 1e6))

    # -- status -----------------------------------------------------------------------------

    def _health(self, source_status: dict, zenoh_stats: dict, link_stats: dict | None) -> tuple[str, str, int]:
        from firmware_link import framing as fr

        bits = 0
        problems = []
        src_state = source_status.get("state", "ok")
        if src_state not in ("ok",):
            problems.append(f"cameras {src_state}: {source_status.get('detail', '')}".strip())
            if src_state in ("degraded", "failed", "closed"):
                left_bad = source_status.get("left", "missing") != "ok"
                right_bad = source_status.get("right", "missing") != "ok"
                bits |= (fr.HEALTH_LEFT_CAMERA if left_bad else 0) | (fr.HEALTH_RIGHT_CAMERA if right_bad else 0)
        now = time.monotonic()
        if src_state == "ok" and (self._last_pair_s is None or now - self._last_pair_s > 0.7):
            if now - self._started_s > 1.5:
                problems.append("no pair processed for %.1f s" % (now - (self._last_pair_s or self._started_s)))
                bits |= fr.HEALTH_LEFT_CAMERA | fr.HEALTH_RIGHT_CAMERA
        if self._window_drops["skew"]:
            bits |= fr.HEALTH_SKEW
            problems.append(f"{self._window_drops['skew']} pairs dropped for skew")
        if self._window_drops["overload"]:
            bits |= fr.HEALTH_OVERLOAD
        if not self.has_table:
            bits |= fr.HEALTH_NO_TABLE
        if zenoh_stats.get("state") not in ("connected", "alone"):
            bits |= fr.HEALTH_ZENOH
            problems.append(f"zenoh {zenoh_stats.get('state')}")
        if link_stats is not None:
            if link_stats.get("frames_dropped", 0) > self._last_link_dropped:
                bits |= fr.HEALTH_SERIAL_DROPS
            self._last_link_dropped = link_stats.get("frames_dropped", 0)
            if link_stats.get("state") != "connected":
                problems.append(f"serial {link_stats.get('state')}")
        row_error = self.processor.row_error_px if self.processor is not None else None
        if row_error is not None and abs(row_error) > self.config.stereo.row_error_max_px:
            fix = (
                f"compensated by {self.processor.row_compensation_px:+.1f} px"
                if self.processor.row_compensation_px
                else "set stereo.row_compensation = true to shift the right view meanwhile"
            )
            problems.append(
                f"rows misaligned by {row_error:+.2f} px (a camera moved since calibration?): recalibrate; {fix}"
            )
        if not self.config.cameras.left.startswith("v4l2:"):
            bits |= fr.HEALTH_SIMULATED
        recent_bad = self._last_error and self.counts["frames"] == 0 and self.counts["bad_frames"] > 0
        if recent_bad and now - self._started_s > 2.0:
            return "failed", f"every pair fails: {self._last_error}", bits
        if src_state == "failed":  # the cameras gave up (cameras.fail_after_s): no distances at all
            return "failed", "; ".join(problems), bits
        if problems:
            return "degraded", "; ".join(problems), bits
        return "ok", "running", bits

    def _status(self, now_s: float, *, notify: bool, final: bool = False) -> dict:
        from firmware_link import framing as fr
        from firmware_link.link import monotonic_ms
        from service.daemon import messages
        from service.io import systemd

        cutoff = now_s - 1.0
        self._window = [w for w in self._window if w[0] >= cutoff]
        source_status = self.source.status() if self.source is not None else {"state": "closed"}

        # pairs the source dropped before the pipeline saw them: too slow (skipped, late,
        # overwritten), skew above the bound, wrong size or unreadable
        def total(keys):
            return sum(int(source_status.get(k, 0) or 0) for k in keys)

        overload = total(("skipped", "late", "overwritten"))
        lost = overload + total(("dropped_skew", "wrong_size", "unreadable"))
        skew_lost = total(("dropped_skew",))
        if lost > self._last_source_skipped:
            self.counts["dropped"] += lost - self._last_source_skipped
        if overload > self._last_overload:
            self._window_drops["overload"] += overload - self._last_overload
        if skew_lost > self._last_skew_lost:
            self._window_drops["skew"] += skew_lost - self._last_skew_lost
            self.counts["skew_dropped"] += skew_lost - self._last_skew_lost
        self._last_source_skipped, self._last_overload, self._last_skew_lost = lost, overload, skew_lost
        zenoh_stats = self.zenoh.stats() if self.zenoh is not None else {"state": "closed"}
        link_stats = self.link.stats() if self.link is not None else None
        state, detail, bits = self._health(source_status, zenoh_stats, link_stats)
        if final:
            detail = f"stopping ({detail})"
        self.state, self.detail = state, detail
        fps = float(len(self._window))  # pairs published in the last second
        lat = [w[1] for w in self._window]
        skew = [w[2] for w in self._window]
        serial_info = (
            {"state": "none"}
            if link_stats is None
            else {
                k: link_stats.get(k)
                for k in (
                    "state",
                    "url",
                    "frames_sent",
                    "frames_dropped",
                    "bad_frames",
                    "unknown_frames",
                    "replayed",
                    "out_of_order",
                    "pings",
                    "selection",
                    "reconnects",
                )
                if k in link_stats
            }
        )
        counters = dict(self.counts, bad_serial_frames=int(link_stats.get("bad_frames", 0)) if link_stats else 0)
        message = messages.status_message(
            stamp_ns=time.time_ns(),
            state=state,
            detail=detail,
            fps=fps,
            latency_ms=_percentile(lat, 50),
            latency_p95_ms=_percentile(lat, 95),
            skew_ms=_percentile(skew, 50),
            serial=serial_info,
            cameras={k: v for k, v in source_status.items() if isinstance(v, (int, float, str, bool))},
            counters=counters,
            zenoh={k: v for k, v in zenoh_stats.items() if isinstance(v, (int, float, str, bool))},
            stereo=self._stereo_status(),
        )
        if self.zenoh is not None:
            self.zenoh.publish_status(message)
        if self.link is not None:
            code = {"ok": fr.STATE_OK, "degraded": fr.STATE_DEGRADED, "failed": fr.STATE_FAILED}[state]
            if final:
                code = fr.STATE_STOPPING
            elif self.counts["frames"] == 0:
                code = fr.STATE_STARTING if state != "failed" else code
            self.link.send_heartbeat(*messages.serial_heartbeat(code, fps, bits), monotonic_ms() & 0xFFFFFFFF)
        if notify:
            lat_text = f"{message['latency_ms']:.1f} ms" if message["latency_ms"] is not None else "-"
            systemd.status(
                f"{state}: {fps:.0f} fps, latency {lat_text}, {self.counts['frames']} pairs, "
                f"{self.counts['dropped']} dropped; {detail}",
                env=self.env,
            )
        self._window_drops = {"skew": 0, "overload": 0}
        self.status_sent += 1
        return message

    def _stereo_status(self) -> dict | None:
        """The matcher's part of the status: the rows' misalignment, its compensation, the range."""
        p = self.processor
        if p is None:
            return None
        from service.fusion import depth

        nearest_cm = depth.nearest_measurable_cm(
            p.max_disparity, focal_px=p.rect.focal_px, baseline_cm=p.rect.baseline_cm
        )
        return {
            "row_error_px": None if p.row_error_px is None else float(p.row_error_px),
            "row_compensation_px": float(p.row_compensation_px),
            "max_disparity": int(p.max_disparity),
            "nearest_m": round(nearest_cm / 100.0, 3),
        }

    def _shutdown(self) -> None:
        from service.io import systemd

        systemd.stopping(env=self.env)
        try:
            if self.zenoh is not None or self.link is not None:
                self._status(time.monotonic(), notify=True, final=True)
        except Exception as exc:  # the final status is best effort; closing must still happen
            log.warning("final status not sent: %s", exc)
        for name in ("link", "zenoh", "source", "relay"):
            part = getattr(self, name)
            if part is None:
                continue
            try:
                t_close = time.monotonic()
                part.close()
                log.debug("closed %s in %.3f s", name, time.monotonic() - t_close)
            except Exception as exc:
                log.warning("closing %s: %s", name, exc)
            setattr(self, name, None)
