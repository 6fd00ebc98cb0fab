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

from calibration_tables.ribbon import RibbonSpec
from service.errors import CalibrationError

log = logging.getLogger(__name__)

# Edges needed in one image: 4 bootstrap the homography, more make it robust.
MIN_EDGES = 6
BOOTSTRAP_EDGES = 4


@dataclass(frozen=True)
class RibbonLayout:
    """Where one image's ribbon lies on the floor (world frame: X right, Y forward, cm).

    Attributes
    ----------
    offset_cm : float
        Lateral position of the ribbon's centre line, cm (+ right of the robot's heading).
    start_cm : float
        Forward distance of its near end from the camera's foot point, cm.
    """

    offset_cm: float = 0.0
    start_cm: float | None = None  # None: the ribbon file's start_cm


@dataclass
class RibbonMeasurement:
    """The raw measurements of one image.

    Attributes
    ----------
    source : str
        Image name (for messages).
    layout_offset_cm, start_cm : float
        Where the ribbon lay, cm.
    edges : ndarray, shape (M, 8)
        Per assigned edge: ``k, Y_cm, a, b, v_centre, width_px, n_columns, rms_px`` with the edge
        line ``v = a + b·u`` and the ribbon's pixel width along that line.
    sides : ndarray, shape (2, 2)
        Left and right side lines ``u = c + d·v`` (left = smaller X on the floor).
    corners_floor : ndarray, shape (2M, 2)
        ``(X, Y)`` cm of the corners; ``corners_image`` ``(u, v)`` px of the same corners.
    skipped : list of int
        Edge indices skipped (not resolvable or not found).
    """

    source: str
    layout_offset_cm: float
    start_cm: float
    edges: np.ndarray
    sides: np.ndarray
    corners_floor: np.ndarray
    corners_image: np.ndarray
    skipped: list[int] = field(default_factory=list)
    homography: np.ndarray | None = None


