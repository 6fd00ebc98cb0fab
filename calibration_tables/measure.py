"""Stripe edges of a ribbon in one image: found, localised to sub-pixel, assigned by the known sequence.

What is measured (the paper's per-row data, Zuckerman & Kolberg 2017, Tables 2-3 and 9):

* every resolvable transverse stripe edge ``k`` as an image line ``v = a + b·u`` fitted to the
  sub-pixel gradient peaks of the columns inside the ribbon, with its row at the ribbon's centre;
* the ribbon's two long sides as image lines ``u = c + d·v`` (sub-pixel gradient peaks per row);
* the ribbon's pixel width at each edge's row, and the four corners where the edge lines cross the
  side lines, at known floor coordinates ``(X, Y)`` in cm.

Assignment is anchored at the near end and driven by the sequence: edge ``k`` is looked for only
where the current floor→image homography (fitted to the edges assigned so far) predicts it, with
the polarity the stripe colours demand, and only where it is resolvable (both neighbouring
stripes at least ``min_stripe_px`` tall there). An edge that is missing, merged with its
neighbour or too thin is skipped, never counted: the next edge keeps its own index, so the scale
cannot shift (the paper's "jump error").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration_tables.locate import MIN_EDGES, Gradients, Located, NotRibbon, edge_sign, locate
from calibration_tables.ribbon import RibbonSpec
from calibration_tables.segments import chains, find_segments
from calibration_tables.subpixel import line_meets_side, measure_edge, plain_homography, project
from service.core.errors import CalibrationError

log = logging.getLogger(__name__)


@dataclass
class ImageMeasurement:
    """The raw measurements of one image of the ribbon.

    Attributes
    ----------
    source : str
        Image name (for messages).
    ribbon : RibbonSpec
        The ribbon as it lay in this image (`RibbonSpec.laid`: offset and near end, cm).
    edges : ndarray, shape (M, 8)
        Per assigned edge: ``k, Y_cm, a, b, v_centre, width_px, n_columns, rms_px`` with the edge
        line ``v = a + b·u`` and the ribbon's pixel width along that line.
    sides : ndarray, shape (2, 2)
        Left and right side lines ``u = c + d·v`` (left = smaller X on the floor).
    corners_floor : ndarray, shape (2M, 2)
        ``(X, Y)`` cm of the corners; ``corners_image`` ``(u, v)`` px of the same corners.
    skipped : list of int
        Edge indices skipped (not resolvable or not found).
    homography : ndarray (3, 3)
        This image's floor→image fit.
    """

    source: str
    ribbon: RibbonSpec
    edges: np.ndarray
    sides: np.ndarray
    corners_floor: np.ndarray
    corners_image: np.ndarray
    skipped: list[int] = field(default_factory=list)
    homography: np.ndarray | None = None


def grey_image(image: np.ndarray, name: str) -> np.ndarray:
    """The image as float32 grey levels; `ValueError` naming it unless an H×W or H×W×3 uint8 array."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValueError(f"{name}: expected a uint8 image array, got {getattr(image, 'dtype', type(image))}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    if image.ndim == 2:
        return image.astype(np.float32)
    raise ValueError(f"{name}: expected an H×W or H×W×3 image, got shape {image.shape}")


def measure_ribbon(
    image: np.ndarray,
    ribbon: RibbonSpec,
    *,
    source: str = "image",
    min_stripe_px: float = 1.8,
) -> ImageMeasurement:
    """Find and measure the ribbon's stripe edges in one image.

    Parameters
    ----------
    image : ndarray, H×W×3 (BGR) or H×W, uint8
        A rectified (undistorted) view of the ribbon, near end in view.
    ribbon : RibbonSpec
        The ribbon as it lay in this image (`RibbonSpec.laid`: lateral offset of its centre line and
        near-end distance, cm).
    source : str
        The image's name, used in error messages.
    min_stripe_px : float
        An edge is used only where both stripes beside it are at least this tall in the image, px
        (thinner stripes blur into their neighbours and bias the edge).

    Returns
    -------
    ImageMeasurement

    Raises
    ------
    CalibrationError
        No ribbon found, near end not in view, or too few edges (message names ``source``).
    """
    grad = Gradients.of(grey_image(image, source))
    found = _find_ribbon(grad, ribbon, source)
    assigned = _Assigned(ribbon, found.sides)
    _bootstrap(assigned, found, grad, ribbon)
    if len(assigned.rows) < 3:
        raise CalibrationError(
            f"{source}: too few stripe edges found near the near end ({len(assigned.rows)}; need at least {MIN_EDGES})"
        )
    _assign_by_sequence(assigned, len(found.first), grad, ribbon, min_stripe_px)
    if len(assigned.rows) < MIN_EDGES:
        raise CalibrationError(
            f"{source}: too few stripe edges found ({len(assigned.rows)}; need at least {MIN_EDGES}): is the ribbon "
            f"in focus and is the camera close enough to resolve its stripes?"
        )
    H = plain_homography(np.array(assigned.floor_pts), np.array(assigned.image_pts))
    log.info("%s: %d edges assigned, %d skipped", source, len(assigned.rows), len(assigned.skipped))
    return ImageMeasurement(
        source=source,
        ribbon=ribbon,
        edges=np.array(assigned.rows, float),
        sides=found.sides,
        corners_floor=np.array(assigned.floor_pts, float),
        corners_image=np.array(assigned.image_pts, float),
        skipped=assigned.skipped,
        homography=H,
    )


