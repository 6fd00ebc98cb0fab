"""A fitted distance–disparity regression: the model, its fit and its accuracy report.

Follows ``sgbm-distance-regression-carla-sakti-2025`` (polynomial orders compared by RMSE, the
best kept) with two changes for conditioning and honesty:

* the polynomial is in the *inverse* disparity ``x = 1/d`` (mapped onto [-1, 1] over the fitted
  range), because the ideal rig obeys z = f·B/d, which is exactly first order in ``x``; higher
  orders then only absorb residual calibration and matcher bias instead of bending a polynomial
  in ``d`` around a hyperbola;
* orders are compared by k-fold cross-validated RMSE over *distances* (all samples of one true
  distance fall in the same fold, and the nearest and farthest distances always stay in the
  training set), so the choice measures interpolation between calibration distances rather than
  memorising repeated samples of one distance.

Distances in cm, disparities in px. `service.fusion.depth.measure_roi` uses a fitted model
instead of z = f·B/d when given one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

__all__ = ["DistanceRegression", "RegressionReport", "fit_distance_regression"]

REGRESSION_KIND = "polynomial-inverse-disparity"
REGRESSION_VERSION = 1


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