def _grey(image: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValueError(f"{name}: expected a uint8 image array, got {getattr(image, 'dtype', type(image))}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    if image.ndim == 2:
        return image.astype(np.float32)
    raise ValueError(f"{name}: expected an H×W or H×W×3 image, got shape {image.shape}")


def edge_sign(spec: RibbonSpec, k: int) -> int:
    """Sign of dI/dv (v = row, down) at stripe edge ``k``: +1 when the side nearer the camera is brighter."""
    n = len(spec.stripes_cm)
    if k < n:  # above the edge (farther) lies stripe k
        return -1 if spec.colour(k) == "white" else 1
    return 1 if spec.colour(n - 1) == "white" else -1  # far end: last stripe below, floor above


# ---------------------------------------------------------------------------------------------
# Coarse localisation: horizontal edge segments stacked with alternating polarity
# ---------------------------------------------------------------------------------------------


@dataclass
class _Segment:
    sign: int
    u0: float
    u1: float
    a: float  # v = a + b u
    b: float
    strength: float

    def v_at(self, u):
        return self.a + self.b * u

    @property
    def uc(self) -> float:
        return 0.5 * (self.u0 + self.u1)

    @property
    def length(self) -> float:
        return self.u1 - self.u0 + 1.0


def _segments(gy: np.ndarray, gx: np.ndarray, threshold: float) -> list[_Segment]:
    mag = np.abs(gy)
    up = np.zeros_like(mag)
    down = np.zeros_like(mag)
    up[1:] = mag[:-1]
    down[:-1] = mag[1:]
    peak = (mag >= threshold) & (mag >= up) & (mag > down) & (mag > 0.7 * np.abs(gx))
    segments = []
    for sign in (1, -1):
        mask = (peak & (np.sign(gy) == sign)).astype(np.uint8)
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for i in range(1, count):
            x, y, w, h, area = stats[i]
            if w < 4 or h > 0.35 * w + 3 or area < 0.6 * w:
                continue
            vv, uu = np.nonzero(labels[y:y + h, x:x + w] == i)
            uu = uu + x
            vv = vv + y
            if np.ptp(uu) == 0:
                continue
            b, a = np.polyfit(uu.astype(float), vv.astype(float), 1)
            segments.append(_Segment(sign, float(uu.min()), float(uu.max()), float(a), float(b),
                                     float(mag[vv, uu].mean())))
    return segments


def _chains(segments: list[_Segment]) -> list[list[_Segment]]:
    """Chains of segments going up the image with alternating polarity and overlapping columns."""
    order = sorted(segments, key=lambda s: -s.v_at(s.uc))
    n = len(order)
    nxt = [-1] * n
    for i, s in enumerate(order):
        vi = s.v_at(s.uc)
        best, best_gap = -1, np.inf
        for j in range(i + 1, n):
            t = order[j]
            if t.sign == s.sign:
                continue
            overlap = min(s.u1, t.u1) - max(s.u0, t.u0) + 1.0
            if overlap < 0.5 * min(s.length, t.length):
                continue
            if not 0.45 * s.length <= t.length <= 1.25 * s.length + 2:
                continue
            u_mid = 0.5 * (max(s.u0, t.u0) + min(s.u1, t.u1))
            gap = s.v_at(u_mid) - t.v_at(u_mid)
            if gap < 1.0 or gap > max(6.0, 0.6 * s.length):
                continue
            if gap < best_gap:
                best, best_gap = j, gap
        nxt[i] = best
    # Longest chain from each segment (segments are sorted bottom-up, links go up).
    length = [1] * n
    for i in range(n - 1, -1, -1):
        if nxt[i] >= 0:
            length[i] = 1 + length[nxt[i]]
    chains = []
    used = set()
    for i in sorted(range(n), key=lambda i: (-length[i], -order[i].v_at(order[i].uc))):
        if i in used:
            continue
        chain, j = [], i
        while j >= 0 and j not in used:
            chain.append(order[j])
            used.add(j)
            j = nxt[j]
        chains.append(chain)
    return chains


# ---------------------------------------------------------------------------------------------
# Sub-pixel measurement
# ---------------------------------------------------------------------------------------------


def _subpixel(values: np.ndarray, i: int) -> float:
    """Offset (−0.5..0.5) of a peak at ``i`` of positive ``values`` (Gaussian fit, parabola fallback)."""
    l, c, r = values[i - 1], values[i], values[i + 1]
    if l > 0 and c > 0 and r > 0:
        ll, lc, lr = np.log(l), np.log(c), np.log(r)
        den = ll - 2 * lc + lr
        if den < 0:
            return float(np.clip(0.5 * (ll - lr) / den, -0.5, 0.5))
    den = l - 2 * c + r
    if den < 0:
        return float(np.clip(0.5 * (l - r) / den, -0.5, 0.5))
    return 0.0


def _robust_line(x: np.ndarray, y: np.ndarray, *, iterations: int = 3) -> tuple[float, float, float, np.ndarray]:
    """Fit ``y = a + b x`` rejecting outliers (3 robust sigma); returns a, b, rms, inlier mask."""
    keep = np.ones(len(x), bool)
    a = b = 0.0
    for _ in range(iterations):
        if keep.sum() < 2:
            break
        b, a = np.polyfit(x[keep], y[keep], 1)
        res = y - (a + b * x)
        sigma = 1.4826 * np.median(np.abs(res[keep])) + 0.05
        new = np.abs(res) <= 3.0 * sigma
        if new.sum() < 2 or np.array_equal(new, keep):
            keep = new if new.sum() >= 2 else keep
            break
        keep = new
    res = y[keep] - (a + b * x[keep])
    return float(a), float(b), float(np.sqrt(np.mean(res ** 2))) if keep.any() else np.inf, keep


def _side_u(side: np.ndarray, v):
    return side[0] + side[1] * v


def _measure_edge(gy: np.ndarray, sides: np.ndarray, line_ab: tuple[float, float], sign: int,
                  radius: float, threshold: float) -> tuple[float, float, int, float] | None:
    """Sub-pixel edge line near the predicted line ``v = a + b u`` between the side lines."""
    h, w = gy.shape
    a0, b0 = line_ab
    # Columns strictly inside the ribbon along the predicted line.
    uc = 0.5 * (_side_u(sides[0], a0) + _side_u(sides[1], a0))
    vc = a0 + b0 * uc
    ul, ur = _side_u(sides[0], vc), _side_u(sides[1], vc)
    inset = max(1.5, 0.12 * (ur - ul))
    cols = np.arange(int(np.ceil(ul + inset)), int(np.floor(ur - inset)) + 1)
    cols = cols[(cols >= 0) & (cols < w)]
    if len(cols) < 3:
        return None
    us, vs = [], []
    r = max(0.8, radius)
    for u in cols:
        v_pred = a0 + b0 * u
        lo, hi = int(np.floor(v_pred - r)), int(np.ceil(v_pred + r))
        lo, hi = max(lo, 1), min(hi, h - 2)
        if hi < lo:
            continue
        profile = sign * gy[lo - 1:hi + 2, u]
        inner = profile[1:-1]
        i = int(np.argmax(inner))
        if inner[i] < threshold:
            continue
        off = _subpixel(profile, i + 1)
        v = lo + i + off
        if abs(v - v_pred) > r:
            continue
        us.append(float(u))
        vs.append(v)
    if len(us) < 3:
        return None
    a, b, rms, keep = _robust_line(np.array(us), np.array(vs))
    if keep.sum() < max(3, 0.5 * len(cols)):
        return None
    return a, b, int(keep.sum()), rms


def _measure_sides(gx: np.ndarray, coarse: np.ndarray, v_lo: float, v_hi: float) -> np.ndarray | None:
    """Refine both side lines ``u = c + d v`` from per-row sub-pixel |∂I/∂u| peaks near the coarse lines."""
    h, w = gx.shape
    mag = np.abs(gx)
    rows = np.arange(max(1, int(np.ceil(v_lo))), min(h - 1, int(np.floor(v_hi)) + 1))
    out = np.zeros((2, 2))
    for s in range(2):
        us, vs, strength = [], [], []
        for v in rows:
            u_pred = _side_u(coarse[s], v)
            lo, hi = int(np.floor(u_pred - 3)), int(np.ceil(u_pred + 3))
            if lo < 1 or hi > w - 2:
                continue
            seg = mag[v, lo - 1:hi + 2]
            i = int(np.argmax(seg[1:-1]))
            off = _subpixel(seg, i + 1)
            us.append(lo + i + off)
            vs.append(float(v))
            strength.append(seg[i + 1])
        if len(us) < 4:
            return None
        us, vs, strength = np.array(us), np.array(vs), np.array(strength)
        good = strength >= 0.35 * np.percentile(strength, 90)
        if good.sum() < 4:
            return None
        c, d, _, _ = _robust_line(vs[good], us[good])
        out[s] = (c, d)
    return out


def _fit_h(floor: np.ndarray, image: np.ndarray) -> np.ndarray:
    H, _ = cv2.findHomography(floor.astype(np.float64), image.astype(np.float64), 0)
    if H is None:
        raise np.linalg.LinAlgError("degenerate homography")
    return H / H[2, 2]


def project(H: np.ndarray, X, Y) -> tuple[np.ndarray, np.ndarray]:
    """Floor (X, Y) cm → image (u, v) px through the floor→image homography ``H``."""
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    w = H[2, 0] * X + H[2, 1] * Y + H[2, 2]
    return (H[0, 0] * X + H[0, 1] * Y + H[0, 2]) / w, (H[1, 0] * X + H[1, 1] * Y + H[1, 2]) / w


def _line_intersect_side(a: float, b: float, side: np.ndarray) -> tuple[float, float]:
    """Intersection of ``v = a + b u`` with ``u = c + d v``."""
    c, d = side
    v = (a + b * c) / (1.0 - b * d)
    return c + d * v, v


def measure_ribbon(image: np.ndarray, spec: RibbonSpec, *, layout: RibbonLayout = RibbonLayout(),
                   source: str = "image", min_stripe_px: float = 2.5) -> RibbonMeasurement:
    """Find and measure the ribbon's stripe edges in one image.

    Parameters
    ----------
    image : ndarray, H×W×3 (BGR) or H×W, uint8
        A rectified (undistorted) view of the ribbon, near end in view.
    spec : RibbonSpec
        The ribbon laid.
    layout : RibbonLayout
        Where it lay: lateral offset of its centre line and near-end distance, cm.
    source : str
        The image's name, used in error messages.
    min_stripe_px : float
        An edge is used only where both stripes beside it are at least this tall in the image, px
        (thinner stripes blur into their neighbours and bias the edge).

    Returns
    -------
    RibbonMeasurement

    Raises
    ------
    CalibrationError
        No ribbon found, near end not in view, or too few edges (message names ``source``).
    """
    grey = _grey(image, source)
    h, w = grey.shape
    start = spec.start_cm if layout.start_cm is None else float(layout.start_cm)
    edges_y = spec.edges_cm - spec.start_cm + start
    n_edges = len(edges_y)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    top = float(np.percentile(np.abs(gy), 99.9))
    threshold = max(6.0, 0.25 * top)

    segments = _segments(gy, gx, threshold)
    chains = [c for c in _chains(segments) if len(c) >= 3]
    if not chains:
        raise CalibrationError(
            f"{source}: too few stripe edges found (no run of ≥ 3 alternating stripe edges; need at least "
            f"{MIN_EDGES}): is the ribbon in view, lit and in focus?"
        )
    chain = chains[0]
    near = chain[0]
    v_near = near.v_at(near.uc)

    # Stripe levels from the first stripes' interiors (between chain segments).
    def band_level(seg_lo: _Segment, seg_hi: _Segment) -> float:
        u0, u1 = int(max(seg_lo.u0, seg_hi.u0)) + 1, int(min(seg_lo.u1, seg_hi.u1)) - 1
        vals = []
        for u in range(max(u0, 0), min(u1, w - 1) + 1):
            v0, v1 = seg_hi.v_at(u), seg_lo.v_at(u)
            lo, hi = int(np.ceil(v0 + 1.0)), int(np.floor(v1 - 1.0))
            if hi >= lo:
                vals.extend(grey[lo:hi + 1, u].tolist())
        return float(np.median(vals)) if vals else np.nan

    first_level = band_level(chain[0], chain[1])
    second_level = band_level(chain[1], chain[2])
    contrast = abs(first_level - second_level) if np.isfinite(first_level + second_level) else 0.0
    first_is_white = spec.first == "white"
    if near.sign != edge_sign(spec, 0) or (np.isfinite(contrast) and contrast > 0 and
                                             (first_level > second_level) != first_is_white):
        raise CalibrationError(
            f"{source}: near end of the ribbon not in view: the nearest stripe found (row {v_near:.0f}) is not "
            f"{spec.first} as the ribbon file says (first = \"{spec.first}\"); lay the ribbon so that its near end "
            f"is visible, or check 'first'"
        )
    # Below the near end there must be floor in view, not the next stripe of a longer ribbon.
    rows_below = (h - 1) - v_near
    first_height = v_near - chain[1].v_at(near.uc)
    if rows_below < 3:
        raise CalibrationError(
            f"{source}: near end of the ribbon not in view: the ribbon runs off the bottom of the image "
            f"(row {v_near:.1f} of {h}); tilt the camera down or lay the ribbon farther away and set start_cm"
        )
    u0, u1 = int(np.ceil(near.u0 + 1)), int(np.floor(near.u1 - 1))
    lo, hi = int(np.ceil(v_near + 1.5)), int(min(h - 1, np.floor(v_near + 1.5 + max(3.0, first_height))))
    below = grey[lo:hi + 1, max(u0, 0):min(u1, w - 1) + 1]
    below_level = float(np.median(below)) if below.size else np.nan
    opposite_level = second_level
    looks_like_stripe = (np.isfinite(below_level) and contrast > 0
                         and abs(below_level - opposite_level) < 0.25 * contrast)
    if looks_like_stripe and rows_below < 1.2 * first_height + 2:
        raise CalibrationError(
            f"{source}: near end of the ribbon not in view: below the nearest edge found (row {v_near:.1f}) the "
            f"image shows another {spec.colour(1)} stripe running off the bottom; lay the ribbon so that its "
            f"near end is visible"
        )

    # Coarse side lines from the segment ends, then sub-pixel refinement.
    vs = np.array([s.v_at(s.u0) for s in chain] + [s.v_at(s.u1) for s in chain])
    ends_l = np.array([s.u0 - 0.5 for s in chain])
    ends_r = np.array([s.u1 + 0.5 for s in chain])
    vl = vs[:len(chain)]
    vr = vs[len(chain):]
    coarse = np.array([_robust_line(vl, ends_l)[:2], _robust_line(vr, ends_r)[:2]])
    v_top = min(s.v_at(s.uc) for s in chain)
    sides = _measure_sides(gx, coarse, v_top, v_near)
    if sides is None:
        raise CalibrationError(f"{source}: the ribbon's long sides could not be measured (ribbon at the image border?)")

    floor_pts: list[tuple[float, float]] = []
    image_pts: list[tuple[float, float]] = []
    rows: list[list[float]] = []
    x_left = layout.offset_cm - spec.width_cm / 2.0
    x_right = layout.offset_cm + spec.width_cm / 2.0

    def accept(k: int, result) -> None:
        a, b, n, rms = result
        pl = _line_intersect_side(a, b, sides[0])
        pr = _line_intersect_side(a, b, sides[1])
        uc = 0.5 * (pl[0] + pr[0])
        floor_pts.extend([(x_left, edges_y[k]), (x_right, edges_y[k])])
        image_pts.extend([pl, pr])
        rows.append([k, edges_y[k], a, b, a + b * uc, float(np.hypot(pr[0] - pl[0], pr[1] - pl[1])), n, rms])

    # Bootstrap: the first edges are the chain's lowest segments (the near stripes are the tallest).
    skipped: list[int] = []
    for k in range(min(BOOTSTRAP_EDGES, len(chain))):
        seg = chain[k]
        gap = abs(seg.v_at(seg.uc) - chain[k + 1].v_at(seg.uc)) if k + 1 < len(chain) else 3.0
        if k > 0:
            gap = min(gap, abs(chain[k - 1].v_at(seg.uc) - seg.v_at(seg.uc)))
        result = _measure_edge(gy, sides, (seg.a, seg.b), edge_sign(spec, k), 0.4 * gap, 0.5 * threshold)
        if result is None:
            break
        accept(k, result)
    if len(rows) < 3:
        raise CalibrationError(
            f"{source}: too few stripe edges found near the near end ({len(rows)}; need at least {MIN_EDGES})"
        )

    # Sequence-driven assignment: predict each edge with the current homography.
    next_k = len(rows)
    H = None
    for k in range(next_k, n_edges):
        try:
            H = _fit_h(np.array(floor_pts), np.array(image_pts))
        except (np.linalg.LinAlgError, cv2.error):
            break
        xs = np.array([x_left, x_right])
        ks = np.arange(max(0, k - 1), min(n_edges, k + 2))
        uu, vv = project(H, np.repeat(xs[None], len(ks), 0), np.repeat(edges_y[ks][:, None], 2, 1))
        if not np.all(np.isfinite(vv)):
            skipped.append(k)
            continue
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
            skipped.append(k)
            continue
        if vc[i] < 1 or vc[i] > h - 2:
            skipped.append(k)
            continue
        b = (vv[i, 1] - vv[i, 0]) / (uu[i, 1] - uu[i, 0]) if uu[i, 1] != uu[i, 0] else 0.0
        a = vv[i, 0] - b * uu[i, 0]
        result = _measure_edge(gy, sides, (a, b), edge_sign(spec, k), 0.4 * gap, 0.5 * threshold)
        if result is None:
            skipped.append(k)
            continue
        uc = 0.5 * (uu[i, 0] + uu[i, 1])
        if abs((result[0] + result[1] * uc) - vc[i]) > 0.35 * gap:
            skipped.append(k)
            continue
        accept(k, result)

    if len(rows) < MIN_EDGES:
        raise CalibrationError(
            f"{source}: too few stripe edges found ({len(rows)}; need at least {MIN_EDGES}): is the ribbon "
            f"in focus and is the camera close enough to resolve its stripes?"
        )
    log.info("%s: %d edges assigned, %d skipped", source, len(rows), len(skipped))
    return RibbonMeasurement(
        source=source,
        layout_offset_cm=float(layout.offset_cm),
        start_cm=start,
        edges=np.array(rows, float),
        sides=sides,
        corners_floor=np.array(floor_pts, float),
        corners_image=np.array(image_pts, float),
        skipped=skipped,
        homography=H,
    )
