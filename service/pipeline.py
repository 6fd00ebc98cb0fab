"""The daemon's wiring: per pair rectify → CBMA → detections → distances → publish.

Two parts:

- `FrameProcessor`: the per-pair work on arrays (no I/O): rectification with the calibration's
  cached maps, the disparity (CBMA by default), colour detections, obstacles from disparity,
  stereo/table fusion, the sector scan, and the ``range`` query on the latest result.
- `Daemon`: frame source, Zenoh, serial link, systemd notifications, signals, the 1 Hz status.
  It runs the processor on each pair in the main thread; Zenoh and the serial link have their own
  threads (the queryable is answered from the latest result, an immutable snapshot).

Hot path: one colour conversion per view (grey for the matcher, HSV of the left view for the
colour classes; the right view's HSV only inside the objects' epipolar strips), maps computed
once, per-pixel ray and floor-disparity tables cached in the geometry.
"""

from __future__ import annotations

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

from service import detect as detect_mod
from service import fusion, sectors, stereo
from service.calibration import StereoCalibration, rectify_pair
from service.depth import measure_roi
from service.detect import ColourClass
from service.model import Detection, ObjectEstimate, StereoPair

log = logging.getLogger(__name__)

# Obstacle class id on the serial link; colour classes are numbered from 1 in config order.
OBSTACLE_CLASS_ID = detect_mod.OBSTACLE_CLASS_ID


