"""Obstacles from the matcher's block grid: separate objects above the floor, and blocks nearer
than the range; the sector scan from the same points (issue 11).

Pure functions on the block grid (cell ``k`` of a row or column covers the pixels ``half + k·step ±
step/2``), pixel coordinates of the left rectified view.

- `grid_points`: the grid's obstacle points (`service.detect.obstacles.obstacle_points`: above
  the floor, in the height band, within range) — what both the objects and the sectors are made of;
- `cluster`, `surfaces`, `grid_obstacles`: those points clustered on the floor plane, the
  components that are surfaces, and of those the separate objects (the colour detections' blocks
  left out, they are measured on their own), each published as an `ObstacleEstimate`
  (`obstacle_estimate`: distance to its nearest face, bearing, width and height);
- `too_close_cells` / `too_close_objects`: blocks nearer than the search range (the matcher
  flags them), one too-close obstacle per group (through the fusion, ``too_close``);
- `scan`: the sector scan of the surfaces' points — measured, clear (+inf: matched texture, no
  obstacle), too close (−inf) or unknown (NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.core.geometry import RigGeometry
from service.core.model import Detection, ObjectEstimate
from service.daemon import obstacle_chain_kernels as _chain_kernels
from service.detect import obstacles as detect_obstacles
from service.fusion import estimate as fusion
from service.fusion import sectors

# Too-close blocks count (objects and sectors) in 8-connected groups of at least this many: on 24
# rendered rigs × 30 pairs every phantom group of too-close blocks (a floor texture the matcher
# takes for a nearer match past its range, 41 of them) held two blocks; a thing within the minimum
# range covers many (3 blocks at 0.3 m are 3 cm at f = 400 px).
TOO_CLOSE_MIN_CELLS = 3


def _cells_bbox(
    gx0: int, gy0: int, gx1: int, gy1: int, step: int, half: int, shape: tuple[int, int]
) -> tuple[int, int, int, int]:
    """Pixel bbox (x0, y0, x1, y1), clipped to ``shape`` = (H, W), of the grid cells gx0..gx1-1 × gy0..gy1-1."""
    height, width = shape
    return (
        max(0, half + gx0 * step - step // 2),
        max(0, half + gy0 * step - step // 2),
        min(width, half + (gx1 - 1) * step + step // 2 + 1),
        min(height, half + (gy1 - 1) * step + step // 2 + 1),
    )


def _obstacle(bbox, u: float, v: float, score: float, disparity_px: float) -> fusion.ObjectInputs:
    """An ``obstacle`` input for the fusion: off the floor, the map's disparity uncertainty."""
    det = Detection(label="obstacle", bbox=bbox, u=u, v=v, contact_v=float(bbox[3] - 1), mask=None, score=score)
    return fusion.ObjectInputs(
        det,
        kind="obstacle",
        on_floor=False,
        disparity_px=disparity_px,
        sigma_d_px=fusion.SIGMA_D_MAP_PX,
        detection_quality=score,
    )


def too_close_cells(
    near: np.ndarray, step: int, half: int, *, geometry, shape: tuple[int, int], max_disparity: int
) -> tuple[np.ndarray, np.ndarray]:
    """Grid cells nearer than the search range in 8-connected groups of at least `TOO_CLOSE_MIN_CELLS`,
    less those where the bare floor itself is that near.

    A steeply pitched camera sees the floor at its feet nearer than the range: those blocks are
    the floor, not an obstacle. A pair of too-close blocks is the matcher's error more often than an
    obstacle's edge: neither the sectors nor the objects take it.

    Parameters
    ----------
    near : numpy.ndarray
        Bool block grid: the matcher's too-close blocks.
    step, half : int
        The grid's layout (px).
    geometry : RigGeometry or None
        The floor model (None: every too-close block is kept).
    shape : (int, int)
        Image (H, W).
    max_disparity : int
        The search range (px); CBMA measures up to ``max_disparity - 2``.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        Rows and columns (int64) of the kept cells.
    """
    near = np.ascontiguousarray(near, np.bool_)
    if not _chain_kernels.any_set(near):
        return np.empty(0, np.int64), np.empty(0, np.int64)
    floor = None if geometry is None else _floor_too_near(geometry, near.shape, step, half, shape, max_disparity)
    # one compiled pass (was np.nonzero, the floor's cells left out, cv2.connectedComponentsWithStats)
    floor_cells = near if floor is None else floor
    return _chain_kernels.too_close_cells(near, floor_cells, floor is not None, TOO_CLOSE_MIN_CELLS)


