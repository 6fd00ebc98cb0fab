"""Depth from disparity: z = f·B/d, a fitted distance–disparity regression, and ROI measurement.

Pure functions on arrays; distances in cm, disparities and image coordinates in pixels
(``u`` = column, ``v`` = row, pixel centres at integers; see ARCHITECTURE.md).

The regression follows ``sgbm-distance-regression-carla-sakti-2025`` (polynomial orders compared
by RMSE, the best kept) with two changes for conditioning and honesty:

* the polynomial is in the *inverse* disparity ``x = 1/d`` (mapped onto [-1, 1] over the fitted
  range), because the ideal rig obeys z = f·B/d, which is exactly first order in ``x``; higher
  orders then only absorb residual calibration and matcher bias instead of bending a polynomial
  in ``d`` around a hyperbola;
* orders are compared by k-fold cross-validated RMSE over *distances* (all samples of one true
  distance fall in the same fold, and the nearest and farthest distances always stay in the
  training set), so the choice measures interpolation between calibration distances rather than
  memorising repeated samples of one distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "depth_from_disparity",
    "DistanceRegression",
    "RegressionReport",
    "fit_distance_regression",
    "RoiMeasurement",
    "measure_roi",
    "parse_roi",
]

REGRESSION_KIND = "polynomial-inverse-disparity"
REGRESSION_VERSION = 1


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
# Distance–disparity regression
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegressionReport:
    """Accuracy of a regression on samples, per true distance (the 2025 paper's Table 2).

    ``rows``: one dict per distinct true distance with ``distance_cm``, ``estimated_cm`` (mean
    prediction), ``abs_error_cm``, ``rel_error_pct``, ``samples``, ``disparity_px`` (mean).
    ``rmse_cm`` over all samples; ``mean_rel_error_pct`` over the distances.
    """

    rows: tuple[dict, ...]
    rmse_cm: float
    mean_rel_error_pct: float
    max_rel_error_pct: float

    def to_dict(self) -> dict:
        """Plain-data form (JSON-safe)."""
        return {
            "rows": [dict(row) for row in self.rows],
            "rmse_cm": self.rmse_cm,
            "mean_rel_error_pct": self.mean_rel_error_pct,
            "max_rel_error_pct": self.max_rel_error_pct,
        }

    def format_table(self) -> str:
        """The per-distance table as text (cm, %)."""
        lines = [
            f"{'actual cm':>10} {'disparity px':>13} {'estimated cm':>13} "
            f"{'abs err cm':>11} {'rel err %':>10} {'n':>5}",
        ]
        for row in self.rows:
            lines.append(
                f"{row['distance_cm']:>10.2f} {row['disparity_px']:>13.3f} {row['estimated_cm']:>13.3f} "
                f"{row['abs_error_cm']:>11.3f} {row['rel_error_pct']:>10.3f} {row['samples']:>5d}"
            )
        lines.append(
            f"RMSE {self.rmse_cm:.3f} cm, mean relative error {self.mean_rel_error_pct:.3f} %, "
            f"worst {self.max_rel_error_pct:.3f} %"
        )
        return "\n".join(lines)


def _as_samples(disparity_px, distance_cm) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(disparity_px, dtype=np.float64).ravel()
    z = np.asarray(distance_cm, dtype=np.float64).ravel()
    if d.shape != z.shape:
        raise ValueError(f"disparity_px and distance_cm differ in length: {d.size} vs {z.size}")
    if not np.all(np.isfinite(z)) or np.any(z <= 0):
        raise ValueError("distance_cm must be positive and finite for every sample")
    return d, z


@dataclass(frozen=True)
class DistanceRegression:
    """A fitted distance–disparity model, z(d) = P(1/d), P a polynomial of ``order``.

    ``coefficients`` are those of P in the scaled variable ``t = (2·x − (a + b)) / (b − a)``,
    ``x = 1/d`` in 1/px and ``(a, b) = domain`` the inverse-disparity range of the fit, lowest
    power first; ``z`` in cm. ``cv_rmse_cm`` maps each order tried to its cross-validated RMSE
    (cm; ``None`` where it could not be evaluated); ``rmse_cm`` is the RMSE of the kept model on
    all its samples. Outside the fitted disparity range, predictions continue along the tangent
    in ``x`` at the nearer end (value and slope continuous), i.e. the ideal z = a + c/d shape,
    rather than extrapolating a high-order polynomial.
    """

    order: int
    coefficients: tuple[float, ...]
    domain: tuple[float, float]  # (1/d_max, 1/d_min), 1/px
    rmse_cm: float
    cv_rmse_cm: dict = field(default_factory=dict)
    n_samples: int = 0
    folds: int = 0

    def __post_init__(self) -> None:
        if len(self.coefficients) != self.order + 1:
            raise ValueError(f"order {self.order} needs {self.order + 1} coefficients, got {len(self.coefficients)}")
        a, b = self.domain
        if not (math.isfinite(a) and math.isfinite(b) and 0.0 < a < b):
            raise ValueError(f"domain must be 0 < a < b (inverse disparity, 1/px), got {self.domain}")

    @property
    def disparity_range_px(self) -> tuple[float, float]:
        """(d_min, d_max) of the fitted samples, px."""
        return 1.0 / self.domain[1], 1.0 / self.domain[0]

    def _poly(self) -> np.polynomial.Polynomial:
        return np.polynomial.Polynomial(self.coefficients, domain=list(self.domain), window=[-1.0, 1.0])

    def predict(self, disparity_px):
        """Distance in cm for disparities in px (NaN where d ≤ 0 or NaN); same shape as the input."""
        scalar = np.ndim(disparity_px) == 0
        d = np.asarray(disparity_px, dtype=np.float64)
        valid = np.isfinite(d) & (d > 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(valid, 1.0 / d, np.nan)
        poly = self._poly()
        deriv = poly.deriv()
        a, b = self.domain
        inside = np.clip(x, a, b)
        z = poly(inside)
        # tangent continuation in x outside [a, b]
        slope = deriv(inside)
        z = z + slope * (x - inside)
        z = np.where(valid, z, np.nan)
        return float(z) if scalar else z

    def report(self, disparity_px, distance_cm) -> RegressionReport:
        """Per-distance absolute and relative error of this model on samples (Table 2 form)."""
        d, z = _as_samples(disparity_px, distance_cm)
        pred = self.predict(d)
        ok = np.isfinite(pred)
        if not np.any(ok):
            raise ValueError("no sample has a valid disparity (all ≤ 0 or NaN)")
        d, z, pred = d[ok], z[ok], pred[ok]
        rows = []
        for distance in np.unique(z):
            sel = z == distance
            estimate = float(np.mean(pred[sel]))
            rows.append(
                {
                    "distance_cm": float(distance),
                    "disparity_px": float(np.mean(d[sel])),
                    "estimated_cm": estimate,
                    "abs_error_cm": abs(estimate - float(distance)),
                    "rel_error_pct": 100.0 * abs(estimate - float(distance)) / float(distance),
                    "samples": int(np.count_nonzero(sel)),
                }
            )
        rel = [row["rel_error_pct"] for row in rows]
        return RegressionReport(
            rows=tuple(rows),
            rmse_cm=float(np.sqrt(np.mean((pred - z) ** 2))),
            mean_rel_error_pct=float(np.mean(rel)),
            max_rel_error_pct=float(np.max(rel)),
        )

    def to_dict(self) -> dict:
        """Plain-data form for the calibration YAML (only str, int, float, lists)."""
        return {
            "kind": REGRESSION_KIND,
            "version": REGRESSION_VERSION,
            "order": int(self.order),
            "coefficients": [float(c) for c in self.coefficients],
            "domain_inv_px": [float(self.domain[0]), float(self.domain[1])],
            "rmse_cm": float(self.rmse_cm),
            "cv_orders": [int(k) for k in self.cv_rmse_cm],
            "cv_rmse_cm": [(-1.0 if v is None else float(v)) for v in self.cv_rmse_cm.values()],
            "n_samples": int(self.n_samples),
            "folds": int(self.folds),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "DistanceRegression":
        """Inverse of :meth:`to_dict`; ``ValueError`` naming the bad or missing field."""
        if not isinstance(data, dict):
            raise ValueError(f"regression must be a mapping, got {type(data).__name__}")
        kind = data.get("kind", REGRESSION_KIND)
        if kind != REGRESSION_KIND:
            raise ValueError(f"regression kind {kind!r} is not supported (expected {REGRESSION_KIND!r})")
        version = int(data.get("version", REGRESSION_VERSION))
        if version > REGRESSION_VERSION:
            raise ValueError(f"regression version {version} is newer than this software ({REGRESSION_VERSION})")
        try:
            order = int(data["order"])
            coefficients = tuple(float(c) for c in np.asarray(data["coefficients"], dtype=np.float64).ravel())
            domain_arr = np.asarray(data["domain_inv_px"], dtype=np.float64).ravel()
        except KeyError as exc:
            raise ValueError(f"regression lacks the field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"regression has a malformed field: {exc}") from None
        if domain_arr.size != 2:
            raise ValueError(f"regression domain_inv_px must have 2 values, got {domain_arr.size}")
        orders = [int(k) for k in np.asarray(data.get("cv_orders", []), dtype=np.int64).ravel()]
        values = [float(v) for v in np.asarray(data.get("cv_rmse_cm", []), dtype=np.float64).ravel()]
        if len(orders) != len(values):
            raise ValueError("regression cv_orders and cv_rmse_cm differ in length")
        cv = {k: (None if v < 0 else v) for k, v in zip(orders, values)}
        return cls(
            order=order,
            coefficients=coefficients,
            domain=(float(domain_arr[0]), float(domain_arr[1])),
            rmse_cm=float(data.get("rmse_cm", float("nan"))),
            cv_rmse_cm=cv,
            n_samples=int(data.get("n_samples", 0)),
            folds=int(data.get("folds", 0)),
        )


def _fit_poly(x: np.ndarray, z: np.ndarray, order: int, domain: tuple[float, float]) -> np.polynomial.Polynomial:
    return np.polynomial.Polynomial.fit(x, z, order, domain=list(domain), window=[-1.0, 1.0])


def _monotone(poly: np.polynomial.Polynomial, domain: tuple[float, float]) -> bool:
    """True when z falls as d grows, i.e. dz/dx > 0 for x = 1/d over the whole domain."""
    grid = np.linspace(domain[0], domain[1], 256)
    return bool(np.all(poly.deriv()(grid) > 0.0))


def fit_distance_regression(
    disparity_px,
    distance_cm,
    *,
    orders: Iterable[int] = range(1, 7),
    folds: int = 5,
) -> DistanceRegression:
    """Fit z(d) as a polynomial in 1/d, the order chosen by k-fold cross-validated RMSE.

    Parameters
    ----------
    disparity_px : array_like
        Measured disparities in px, one per sample (samples with d ≤ 0 or NaN are dropped).
    distance_cm : array_like
        True distance of each sample in cm (repeat a distance for several samples at it).
    orders : iterable of int
        Polynomial orders to compare (1..6 by default, as the 2025 paper's 3rd/5th/6th).
    folds : int
        Number of cross-validation folds (≥ 2). Folds are over distinct distances; the nearest
        and the farthest distance always stay in training (no extrapolation is scored). Fewer
        folds are used when there are fewer testable distances.

    Returns
    -------
    DistanceRegression
        Among the orders whose fit is monotone (z falls as d grows), the lowest order whose CV
        mean squared error exceeds the best one's by at most one standard error of the
        difference (paired over held-out distances; the "one-standard-error rule": a higher
        order must earn its extra coefficients), refitted on all samples.

    Raises
    ------
    ValueError
        Too few samples or distinct distances for any requested order, mismatched lengths,
        non-positive distances, or bad ``orders``/``folds``.
    """
    d, z = _as_samples(disparity_px, distance_cm)
    order_list = sorted({int(k) for k in orders})
    if not order_list or order_list[0] < 1 or order_list[-1] > 10:
        raise ValueError(f"orders must be integers in 1..10, got {order_list}")
    if int(folds) < 2:
        raise ValueError(f"folds must be at least 2, got {folds!r}")
    folds = int(folds)
    keep = np.isfinite(d) & (d > 0.0)
    d, z = d[keep], z[keep]
    distances = np.unique(z)
    if distances.size < 3:
        raise ValueError(
            f"need samples at 3 or more distinct distances to fit and cross-validate a regression, "
            f"got {distances.size} (of {d.size} valid samples)"
        )
    x = 1.0 / d
    domain = (float(x.min()), float(x.max()))
    if not domain[0] < domain[1]:
        raise ValueError("all samples have the same disparity; a regression needs a spread of disparities")

    # Fold assignment over interior distances, interleaved by distance.
    interior = distances[1:-1]
    n_folds = min(folds, interior.size)
    group_fold = {float(v): i % n_folds for i, v in enumerate(interior)}
    sample_fold = np.array([group_fold.get(float(v), -1) for v in z])

    cv: dict[int, float | None] = {}
    group_mse: dict[int, np.ndarray] = {}
    feasible: list[int] = []
    for order in order_list:
        # every training set must hold more distinct distances than parameters
        ok = True
        squared = np.empty(z.size)
        tested = np.zeros(z.size, dtype=bool)
        for k in range(n_folds):
            test = sample_fold == k
            train = ~test
            if np.unique(z[train]).size < order + 2 or np.unique(x[train]).size < order + 1:
                ok = False
                break
            poly = _fit_poly(x[train], z[train], order, domain)
            squared[test] = (poly(x[test]) - z[test]) ** 2
            tested |= test
        if not ok:
            cv[order] = None
            continue
        # per held-out distance MSE (samples of one distance are correlated; compare by distance)
        group_mse[order] = np.array([squared[tested & (z == v)].mean() for v in interior])
        cv[order] = float(np.sqrt(squared[tested].mean()))
        feasible.append(order)
    if not feasible:
        raise ValueError(
            f"too few samples for the requested orders {order_list}: order {order_list[0]} needs "
            f"{order_list[0] + 3} or more distinct distances (got {distances.size}) for {n_folds}-fold "
            f"cross-validation"
        )
    full = {order: _fit_poly(x, z, order, domain) for order in feasible}
    candidates = [order for order in feasible if _monotone(full[order], domain)] or feasible
    # one-standard-error rule, paired by held-out distance: the lowest order whose CV MSE exceeds
    # the best one's by no more than the standard error of that (per-distance) difference
    best_order = min(candidates, key=lambda k: cv[k])

    def within_one_se(order: int) -> bool:
        diff = group_mse[order] - group_mse[best_order]
        se = diff.std(ddof=1) / np.sqrt(diff.size) if diff.size > 1 else 0.0
        return bool(diff.mean() <= se)

    best = min(order for order in candidates if within_one_se(order))
    poly = full[best]
    coefficients = tuple(float(c) for c in poly.coef)
    coefficients = coefficients + (0.0,) * (best + 1 - len(coefficients))
    rmse = float(np.sqrt(np.mean((poly(x) - z) ** 2)))
    return DistanceRegression(
        order=best,
        coefficients=coefficients,
        domain=domain,
        rmse_cm=rmse,
        cv_rmse_cm=cv,
        n_samples=int(d.size),
        folds=n_folds,
    )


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
        bool H×W: pixels whose disparity was measured (`service.stereo.matcher.measured_mask`, or the
        ``measured`` stage of `service.stereo.matcher.cbma_stages`). Other pixels count as invalid, so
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
    too_close_fraction = float(np.count_nonzero(np.isposinf(patch))) / n_roi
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
    counts = np.searchsorted(values, candidates + half, side="right") - np.searchsorted(
        values, candidates - half, side="left"
    )
    best = np.flatnonzero(counts == counts.max())
    centre = float(np.median(candidates[best]))  # several equal modes: their middle (plateau centre)
    for _ in range(3):
        h = float(_band(centre, abs_tol_px, rel_tol))
        lo, hi = np.searchsorted(values, centre - h, side="left"), np.searchsorted(values, centre + h, side="right")
        new_centre = float(np.median(values[lo:hi]))
        if new_centre == centre:
            break
        centre = new_centre
    h = float(_band(centre, abs_tol_px, rel_tol))
    lo, hi = np.searchsorted(values, centre - h, side="left"), np.searchsorted(values, centre + h, side="right")
    inliers = values[lo:hi]
    estimate = float(np.median(inliers))
    spread = float(1.4826 * np.median(np.abs(inliers - estimate)))
    inlier_fraction = inliers.size / n_roi
    if too_close_fraction >= inlier_fraction:
        return RoiMeasurement(nan, nan, nan, 0.0, valid_fraction, nan, inlier_fraction, too_close_fraction)
    sharpness = 1.0 / (1.0 + (spread / (0.5 * h)) ** 2)
    confidence = float(np.clip(inlier_fraction * sharpness, 0.0, 1.0))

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
