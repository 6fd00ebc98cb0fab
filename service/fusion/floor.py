"""The floor from the stereo pair itself: camera height, pitch and roll from the disparity map.

Pure functions on arrays (cm, degrees, px), no table needed (issue 11).

Model
-----
In the rectified left camera (OpenCV frame: x right, y down, z forward) a point ``X`` of the floor
satisfies ``n·X = h``: ``n`` the unit *down* vector of the world seen in the camera frame, ``h``
the camera's height above the floor (cm). The pixel ``(u, v)`` sees ``X = Z·((u − cx)/f,
(v − cy)/f, 1)``, so ``1/Z = n·((u − cx)/f, (v − cy)/f, 1) / h`` and the disparity ``d = f·B/Z``
is a plane in the image::

    d(u, v) = a·(u − cx) + b·(v − cy) + c,      (a·f, b·f, c) = (f·B / h)·n

Given the fitted ``(a, b, c)``: ``h = f·B / |(a·f, b·f, c)|`` and ``n = (a·f, b·f, c) / |…|``.
In the project's convention (`service.core.geometry.rig_orientation`: pitch = down-tilt, roll
about the optical axis), ``n = (sin r·cos p, cos r·cos p, sin p)`` in the *unrectified* left
camera, which is ``R1ᵀ·n`` when the rectification rotates it (``rect_rotation`` = R1, as in
`RigGeometry`): ``pitch = asin(n_z)``, ``roll = atan2(n_x, n_y)``. Yaw is not observable (the
floor is the same under any heading), as in `RigGeometry` where it is 0. The model is exact for
`RigGeometry.floor_disparity` (tests/unit/fusion/test_floor.py).

Fit
---
`fit_floor`: RANSAC on the valid disparities (hypotheses drawn from the lower rows, every point
votes), then re-weighted least squares on the inliers. A hypothesis must be a plausible floor
(height, pitch and roll within the given ranges: a wall facing the camera has pitch 90° minus the
camera's, a side wall roll 90°) and is scored by its inliers minus the points clearly *below*
it: everything standing on the floor (a box, a wall, a ball) has a disparity at least the
floor's at its pixel, so a plane through box faces or box tops leaves the true floor's points
below it and loses. Inliers: ``|d − d̂| ≤ inlier_px + inlier_rel·d̂`` (a slanted floor's block
matches are noisier where its disparity is large), and only where the point's vertical
neighbours (the samples above and below it) are inliers too: down a box's face the disparity
stays put while the floor's grows by ``b`` px per row, so a plane mixing face and floor points
collects neither, and the first row of a wall standing on the floor, close to the floor's plane
at the junction, does not tilt the floor. The best few hypotheses are refined; the refined plane
with the most inliers wins. A fit with too few inliers is returned with ``ok=False`` (the floor
is hidden).

Limits: the floor must be matchable. Its disparity grows by ``B·cos(pitch)/h`` px per row; above
about 0.5 px/row a 13-px block sees a range of disparities of more than 6 px and CBMA finds
almost no floor (a camera 10 cm up needs a baseline under 5 cm): the fit then reports no floor.

`service.fusion.floor_track.FloorTracker` refines the fits slowly over frames (a gated running
mean), holds the last good floor while the floor is hidden, and says when it has converged;
`service.fusion.floor_track.floors_disagree` compares two floors (this one and a table's:
*degraded: floor moved*).

Cost: the scoring and the refinement are compiled (`service.fusion.floor_kernels`); about a
millisecond per fit on the daemon's block grid of a 320×240 pair (bench/bench_floor.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.core.geometry import RigGeometry
from service.fusion import floor_kernels as _kernels

__all__ = [
    "FloorEstimate",
    "fit_floor",
    "fit_floor_map",
    "floor_plane",
    "points_from_disparity",
    "pose_from_plane",
]


@dataclass(frozen=True, eq=False)
class FloorEstimate:
    """A ground plane seen by the rectified left camera.

    Parameters
    ----------
    height_cm : float
        Height of the left camera's centre above the floor, cm.
    pitch_deg, roll_deg : float
        Down-tilt and roll of the left camera in `RigGeometry`'s convention, degrees.
    plane : (a, b, c)
        The floor's disparity plane ``d(u, v) = a·(u − cx) + b·(v − cy) + c`` (px/px, px/px, px).
    residual_px : float
        RMS disparity residual of the inliers, px (NaN when no fit).
    inlier_fraction : float
        Inliers / points considered (0..1).
    inliers, points : int
        Number of inliers and of points considered.
    ok : bool
        True when the fit found a floor (enough inliers); False: the floor is hidden (the other
        fields then describe the best plane seen, or NaN).
    focal_px, cx, cy, baseline_cm : float
        The rectified camera the plane belongs to (px, px, px, cm).
    rect_rotation : numpy.ndarray or None
        R1 of the rectification, as in `RigGeometry` (None = identity).
    """

    height_cm: float
    pitch_deg: float
    roll_deg: float
    plane: tuple[float, float, float]
    residual_px: float
    inlier_fraction: float
    inliers: int
    points: int
    ok: bool
    focal_px: float
    cx: float
    cy: float
    baseline_cm: float
    rect_rotation: np.ndarray | None = field(default=None, repr=False)

    def geometry(self) -> RigGeometry:
        """This floor as the rig's `RigGeometry` (raises ValueError when the height is not positive)."""
        return RigGeometry(
            self.focal_px,
            self.cx,
            self.cy,
            self.baseline_cm,
            self.height_cm,
            self.pitch_deg,
            self.roll_deg,
            self.rect_rotation,
        )

    def disparity(self, u, v) -> np.ndarray:
        """The floor's disparity at pixels ``(u, v)`` (px; ≤ 0 above the horizon)."""
        a, b, c = self.plane
        return a * (np.asarray(u, np.float64) - self.cx) + b * (np.asarray(v, np.float64) - self.cy) + c

    def to_dict(self) -> dict:
        """The fields a status message carries (cm, degrees, px; plain floats)."""
        return {
            "height_cm": round(float(self.height_cm), 2),
            "pitch_deg": round(float(self.pitch_deg), 3),
            "roll_deg": round(float(self.roll_deg), 3),
            "residual_px": round(float(self.residual_px), 3),
            "inlier_fraction": round(float(self.inlier_fraction), 3),
            "ok": bool(self.ok),
        }