# the last floor's `_floor_too_near` table: (geometry, its layout, the table); one floor is in use
# at a time and it changes seldom (a fixed one never), so per pair the check is one lookup
_FLOOR_NEAR: list = [None]


def _floor_too_near(
    geometry: RigGeometry, grid_shape: tuple[int, int], step: int, half: int, shape: tuple[int, int], max_disparity: int
) -> np.ndarray:
    """Bool block grid: the cells whose centre (clipped to the image) the bare floor holds at the end
    of the search range or nearer (`floor_disparity_at` ≥ ``max_disparity - 2``), cached per floor."""
    key = (tuple(grid_shape), int(step), int(half), tuple(shape), int(max_disparity))
    cached = _FLOOR_NEAR[0]
    if cached is not None and cached[0] is geometry and cached[1] == key:
        return cached[2]
    height, width = shape
    rows, cols = np.indices(grid_shape).reshape(2, -1)
    v = np.clip(half + rows * step, 0, height - 1)
    u = np.clip(half + cols * step, 0, width - 1)
    table = (floor_disparity_at(geometry, u, v) >= max_disparity - 2).reshape(grid_shape)
    _FLOOR_NEAR[0] = (geometry, key, table)
    return table


def floor_disparity_at(geometry: RigGeometry, u, v) -> np.ndarray:
    """The bare floor's disparity (px, 0 above the horizon) at pixels (u, v): what
    `RigGeometry.floor_disparity` holds there, without its H×W table (the floor estimate changes)."""
    rays = geometry.rays(np.asarray(u, np.float64), np.asarray(v, np.float64))
    fb = float(geometry.focal_px) * float(geometry.baseline_cm)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rays[..., 2] < 0, -fb * rays[..., 2] / float(geometry.height_cm), 0.0)


def bearings_at(geometry: RigGeometry, u, v) -> np.ndarray:
    """Bearings (rad, positive right) on the floor of the rays through pixels (u, v)."""
    rays = geometry.rays(np.asarray(u, np.float64), np.asarray(v, np.float64))
    return np.arctan2(rays[..., 0], rays[..., 1])


def too_close_objects(
    cells: tuple[np.ndarray, np.ndarray], step: int, half: int, *, shape: tuple[int, int], max_disparity: int
) -> list[fusion.ObjectInputs]:
    """One obstacle per 8-connected group of ≥ `TOO_CLOSE_MIN_CELLS` too-close cells, at the nearest
    measured disparity.

    The distance is an upper bound (``max_disparity - 2``): the daemon flags these estimates
    ``too_close``.

    Parameters
    ----------
    cells : (numpy.ndarray, numpy.ndarray)
        Rows and columns of the too-close cells (`too_close_cells`).
    step, half : int
        The grid's layout (px).
    shape : (int, int)
        Image (H, W).
    max_disparity : int
        The search range (px).

    Returns
    -------
    list of ObjectInputs
    """
    rows, cols = cells
    if rows.size < 2:
        return []
    grid = np.zeros((rows.max() + 1, cols.max() + 1), np.uint8)
    grid[rows, cols] = 1
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(grid, connectivity=8)
    out = []
    for k in range(1, count):
        gx0, gy0, gw, gh, area = (int(x) for x in stats[k])
        if area < TOO_CLOSE_MIN_CELLS:
            continue
        bbox = _cells_bbox(gx0, gy0, gx0 + gw, gy0 + gh, step, half, shape)
        u = half + float(centroids[k][0]) * step
        v = half + float(centroids[k][1]) * step
        out.append(_obstacle(bbox, u, v, 1.0, float(max_disparity - 2)))
    return out


