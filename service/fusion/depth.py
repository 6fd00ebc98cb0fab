"""Depth from disparity: z = f·B/d, the search range it implies, and ROI measurement.

Pure functions on arrays; distances in cm, disparities and image coordinates in pixels
(``u`` = column, ``v`` = row, pixel centres at integers; see ARCHITECTURE.md). The fitted
distance–disparity regression, which `measure_roi` may use instead of z = f·B/d, is in
`service.fusion.regression`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from service.fusion.kernels import band_counts
from service.fusion.regression import DistanceRegression

__all__ = [
    "depth_from_disparity",
    "search_range_px",
    "nearest_measurable_cm",
    "RoiMeasurement",
    "measure_roi",
    "parse_roi",
]


# ----------------------------------------------------------------------------------------------
# z = f·B/d
# ----------------------------------------------------------------------------------------------


def _positive_finite(value: float, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return number


def depth_from_disparity(disparity_px, *, focal_px: float, baseline_cm: float):
    """Depth of a rectified rig, z = f·B/d.

    Parameters
    ----------
    disparity_px : float or array_like
        Disparity in pixels (left x minus right x). Values ≤ 0 or NaN are invalid.
    focal_px : float
        Rectified focal length in pixels (``P1[0, 0]``).
    baseline_cm : float
        Baseline in cm (distance between the two optical centres).

    Returns
    -------
    float or numpy.ndarray
        Depth along the optical axis in cm (float64, same shape as the input; a Python float
        for a scalar input); NaN where the disparity is ≤ 0 or not finite.
    """
    focal = _positive_finite(focal_px, "focal_px")
    baseline = _positive_finite(baseline_cm, "baseline_cm")
    scalar = np.ndim(disparity_px) == 0
    d = np.asarray(disparity_px, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.isfinite(d) & (d > 0.0), focal * baseline / d, np.nan)
    return float(z) if scalar else z


def search_range_px(*, focal_px: float, baseline_cm: float, min_range_cm: float, width: int) -> int:
    """Disparities to search so that a target at ``min_range_cm`` is measured.

    Parameters
    ----------
    focal_px, baseline_cm : float
        Rectified focal length (px) and baseline (cm).
    min_range_cm : float
        Nearest depth to measure, cm.
    width : int
        Image width, px: the search is cut to half of it. Past that, less than half of the
        image is seen by both cameras, and a search over most of a row finds "clear" matches
        in random texture (a target nearer than the rig can see would read far).

    Returns
    -------
    int
        ``ceil(f·B / z_min) + 2``, at most ``width // 2``: CBMA's last disparity means "still
        falling, nearer than this" (too close), so the search runs two past the one it must
        measure. `nearest_measurable_cm` tells how near the result reaches.
    """
    focal = _positive_finite(focal_px, "focal_px")
    baseline = _positive_finite(baseline_cm, "baseline_cm")
    nearest = _positive_finite(min_range_cm, "min_range_cm")
    if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width < 16:
        raise ValueError(f"width must be an integer ≥ 16 px, got {width!r}")
    return int(min(math.ceil(focal * baseline / nearest) + 2, width // 2))


def nearest_measurable_cm(max_disparity: int, *, focal_px: float, baseline_cm: float) -> float:
    """Depth (cm) of the largest disparity a search of ``max_disparity`` measures (max_disparity - 2 px)."""
    if isinstance(max_disparity, bool) or not isinstance(max_disparity, (int, np.integer)) or max_disparity < 3:
        raise ValueError(f"max_disparity must be an integer ≥ 3, got {max_disparity!r}")
    return float(depth_from_disparity(max_disparity - 2, focal_px=focal_px, baseline_cm=baseline_cm))


# ----------------------------------------------------------------------------------------------
# ROI measurement
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoiMeasurement:
    """Distance of what a region of the left rectified image shows.

    ``depth_cm``: along the optical axis; ``range_cm``: 3-D distance from the left camera centre
    to the point at that depth on the ray through the ROI's centre; ``disparity_px``: the robust
    disparity of the ROI; ``confidence``: 0..1 (support × sharpness, see :func:`measure_roi`);
    ``valid_fraction``: share of ROI pixels with a valid disparity; ``spread_px``: robust standard
    deviation (1.4826·MAD) of the disparities agreeing with the estimate. NaN distances and zero
    confidence when nothing in the ROI is measurable.
    """

    depth_cm: float
    range_cm: float
    disparity_px: float
    confidence: float
    valid_fraction: float
    spread_px: float
    inlier_fraction: float = 0.0  # share of ROI pixels agreeing with the estimate
    too_close_fraction: float = 0.0  # share of ROI pixels the matcher flagged too close (+inf)

    @property
    def too_close(self) -> bool:
        """More of the ROI is nearer than the search range than agrees with any distance."""
        return self.too_close_fraction > 0.0 and self.too_close_fraction >= self.inlier_fraction

    def to_dict(self) -> dict:
        """The published fields (the ``ranging measure --json`` form)."""
        return {
            "depth_cm": _json_float(self.depth_cm),
            "range_cm": _json_float(self.range_cm),
            "disparity_px": _json_float(self.disparity_px),
            "confidence": _json_float(self.confidence),
            "too_close": bool(self.too_close),
        }


def _json_float(value: float):
    return None if not math.isfinite(value) else float(value)


def parse_roi(text: str) -> tuple[int, int, int, int]:
    """Parse ``"x0,y0,x1,y1"`` (integers, pixels, x1/y1 exclusive); ``ValueError`` naming the text."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 4:
        raise ValueError(f"ROI {text!r} must be x0,y0,x1,y1 (four integers)")
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(f"ROI {text!r} must be x0,y0,x1,y1 (four integers)") from None
    return values  # type: ignore[return-value]


