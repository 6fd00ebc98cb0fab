"""From detections to object estimates: stereo distance, table distance, fused, in floor coordinates.

Pure functions on arrays (cm inside, metres and radians in `service.core.model.ObjectEstimate`).

Geometry
--------
`RigGeometry` is the left rectified camera placed in the world frame of ARCHITECTURE.md (X right,
Y forward, Z up, cm, floor Z = 0, origin the floor point below the left camera's centre, heading
+Y): height above the floor, pitch (down-tilt), roll. Stereo alone gives a 3-D point in the camera
frame; the geometry turns it into floor coordinates. It comes from the rig (the simulator knows
its own), or is fitted to a floor table (`fit_floor_geometry`: the table maps floor pixels to floor
distances, which pins down height and pitch).

Distances of one object
-----------------------
- **stereo**: a ball's disparity is measured on its rim, the only texture a uniformly coloured
  ball has: the ball's ROI is block-matched between the two rectified views on its colour
  membership image (soft 0..1: 1 inside the colour class, 0 outside, so the rim is the ROI's one
  edge and the textured background cannot pull the match), SSD over the disparity range,
  parabolic sub-pixel minimum. The outlines are ellipses centred at f·(X, Y)·Z/(Z² − R²), not at
  the centre's images, so f·B/d = Z − R²/Z: the centre's depth Z solves Z² − (f·B/d)·Z − R² = 0
  (`_sphere_depth`; 1 % at ten radii, the demo's near balls). Other objects use the CBMA map's
  robust ROI disparity (`service.fusion.depth.measure_roi`). Expected error σ_z = z²·σ_d/(f·B).
- **table**: the floor contact point's pixel looked up in the floor table. A ball's contact point
  is the floor point below its centre: the ray through the centre's image (the outline's centre
  moved towards the principal point by 1 − R²/Z²) meets the plane
  Z = radius at the centre, the contact point is straight below, and it is projected back into the
  image. The table holds only for points on the floor inside its field; its expected error is
  |∂D/∂v|·σ_v (σ_v the contact row's uncertainty) plus the table's own relative error.
- **fused**: inverse-variance weighting of the two; when they disagree by more than 3σ of the
  difference the better one alone is kept and the confidence drops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.core.geometry import RigGeometry
from service.core.model import Detection, ObjectEstimate
from service.fusion.kernels import band_counts, floor_table_distance, pick_minimum, rim_costs, rim_match

# Expected errors (defaults; see the module docstring).
SIGMA_D_RIM_PX = 0.2  # rim match disparity error, px (sub-pixel SAD on a silhouette)
SIGMA_D_MAP_PX = 0.5  # CBMA map ROI disparity error, px
SIGMA_V_CONTACT_PX = 0.4  # contact row error, px (circle fit + geometry)
TABLE_REL_ERROR = 0.01  # the table's own relative error (interpolation between stripe edges)
CONSISTENCY_SIGMAS = 3.0


# --------------------------------------------------------------------------------------------
# Floor geometry from a table


def fit_floor_geometry(
    samples_uvd,
    *,
    focal_px: float,
    cx: float,
    cy: float,
    baseline_cm: float,
    rect_rotation: np.ndarray | None = None,
    pitch_range_deg: tuple[float, float] = (-10.0, 80.0),
) -> tuple[RigGeometry, float]:
    """Fit the camera's height, pitch and roll to floor samples (pixel → ground distance).

    Parameters
    ----------
    samples_uvd : array-like, N×3
        ``(u, v, distance_cm)``: floor pixels and their ground distance from the camera's foot
        point (e.g. a floor table's lookups over its field).
    focal_px, cx, cy, baseline_cm : float
        Rectified left camera.
    pitch_range_deg : (float, float)
        Pitches searched, degrees.

    Returns
    -------
    (RigGeometry, rms_rel)
        The geometry and the fit's RMS relative residual. Ground distance is linear in the
        height for fixed angles, so height is solved in closed form for each (pitch, roll) of a
        coarse-to-fine search.
    """
    s = np.asarray(samples_uvd, np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"samples must be N×3 (u, v, distance_cm), got shape {s.shape}")
    s = s[np.all(np.isfinite(s), axis=1) & (s[:, 2] > 0)]
    if len(s) < 6:
        raise ValueError(f"need at least 6 finite floor samples to fit the floor, got {len(s)}")
    u, v, dist = s[:, 0], s[:, 1], s[:, 2]

    def residual(pitch: float, roll: float) -> tuple[float, float]:
        g = RigGeometry(focal_px, cx, cy, baseline_cm, 1.0, pitch, roll, rect_rotation)
        p = g.plane_point(u, v, 0.0)  # for unit height: ground distance scales with the height
        unit = np.hypot(p[:, 0], p[:, 1])
        ok = np.isfinite(unit)
        if ok.sum() < 0.8 * len(unit):
            return math.inf, 1.0
        w = 1.0 / dist[ok] ** 2  # relative residuals
        h = float(np.sum(w * unit[ok] * dist[ok]) / np.sum(w * unit[ok] ** 2))
        rel = (h * unit[ok] - dist[ok]) / dist[ok]
        return float(np.sqrt(np.mean(rel**2)) + (len(unit) - ok.sum())), h

    best = (math.inf, 0.0, 0.0, 1.0)
    lo, hi = pitch_range_deg
    for pitch in np.arange(lo, hi + 1e-9, 1.0):
        err, h = residual(float(pitch), 0.0)
        if err < best[0]:
            best = (err, float(pitch), 0.0, h)
    step = 0.5
    for _ in range(12):  # coordinate refinement in pitch and roll
        err0, p0, r0, _h = best
        for dp, dr in ((step, 0), (-step, 0), (0, step), (0, -step)):
            err, h = residual(p0 + dp, r0 + dr)
            if err < best[0]:
                best = (err, p0 + dp, r0 + dr, h)
        if best[1] == p0 and best[2] == r0:
            step /= 2.0
    err, pitch, roll, h = best
    return RigGeometry(focal_px, cx, cy, baseline_cm, h, pitch, roll, rect_rotation), err


# --------------------------------------------------------------------------------------------
# Stereo on a ball's rim


_LUT_CACHE: dict = {}


def _membership_luts(colour_class) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per HSV box, uint8 penalty tables (255 = one whole unit) for H, S and V (cached per class)."""
    key = colour_class.hsv_ranges
    luts = _LUT_CACHE.get(key)
    if luts is None:
        luts = []
        h = np.arange(256, dtype=np.float64)
        for lo, hi in colour_class.hsv_ranges:
            if lo[0] <= hi[0]:
                centre, half = 0.5 * (lo[0] + hi[0]), 0.5 * (hi[0] - lo[0])
            else:  # wrapping hue range
                span = hi[0] + 180 - lo[0]
                centre, half = (lo[0] + 0.5 * span) % 180, 0.5 * span
            dh = np.abs(h - centre)
            dh = np.minimum(dh, 180.0 - dh) - half
            pen_h = np.maximum(dh, 0.0) / 8.0
            pen_s = (np.maximum(lo[1] - h, 0.0) + np.maximum(h - hi[1], 0.0)) / 40.0
            pen_v = (np.maximum(lo[2] - h, 0.0) + np.maximum(h - hi[2], 0.0)) / 40.0
            luts.append(tuple(np.clip(np.rint(255.0 * p), 0, 255).astype(np.uint8) for p in (pen_h, pen_s, pen_v)))
        _LUT_CACHE[key] = luts
    return luts


def colour_membership(hsv: np.ndarray, colour_class) -> np.ndarray:
    """Soft membership (uint8, 255 = inside) of HSV pixels in a colour class: full inside its boxes,
    falling linearly to 0 over 8 hue steps, 40 saturation or value steps outside."""
    hsv = np.ascontiguousarray(hsv)
    h, s_, v = cv2.split(hsv)
    out = None
    for lut_h, lut_s, lut_v in _membership_luts(colour_class):
        penalty = cv2.add(cv2.add(cv2.LUT(h, lut_h), cv2.LUT(s_, lut_s)), cv2.LUT(v, lut_v))  # saturating
        member = cv2.subtract(np.full_like(penalty, 255), penalty)
        out = member if out is None else cv2.max(out, member)
    return out


def _lut_array(colour_class) -> np.ndarray:
    """`_membership_luts` of a class stacked as uint8 (boxes, 3, 256) for the kernel (cached)."""
    key = ("array", colour_class.hsv_ranges)
    arr = _LUT_CACHE.get(key)
    if arr is None:
        # writable like `warm_kernels`' tables: numba compiles read-only arrays separately
        arr = np.ascontiguousarray(np.stack([np.stack(box) for box in _membership_luts(colour_class)]), np.uint8)
        _LUT_CACHE[key] = arr
    return arr


def _check_hsv_pair(left_hsv: np.ndarray, right_hsv: np.ndarray) -> None:
    for name, a in (("left_hsv", left_hsv), ("right_hsv", right_hsv)):
        if not isinstance(a, np.ndarray) or a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise ValueError(
                f"{name} must be an H×W×3 uint8 HSV image, got "
                f"{getattr(a, 'shape', type(a).__name__)} {getattr(a, 'dtype', '')}"
            )
    if left_hsv.shape != right_hsv.shape:
        raise ValueError(f"left_hsv and right_hsv must have one shape, got {left_hsv.shape} and {right_hsv.shape}")


def warm_kernels(table=None) -> None:
    """Load (or compile, once) the compiled kernels now, not on the first ball: the rim match's,
    `depth.measure_roi`'s band counts and, given the floor table, its point lookup (for the
    table's own array types)."""
    hsv = np.zeros((8, 8, 3), np.uint8)
    luts = np.zeros((1, 3, 256), np.uint8)
    pick_minimum(rim_costs(hsv, hsv, luts, 0, 4, 4, 8, 0, 4))
    rim_match(hsv, hsv, luts, 0, 4, 4, 8, 0, 4)
    values = np.zeros(3, np.float32)
    band_counts(values, values[:1], values[:1])
    if table is not None:
        table_distances(table, [0.0], [0.0])


def rim_disparity(
    left_hsv: np.ndarray,
    right_hsv: np.ndarray,
    detection: Detection,
    colour_class,
    *,
    max_disparity: int,
    min_disparity: int = 0,
    margin_px: int = 3,
) -> tuple[float, float]:
    """Disparity of a colour blob measured on its rim (see the module docstring).

    Parameters
    ----------
    left_hsv, right_hsv : numpy.ndarray
        H×W×3 uint8 HSV of the rectified views.
    detection : Detection
        The blob in the left view.
    colour_class : ColourClass
        Its class (for the membership image).
    max_disparity, min_disparity : int
        Disparities searched: min_disparity .. max_disparity - 1 px.
    margin_px : int
        The ROI is the bbox grown by this many pixels (the rim must be inside it).

    Returns
    -------
    (disparity_px, quality)
        NaN when nothing matched; ``quality`` 0..1: how much better the best match is than the
        median cost (1 = a sharp, unique minimum).

    Notes
    -----
    One compiled pass (`service.fusion.kernels.rim_match`: `rim_costs`, memberships and exact integer
    SSD, and `pick_minimum`).
    tests/oracles/fusion_reference.py keeps the OpenCV version it replaced (float32 SSD), the reference
    it is tested against.
    """
    _check_hsv_pair(left_hsv, right_hsv)
    height, width = left_hsv.shape[:2]
    x0, y0, x1, y1 = (int(c) for c in detection.bbox)
    x0, y0 = max(0, x0 - margin_px), max(0, y0 - margin_px)
    x1, y1 = min(width, x1 + margin_px), min(height, y1 + margin_px)
    d_lo = max(0, int(min_disparity) - 1)
    d_hi = min(int(max_disparity), x0 + 1)  # the right ROI must stay in the image: x0 - d >= 0
    if d_hi - d_lo < 3 or x1 - x0 < 3 or y1 - y0 < 3:
        return float("nan"), 0.0
    index, quality = rim_match(  # rim_costs, then pick_minimum, in one call
        np.ascontiguousarray(left_hsv),
        np.ascontiguousarray(right_hsv),
        _lut_array(colour_class),
        y0,
        y1,
        x0,
        x1,
        d_lo,
        d_hi,
    )
    if not math.isfinite(index):
        return float("nan"), 0.0  # minimum at a range end: not found inside the range
    return d_lo + float(index), float(quality)


# --------------------------------------------------------------------------------------------
# One object


def table_distance(table, u: float, v: float) -> float:
    """Ground distance (cm) a floor table gives for pixel (u, v); NaN outside its field.

    Accepts `calibration_tables.table.FloorTable` (``lookup`` → (forward, lateral, distance) or
    None) and anything whose ``lookup`` returns a distance in cm.
    """
    value = table.lookup(float(u), float(v))
    if value is None:
        return math.nan
    if isinstance(value, tuple):
        value = value[-1]
    value = float(value)
    return value if math.isfinite(value) and value > 0 else math.nan


def _floor_table_class():
    try:
        from calibration_tables.table import FloorTable
    except ImportError:  # pragma: no cover - the package is part of the repo
        return None
    return FloorTable


def table_distances(table, u, v) -> list[float]:
    """`table_distance` of several pixels (one ``lookup_many`` call when the table has it;
    a `calibration_tables.table.FloorTable` is read point by point by a compiled kernel with
    ``lookup_many``'s rule: its array set-up costs ~50 µs for three points, the kernel ~1 µs)."""
    floor_table = _floor_table_class()
    if floor_table is not None and type(table) is floor_table:
        fwd, lat, valid = table.forward_cm, table.lateral_cm, table.valid
        out = []
        for a, b in zip(u, v):
            d = floor_table_distance(fwd, lat, valid, float(a), float(b))
            out.append(d if d > 0 else math.nan)  # NaN > 0 is False
        return out
    if hasattr(table, "lookup_many"):
        _, _, dist = table.lookup_many(np.asarray(u, np.float64), np.asarray(v, np.float64))
        return [float(d) if np.isfinite(d) and d > 0 else math.nan for d in dist]
    return [table_distance(table, a, b) for a, b in zip(u, v)]


def geometry_from_table(
    table,
    *,
    focal_px: float,
    cx: float,
    cy: float,
    baseline_cm: float,
    rect_rotation: np.ndarray | None = None,
    step_px: int = 8,
) -> tuple[RigGeometry, float]:
    """Fit the rig's height, pitch and roll to a floor table's valid pixels (see `fit_floor_geometry`)."""
    width, height = (int(x) for x in table.image_size)
    vv, uu = np.mgrid[step_px // 2 : height : step_px, step_px // 2 : width : step_px]
    u = uu.ravel().astype(np.float64)
    v = vv.ravel().astype(np.float64)
    _, _, dist = table.lookup_many(u, v)
    return fit_floor_geometry(
        np.column_stack([u, v, dist]),
        focal_px=focal_px,
        cx=cx,
        cy=cy,
        baseline_cm=baseline_cm,
        rect_rotation=rect_rotation,
    )


def _confidence(sigma_cm: float, distance_cm: float) -> float:
    rel = sigma_cm / max(distance_cm, 1e-6)
    return 1.0 / (1.0 + (rel / 0.03) ** 2)


@dataclass(frozen=True)
class ObjectInputs:
    """What fusion knows about one detection (cm, px)."""

    detection: Detection
    kind: str = "ball"  # ball / post / blob / obstacle
    radius_cm: float | None = None  # ball radius
    on_floor: bool = True
    disparity_px: float = float("nan")  # the object's stereo disparity
    sigma_d_px: float = SIGMA_D_MAP_PX
    detection_quality: float = 1.0


def _clip01(x: float) -> float:
    """np.clip(x, 0, 1) for a float (NaN stays NaN)."""
    return x if x != x else (0.0 if x < 0.0 else 1.0 if x > 1.0 else x)


def _sphere_depth(z_outline: float, inputs: ObjectInputs, focal_px: float) -> float:
    """A ball's centre depth (cm) from the depth ``z_outline`` = f·B/d of its outline's disparity.

    A sphere's outline in a pinhole image is an ellipse centred at f·(X, Y)·Z/(Z² - R²) (centre
    (X, Y, Z), radius R), not at its centre's image f·(X, Y)/Z: the outlines' disparity is
    f·B·Z/(Z² - R²), so f·B/d = Z - R²/Z (1 % short at 10 radii), while (u - cx)·(f·B/d)/f is X
    exactly. Z solves Z² - z·Z - R² = 0; without a known radius R²/(Z² - R²) is the silhouette's
    (r/f)² (r its image radius: detect_colour's contact_v - v), Z = z·(1 + (r/f)²)."""
    radius = inputs.radius_cm
    if radius is not None and radius > 0:
        return 0.5 * (z_outline + math.sqrt(z_outline * z_outline + 4.0 * float(radius) ** 2))
    r_px = float(inputs.detection.contact_v) - float(inputs.detection.v)
    return z_outline * (1.0 + (r_px / focal_px) ** 2) if r_px > 0 else z_outline


def _stereo_position(
    inputs: ObjectInputs,
    u: float,
    v: float,
    geometry: RigGeometry | None,
    focal_px: float,
    baseline_cm: float,
    cx: float,
    cy: float,
) -> tuple[float, float, float, float, float]:
    """The object's position from its disparity: z = f·B/d, then on the floor.

    Returns
    -------
    (float, float, float, float, float)
        ``stereo_cm`` (ground distance), ``sigma_cm`` (its expected error: σ_z = z²·σ_d/(f·B)
        scaled to the ground distance, doubled without a geometry), ``range_cm`` (3-D distance
        from the left camera), ``forward_cm``, ``lateral_cm`` (floor coordinates, or the camera
        frame's z and x without a geometry); NaN distances and an infinite σ without a disparity.
    """
    d = float(inputs.disparity_px)
    if not (math.isfinite(d) and d > 0):
        return math.nan, math.inf, math.nan, math.nan, math.nan
    z = focal_px * baseline_cm / d
    x_cam, y_cam = (u - cx) * z / focal_px, (v - cy) * z / focal_px
    if inputs.kind == "ball":
        z = _sphere_depth(z, inputs, focal_px)  # x, y above are already the centre's (see `_sphere_depth`)
    range_cm = math.sqrt(x_cam * x_cam + y_cam * y_cam + z * z)
    sigma_z = z * z * inputs.sigma_d_px / (focal_px * baseline_cm)
    if geometry is not None:
        lateral_s, forward_s, _ = geometry.camera_to_world_point(x_cam, y_cam, z)
    else:
        forward_s, lateral_s = z, x_cam
    stereo_cm = math.hypot(forward_s, lateral_s)
    sigma_s = stereo_cm * sigma_z / z
    if geometry is None:
        sigma_s *= 2.0  # the floor is not known: forward/lateral are the camera's, not the floor's
    return stereo_cm, sigma_s, range_cm, forward_s, lateral_s


def _contact_point(
    inputs: ObjectInputs, u: float, v: float, geometry: RigGeometry, range_cm: float, focal_px: float
) -> tuple[float, float, float] | None:
    """The object's floor contact point, world (X, Y, 0) cm; None when it cannot be placed.

    A ball's is the floor point below its centre (the ray through the centre's image meets the
    plane Z = radius; a radius not given comes from the stereo range and the silhouette's
    angular radius); any other object's is the ray through its contact row meeting the floor.
    """
    det = inputs.detection
    if inputs.kind != "ball":
        return geometry.plane_point_at(u, float(det.contact_v), 0.0)
    radius = inputs.radius_cm
    if radius is None or not radius > 0:
        # from stereo: the silhouette's angular radius
        radius = None
        r_px = 0.5 * min(det.bbox[2] - det.bbox[0], det.bbox[3] - det.bbox[1])
        if math.isfinite(range_cm):
            radius = range_cm * r_px / focal_px
    if radius is None:
        return None
    centre = geometry.plane_point_at(u, v, float(radius))
    # the outline's centre (u, v) lies off the centre's image by the factor Z²/(Z² - R²) (see
    # `_sphere_depth`): the ray through the image point c + (1 - R²/Z²)(u - c) instead, Z the
    # camera depth of the centre found so far (twice: the factor is within 1e-4 then)
    for _ in range(2):
        if centre is None:
            return None
        z_cam = geometry.world_to_pixel_point(*centre)[2]
        if not z_cam > radius:
            break
        k = 1.0 - (radius / z_cam) ** 2
        centre = geometry.plane_point_at(
            geometry.cx + k * (u - geometry.cx), geometry.cy + k * (v - geometry.cy), radius
        )
    if centre is None:
        return None
    return (centre[0], centre[1], 0.0)


def _table_at_contact(
    table, geometry: RigGeometry, contact: tuple[float, float, float], sigma_v_px: float, table_rel_error: float
) -> tuple[float, float]:
    """The floor table's distance at a contact point and its expected error, cm.

    The error is the table's slope across the contact row (|∂D/∂v|, from the rows above and
    below) times ``sigma_v_px``, combined with ``table_rel_error`` of the distance; (NaN, inf)
    when the point is behind the camera or outside the table.
    """
    cu, cv, cz = geometry.world_to_pixel_point(*contact)
    if not cz > 0:
        return math.nan, math.inf
    table_cm, above, below = table_distances(table, (cu, cu, cu), (cv, cv - 1.0, cv + 1.0))
    if not (math.isfinite(table_cm) and table_cm > 0):
        return math.nan, math.inf
    if math.isfinite(above) and math.isfinite(below):
        slope = 0.5 * abs(above - below)
    else:
        slope = abs((above if math.isfinite(above) else below) - table_cm)
    if not math.isfinite(slope):
        slope = 0.05 * table_cm
    return table_cm, math.hypot(slope * sigma_v_px, table_rel_error * table_cm)


def _fuse(stereo_cm: float, sigma_s: float, table_cm: float, sigma_t: float) -> tuple[float, float, str, float] | None:
    """Inverse-variance fusion of the stereo and table distances (cm).

    When they disagree by more than `CONSISTENCY_SIGMAS` σ of their difference, the one with the
    smaller σ is kept alone and the agreement (0..1) falls with the excess.

    Returns
    -------
    (float, float, str, float) or None
        Distance (cm), its σ (cm), the source ("fused", "stereo", "table") and the agreement;
        None when neither distance is finite.
    """
    have_s, have_t = math.isfinite(stereo_cm), math.isfinite(table_cm)
    if not have_s and not have_t:
        return None
    agreement = 1.0
    if have_s and have_t:
        diff = abs(stereo_cm - table_cm)
        sigma_diff = math.hypot(sigma_s, sigma_t)
        if diff > CONSISTENCY_SIGMAS * sigma_diff:
            agreement = math.exp(-0.5 * (diff / sigma_diff - CONSISTENCY_SIGMAS) ** 2)
            have_s, have_t = (True, False) if sigma_s <= sigma_t else (False, True)
    if have_s and have_t:
        ws, wt = 1.0 / sigma_s**2, 1.0 / sigma_t**2
        return (ws * stereo_cm + wt * table_cm) / (ws + wt), 1.0 / math.sqrt(ws + wt), "fused", agreement
    if have_s:
        return stereo_cm, sigma_s, "stereo", agreement
    return table_cm, sigma_t, "table", agreement


def estimate_object(
    inputs: ObjectInputs,
    *,
    object_id: int,
    geometry: RigGeometry | None,
    focal_px: float,
    baseline_cm: float,
    cx: float,
    cy: float,
    table=None,
    sigma_v_px: float = SIGMA_V_CONTACT_PX,
    table_rel_error: float = TABLE_REL_ERROR,
) -> ObjectEstimate | None:
    """Stereo, table and fused distance of one detection (None when neither can be measured).

    ``table``: a floor table (see `table_distance`), or None. Without a geometry, floor coordinates
    fall back to the camera frame (forward = z, lateral = x, distance = hypot of both) with a
    lowered confidence. Plain float arithmetic throughout (one object: numpy's per-call cost
    would dominate). The steps: `_stereo_position`, `_contact_point` and `_table_at_contact`
    (the table's distance through the floor contact point), `_fuse`, then the direction on the floor.
    """
    det = inputs.detection
    u, v = float(det.u), float(det.v)
    focal_px, baseline_cm, cx, cy = float(focal_px), float(baseline_cm), float(cx), float(cy)
    stereo_cm, sigma_s, range_cm, forward_s, lateral_s = _stereo_position(
        inputs, u, v, geometry, focal_px, baseline_cm, cx, cy
    )
    contact = None  # world (X, Y, 0), cm
    table_cm, sigma_t = math.nan, math.inf
    if table is not None and geometry is not None and inputs.on_floor:
        contact = _contact_point(inputs, u, v, geometry, range_cm, focal_px)
        if contact is not None:
            table_cm, sigma_t = _table_at_contact(table, geometry, contact, sigma_v_px, table_rel_error)
    fused = _fuse(stereo_cm, sigma_s, table_cm, sigma_t)
    if fused is None:
        return None
    distance, sigma, source, agreement = fused

    # direction on the floor: the contact point's when known (ball: below its centre), else stereo's
    if contact is not None:
        bearing = math.atan2(contact[0], contact[1])
    elif math.isfinite(forward_s):
        bearing = math.atan2(lateral_s, forward_s)
    else:
        bearing = math.atan2((u - cx), focal_px)
    forward = distance * math.cos(bearing)
    lateral = distance * math.sin(bearing)
    if not math.isfinite(range_cm) and geometry is not None:
        height = inputs.radius_cm if (inputs.kind == "ball" and inputs.radius_cm) else 0.0
        range_cm = math.sqrt(distance**2 + (geometry.height_cm - (height or 0.0)) ** 2)

    confidence = _confidence(sigma, distance) * agreement * _clip01(float(inputs.detection_quality))
    if geometry is None:
        confidence *= 0.5
    return ObjectEstimate(
        id=int(object_id),
        label=det.label,
        distance_m=distance / 100.0,
        bearing_rad=bearing,
        forward_m=forward / 100.0,
        lateral_m=lateral / 100.0,
        u=u,
        v=v,
        confidence=_clip01(confidence),
        source=source,
        range_m=range_cm / 100.0 if math.isfinite(range_cm) else None,
        stereo_m=stereo_cm / 100.0 if math.isfinite(stereo_cm) else None,
        table_m=table_cm / 100.0 if math.isfinite(table_cm) else None,
    )