@dataclass(frozen=True)
class ObstacleEstimate(ObjectEstimate):
    """An obstacle as published: an `ObjectEstimate` plus its size (m; see `obstacle_estimate`)."""

    width_m: float | None = None
    height_m: float | None = None


@dataclass(frozen=True)
class ObstacleSettings:
    """The obstacles' and sectors' settings (m, cm, px; the config's detect.obstacles and sectors)."""

    min_height_m: float = 0.05
    max_height_m: float = 1.5
    max_distance_cm: float = 200.0  # farthest obstacle object
    sector_max_distance_cm: float = 500.0  # farthest sector value
    min_points: int = 4  # smallest object, matched blocks

    @property
    def max_range_m(self) -> float:
        return max(self.max_distance_cm, self.sector_max_distance_cm) / 100.0


def grid_points(
    pu, pv, pd, geometry: RigGeometry, shape: tuple[int, int], settings: ObstacleSettings
) -> detect_obstacles.ObstaclePoints:
    """The obstacle points among the matched blocks (pixels pu, pv, disparities pd): above the floor,
    within the height band, out to the farther of the obstacles' and the sectors' range."""
    return detect_obstacles.obstacle_points(
        pu,
        pv,
        pd,
        geometry,
        shape,
        min_height_m=settings.min_height_m,
        max_height_m=settings.max_height_m,
        max_range_m=settings.max_range_m,
    )


def cluster(points: detect_obstacles.ObstaclePoints, geometry: RigGeometry, *, step: int) -> np.ndarray:
    """The grid's obstacle points clustered on the floor plane (`service.detect.obstacles.cluster_labels`,
    the block step as the sample spacing): a component label per point."""
    return detect_obstacles.cluster_labels(points, geometry, spacing_px=float(step))


def below_band(
    pu, pv, pd, geometry: RigGeometry, shape: tuple[int, int], settings: ObstacleSettings
) -> detect_obstacles.ObstaclePoints:
    """The matched blocks above the floor but under the height band (0..``settings.min_height_m``):
    not obstacle points, but the foot of a face standing on the floor (`surfaces`)."""
    return detect_obstacles.obstacle_points(
        pu,
        pv,
        pd,
        geometry,
        shape,
        min_height_m=0.0,
        max_height_m=settings.min_height_m,
        max_range_m=settings.max_range_m,
    )


def surfaces(
    points: detect_obstacles.ObstaclePoints,
    labels: np.ndarray,
    geometry: RigGeometry,
    *,
    step: int,
    settings: ObstacleSettings,
    below: detect_obstacles.ObstaclePoints | None = None,
) -> np.ndarray:
    """Whether each point is in a component that is a surface (`service.detect.obstacles.surface_mask`:
    enough points, a square of consistent blocks, which the blocks ``below`` the band (`below_band`)
    may complete): the points the sectors measure and the objects are made of. Scattered wild
    matches — a far floor's texture matched at the wrong place floats above the floor — are not."""
    return detect_obstacles.surface_mask(
        points, labels, geometry, spacing_px=float(step), min_points=settings.min_points, below=below
    )


def subset(points: detect_obstacles.ObstaclePoints, keep) -> detect_obstacles.ObstaclePoints:
    """The points ``keep`` selects (a bool mask or indices; ``seen_bearings`` is the whole set's)."""
    fields = ("index", "X", "Y", "Z", "z_cm", "u", "v")
    return detect_obstacles.ObstaclePoints(*(getattr(points, f)[keep] for f in fields), points.seen_bearings)


