"""`service.detect.obstacles`' per-frame loops as they were before their compiled kernels (numpy):
`cluster_labels`, `obstacle_points` and the surface test (`_has_square` per component), the
references tests/unit/detect/test_obstacles.py compares the kernels with. Verbatim, only renamed."""

from __future__ import annotations

import numpy as np

from service.core.geometry import RigGeometry
from service.detect.obstacles import ObstaclePoints, _components, _spacing


def cluster_labels_reference(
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
    ``min_support=0``: plain single linkage.
    """
    if not (gap_cm > 0 and lateral_cells > 0 and depth_tol_px >= 0):
        raise ValueError("gap_cm and lateral_cells must be positive, depth_tol_px ≥ 0")
    n = points.count
    f = float(geometry.focal_px)
    fb = f * float(geometry.baseline_cm)
    spacing_px = _spacing(points, spacing_px)
    r = np.hypot(points.X, points.Y)
    theta = np.arctan2(points.X, points.Y)
    z = points.z_cm
    # all pairs (the daemon's block grid gives at most a few hundred obstacle points)
    iu, ju = np.triu_indices(n, 1)
    zbar = 0.5 * (z[iu] + z[ju])
    across = 0.5 * (r[iu] + r[ju]) * np.abs(theta[iu] - theta[ju])
    along = np.abs(r[iu] - r[ju])
    linked = (across <= np.maximum(gap_cm, lateral_cells * spacing_px * zbar / f)) & (
        along <= np.maximum(gap_cm, depth_tol_px * zbar * zbar / fb)
    )
    if min_support <= 0:
        return _components(n, iu[linked], ju[linked])
    # image support: neighbouring sample cells (8-neighbourhood) of a consistent disparity
    col = np.rint(points.u / spacing_px).astype(np.int64)
    row = np.rint(points.v / spacing_px).astype(np.int64)
    disp = fb / z
    hi = np.maximum(disp[iu], disp[ju])
    adjacent = (
        (np.abs(col[iu] - col[ju]) <= 1)
        & (np.abs(row[iu] - row[ju]) <= 1)
        & (np.abs(disp[iu] - disp[ju]) <= np.maximum(1.0, 0.1 * hi))
    )
    support = np.bincount(iu[adjacent], minlength=n) + np.bincount(ju[adjacent], minlength=n)
    core = support >= min_support
    iu, ju = iu[linked], ju[linked]
    both = core[iu] & core[ju]
    label = _components(n, iu[both], ju[both])
    # border points: the component of the nearest core point they link to
    one = core[iu] != core[ju]
    bi = np.where(core[iu[one]], ju[one], iu[one])  # the border point of each pair
    ci = np.where(core[iu[one]], iu[one], ju[one])  # its core partner
    if bi.size:
        dist = np.hypot(points.X[bi] - points.X[ci], points.Y[bi] - points.Y[ci])
        order = np.lexsort((dist, bi))
        first = np.ones(order.size, bool)
        first[1:] = bi[order][1:] != bi[order][:-1]
        label[bi[order][first]] = label[ci[order][first]]
    return label


def obstacle_points_reference(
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
    height, width = (int(x) for x in shape)
    ok = np.isfinite(d32) & (d32 > 0) & np.isfinite(u) & np.isfinite(v)
    index = np.flatnonzero(ok)
    dd = d32[index]
    ui = np.clip(np.rint(u[index]).astype(np.int64), 0, width - 1)
    vi = np.clip(np.rint(v[index]).astype(np.int64), 0, height - 1)
    # the rays and the bare floor's disparity at the points' (rounded) pixels: what
    # `RigGeometry.pixel_tables` / `floor_disparity` hold there, without building H×W maps for a
    # geometry that may change every frame (the floor estimate)
    rays = geometry.rays(ui.astype(np.float64), vi.astype(np.float64))
    fb = float(geometry.focal_px) * float(geometry.baseline_cm)
    h_cm = float(geometry.height_cm)
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = np.where(rays[:, 2] < 0, -fb * rays[:, 2] / h_cm, 0.0).astype(np.float32)
    margin = np.maximum(np.float32(floor_margin_px), np.float32(floor_margin_rel) * dd)  # float32, as the sector scan
    above = dd > floor + margin
    index, dd, rays = index[above], dd[above], rays[above]
    z = fb / dd.astype(np.float64)
    X = z * rays[:, 0]
    Y = z * rays[:, 1]
    Z = h_cm + z * rays[:, 2]
    keep = (Z >= 100.0 * min_height_m) & (Z <= 100.0 * max_height_m) & (np.hypot(X, Y) <= 100.0 * max_range_m)
    keep &= Y > 0
    index = index[keep]
    return ObstaclePoints(index, X[keep], Y[keep], Z[keep], z[keep], u[index], v[index])


def _has_square(col: np.ndarray, row: np.ndarray, disp: np.ndarray, k: int, tol_px: float, tol_rel: float) -> bool:
    """Whether the sample cells (col, row) hold a k × k square of neighbours whose disparities
    ``disp`` (px) agree within max(tol_px, tol_rel·d)."""
    if k <= 1:
        return col.size > 0
    c0, r0 = int(col.min()), int(row.min())
    shape = (int(row.max()) - r0 + 1, int(col.max()) - c0 + 1)
    if shape[0] < k or shape[1] < k:
        return False
    grid = np.full(shape, np.nan)
    grid[row - r0, col - c0] = disp
    rows, cols = shape[0] - k + 1, shape[1] - k + 1
    windows = np.stack([grid[i : i + rows, j : j + cols] for i in range(k) for j in range(k)])
    full = np.all(np.isfinite(windows), axis=0)
    if not full.any():
        return False
    windows = np.where(full[None], windows, 0.0)
    lo, hi = windows.min(axis=0), windows.max(axis=0)
    return bool(np.any(full & ((hi - lo) <= np.maximum(tol_px, tol_rel * hi))))


def surface_groups_reference(
    points: ObstaclePoints,
    label: np.ndarray,
    geometry: RigGeometry,
    *,
    spacing_px: float | None = None,
    min_points: int = 4,
    min_cells: int = 2,
) -> list[np.ndarray]:
    """The components of ``label`` (`cluster_labels`) that are objects: at least ``min_points``
    points holding a ``min_cells`` × ``min_cells`` square of neighbouring samples of consistent
    disparity (see `cluster_obstacles`); each as the indices of its points."""
    if points.count < min_points:
        return []
    fb = float(geometry.focal_px) * float(geometry.baseline_cm)
    spacing_px = _spacing(points, spacing_px)
    _, inverse, counts = np.unique(label, return_inverse=True, return_counts=True)
    col = np.rint(points.u / spacing_px).astype(np.int64)
    row = np.rint(points.v / spacing_px).astype(np.int64)
    out = []
    for g in np.flatnonzero(counts >= min_points):
        sel = np.flatnonzero(inverse == g)
        if _has_square(col[sel], row[sel], fb / points.z_cm[sel], min_cells, 1.0, 0.1):
            out.append(sel)
    return out
