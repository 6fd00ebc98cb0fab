"""Obstacles as separate objects: stereo points above the floor, clustered on the floor plane.

Pure functions on arrays (cm, px, degrees), issue 11.

Points
------
`obstacle_points`: a stereo point (pixel ``(u, v)``, disparity ``d``) is an obstacle point when
its disparity exceeds the bare floor's at its pixel by more than ``max(floor_margin_px,
floor_margin_rel·d)`` (the floor itself, and anything the matcher puts below it, is not an
obstacle), its 3-D point (`RigGeometry`: z = f·B/d along the pixel's ray) stands
``min_height_m``..``max_height_m`` above the floor, and its ground distance is within
``max_range_m``. The rule and its float32 arithmetic are `service.fusion.sectors.obstacle_points`'
(the sector scan's points), plus the range limit; here the points' indices are kept too.

Objects
-------
`cluster_obstacles` links two points when they are close on the floor plane, separately across
and along the line of sight (floor positions from the robot's origin, ARCHITECTURE.md)::

    across: r̄·|Δθ| ≤ max(gap_cm, lateral_cells · spacing_px · z̄ / f)
    along:  |Δr|   ≤ max(gap_cm, depth_tol_px · z̄² / (f·B))

(r ground distance, θ bearing, z̄ the pair's mean camera depth, ``spacing_px`` the image spacing of
the points: the matcher's block step). ``gap_cm`` is the gap that separates two objects; the
other terms let the samples of one face stay linked where they lie farther apart (one block at
2 m is ~10 cm at f = 250 px) and where the depth noise spreads them (a disparity error of
``depth_tol_px`` moves a point by z²·δd/(f·B)). Links are made between *core* points — points
with at least ``min_support`` of their 8 neighbouring sample cells holding obstacle points of a
consistent disparity; the others join the nearest core point they link to but link nothing
(DBSCAN's border points), so a few matches in the gap between two boxes (the background there
taking a box's disparity near its edge) do not join the boxes. An object is a connected
component with at least ``min_points`` points holding a ``min_cells`` × ``min_cells`` square of
neighbouring samples of consistent disparity: a real surface shows an area of matched blocks,
the matcher's errors along an occluding edge line up in one row or column, its wild matches of
a repeated or blurred texture lie scattered — in 3-D both can fall close together. So two boxes
side by side are two objects when the gap between them, less the matcher's spill from each
side (about half a block), exceeds ``gap_cm`` and one sample column; one behind the other when
the gap along the line of sight exceeds the along-term (at 2 m with f·B = 1500 px·cm: 20 cm).

Per object (`Obstacle`):

- ``distance_cm``: ground distance (hypot(forward, lateral) on the floor from the origin below the
  left camera, the project's "ground distance") of its nearest face: the ``nearest_rank``-th
  nearest of its points (0 = the nearest; default the second nearest when it has ≥ 4 points, so
  one stray match does not pull it in);
- ``bearing_deg``: the middle of its points' bearings, atan2(lateral, forward), 0 straight ahead,
  **positive to the right (+X)** like `service.fusion.sectors` and the objects message;
- ``width_cm``: extent across the bearing plus one sample cell (each point stands for a block);
  ``height_cm``: its highest point above the floor plus half a cell; both approximate to a cell;
- ``points``: how many obstacle points it holds; ``bbox``, ``u``, ``v``: the image box of its
  points and the pixel of its floor point (distance, bearing).

`ObstacleTracker` gives stable ids across frames (nearest neighbour on the floor, greedy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.core.geometry import RigGeometry
from service.detect import obstacle_kernels as _kernels
from service.detect.obstacle_tracker import ObstacleTrack, ObstacleTracker, ObstacleTracks

__all__ = [
    "Obstacle",
    "ObstaclePoints",
    "ObstacleTrack",
    "ObstacleTracker",
    "ObstacleTracks",
    "cluster_labels",
    "cluster_obstacles",
    "find_obstacles",
    "obstacle_points",
    "groups_of",
    "obstacles_from_groups",
    "obstacles_from_labels",
    "surface_groups",
    "surface_mask",
    "warm_kernels",
]


@dataclass(frozen=True)
class ObstaclePoints:
    """Obstacle points: ``index`` into the inputs (flattened), world ``X``, ``Y``, ``Z`` (cm), camera
    depth ``z_cm``, pixels ``u``, ``v``; ``seen_bearings`` (from `obstacle_points`): the bearings
    (rad) of all the inputs with a valid disparity, obstacle or not."""

    index: np.ndarray
    X: np.ndarray
    Y: np.ndarray
    Z: np.ndarray
    z_cm: np.ndarray
    u: np.ndarray
    v: np.ndarray
    seen_bearings: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.index.size)


@dataclass(frozen=True)
class Obstacle:
    """One obstacle on the floor (cm, degrees; see the module docstring for each field's meaning)."""

    distance_cm: float
    bearing_deg: float
    forward_cm: float
    lateral_cm: float
    width_cm: float
    height_cm: float
    points: int
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (x1, y1 exclusive), left rectified image, px
    u: float  # column of the floor point at (distance, bearing), px
    v: float  # its row, px
    id: int = 0  # 0 until a tracker gives one

    @property
    def bearing_rad(self) -> float:
        """Bearing in radians (positive to the right), as in `service.core.model.ObjectEstimate`."""
        return math.radians(self.bearing_deg)


def obstacle_points(
    u,
    v,
    d,
    geometry: RigGeometry,
    shape: tuple[int, int],
    *,
    min_height_m: float = 0.05,
    max_height_m: float = 1.5,
    max_range_m: float = 2.5,
    floor_margin_px: float = 0.75,
    floor_margin_rel: float = 0.06,
) -> ObstaclePoints:
    """The stereo points that are obstacles (see the module docstring).

    Parameters
    ----------
    u, v, d : array_like
        Pixels (column, row) and disparities (px) of the stereo points, one shape; non-finite or
        non-positive disparities (NaN unknown, +inf too close) are never obstacle points.
    geometry : RigGeometry
        The rig over the floor (from a table, or `service.fusion.floor.FloorEstimate.geometry`).
    shape : (H, W)
        Image size, px.
    min_height_m, max_height_m : float
        Height band above the floor, m.
    max_range_m : float
        Largest ground distance kept, m.
    floor_margin_px, floor_margin_rel : float
        A point's disparity must exceed the floor's by max(floor_margin_px, floor_margin_rel·d).

    Returns
    -------
    ObstaclePoints
        With ``seen_bearings``: the bearings of all the points with a valid disparity.

    The points' loop is compiled (`service.detect.obstacle_kernels`; the numpy code it replaced
    is tests/oracles/obstacles_reference.py's).
    """
    if not (0 <= min_height_m < max_height_m):
        raise ValueError(f"need 0 ≤ min_height_m < max_height_m, got {min_height_m!r}, {max_height_m!r}")
    if not max_range_m > 0:
        raise ValueError(f"max_range_m must be positive, got {max_range_m!r}")
    u = np.asarray(u, np.float64).ravel()
    v = np.asarray(v, np.float64).ravel()
    d32 = np.asarray(d, np.float32).ravel()
    if not (u.shape == v.shape == d32.shape):
        raise ValueError(f"u, v and d must have one size, got {u.size}, {v.size}, {d32.size}")
    c2w = np.ascontiguousarray(geometry.camera_to_world_rotation, np.float64)
    index, X, Y, Z, z, bearings = _kernels.obstacle_points(
        np.ascontiguousarray(u),
        np.ascontiguousarray(v),
        np.ascontiguousarray(d32),
        c2w,
        float(geometry.focal_px),
        float(geometry.cx),
        float(geometry.cy),
        float(geometry.focal_px) * float(geometry.baseline_cm),
        float(geometry.height_cm),
        np.float32(floor_margin_px),
        np.float32(floor_margin_rel),
        100.0 * float(min_height_m),
        100.0 * float(max_height_m),
        100.0 * float(max_range_m),
        int(shape[1]),
        int(shape[0]),
    )
    return ObstaclePoints(index, X, Y, Z, z, u[index], v[index], bearings)


def _components(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Connected components of ``n`` nodes joined by the edges (i, j): a label per node (the
    smallest node index of its component)."""
    label = np.arange(n)
    if not i.size:
        return label
    while True:
        m = np.minimum(label[i], label[j])
        new = label.copy()
        np.minimum.at(new, i, m)
        np.minimum.at(new, j, m)
        new = new[new[new]]  # pointer jumping: labels are node indices of the same component, never larger
        if np.array_equal(new, label):
            return label
        label = new


def _spacing(points: ObstaclePoints, spacing_px: float | None) -> float:
    if spacing_px is None:
        cols = np.unique(np.rint(points.u))
        spacing_px = float(np.median(np.diff(cols))) if cols.size > 1 else 1.0
    return max(1.0, float(spacing_px))


def cluster_labels(
    points: ObstaclePoints,
    geometry: RigGeometry,
    *,
    spacing_px: float | None = None,
    gap_cm: float = 8.0,
    lateral_cells: float = 1.5,
    depth_tol_px: float = 0.75,
    min_support: int = 2,
) -> np.ndarray:
    """The component of each obstacle point (int array: the smallest point index of its
    component; parameters as in `cluster_obstacles`).

    Single linkage on the floor plane among *core* points: points with at least ``min_support``
    image neighbours (the 8 neighbouring sample cells) holding obstacle points of a consistent
    disparity. Other points join the component of the nearest core point they link to, and link
    nothing themselves (DBSCAN's border points): a few stray matches between two boxes — the
    background between them taking a box's disparity near its edge — do not join the boxes.
    ``min_support=0``: plain single linkage. Compiled (`service.detect.obstacle_kernels`).
    """
    if not (gap_cm > 0 and lateral_cells > 0 and depth_tol_px >= 0):
        raise ValueError("gap_cm and lateral_cells must be positive, depth_tol_px ≥ 0")
    f = float(geometry.focal_px)
    fb = f * float(geometry.baseline_cm)
    spacing_px = _spacing(points, spacing_px)
    return _kernels.cluster_labels(
        np.ascontiguousarray(points.X, np.float64),
        np.ascontiguousarray(points.Y, np.float64),
        np.ascontiguousarray(points.z_cm, np.float64),
        np.rint(points.u / spacing_px).astype(np.int64),
        np.rint(points.v / spacing_px).astype(np.int64),
        f,
        fb,
        float(spacing_px),
        float(gap_cm),
        float(lateral_cells),
        float(depth_tol_px),
        int(min_support),
    )


def warm_kernels() -> None:
    """Load the clustering kernel (compiled once, then from numba's cache) before the first frame."""
    z = np.array([100.0, 101.0, 102.0])
    cells = np.array([0, 1, 2], np.int64)
    _kernels.cluster_labels(z * 0.0, z, z, cells, cells, 300.0, 3000.0, 13.0, 8.0, 1.5, 0.75, 2)
    _kernels.surface_mask(cells, cells, cells, z, 2, 1.0, 0.1, 4, cells, cells, z)  # else loaded on a later pair


def cluster_obstacles(
    points: ObstaclePoints,
    geometry: RigGeometry,
    *,
    spacing_px: float | None = None,
    gap_cm: float = 8.0,
    lateral_cells: float = 1.5,
    depth_tol_px: float = 0.75,
    min_points: int = 4,
    min_cells: int = 2,
    min_support: int = 2,
    nearest_rank: int | None = None,
    shape: tuple[int, int] | None = None,
) -> list[Obstacle]:
    """Group obstacle points into objects on the floor plane (see the module docstring).

    Parameters
    ----------
    points : ObstaclePoints
        From `obstacle_points`.
    geometry : RigGeometry
        The rig (focal length, baseline, the floor's projection).
    spacing_px : float, optional
        Image spacing of the points, px (the matcher's block step); default: the median gap
        between the distinct columns of the points (at least 1).
    gap_cm : float
        Smallest gap that separates two objects, cm.
    lateral_cells : float
        Samples this many spacings apart across the line of sight still link.
    depth_tol_px : float
        Disparity difference along the line of sight that still links, px.
    min_points : int
        Smaller groups are dropped (noise).
    min_cells : int
        A group must also hold a ``min_cells`` × ``min_cells`` square of neighbouring samples
        (sample cells: the points' pixels divided by ``spacing_px``) whose disparities agree
        (within max(1 px, 10 %)): a real surface shows an area of consistently matched blocks,
        while the matcher's errors line up along an occluding edge (a block straddling a box's
        edge against the background takes a disparity between the two) or lie scattered with
        disparities all over (a repeated or blurred texture matched at the wrong place) — in
        3-D such points can still fall close together. 1 turns the test off.
    min_support : int
        Image neighbours of consistent disparity a point needs to link others (see
        `cluster_labels`); 0: plain single linkage.
    nearest_rank : int, optional
        The distance is the ``nearest_rank``-th nearest point's (0 = nearest); default 1 for
        objects of ≥ 4 points, else 0.
    shape : (H, W), optional
        Image size for clipping the boxes, px.

    Returns
    -------
    list of Obstacle
        Nearest first; ids 0.
    """
    if min_points < 1:
        raise ValueError(f"min_points must be ≥ 1, got {min_points!r}")
    if points.count < min_points:
        return []
    spacing_px = _spacing(points, spacing_px)
    label = cluster_labels(
        points,
        geometry,
        spacing_px=spacing_px,
        gap_cm=gap_cm,
        lateral_cells=lateral_cells,
        depth_tol_px=depth_tol_px,
        min_support=min_support,
    )
    return obstacles_from_labels(
        points,
        label,
        geometry,
        spacing_px=spacing_px,
        min_points=min_points,
        min_cells=min_cells,
        nearest_rank=nearest_rank,
        shape=shape,
    )


def surface_mask(
    points: ObstaclePoints,
    label: np.ndarray,
    geometry: RigGeometry,
    *,
    spacing_px: float | None = None,
    min_points: int = 4,
    min_cells: int = 2,
    below: ObstaclePoints | None = None,
) -> np.ndarray:
    """Whether each point belongs to a component of ``label`` (`cluster_labels`) that is an object: at
    least ``min_points`` points holding a ``min_cells`` × ``min_cells`` square of neighbouring
    samples whose disparities agree within max(1 px, 10 %) (see `cluster_obstacles`). Compiled
    (`service.detect.obstacle_kernels`).

    ``below``: samples matched above the floor but under the height band (`obstacle_points` with
    the band 0..min_height_m): they may complete a square where no point is, with at least half
    its cells the component's points — a face standing on the floor shows an area of matched
    blocks down to its foot, while only its blocks above the band are points (a box two blocks
    tall whose top row the matcher half misses is still a surface). None: the points alone.
    """
    if points.count < min_points:
        return np.zeros(points.count, bool)
    fb = float(geometry.focal_px) * float(geometry.baseline_cm)
    spacing_px = _spacing(points, spacing_px)
    if below is None or below.count == 0:
        xcol = xrow = np.empty(0, np.int64)
        xdisp = np.empty(0, np.float64)
    else:
        xcol = np.rint(below.u / spacing_px).astype(np.int64)
        xrow = np.rint(below.v / spacing_px).astype(np.int64)
        xdisp = fb / np.asarray(below.z_cm, np.float64)
    return _kernels.surface_mask(
        np.ascontiguousarray(label, np.int64),
        np.rint(points.u / spacing_px).astype(np.int64),
        np.rint(points.v / spacing_px).astype(np.int64),
        fb / np.asarray(points.z_cm, np.float64),
        int(min_cells),
        1.0,
        0.1,
        int(min_points),
        xcol,
        xrow,
        xdisp,
    )


def groups_of(label: np.ndarray, keep: np.ndarray, min_points: int = 1) -> list[np.ndarray]:
    """The indices of the points ``keep`` selects, per component of ``label`` with at least
    ``min_points`` of them."""
    sel = np.flatnonzero(keep)
    if not sel.size:
        return []
    order = sel[np.argsort(label[sel], kind="stable")]
    cuts = np.flatnonzero(np.diff(label[order])) + 1
    return [g for g in np.split(order, cuts) if g.size >= min_points]


def surface_groups(
    points: ObstaclePoints,
    label: np.ndarray,
    geometry: RigGeometry,
    *,
    spacing_px: float | None = None,
    min_points: int = 4,
    min_cells: int = 2,
) -> list[np.ndarray]:
    """The components of ``label`` that are objects (`surface_mask`), each as the indices of its points."""
    keep = surface_mask(points, label, geometry, spacing_px=spacing_px, min_points=min_points, min_cells=min_cells)
    return groups_of(label, keep)


def obstacles_from_labels(
    points: ObstaclePoints,
    label: np.ndarray,
    geometry: RigGeometry,
    *,
    spacing_px: float | None = None,
    min_points: int = 4,
    min_cells: int = 2,
    nearest_rank: int | None = None,
    shape: tuple[int, int] | None = None,
) -> list[Obstacle]:
    """The obstacles of the components ``label`` (`cluster_labels`) that are objects
    (`surface_groups`), nearest first (parameters as in `cluster_obstacles`)."""
    spacing_px = _spacing(points, spacing_px)
    groups = surface_groups(points, label, geometry, spacing_px=spacing_px, min_points=min_points, min_cells=min_cells)
    return obstacles_from_groups(
        points, groups, geometry, spacing_px=spacing_px, nearest_rank=nearest_rank, shape=shape
    )


def obstacles_from_groups(
    points: ObstaclePoints,
    groups: list[np.ndarray],
    geometry: RigGeometry,
    *,
    spacing_px: float | None = None,
    nearest_rank: int | None = None,
    shape: tuple[int, int] | None = None,
) -> list[Obstacle]:
    """One `Obstacle` per group of points (indices into ``points``), nearest first (see the module
    docstring for its fields; parameters as in `cluster_obstacles`)."""
    f = float(geometry.focal_px)
    spacing_px = _spacing(points, spacing_px)
    r = np.hypot(points.X, points.Y)
    theta = np.arctan2(points.X, points.Y)
    z = points.z_cm
    out = []
    cell = spacing_px / f  # one sample cell at depth z spans cell·z cm
    for sel in groups:
        count = sel.size
        rs = r[sel]
        rank = (1 if count >= 4 else 0) if nearest_rank is None else min(int(nearest_rank), count - 1)
        distance = float(np.partition(rs, rank)[rank])
        th = theta[sel]
        bearing = 0.5 * float(th.min() + th.max())
        cb, sb = math.cos(bearing), math.sin(bearing)
        t = points.X[sel] * cb - points.Y[sel] * sb
        zmean = float(np.mean(z[sel]))
        width_cm = float(t.max() - t.min()) + cell * zmean
        top = int(np.argmax(points.Z[sel]))
        height_cm = float(points.Z[sel][top]) + 0.5 * cell * float(z[sel][top])
        forward, lateral = distance * cb, distance * sb
        fu, fv, fz = geometry.world_to_pixel_point(lateral, forward, 0.0)
        us, vs = points.u[sel], points.v[sel]
        half = 0.5 * spacing_px
        x0, y0 = int(math.floor(us.min() - half)), int(math.floor(vs.min() - half))
        x1, y1 = int(math.ceil(us.max() + half)) + 1, int(math.ceil(vs.max() + half)) + 1
        if shape is not None:
            x0, y0 = max(0, x0), max(0, y0)
            x1, y1 = min(int(shape[1]), x1), min(int(shape[0]), y1)
        out.append(
            Obstacle(
                distance_cm=distance,
                bearing_deg=math.degrees(bearing),
                forward_cm=forward,
                lateral_cm=lateral,
                width_cm=width_cm,
                height_cm=height_cm,
                points=int(count),
                bbox=(x0, y0, x1, y1),
                u=float(fu) if fz > 0 else float(np.mean(us)),
                v=float(fv) if fz > 0 else float(vs.max()),
            )
        )
    out.sort(key=lambda o: o.distance_cm)
    return out


def find_obstacles(
    u,
    v,
    d,
    geometry: RigGeometry,
    shape: tuple[int, int],
    *,
    min_height_m: float = 0.05,
    max_height_m: float = 1.5,
    max_range_m: float = 2.5,
    floor_margin_px: float = 0.75,
    floor_margin_rel: float = 0.06,
    spacing_px: float | None = None,
    gap_cm: float = 8.0,
    lateral_cells: float = 1.5,
    depth_tol_px: float = 0.75,
    min_points: int = 4,
    min_cells: int = 2,
    min_support: int = 2,
) -> list[Obstacle]:
    """Obstacles from stereo points: `obstacle_points` then `cluster_obstacles` (parameters there).

    Returns
    -------
    list of Obstacle
        Nearest first; an empty floor gives none.
    """
    pts = obstacle_points(
        u,
        v,
        d,
        geometry,
        shape,
        min_height_m=min_height_m,
        max_height_m=max_height_m,
        max_range_m=max_range_m,
        floor_margin_px=floor_margin_px,
        floor_margin_rel=floor_margin_rel,
    )
    return cluster_obstacles(
        pts,
        geometry,
        spacing_px=spacing_px,
        gap_cm=gap_cm,
        lateral_cells=lateral_cells,
        depth_tol_px=depth_tol_px,
        min_points=min_points,
        min_cells=min_cells,
        min_support=min_support,
        shape=shape,
    )