def _check_roi(roi: Sequence, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    try:
        values = [float(v) for v in roi]
    except (TypeError, ValueError):
        raise ValueError(f"roi must be four numbers (x0, y0, x1, y1), got {roi!r}") from None
    if len(values) != 4 or any(not math.isfinite(v) or v != int(v) for v in values):
        raise ValueError(f"roi must be four integers (x0, y0, x1, y1), got {roi!r}")
    x0, y0, x1, y1 = (int(v) for v in values)
    height, width = shape
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(
            f"roi {x0},{y0},{x1},{y1} is empty or outside the {width}×{height} image "
            f"(need 0 ≤ x0 < x1 ≤ {width}, 0 ≤ y0 < y1 ≤ {height}; x1, y1 exclusive)"
        )
    return x0, y0, x1, y1


def _clip_roi(roi: Sequence, shape: tuple[int, int]) -> tuple:
    try:
        x0, y0, x1, y1 = (float(v) for v in roi)
    except (TypeError, ValueError):
        raise ValueError(f"roi must be four numbers (x0, y0, x1, y1), got {roi!r}") from None
    height, width = shape
    return (min(max(x0, 0), width), min(max(y0, 0), height), min(max(x1, 0), width), min(max(y1, 0), height))


_MODE_CANDIDATES = 2048


def _sorted_median(a: np.ndarray, *, scalar: bool = False):
    """``np.median`` of a sorted 1-D array, without its partition and checks (~15 µs a call): the
    middle value, or the mean of the two middle ones in the array's dtype, exactly as np.median
    computes it; NaN when empty. A float, or with ``scalar`` the array's scalar type."""
    n = a.size
    if n == 0:
        return a.dtype.type(np.nan) if scalar else math.nan
    m = n // 2
    value = a[m] if n % 2 else (a[m - 1] + a[m]) / 2
    return value if scalar else float(value)


def _band(d: float | np.ndarray, abs_tol_px: float, rel_tol: float):
    return np.maximum(abs_tol_px, rel_tol * d)


def measure_roi(
    disparity: np.ndarray,
    roi: Sequence[int],
    *,
    focal_px: float,
    baseline_cm: float,
    cx: float,
    cy: float,
    regression: DistanceRegression | dict | None = None,
    abs_tol_px: float = 1.0,
    rel_tol: float = 0.03,
    clip: bool = False,
    measured_mask: np.ndarray | None = None,
) -> RoiMeasurement:
    """Measure the distance of what a ROI of the left rectified view shows.

    The estimate is mode-seeking, so background bleeding into the ROI (or a foreground edge)
    does not drag it: among the valid disparities, the value with the most neighbours within a
    band of ±max(``abs_tol_px``, ``rel_tol``·d) is found; the band is re-centred on the median
    of its members twice; the disparity is the median of the final members (the inliers).

    Parameters
    ----------
    disparity : numpy.ndarray
        H×W float disparity of the left view in px, NaN (or ≤ 0) where invalid.
    roi : sequence of 4 int
        ``(x0, y0, x1, y1)``: columns x0 ≤ u < x1, rows y0 ≤ v < y1 (pixels).
    focal_px : float
        Rectified focal length, px.
    baseline_cm : float
        Baseline, cm.
    cx, cy : float
        Rectified principal point, px.
    regression : DistanceRegression or dict, optional
        A fitted distance–disparity model (or its :meth:`DistanceRegression.to_dict` form) used
        instead of z = f·B/d.
    abs_tol_px, rel_tol : float
        Half-width of the agreement band: max(abs_tol_px, rel_tol·d) px.
    clip : bool
        Clip a ROI that reaches outside the image to the image (a detection box at the border)
        instead of raising; a ROI with nothing left inside still raises.
    measured_mask : numpy.ndarray, optional
        bool H×W: pixels whose disparity was measured (`service.stereo.interpolation.measured_mask`, or
        the ``measured`` field of `service.stereo.matcher.CbmaResult`). Other pixels count as invalid, so
        a dense (interpolated) map measures only what the matcher matched, and the confidence
        falls with the matched share of the ROI. Same as passing the map with NaN there
        (``stereo.disparity(..., fill=False)``).

    Returns
    -------
    RoiMeasurement
        ``confidence`` = support × sharpness: support = inliers / ROI pixels (the share of the ROI
        that agrees), sharpness = 1 / (1 + (spread_px / (band / 2))²); 0 with NaN distances when
        fewer than 3 valid disparities are in the ROI. Pixels at +inf (the matcher's "too close",
        nearer than its search range) are counted apart: when they are at least as many as the
        inliers the result is ``too_close``, with NaN distances (never a distance).
    """
    if not isinstance(disparity, np.ndarray) or disparity.ndim != 2:
        shape = getattr(disparity, "shape", None)
        raise ValueError(f"disparity must be a 2-D H×W array, got shape {shape}")
    if not np.issubdtype(disparity.dtype, np.floating):
        raise ValueError(f"disparity must be a float array (px, NaN invalid), got {disparity.dtype}")
    focal = _positive_finite(focal_px, "focal_px")
    baseline = _positive_finite(baseline_cm, "baseline_cm")
    cx, cy = float(cx), float(cy)
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise ValueError(f"cx, cy must be finite, got {cx}, {cy}")
    abs_tol_px = _positive_finite(abs_tol_px, "abs_tol_px")
    rel_tol = _positive_finite(rel_tol, "rel_tol")
    if isinstance(regression, dict):
        regression = DistanceRegression.from_dict(regression)
    if clip:
        roi = _clip_roi(roi, disparity.shape)
    x0, y0, x1, y1 = _check_roi(roi, disparity.shape)

    if measured_mask is not None:
        if not isinstance(measured_mask, np.ndarray) or measured_mask.shape != disparity.shape:
            raise ValueError(
                f"measured_mask must be a bool array of the disparity's shape {disparity.shape}, "
                f"got {getattr(measured_mask, 'shape', type(measured_mask).__name__)}"
            )
        if measured_mask.dtype != np.bool_:
            raise ValueError(f"measured_mask must be bool, got {measured_mask.dtype}")

    patch = disparity[y0:y1, x0:x1]
    n_roi = patch.size
    too_close_fraction = float(np.count_nonzero(patch == np.inf)) / n_roi
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(patch) & (patch > 0)
    if measured_mask is not None:
        ok &= measured_mask[y0:y1, x0:x1]
    values = patch[ok].astype(np.float32)
    valid_fraction = values.size / n_roi
    # ray through the ROI centre (pixel centres at integers)
    uc, vc = 0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1)
    ray_scale = math.sqrt(1.0 + ((uc - cx) / focal) ** 2 + ((vc - cy) / focal) ** 2)
    nan = float("nan")
    if values.size < 3:
        return RoiMeasurement(nan, nan, nan, 0.0, valid_fraction, nan, 0.0, too_close_fraction)

    values.sort()
    # mode: the sample with the most neighbours inside its band (candidates: every sample, or
    # evenly spaced order statistics of a large ROI — the band is far wider than their spacing)
    candidates = values[:: max(1, values.size // _MODE_CANDIDATES)]
    half = _band(candidates, abs_tol_px, rel_tol)
    counts = band_counts(values, candidates - half, candidates + half)
    best = np.flatnonzero(counts == counts.max())
    centre = _sorted_median(candidates[best])  # several equal modes: their middle (plateau centre)
    for _ in range(3):
        h = float(_band(centre, abs_tol_px, rel_tol))
        lo, hi = np.searchsorted(values, centre - h, side="left"), np.searchsorted(values, centre + h, side="right")
        new_centre = _sorted_median(values[lo:hi])
        if new_centre == centre:
            break
        centre = new_centre
    h = float(_band(centre, abs_tol_px, rel_tol))
    lo, hi = np.searchsorted(values, centre - h, side="left"), np.searchsorted(values, centre + h, side="right")
    inliers = values[lo:hi]
    estimate = _sorted_median(inliers)
    deviations = np.abs(inliers - estimate)
    deviations.sort()
    spread = float(1.4826 * _sorted_median(deviations, scalar=True))
    inlier_fraction = inliers.size / n_roi
    if too_close_fraction >= inlier_fraction:
        return RoiMeasurement(nan, nan, nan, 0.0, valid_fraction, nan, inlier_fraction, too_close_fraction)
    sharpness = 1.0 / (1.0 + (spread / (0.5 * h)) ** 2)
    confidence = min(max(float(inlier_fraction * sharpness), 0.0), 1.0)

    if regression is not None:
        depth = float(regression.predict(estimate))
    else:
        depth = float(depth_from_disparity(estimate, focal_px=focal, baseline_cm=baseline))
    return RoiMeasurement(
        depth_cm=depth,
        range_cm=depth * ray_scale,
        disparity_px=estimate,
        confidence=confidence,
        valid_fraction=float(valid_fraction),
        spread_px=spread,
        inlier_fraction=float(inlier_fraction),
        too_close_fraction=too_close_fraction,
    )
