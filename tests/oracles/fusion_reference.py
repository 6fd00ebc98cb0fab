"""The fusion hot path as it was before its fast versions: the references the tests compare with.

`rim_disparity_reference`: OpenCV LUTs per channel and ``matchTemplate(TM_SQDIFF)`` (float32)
where `service.fusion.estimate.rim_disparity` runs one compiled kernel; `estimate_object_reference`:
numpy 3-vectors and ``FloorTable.lookup_many`` where `service.fusion.estimate.estimate_object` works on
plain floats. Kept verbatim (only renamed), so a change to the fast versions is checked against
the computation they replaced.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from service.core.model import Detection, ObjectEstimate
from service.fusion.estimate import (
    CONSISTENCY_SIGMAS,
    SIGMA_V_CONTACT_PX,
    TABLE_REL_ERROR,
    ObjectInputs,
    RigGeometry,
    _confidence,
    colour_membership,
    table_distance,
)


def _table_distances_reference(table, u, v) -> list[float]:
    if hasattr(table, "lookup_many"):
        _, _, dist = table.lookup_many(np.asarray(u, np.float64), np.asarray(v, np.float64))
        return [float(d) if np.isfinite(d) and d > 0 else math.nan for d in dist]
    return [table_distance(table, a, b) for a, b in zip(u, v)]


def rim_disparity_reference(
    left_hsv: np.ndarray,
    right_hsv: np.ndarray,
    detection: Detection,
    colour_class,
    *,
    max_disparity: int,
    min_disparity: int = 0,
    margin_px: int = 3,
) -> tuple[float, float]:
    """`rim_disparity` the slow way, with OpenCV (LUTs, ``matchTemplate``): the reference the
    compiled kernel is tested against (same results up to matchTemplate's float32 rounding).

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
    """
    height, width = left_hsv.shape[:2]
    x0, y0, x1, y1 = detection.bbox
    x0, y0 = max(0, x0 - margin_px), max(0, y0 - margin_px)
    x1, y1 = min(width, x1 + margin_px), min(height, y1 + margin_px)
    d_lo = max(0, int(min_disparity) - 1)
    d_hi = min(int(max_disparity), x0 + 1)  # the right ROI must stay in the image: x0 - d >= 0
    if d_hi - d_lo < 3 or x1 - x0 < 3 or y1 - y0 < 3:
        return float("nan"), 0.0
    left_m = colour_membership(left_hsv[y0:y1, x0:x1], colour_class)
    strip = colour_membership(right_hsv[y0:y1, x0 - d_hi + 1 : x1 - d_lo], colour_class)
    # SSD of the template at every shift (OpenCV's matchTemplate); column j ↔ disparity d_hi - 1 - j
    costs = cv2.matchTemplate(strip, left_m, cv2.TM_SQDIFF)[0, ::-1].astype(np.float64)
    n = costs.size
    best = int(np.argmin(costs))
    if best == 0 or best == n - 1:
        return float("nan"), 0.0  # minimum at a range end: not found inside the range
    cm, c0, cp = costs[best - 1], costs[best], costs[best + 1]
    # sub-pixel: the SSD of a soft edge is parabolic near its minimum
    denom = cm - 2.0 * c0 + cp
    offset = 0.0 if denom <= 0 else float(np.clip(0.5 * (cm - cp) / denom, -0.5, 0.5))
    median = float(np.median(costs))
    quality = 0.0 if median <= 0 else float(np.clip(1.0 - c0 / median, 0.0, 1.0))
    return d_lo + best + offset, quality


def estimate_object_reference(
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
    lowered confidence.
    """
    det = inputs.detection
    u, v = float(det.u), float(det.v)
    d = float(inputs.disparity_px)
    stereo_cm = table_cm = math.nan
    sigma_s = sigma_t = math.inf
    centre_world = None
    range_cm = math.nan
    lateral_s = forward_s = math.nan

    # -- stereo --
    if math.isfinite(d) and d > 0:
        z = focal_px * baseline_cm / d
        cam = np.array([(u - cx) * z / focal_px, (v - cy) * z / focal_px, z])
        if inputs.kind == "ball":
            # the outlines' disparity gives z = Z - R²/Z (centre depth Z); x, y are the centre's
            if inputs.radius_cm is not None and inputs.radius_cm > 0:
                z = float(np.roots([1.0, -z, -(float(inputs.radius_cm) ** 2)]).max())
            elif det.contact_v > det.v:
                z = z * (1.0 + ((det.contact_v - det.v) / focal_px) ** 2)
            cam[2] = z
        range_cm = float(np.linalg.norm(cam))
        sigma_z = z * z * inputs.sigma_d_px / (focal_px * baseline_cm)
        if geometry is not None:
            centre_world = geometry.camera_to_world(cam)
            forward_s, lateral_s = float(centre_world[1]), float(centre_world[0])
        else:
            forward_s, lateral_s = float(z), float(cam[0])
        stereo_cm = math.hypot(forward_s, lateral_s)
        sigma_s = stereo_cm * sigma_z / z
        if geometry is None:
            sigma_s *= 2.0  # the floor is not known: forward/lateral are the camera's, not the floor's

    # -- table, through the floor contact point --
    contact = None
    if table is not None and geometry is not None and inputs.on_floor:
        if inputs.kind == "ball":
            radius = inputs.radius_cm
            if radius is None or not radius > 0:
                # from stereo: the silhouette's angular radius
                radius = None
                r_px = 0.5 * min(det.bbox[2] - det.bbox[0], det.bbox[3] - det.bbox[1])
                if math.isfinite(range_cm):
                    radius = range_cm * r_px / focal_px
            if radius is not None:
                centre = geometry.plane_point(u, v, float(radius))
                for _ in range(2):  # the ray through the centre's image, not the outline's centre
                    if not np.all(np.isfinite(centre)):
                        break
                    z_cam = float(geometry.world_to_pixel(centre)[2])
                    if not z_cam > radius:
                        break
                    k = 1.0 - (radius / z_cam) ** 2
                    centre = geometry.plane_point(
                        geometry.cx + k * (u - geometry.cx), geometry.cy + k * (v - geometry.cy), float(radius)
                    )
                if np.all(np.isfinite(centre)):
                    contact = np.array([centre[0], centre[1], 0.0])
        else:
            foot = geometry.plane_point(u, det.contact_v, 0.0)
            if np.all(np.isfinite(foot)):
                contact = foot
        if contact is not None:
            cu, cv, cz = geometry.world_to_pixel(contact)
            cu, cv = float(cu), float(cv)
            if cz > 0:
                table_cm, above, below = _table_distances_reference(table, [cu, cu, cu], [cv, cv - 1.0, cv + 1.0])
                if math.isfinite(table_cm) and table_cm > 0:
                    if math.isfinite(above) and math.isfinite(below):
                        slope = 0.5 * abs(above - below)
                    else:
                        slope = abs((above if math.isfinite(above) else below) - table_cm)
                    if not math.isfinite(slope):
                        slope = 0.05 * table_cm
                    sigma_t = math.hypot(slope * sigma_v_px, table_rel_error * table_cm)
                else:
                    table_cm = math.nan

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
        distance = (ws * stereo_cm + wt * table_cm) / (ws + wt)
        sigma = 1.0 / math.sqrt(ws + wt)
        source = "fused"
    elif have_s:
        distance, sigma, source = stereo_cm, sigma_s, "stereo"
    else:
        distance, sigma, source = table_cm, sigma_t, "table"

    # direction on the floor: the contact point's when known (ball: below its centre), else stereo's
    if contact is not None:
        bearing = math.atan2(float(contact[0]), float(contact[1]))
    elif math.isfinite(forward_s):
        bearing = math.atan2(lateral_s, forward_s)
    else:
        bearing = math.atan2((u - cx), focal_px)
    forward = distance * math.cos(bearing)
    lateral = distance * math.sin(bearing)
    if not math.isfinite(range_cm) and geometry is not None:
        height = inputs.radius_cm if (inputs.kind == "ball" and inputs.radius_cm) else 0.0
        range_cm = math.sqrt(distance**2 + (geometry.height_cm - (height or 0.0)) ** 2)

    confidence = _confidence(sigma, distance) * agreement * float(np.clip(inputs.detection_quality, 0.0, 1.0))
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
        confidence=float(np.clip(confidence, 0.0, 1.0)),
        source=source,
        range_m=range_cm / 100.0 if math.isfinite(range_cm) else None,
        stereo_m=stereo_cm / 100.0 if math.isfinite(stereo_cm) else None,
        table_m=table_cm / 100.0 if math.isfinite(table_cm) else None,
    )