# --------------------------------------------------------------------------------------------
# plane <-> pose


def _down_to_pose(n: np.ndarray, rect_rotation: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Unit down vectors (…×3, rectified frame) → (pitch_deg, roll_deg) arrays."""
    if rect_rotation is not None:
        n = n @ np.asarray(rect_rotation, np.float64)  # row form of R1ᵀ·n
    pitch = np.degrees(np.arcsin(np.clip(n[..., 2], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(n[..., 0], n[..., 1]))
    return pitch, roll


def pose_from_plane(
    plane, *, focal_px: float, baseline_cm: float, rect_rotation: np.ndarray | None = None
) -> tuple[float, float, float]:
    """Camera height (cm), pitch and roll (degrees) of a floor disparity plane.

    Parameters
    ----------
    plane : (a, b, c)
        ``d(u, v) = a·(u − cx) + b·(v − cy) + c``, px.
    focal_px, baseline_cm : float
        Rectified camera, px and cm.
    rect_rotation : numpy.ndarray, optional
        R1 of the rectification (None = identity).

    Returns
    -------
    (height_cm, pitch_deg, roll_deg)
        NaN when the plane is not a floor below the camera (zero norm).
    """
    a, b, c = (float(x) for x in plane)
    gx, gy, gz = a * focal_px, b * focal_px, c
    norm = math.sqrt(gx * gx + gy * gy + gz * gz)
    if not (math.isfinite(norm) and norm > 0):
        return math.nan, math.nan, math.nan
    n = (gx / norm, gy / norm, gz / norm)
    if rect_rotation is not None:
        m = np.asarray(rect_rotation, np.float64)
        n = tuple(float(x) for x in np.asarray(n) @ m)  # row form of R1ᵀ·n
    pitch = math.degrees(math.asin(min(1.0, max(-1.0, n[2]))))
    roll = math.degrees(math.atan2(n[0], n[1]))
    return focal_px * baseline_cm / norm, pitch, roll


def floor_plane(
    height_cm: float,
    pitch_deg: float,
    roll_deg: float = 0.0,
    *,
    focal_px: float,
    baseline_cm: float,
    rect_rotation: np.ndarray | None = None,
) -> tuple[float, float, float]:
    """The disparity plane ``(a, b, c)`` of the floor under a camera at this pose (`pose_from_plane`'s inverse)."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    n = np.array([math.sin(r) * math.cos(p), math.cos(r) * math.cos(p), math.sin(p)])
    if rect_rotation is not None:
        n = np.asarray(rect_rotation, np.float64) @ n
    k = focal_px * baseline_cm / height_cm
    return float(k * n[0] / focal_px), float(k * n[1] / focal_px), float(k * n[2])


# --------------------------------------------------------------------------------------------
# the fit


def points_from_disparity(
    disparity: np.ndarray, *, stride_px: int = 4, offset_px: int | None = None, min_row_px: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid pixels of a disparity map on a regular subsample: (u, v, d) float arrays.

    Parameters
    ----------
    disparity : numpy.ndarray
        H×W float disparity, px (NaN / ≤ 0 invalid, +inf too close: all dropped).
    stride_px : int
        Sampling step in both directions, px.
    offset_px : int, optional
        First sampled row and column (default ``stride_px // 2``).
    min_row_px : float
        Rows above this one are skipped.
    """
    disp = np.asarray(disparity)
    if disp.ndim != 2:
        raise ValueError(f"disparity must be an H×W map, got shape {disp.shape}")
    stride = int(stride_px)
    if stride < 1:
        raise ValueError(f"stride_px must be ≥ 1, got {stride_px!r}")
    off = stride // 2 if offset_px is None else int(offset_px)
    row0 = max(off, off + stride * math.ceil((min_row_px - off) / stride))
    sub = disp[row0::stride, off::stride]
    ok = np.isfinite(sub) & (sub > 0)
    gy, gx = np.nonzero(ok)
    return (
        (off + gx * stride).astype(np.float64),
        (row0 + gy * stride).astype(np.float64),
        sub[gy, gx].astype(np.float64),
    )


def _nan_estimate(n: int, focal_px, cx, cy, baseline_cm, rect_rotation) -> FloorEstimate:
    nan = math.nan
    return FloorEstimate(
        nan, nan, nan, (nan, nan, nan), nan, 0.0, 0, n, False, focal_px, cx, cy, baseline_cm, rect_rotation
    )


def _poses(planes: np.ndarray, focal_px: float, baseline_cm: float, rect_rotation) -> tuple[np.ndarray, ...]:
    """Vectorised `pose_from_plane` of K×3 planes → (height_cm, pitch_deg, roll_deg) arrays."""
    g = np.column_stack([planes[:, 0] * focal_px, planes[:, 1] * focal_px, planes[:, 2]])
    norm = np.linalg.norm(g, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        n = g / norm[:, None]
        height = focal_px * baseline_cm / norm
    pitch, roll = _down_to_pose(n, rect_rotation)
    return height, pitch, roll


def _vertical_neighbours(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's next point down and up its column (same rounded u, at most two row spacings
    away), −1 when none: on a regular sample grid, the samples below and above."""
    n = u.size
    below = np.full(n, -1, np.int64)
    above = np.full(n, -1, np.int64)
    if n < 2:
        return below, above
    col = np.rint(u)
    order = np.lexsort((v, col))
    same = col[order][1:] == col[order][:-1]
    gap = v[order][1:] - v[order][:-1]
    step = same & (gap > 0)
    if not np.any(step):
        return below, above
    pair = step & (gap <= 2.0 * float(np.median(gap[step])))
    below[order[:-1][pair]] = order[1:][pair]
    above[order[1:][pair]] = order[:-1][pair]
    return below, above


def _column_subset(u: np.ndarray, limit: int) -> np.ndarray:
    """Indices of the points in every k-th distinct column, k chosen to keep about ``limit`` points
    (whole columns: the vertical neighbours stay neighbours)."""
    if u.size <= limit:
        return np.arange(u.size)
    cols, inverse = np.unique(np.rint(u), return_inverse=True)
    k = math.ceil(u.size / limit)
    return np.flatnonzero(inverse % k == 0)


def fit_floor(
    u,
    v,
    d,
    *,
    focal_px: float,
    cx: float,
    cy: float,
    baseline_cm: float,
    rect_rotation: np.ndarray | None = None,
    min_row_px: float = 0.0,
    prior: FloorEstimate | tuple[float, float, float] | None = None,
    height_range_cm: tuple[float, float] = (3.0, 300.0),
    pitch_range_deg: tuple[float, float] = (-20.0, 60.0),
    max_abs_roll_deg: float = 25.0,
    inlier_px: float = 0.4,
    inlier_rel: float = 0.015,
    iterations: int = 256,
    refine_best: int = 3,
    min_inliers: int = 18,
    min_inlier_fraction: float = 0.05,
    max_score_points: int = 800,
    below_weight: float = 0.25,
    seed: int = 0,
) -> FloorEstimate:
    """Fit the floor's disparity plane to stereo points and recover the camera's pose.

    Parameters
    ----------
    u, v, d : array_like
        Pixels (column, row) and their disparities, px (any shape, same for all three: e.g. the
        matcher's block centres). Non-finite or non-positive disparities are ignored.
    focal_px, cx, cy, baseline_cm : float
        Rectified left camera (P1), px; baseline cm.
    rect_rotation : numpy.ndarray, optional
        R1 of the rectification (x_rect = R1·x_cam), as in `RigGeometry`; None = identity.
    min_row_px : float
        Hypotheses are drawn from points at or below this row (the floor is in the lower image;
        e.g. 0.4·H); all points vote.
    prior : FloorEstimate or (a, b, c), optional
        A floor expected here (the tracker's, or a table's): scored as one more hypothesis.
    height_range_cm, pitch_range_deg, max_abs_roll_deg
        What counts as a floor: camera height (cm), pitch and |roll| (degrees). A wall facing
        the camera looks like a floor seen at pitch 90° − the camera's pitch, from a height equal
        to its distance: keep the pitch range below 90° minus the rig's largest pitch.
    inlier_px, inlier_rel : float
        Inlier tolerance ``inlier_px + inlier_rel·d̂`` around the plane's disparity d̂, px.
    iterations : int
        RANSAC hypotheses (three points each; fixed ``seed``: the fit is a pure function).
    refine_best : int
        The best-scored hypotheses refined; the refined plane with the most inliers wins.
    min_inliers, min_inlier_fraction
        Below either the floor is hidden: ``ok=False``.
    max_score_points : int
        Hypotheses are scored on at most about this many points (whole columns of them); the
        refinement uses all points.
    below_weight : float
        What a point clearly below a hypothesis costs it, in inliers (the matcher's wild
        matches, near the end of its search range or on a steep floor, fall below the floor too).
    seed : int
        Seed of the hypotheses' sampling.

    Returns
    -------
    FloorEstimate
        ``ok=False`` (with the best plane seen, or NaNs) when no plausible floor has enough inliers.

    Notes
    -----
    An inlier counts only when its vertical neighbours (the samples above and below it in its
    column, where valid) are inliers too: a box's face has one disparity down its rows while the
    floor's grows by ``b`` px per row, so a plane through face points and floor points does not
    collect both; and the first row of a wall above the floor, close to the floor's plane at the
    junction, does not pull the floor's far end. The refinement is iteratively re-weighted least
    squares (Tukey weights of the residual over the tolerance, divided by the tolerance²) on such
    inliers, until the inliers stop changing.
    """
    for name, value in (("focal_px", focal_px), ("baseline_cm", baseline_cm)):
        if not (math.isfinite(float(value)) and float(value) > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    if not (inlier_px > 0 and inlier_rel >= 0):
        raise ValueError(f"inlier_px must be > 0 and inlier_rel ≥ 0, got {inlier_px!r}, {inlier_rel!r}")
    if int(iterations) < 1 or int(max_score_points) < 3 or int(refine_best) < 1:
        raise ValueError("iterations and refine_best must be ≥ 1, max_score_points ≥ 3")
    focal_px, cx, cy, baseline_cm = float(focal_px), float(cx), float(cy), float(baseline_cm)
    rot = None if rect_rotation is None else np.asarray(rect_rotation, np.float64)
    u = np.asarray(u, np.float64).ravel()
    v = np.asarray(v, np.float64).ravel()
    d = np.asarray(d, np.float64).ravel()
    if not (u.shape == v.shape == d.shape):
        raise ValueError(f"u, v and d must have one size, got {u.size}, {v.size}, {d.size}")
    keep = np.isfinite(d) & (d > 0) & np.isfinite(u) & np.isfinite(v)
    du, dv, d = u[keep] - cx, v[keep] - cy, d[keep]
    n = int(d.size)
    lower = np.flatnonzero(dv >= min_row_px - cy)  # where the hypotheses are drawn from
    if lower.size < 3:
        return _nan_estimate(n, focal_px, cx, cy, baseline_cm, rot)
    h_lo, h_hi = height_range_cm
    p_lo, p_hi = pitch_range_deg

    def plausible(planes: np.ndarray) -> np.ndarray:
        h, p, r = _poses(planes, focal_px, baseline_cm, rot)
        return (h >= h_lo) & (h <= h_hi) & (p >= p_lo) & (p <= p_hi) & (np.abs(r) <= max_abs_roll_deg)

    def plausible_one(plane) -> bool:
        h, p, r = pose_from_plane(plane, focal_px=focal_px, baseline_cm=baseline_cm, rect_rotation=rot)
        return h_lo <= h <= h_hi and p_lo <= p <= p_hi and abs(r) <= max_abs_roll_deg

    # hypotheses: planes through three points (their triangle in the image not too thin)
    rng = np.random.default_rng(seed)
    idx = lower[rng.integers(0, lower.size, size=(int(iterations), 3))]
    p1 = np.stack([du[idx[:, 0]], dv[idx[:, 0]], d[idx[:, 0]]], -1)
    e1 = np.stack([du[idx[:, 1]], dv[idx[:, 1]], d[idx[:, 1]]], -1) - p1
    e2 = np.stack([du[idx[:, 2]], dv[idx[:, 2]], d[idx[:, 2]]], -1) - p1
    normal = np.cross(e1, e2)
    good = np.abs(normal[:, 2]) >= 50.0  # twice the image area of the triangle, px²
    normal, p1 = normal[good], p1[good]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = -normal[:, 0] / normal[:, 2]
        b = -normal[:, 1] / normal[:, 2]
        c = p1[:, 2] - a * p1[:, 0] - b * p1[:, 1]
    planes = np.column_stack([a, b, c])
    if prior is not None:
        prior_plane = prior.plane if isinstance(prior, FloorEstimate) else tuple(prior)
        if all(math.isfinite(float(x)) for x in prior_plane):
            planes = np.vstack([np.asarray(prior_plane, np.float64)[None, :], planes])
    planes = planes[np.all(np.isfinite(planes), axis=1)]
    planes = np.ascontiguousarray(planes[plausible(planes)]) if len(planes) else planes
    if not len(planes):
        return _nan_estimate(n, focal_px, cx, cy, baseline_cm, rot)

    below, above = _vertical_neighbours(du, dv)
    tol_px, tol_rel, weight = float(inlier_px), float(inlier_rel), float(below_weight)
    voters = _column_subset(du, int(max_score_points))  # the points that score the hypotheses
    best, best_score, count, residual = None, None, 0, math.nan
    fallback = None  # the best refined plane when none is plausible (returned with ok=False)
    for _ in range(3):
        if voters.size == n:
            scores = _kernels.score_planes(planes, du, dv, d, below, above, tol_px, tol_rel, weight)
        else:
            vb, va = _vertical_neighbours(du[voters], dv[voters])
            scores = _kernels.score_planes(planes, du[voters], dv[voters], d[voters], vb, va, tol_px, tol_rel, weight)
        walls = []
        for k in np.argsort(-scores, kind="stable")[: int(refine_best)]:
            a, b, c, inliers, under, rms = _kernels.refine_plane(
                *(float(x) for x in planes[k]), du, dv, d, below, above, tol_px, tol_rel, 8
            )
            plane = np.array([a, b, c])
            score = inliers - weight * under
            if not plausible_one(plane):
                walls.append(plane)  # the samples' plane refined into a wall (or worse): not a floor
                if fallback is None or inliers > fallback[1]:
                    fallback = (plane, int(inliers), float(rms))
                continue
            if best_score is None or score > best_score:
                best, best_score, count, residual = plane, score, int(inliers), float(rms)
        if best is not None or not walls:
            break
        # every refined candidate was a wall filling the view: let the points it does not explain vote again
        explained = np.zeros(n, bool)
        for plane in walls:
            pred = plane[0] * du + plane[1] * dv + plane[2]
            explained |= np.abs(d - pred) <= tol_px + tol_rel * np.maximum(pred, 0.0)
        voters = voters[~explained[voters]]
        if voters.size < 3:
            break
    if best is None:
        if fallback is None:
            return _nan_estimate(n, focal_px, cx, cy, baseline_cm, rot)
        best, count, residual = fallback
    height, pitch, roll = pose_from_plane(best, focal_px=focal_px, baseline_cm=baseline_cm, rect_rotation=rot)
    fraction = count / n
    ok = bool(
        count >= min_inliers and fraction >= min_inlier_fraction and math.isfinite(height) and plausible_one(best)
    )
    return FloorEstimate(
        float(height),
        float(pitch),
        float(roll),
        (float(best[0]), float(best[1]), float(best[2])),
        residual,
        float(fraction),
        count,
        n,
        ok,
        focal_px,
        cx,
        cy,
        baseline_cm,
        rot,
    )


def fit_floor_map(
    disparity: np.ndarray,
    *,
    focal_px: float,
    cx: float,
    cy: float,
    baseline_cm: float,
    rect_rotation: np.ndarray | None = None,
    stride_px: int = 8,
    lower_fraction: float = 0.6,
    **options,
) -> FloorEstimate:
    """`fit_floor` on a disparity map: its valid pixels every ``stride_px`` in the lower
    ``lower_fraction`` of the rows (``options`` go to `fit_floor`)."""
    disp = np.asarray(disparity)
    if disp.ndim != 2:
        raise ValueError(f"disparity must be an H×W map, got shape {disp.shape}")
    if not 0 < lower_fraction <= 1:
        raise ValueError(f"lower_fraction must be in (0, 1], got {lower_fraction!r}")
    min_row = (1.0 - lower_fraction) * disp.shape[0]
    u, v, d = points_from_disparity(disp, stride_px=stride_px, min_row_px=min_row)
    return fit_floor(
        u, v, d, focal_px=focal_px, cx=cx, cy=cy, baseline_cm=baseline_cm, rect_rotation=rect_rotation, **options
    )