def grid_obstacles(
    points: detect_obstacles.ObstaclePoints,
    labels: np.ndarray,
    surface: np.ndarray,
    dets,
    geometry: RigGeometry,
    *,
    step: int,
    shape: tuple[int, int],
    settings: ObstacleSettings,
) -> list[detect_obstacles.Obstacle]:
    """Separate obstacles, nearest first: the surfaces (``surface``, `surfaces`) among the grid's
    obstacle points (`grid_points`) and their components (``labels``, `cluster`).

    The points in a colour detection's box grown by one block (the detections are measured on
    their own) are left out, then a component with ``settings.min_points`` left is an obstacle
    (`service.detect.obstacles.obstacles_from_groups`); those whose nearest face is within
    ``settings.max_distance_cm`` are reported (an obstacle keeps its points beyond).
    """
    boxes = [(x0 - step, y0 - step, x1 + step, y1 + step) for x0, y0, x1, y1 in (det.bbox for det in dets)]
    order, starts, ok = _chain_kernels.object_groups(  # one compiled pass: the boxes' points out, the groups
        np.ascontiguousarray(labels, np.int64),
        np.ascontiguousarray(surface, np.bool_),
        np.ascontiguousarray(points.u, np.float64),
        np.ascontiguousarray(points.v, np.float64),
        np.array(boxes, np.float64).reshape(-1, 4),
        int(settings.min_points),
    )
    if ok:
        groups = [order[a:b] for a, b in zip(starts[:-1].tolist(), starts[1:].tolist())]
    else:  # labels that are not point indices: as before
        keep = np.array(surface, bool, copy=True)
        for x0, y0, x1, y1 in boxes:
            keep &= ~((points.u >= x0) & (points.u < x1) & (points.v >= y0) & (points.v < y1))
        groups = detect_obstacles.groups_of(labels, keep, settings.min_points)
    if not groups:
        return []
    found = detect_obstacles.obstacles_from_groups(points, groups, geometry, spacing_px=float(step), shape=shape)
    return [ob for ob in found if ob.distance_cm <= settings.max_distance_cm]


def obstacle_estimate(ob: detect_obstacles.Obstacle, geometry: RigGeometry, *, object_id: int) -> ObstacleEstimate:
    """One obstacle as published: distance to its nearest face, bearing, its floor point and size.

    ``u``, ``v``: the pixel of its floor point at (distance, bearing), kept inside its image box;
    ``range_m``: from the camera's centre to its nearest face (at the camera's height, or its top
    when lower); confidence from the depth error of one block at that distance (0.5 px) and how
    many blocks it holds.
    """
    fb = float(geometry.focal_px) * float(geometry.baseline_cm)
    distance = float(ob.distance_cm)
    z = max(distance, 1.0)
    sigma_cm = z * z * fusion.SIGMA_D_MAP_PX / fb
    confidence = (1.0 / (1.0 + (sigma_cm / z / 0.03) ** 2)) * min(1.0, ob.points / 8.0)
    dz = float(geometry.height_cm) - min(float(geometry.height_cm), float(ob.height_cm))
    x0, y0, x1, y1 = ob.bbox
    return ObstacleEstimate(
        id=int(object_id),
        label="obstacle",
        distance_m=distance / 100.0,
        bearing_rad=ob.bearing_rad,
        forward_m=ob.forward_cm / 100.0,
        lateral_m=ob.lateral_cm / 100.0,
        u=float(min(max(ob.u, x0), x1 - 1)) if math.isfinite(ob.u) else 0.5 * (x0 + x1),
        v=float(min(max(ob.v, y0), y1 - 1)) if math.isfinite(ob.v) else float(y1 - 1),
        confidence=min(1.0, max(0.0, confidence)),
        source="stereo",
        range_m=math.hypot(distance, dz) / 100.0,
        stereo_m=distance / 100.0,
        width_m=float(ob.width_cm) / 100.0,
        height_m=float(ob.height_cm) / 100.0,
    )


