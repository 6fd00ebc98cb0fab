"""`service.detect.obstacles.cluster_labels` as it was before its compiled kernel (numpy), the
reference tests/unit/detect/test_obstacles.py compares the kernel with. Verbatim, only renamed."""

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