def _find_ribbon(grad: Gradients, ribbon: RibbonSpec, source: str) -> Located:
    """The ribbon along the strongest chain of edge segments that proves to be a black/white ribbon."""
    candidates = [c for c in chains(find_segments(grad.gy, grad.gx, grad.threshold)) if len(c) >= 3]
    if not candidates:
        raise CalibrationError(
            f"{source}: too few stripe edges found (no run of ≥ 3 alternating stripe edges; need at least "
            f"{MIN_EDGES}): is the ribbon in view, lit and in focus?"
        )
    not_ribbon: CalibrationError | None = None
    for candidate in candidates[:6]:
        try:
            return locate(candidate, grad, ribbon, source)
        except NotRibbon as exc:
            not_ribbon = not_ribbon or exc
    raise CalibrationError(str(not_ribbon)) from None


class _Assigned:
    """The edges assigned so far: their rows, corners (floor and image) and the indices skipped."""

    def __init__(self, ribbon: RibbonSpec, sides: np.ndarray) -> None:
        self.edges_y = ribbon.edges_cm
        self.x_left, self.x_right = ribbon.x_left_cm, ribbon.x_right_cm
        self.sides = sides
        self.floor_pts: list[tuple[float, float]] = []
        self.image_pts: list[tuple[float, float]] = []
        self.rows: list[list[float]] = []
        self.skipped: list[int] = []

    def accept(self, k: int, result: tuple[float, float, int, float]) -> None:
        """Edge ``k`` measured as ``(a, b, n_columns, rms_px)``: its corners on both side lines."""
        a, b, n, rms = result
        pl = line_meets_side(a, b, self.sides[0])
        pr = line_meets_side(a, b, self.sides[1])
        uc = 0.5 * (pl[0] + pr[0])
        y = self.edges_y[k]
        self.floor_pts.extend([(self.x_left, y), (self.x_right, y)])
        self.image_pts.extend([pl, pr])
        self.rows.append([k, y, a, b, a + b * uc, float(np.hypot(pr[0] - pl[0], pr[1] - pl[1])), n, rms])


def _bootstrap(assigned: _Assigned, found: Located, grad: Gradients, ribbon: RibbonSpec) -> None:
    """The first edges as found on the profile, measured column by column."""
    first, sides = found.first, found.sides
    for k, (v_k, _) in enumerate(first):
        gaps = [abs(v_k - first[j][0]) for j in (k - 1, k + 1) if 0 <= j < len(first)]
        a_k = v_k - found.slope * found.uc_near
        result = measure_edge(
            grad.gy, sides, (a_k, found.slope), edge_sign(ribbon, k), 0.4 * min(gaps), 0.5 * grad.threshold
        )
        if result is None:  # e.g. a near end of low contrast against the floor: skipped, not miscounted
            assigned.skipped.append(k)
            continue
        assigned.accept(k, result)


def _assign_by_sequence(
    assigned: _Assigned, next_k: int, grad: Gradients, ribbon: RibbonSpec, min_stripe_px: float
) -> None:
    """Edges ``next_k…`` where the homography of the edges assigned so far predicts them, one by one.

    An edge is skipped (never counted, so the next keeps its index) when its stripes would be
    thinner than ``min_stripe_px``, it falls off the image, it is not found, or it is found too far
    from the prediction.
    """
    n_edges = len(assigned.edges_y)
    for k in range(next_k, n_edges):
        try:
            H = plain_homography(np.array(assigned.floor_pts), np.array(assigned.image_pts))
        except (np.linalg.LinAlgError, cv2.error):
            break
        predicted = _predict_edge(H, k, assigned, grad.height, min_stripe_px)
        if predicted is None:
            assigned.skipped.append(k)
            continue
        (a, b), uc, vc, gap = predicted
        result = measure_edge(grad.gy, assigned.sides, (a, b), edge_sign(ribbon, k), 0.4 * gap, 0.5 * grad.threshold)
        if result is None or abs((result[0] + result[1] * uc) - vc) > 0.35 * gap:
            assigned.skipped.append(k)
            continue
        assigned.accept(k, result)


def _predict_edge(
    H: np.ndarray, k: int, assigned: _Assigned, height: int, min_stripe_px: float
) -> tuple[tuple[float, float], float, float, float] | None:
    """Edge ``k`` predicted through ``H``: its line ``(a, b)``, centre column and row, and the height of
    the thinner stripe beside it, px; None where it cannot be resolved or lies off the image."""
    edges_y, n_edges = assigned.edges_y, len(assigned.edges_y)
    xs = np.array([assigned.x_left, assigned.x_right])
    ks = np.arange(max(0, k - 1), min(n_edges, k + 2))
    uu, vv = project(H, np.repeat(xs[None], len(ks), 0), np.repeat(edges_y[ks][:, None], 2, 1))
    if not np.all(np.isfinite(vv)):
        return None
    i = list(ks).index(k)
    vc = 0.5 * (vv[:, 0] + vv[:, 1])
    gaps = []
    if i > 0:
        gaps.append(vc[i - 1] - vc[i])
    if i + 1 < len(ks):
        gaps.append(vc[i] - vc[i + 1])
    gap = min(gaps) if gaps else 3.0
    if k == n_edges - 1:  # far end: only the last stripe lies beside it
        gap = vc[i - 1] - vc[i]
    if gap < min_stripe_px:
        return None
    if vc[i] < 1 or vc[i] > height - 2:
        return None
    b = (vv[i, 1] - vv[i, 0]) / (uu[i, 1] - uu[i, 0]) if uu[i, 1] != uu[i, 0] else 0.0
    a = vv[i, 0] - b * uu[i, 0]
    return (a, b), 0.5 * (uu[i, 0] + uu[i, 1]), vc[i], gap