def scan(
    points: detect_obstacles.ObstaclePoints,
    labels: np.ndarray | None,
    near_cells: tuple[np.ndarray, np.ndarray],
    *,
    geometry: RigGeometry,
    step: int,
    half: int,
    first_bearing_rad: float,
    step_rad: float,
    count: int,
    max_distance_cm: float,
    extra: list[tuple[float, float]],
) -> sectors.SectorScan:
    """The sector scan of the surfaces' points (`surfaces`, `subset`; their ``seen_bearings``: what the
    matcher saw), the too-close cells and the colour objects ``extra`` ((distance_cm, bearing_rad)).

    ``labels``: the points' components (`cluster`): a block whose window (``step`` px across)
    straddles two sectors its component shows in counts in both (`sectors.sector_scan`'s
    ``spans_rad``); None: each point in its own bearing's sector."""
    near_bearings = None
    spans = None  # a block was measured over its whole window
    n, rows, cols = points.u.size if labels is not None else 0, near_cells[0], near_cells[1]
    if n or rows.size:  # the spans' two ends and the too-close cells: the bearings in one call
        # `bearings_at` of the ends and cells: their rays built in one compiled pass, rotated and
        # turned into bearings by the same numpy calls (the same bits)
        cam = _chain_kernels.scan_camera_rays(
            np.ascontiguousarray(points.u, np.float64),
            np.ascontiguousarray(points.v, np.float64),
            int(n),
            int(step),
            int(half),
            np.ascontiguousarray(rows, np.int64),
            np.ascontiguousarray(cols, np.int64),
            float(geometry.cx),
            float(geometry.cy),
            float(geometry.focal_px),
        )
        rays = cam @ geometry.camera_to_world_rotation.T
        bearings = np.arctan2(rays[..., 0], rays[..., 1])
        if n:
            spans = (bearings[:n], bearings[n : 2 * n])
        if rows.size:
            near_bearings = bearings[2 * n :]
    if spans is not None:  # one compiled pass, the same result (`sectors.sector_scan_spans`)
        return sectors.sector_scan_spans(
            points.X,
            points.Y,
            bearings[: 2 * n],
            labels,
            first_bearing_rad=first_bearing_rad,
            step_rad=step_rad,
            count=count,
            max_distance_cm=max_distance_cm,
            extra=extra,
            too_close_bearings=near_bearings,
            seen_bearings=points.seen_bearings,
        )
    return sectors.sector_scan(
        points.X,
        points.Y,
        first_bearing_rad=first_bearing_rad,
        step_rad=step_rad,
        count=count,
        max_distance_cm=max_distance_cm,
        extra=extra,
        too_close_bearings=near_bearings,
        seen_bearings=points.seen_bearings,
        spans_rad=spans,
        groups=None if spans is None else labels,
    )


class PublishedIds:
    """Published object ids over two trackers' ids (the colour objects' `Tracker`, the obstacles'
    `ObstacleTracker`): the same while a track lives, never two alike in one pair (1 … 65535). An
    id unseen for ``memory`` pairs is free again (a track that returns within them keeps it)."""

    def __init__(self, memory: int = 10) -> None:
        self.memory = int(memory)
        self._ids: dict = {}  # (kind, track id) -> [published id, last pair seen]
        self._next = 1
        self._pair = 0

    def get(self, kind: str, track_id: int) -> int:
        """The published id of track ``track_id`` of ``kind`` (e.g. ``"t"``, ``"o"``) in this pair."""
        key = (kind, int(track_id))
        entry = self._ids.get(key)
        if entry is None:
            taken = {e[0] for e in self._ids.values()}
            while self._next in taken:
                self._next = self._next % 0xFFFF + 1
            entry = self._ids[key] = [self._next, self._pair]
            self._next = self._next % 0xFFFF + 1
        entry[1] = self._pair
        return entry[0]

    def next_pair(self) -> None:
        """The pair is done: ids unseen for ``memory`` pairs are forgotten."""
        self._pair += 1
        self._ids = {k: e for k, e in self._ids.items() if self._pair - e[1] <= self.memory}