def colour_classes_from_config(colours) -> tuple[ColourClass, ...]:
    """`service.config.ColourClass` entries → detector classes (class ids 1, 2, … in order)."""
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
            raise ValueError(f"pixel u={u:g}, v={v:g} is outside the {width}×{height} image (0 ≤ u ≤ {width - 1}, 0 ≤ v ≤ {height - 1})")
        ui, vi = int(round(u)), int(round(v))
        roi = (max(0, ui - 2), max(0, vi - 2), min(width, ui + 3), min(height, vi + 3))
        return "pixel", roi, u, v
    if keys == {"roi"}:
        parts = params["roi"].split(",")
        if len(parts) != 4:
            raise ValueError(f"roi must be x0,y0,x1,y1 (four integers), got {params['roi']!r}")
        try:
            x0, y0, x1, y1 = (int(p.strip()) for p in parts)
        except ValueError:
            raise ValueError(f"roi must be x0,y0,x1,y1 (four integers), got {params['roi']!r}") from None
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ValueError(
                f"roi {x0},{y0},{x1},{y1} is empty or outside the {width}×{height} image (0 ≤ x0 < x1 ≤ {width}, 0 ≤ y0 < y1 ≤ {height})"
            )
        return "roi", (x0, y0, x1, y1), 0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1)
    raise ValueError(f"range query takes u=…;v=… or roi=x0,y0,x1,y1, got keys {', '.join(sorted(keys)) or 'none'}")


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
    method, max_disparity, window : matcher settings (`service.stereo.disparity`).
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

    # -- per pair ---------------------------------------------------------------------------

    def _disparity(self, left_grey: np.ndarray, right_grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Dense map plus the sparse measured points (u, v, d) of the matcher's block grid."""
        if self.method in ("cbma", "cbma-adaptive"):
            left_grey, right_grey = stereo.validate_pair(left_grey, right_grey, max_disparity=self.max_disparity, window=self.window)
            st = stereo.cbma_stages(
                left_grey, right_grey, max_disparity=self.max_disparity, window=self.window,
                adaptive=self.method == "cbma-adaptive", **self.stereo_options,
            )
            grid = st["filtered"]
            step, half = int(st["step"]), int(st["half"])
            dense = st["disparity"]
        else:
            dense = stereo.disparity(left_grey, right_grey, method=self.method, max_disparity=self.max_disparity,
                                     window=self.window, **self.stereo_options)
            step = max(4, self.window // 2)
            half = step // 2
            grid = dense[half::step, half::step]
        gy, gx = np.nonzero(np.isfinite(grid) & (grid > 0))
        return dense, (half + gx * step).astype(np.float32), (half + gy * step).astype(np.float32), grid[gy, gx].astype(np.float32)

    def _search_range(self, det: Detection, colour_class: ColourClass) -> tuple[int, int]:
        """Disparities where the object can be: around the floor model's prediction, else everything."""
        top = self.width // 2
        g = self.geometry
        if g is not None and colour_class.kind == "ball" and colour_class.radius_cm:
            centre = g.plane_point(det.u, det.v, float(colour_class.radius_cm))
            if np.all(np.isfinite(centre)):
                _, _, z = g.world_to_pixel(centre)
                z = float(z)
                if z > 0:
                    d = g.focal_px * g.baseline_cm / z
                    return max(0, int(d / 1.6)), min(top, int(math.ceil(d * 1.6)) + 2)
        return 0, top

    def _plausible(self, det: Detection) -> bool:
        """A ball of known radius on the floor must look its size where it is (rejects specks of a
        colour-cast floor, and reflections): image radius within 0.6–1.6× the expected."""
        klass = self.class_by_label[det.label]
        g = self.geometry
        if g is None or klass.kind != "ball" or not klass.radius_cm:
            return True
        r = float(klass.radius_cm)
        centre = g.plane_point(det.u, det.v, r)
        if not np.all(np.isfinite(centre)):
            return False
        dist = float(np.linalg.norm(centre - g.origin))
        if dist <= r:
            return False
        expected = g.focal_px * r / math.sqrt(dist * dist - r * r)
        measured = det.contact_v - det.v  # detect_colour: a ball's contact_v is v + its radius
        return 0.6 * expected <= measured <= 1.6 * expected

    def process(self, pair: StereoPair) -> FrameResult:
        """Rectify, match, detect, measure one pair (raises ValueError for a malformed pair)."""
        t0 = time.perf_counter()
        left, right = rectify_pair(self.calibration, pair.left, pair.right)
        colour = left.ndim == 3
        if colour:
            left_grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
            right_grey = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        else:
            left_grey, right_grey = left, right
        t1 = time.perf_counter()
        dense, pu, pv, pd = self._disparity(left_grey, right_grey)
        t2 = time.perf_counter()

        inputs: list[fusion.ObjectInputs] = []
        dets: list[Detection] = []
        if colour and self.classes:
            left_hsv = cv2.cvtColor(left, cv2.COLOR_BGR2HSV)
            dets = detect_mod.detect_colour(left, self.classes, hsv=left_hsv)
            right_hsv = None
            dets = [det for det in dets if self._plausible(det)]
            for det in dets:
                klass = self.class_by_label[det.label]
                d = math.nan
                sigma_d = fusion.SIGMA_D_MAP_PX
                if klass.kind == "ball":
                    if right_hsv is None:
                        right_hsv = cv2.cvtColor(right, cv2.COLOR_BGR2HSV)
                    lo, hi = self._search_range(det, klass)
                    d, quality = fusion.rim_disparity(left_hsv, right_hsv, det, klass, min_disparity=lo, max_disparity=hi)
                    rows = max(1.0, det.bbox[3] - det.bbox[1])
                    sigma_d = max(0.12, 1.2 / math.sqrt(2.0 * rows))
                if not math.isfinite(d):
                    m = measure_roi(dense, det.bbox, focal_px=self.rect.focal_px, baseline_cm=self.rect.baseline_cm,
                                    cx=self.rect.cx, cy=self.rect.cy)
                    d = m.disparity_px
                    sigma_d = max(fusion.SIGMA_D_MAP_PX, m.spread_px)
                inputs.append(fusion.ObjectInputs(det, kind=klass.kind, radius_cm=klass.radius_cm, on_floor=klass.on_floor,
                                                  disparity_px=d, sigma_d_px=sigma_d, detection_quality=det.score))
        if self.obstacles and pd.size:
            inputs.extend(self._obstacles(pu, pv, pd, dets))
        t3 = time.perf_counter()

        items = [(i.detection.label, i.detection.u, i.detection.v, 0.5 * max(8, i.detection.bbox[2] - i.detection.bbox[0])) for i in inputs]
        ids = self.tracker.assign(items)
        estimates = []
        for object_id, inp in zip(ids, inputs):
            est = fusion.estimate_object(
                inp, object_id=object_id, geometry=self.geometry, focal_px=self.rect.focal_px,
                baseline_cm=self.rect.baseline_cm, cx=self.rect.cx, cy=self.rect.cy, table=self.table,
            )
            if est is not None:
                estimates.append(est)
        estimates.sort(key=lambda e: e.distance_m)

        scan = None
        if self.geometry is not None:
            X, Y, _ = sectors.obstacle_points(pu, pv, pd, self.geometry, (self.height, self.width))
            scan = sectors.sector_scan(
                X, Y, first_bearing_rad=self.sector_first, step_rad=self.sector_step, count=self.sector_count,
                max_distance_cm=self.sector_max_distance_cm,
                extra=[(e.distance_m * 100.0, e.bearing_rad) for e in estimates],
            )
        t4 = time.perf_counter()
        result = FrameResult(
            pair=pair, estimates=tuple(estimates), scan=scan, disparity=dense, detections=tuple(dets),
            timings_ms={"rectify": 1e3 * (t1 - t0), "disparity": 1e3 * (t2 - t1), "detect": 1e3 * (t3 - t2), "fuse": 1e3 * (t4 - t3)},
        )
        self.latest = result
        return result

    def _obstacles(self, pu: np.ndarray, pv: np.ndarray, pd: np.ndarray, dets: list[Detection]) -> list[fusion.ObjectInputs]:
        """Obstacles from the matcher's measured points: above the floor, close, connected."""
        g = self.geometry
        shape = (self.height, self.width)
        ui = np.clip(np.rint(pu).astype(np.intp), 0, self.width - 1)
        vi = np.clip(np.rint(pv).astype(np.intp), 0, self.height - 1)
        floor_d = g.floor_disparity(shape)[vi, ui]
        above = pd > floor_d + np.maximum(0.75, 0.06 * pd)
        for det in dets:  # colour objects are measured on their own
            x0, y0, x1, y1 = det.bbox
            above &= ~((pu >= x0 - 2) & (pu < x1 + 2) & (pv >= y0 - 2) & (pv < y1 + 2))
        if not above.any():
            return []
        # a sparse image of the candidate points at their pixels; regions connect over a block's width
        img = np.full(shape, np.nan, np.float32)
        img[vi[above], ui[above]] = pd[above]
        spacing = int(np.min(np.diff(np.unique(ui)))) if np.unique(ui).size > 1 else 8
        min_points = max(2, int(math.ceil(self.obstacle_min_area_px / float(spacing * spacing))))
        regions = detect_mod.detect_obstacles(img, min_disparity=self.obstacle_min_disparity, tolerance_px=max(1.0, 0.1 * self.obstacle_min_disparity),
                                              min_points=min_points, join_px=spacing + 1)
        out = []
        for det in regions:
            pts = img[det.bbox[1] : det.bbox[3], det.bbox[0] : det.bbox[2]][det.mask]
            out.append(fusion.ObjectInputs(det, kind="obstacle", on_floor=False, disparity_px=float(np.median(pts)),
                                           sigma_d_px=fusion.SIGMA_D_MAP_PX, detection_quality=det.score))
        return out

    # -- the range queryable ---------------------------------------------------------------

    def range_query(self, parameters: str) -> dict:
        """Answer ``u=…;v=…`` or ``roi=x0,y0,x1,y1`` on the latest frame (ValueError if malformed)."""
        from service.messages import range_reply

        result = self.latest
        if result is None:
            raise ValueError("no frame processed yet")
        kind, roi, u, v = parse_range_parameters(parameters, result.disparity.shape)
        m = measure_roi(result.disparity, roi, focal_px=self.rect.focal_px, baseline_cm=self.rect.baseline_cm,
                        cx=self.rect.cx, cy=self.rect.cy)
        ground = math.nan
        if self.geometry is not None and math.isfinite(m.depth_cm):
            cam = np.array([(u - self.rect.cx) * m.depth_cm / self.rect.focal_px, (v - self.rect.cy) * m.depth_cm / self.rect.focal_px, m.depth_cm])
            p = self.geometry.camera_to_world(cam)
            ground = math.hypot(float(p[0]), float(p[1]))
        return range_reply(
            frame=result.pair.frame, stamp_ns=result.pair.stamp_ns, query=parameters, u=u, v=v,
            distance={"depth_cm": m.depth_cm, "range_cm": m.range_cm, "ground_cm": ground,
                      "disparity_px": m.disparity_px, "confidence": m.confidence},
        )
