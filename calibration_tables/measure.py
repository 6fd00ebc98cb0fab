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
from service.core.errors import CalibrationError

log = logging.getLogger(__name__)


class _NotRibbon(CalibrationError):
    """A candidate chain that is not the ribbon (the next candidate is tried)."""


# Edges needed in one image: 4 bootstrap the homography, more make it robust.
MIN_EDGES = 6
BOOTSTRAP_EDGES = 5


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
    homography : ndarray (3, 3)
        This image's floor→image fit.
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
            if w < 4 or area < 0.6 * w:
                continue
            vv, uu = np.nonzero(labels[y : y + h, x : x + w] == i)
            uu = uu + x
            vv = vv + y
            strength = mag[vv, uu]
            # Split where the edge strength changes by 2x (a stripe edge running into a floor line).
            col_strength = np.zeros(w)
            np.maximum.at(col_strength, uu - x, strength)
            if w >= 3:  # a single noisy column must not join or split runs
                col_strength = np.maximum(col_strength, 0)
                padded = np.concatenate([[col_strength[0]], col_strength, [col_strength[-1]]])
                col_strength = np.where(
                    col_strength > 0, np.median(np.stack([padded[:-2], padded[1:-1], padded[2:]]), axis=0), 0
                )
            strong = col_strength >= 0.5 * col_strength.max()
            runs = np.flatnonzero(np.diff(np.concatenate([[False], strong, [False]]).astype(int)))
            weak = ~strong & (col_strength > 0)
            runs_weak = np.flatnonzero(np.diff(np.concatenate([[False], weak, [False]]).astype(int)))
            for r0, r1 in list(zip(runs[::2], runs[1::2])) + list(zip(runs_weak[::2], runs_weak[1::2])):
                if r1 - r0 < 4:
                    continue
                sel = (uu - x >= r0) & (uu - x < r1)
                us, vs_ = uu[sel].astype(float), vv[sel].astype(float)
                if np.ptp(us) == 0 or np.ptp(vs_) > 0.35 * (r1 - r0) + 3:
                    continue
                b, a = np.polyfit(us, vs_, 1)
                segments.append(
                    _Segment(sign, float(us.min()), float(us.max()), float(a), float(b), float(strength[sel].mean()))
                )
    return _merge_collinear(segments)


def _merge_collinear(segments: list[_Segment]) -> list[_Segment]:
    """Join same-sign segments that continue each other (an edge broken by texture or noise)."""
    out: list[_Segment] = []
    ends: dict[tuple[int, int], list[int]] = {}  # (sign, row of the right end) -> indices into out
    for s in sorted(segments, key=lambda s: s.u0):
        v0 = s.v_at(s.u0)
        target = None
        for row in (int(round(v0)) - 1, int(round(v0)), int(round(v0)) + 1):
            for idx in ends.get((s.sign, row), []):
                t = out[idx]
                if (
                    s.u1 - 1 >= t.u1
                    and s.u0 - t.u1 <= 3.5
                    and s.u0 > t.u1 - 1
                    and abs(t.v_at(t.u1) - v0) <= 1.2
                    and abs(s.b - t.b) <= 0.15
                ):
                    target = idx
                    break
            if target is not None:
                break
        if target is None:
            out.append(s)
            ends.setdefault((s.sign, int(round(s.v_at(s.u1)))), []).append(len(out) - 1)
            continue
        t = out[target]
        key = (t.sign, int(round(t.v_at(t.u1))))
        ends[key].remove(target)
        uu = np.array([t.u0, t.u1, s.u0, s.u1])
        vv = np.array([t.v_at(t.u0), t.v_at(t.u1), s.v_at(s.u0), s.v_at(s.u1)])
        b, a = np.polyfit(uu, vv, 1)
        merged = _Segment(
            s.sign,
            t.u0,
            s.u1,
            float(a),
            float(b),
            (t.strength * t.length + s.strength * s.length) / (t.length + s.length),
        )
        out[target] = merged
        ends.setdefault((merged.sign, int(round(merged.v_at(merged.u1)))), []).append(target)
    return out


def _chains(segments: list[_Segment]) -> list[list[_Segment]]:
    """Chains of segments going up the image: alternating polarity, ends moving smoothly.

    The strongest chain (largest summed edge strength) comes first: a path through a DAG whose links
    join a segment to one above it with the opposite sign, overlapping columns, similar length and
    ends that continue straight side lines; the ribbon's stack of black/white edges wins.
    """
    if not segments:
        return []
    order = sorted(segments, key=lambda s: s.v_at(s.uc))  # top first
    n = len(order)
    sign = np.array([s.sign for s in order])
    u0 = np.array([s.u0 for s in order])
    u1 = np.array([s.u1 for s in order])
    a = np.array([s.a for s in order])
    b = np.array([s.b for s in order])
    length = u1 - u0 + 1.0
    vc = a + b * 0.5 * (u0 + u1)
    strength = np.array([s.strength for s in order])
    best = strength.copy()  # total edge strength of the best chain from each segment upward
    link = np.full(n, -1)
    cost = np.zeros(n)
    max_gap = np.maximum(6.0, 0.8 * length)
    for i in range(n):  # i lower than every candidate j < i (sorted top first)
        lo = int(np.searchsorted(vc, vc[i] - max_gap[i] - 3.0))
        if lo >= i:
            continue
        j = np.arange(lo, i)
        u_mid = 0.5 * (np.maximum(u0[i], u0[j]) + np.minimum(u1[i], u1[j]))
        gap = (a[i] + b[i] * u_mid) - (a[j] + b[j] * u_mid)
        overlap = np.minimum(u1[i], u1[j]) - np.maximum(u0[i], u0[j]) + 1.0
        ok = (
            (sign[j] != sign[i])
            & (gap >= 1.0)
            & (gap <= max_gap[i])
            & (overlap >= 0.6 * np.minimum(length[i], length[j]))
            & (np.abs(u0[j] - u0[i]) <= 2.5 + 2.0 * gap)
            & (np.abs(u1[j] - u1[i]) <= 2.5 + 2.0 * gap)
            & (length[j] <= length[i] + 3.0 + 0.2 * gap)
            & (length[j] >= 0.7 * length[i] - 2.0)
        )
        if not ok.any():
            continue
        cand = j[ok]
        # The strongest chain (the ribbon's black/white edges outweigh floor texture), then the tightest.
        score = best[cand] * 1000.0 - (cost[cand] + gap[ok])
        k = int(np.argmax(score))
        best[i] = best[cand[k]] + strength[i]
        link[i] = cand[k]
        cost[i] = cost[cand[k]] + gap[ok][k]
    chains = []
    used = np.zeros(n, bool)
    for i in sorted(range(n), key=lambda i: (-best[i], -vc[i])):
        if used[i]:
            continue
        chain, j = [], i
        while j >= 0 and not used[j]:
            chain.append(order[j])
            used[j] = True
            j = int(link[j])
        chains.append(chain)
    return chains


def _coarse_sides(chain: list[_Segment]) -> np.ndarray:
    """Side lines ``u = c + d v`` through the chain's segment ends (robust)."""
    vl = np.array([s.v_at(s.u0) for s in chain])
    vr = np.array([s.v_at(s.u1) for s in chain])
    left = _robust_line(vl, np.array([s.u0 - 0.5 for s in chain]))[:2]
    right = _robust_line(vr, np.array([s.u1 + 0.5 for s in chain]))[:2]
    return np.array([left, right])


def _trim_bottom(chain: list[_Segment]) -> list[_Segment]:
    """Drop segments below the ribbon (floor edges that happened to link) whose ends miss its sides."""
    while len(chain) >= 5:
        sides = _coarse_sides(chain[1:])
        s = chain[0]
        tol = 2.5 + 0.15 * s.length
        off_l = abs(s.u0 - 0.5 - _side_u(sides[0], s.v_at(s.u0)))
        off_r = abs(s.u1 + 0.5 - _side_u(sides[1], s.v_at(s.u1)))
        if max(off_l, off_r) <= tol:
            break
        chain = chain[1:]
    return chain


# ---------------------------------------------------------------------------------------------
# Sub-pixel measurement
# ---------------------------------------------------------------------------------------------


def _subpixel(values: np.ndarray, i: int) -> float:
    """Offset (−0.5..0.5) of a peak at ``i`` of positive ``values`` (Gaussian fit, parabola fallback)."""
    left, centre, right = values[i - 1], values[i], values[i + 1]
    if left > 0 and centre > 0 and right > 0:
        ll, lc, lr = np.log(left), np.log(centre), np.log(right)
        den = ll - 2 * lc + lr
        if den < 0:
            return float(np.clip(0.5 * (ll - lr) / den, -0.5, 0.5))
    den = left - 2 * centre + right
    if den < 0:
        return float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))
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
    return float(a), float(b), float(np.sqrt(np.mean(res**2))) if keep.any() else np.inf, keep


def _side_u(side: np.ndarray, v):
    return side[0] + side[1] * v


def _measure_edge(
    gy: np.ndarray, sides: np.ndarray, line_ab: tuple[float, float], sign: int, radius: float, threshold: float
) -> tuple[float, float, int, float] | None:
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
        profile = sign * gy[lo - 1 : hi + 2, u]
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


def _measure_sides(
    gx: np.ndarray, coarse: np.ndarray, v_lo: float, v_hi: float, rows: np.ndarray | None = None
) -> np.ndarray | None:
    """Refine both side lines ``u = c + d v`` from per-row sub-pixel |∂I/∂u| peaks near the coarse lines.

    ``rows``: the image rows to use (default every row from v_lo to v_hi); rows inside stripes, away
    from the transverse edges, give clean steps.
    """
    h, w = gx.shape
    if rows is None:
        rows = np.arange(max(1, int(np.ceil(v_lo))), min(h - 1, int(np.floor(v_hi)) + 1))
    rows = rows[(rows >= 1) & (rows <= h - 2)]
    out = np.zeros((2, 2))
    for s in range(2):
        # Per row, the strongest rising and the strongest falling step near the coarse line: white
        # and black stripes meet the floor with opposite polarity.
        groups = {1: ([], [], []), -1: ([], [], [])}
        for v in rows:
            u_pred = _side_u(coarse[s], v)
            lo, hi = int(np.floor(u_pred - 3)), int(np.ceil(u_pred + 3))
            if lo < 1 or hi > w - 2:
                continue
            for sign in (1, -1):
                seg = np.maximum(sign * gx[v, lo - 1 : hi + 2], 0.0)
                i = int(np.argmax(seg[1:-1]))
                if seg[i + 1] <= 0:
                    continue
                us, vs, st = groups[sign]
                us.append(lo + i + _subpixel(seg, i + 1))
                vs.append(float(v))
                st.append(float(seg[i + 1]))
        fits = []
        for sign, (us, vs, st) in groups.items():
            if len(us) < 6:
                continue
            us, vs, st = np.array(us), np.array(vs), np.array(st)
            good = st >= 0.5 * np.percentile(st, 90)
            if good.sum() < 6:
                continue
            c, d, rms, keep = _robust_line(vs[good], us[good])
            fits.append({"c": c, "d": d, "strength": float(np.mean(st[good][keep])), "v": vs[good]})
        if not fits:
            return None
        # A floor feature beside the ribbon (a joint, a shadow) biases the weaker step: when the two
        # polarities disagree, keep the stronger (higher-contrast) one; else average them.
        best = max(fits, key=lambda f: f["strength"])
        if len(fits) == 2:
            span = np.array([min(f["v"].min() for f in fits), max(f["v"].max() for f in fits)])
            lines = [f["c"] + f["d"] * span for f in fits]
            if np.max(np.abs(lines[0] - lines[1])) <= 0.3:
                wsum = sum(f["strength"] for f in fits)
                out[s] = (
                    sum(f["c"] * f["strength"] for f in fits) / wsum,
                    sum(f["d"] * f["strength"] for f in fits) / wsum,
                )
                continue
        out[s] = (best["c"], best["d"])
    return out


def _centre_profile(
    gy: np.ndarray,
    sides: np.ndarray,
    slope: float,
    v_lo: float,
    v_hi: float,
    *,
    fraction: float = 0.6,
    samples: int = 9,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean ∂I/∂v along the ribbon's central band, following the edges' tilt ``slope`` (dv/du).

    Returns rows (px, the row at the ribbon's centre line) and the profile values.
    """
    h, w = gy.shape
    rows = np.arange(max(1, int(np.floor(v_lo))), min(h - 2, int(np.ceil(v_hi))) + 1, dtype=np.float64)
    ul, ur = _side_u(sides[0], rows), _side_u(sides[1], rows)
    uc, half = 0.5 * (ul + ur), 0.5 * fraction * (ur - ul)
    offsets = np.linspace(-1.0, 1.0, samples)
    map_x = (uc[:, None] + offsets[None, :] * half[:, None]).astype(np.float32)
    map_y = (rows[:, None] + slope * (map_x - uc[:, None])).astype(np.float32)
    sampled = cv2.remap(gy, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    if not sampled.size:
        return rows, np.zeros(0)
    with np.errstate(invalid="ignore"):
        counts = np.isfinite(sampled).sum(axis=1)
        sums = np.nansum(sampled, axis=1)
    return rows, np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def _profile_peaks(rows: np.ndarray, profile: np.ndarray, threshold: float) -> list[tuple[float, int]]:
    """Sub-pixel local extrema of ``|profile| ≥ threshold``, top to bottom, as (row, sign)."""
    p = np.nan_to_num(profile)
    mag = np.abs(p)
    out = []
    for i in range(1, len(p) - 1):
        if mag[i] >= threshold and mag[i] >= mag[i - 1] and mag[i] > mag[i + 1]:
            out.append((float(rows[i] + _subpixel(mag, i)), int(np.sign(p[i]))))
    return out


def _profile_edges(
    rows: np.ndarray, profile: np.ndarray, v_near: float, first_sign: int, threshold: float, count: int
) -> list[tuple[float, int]]:
    """The first ``count`` alternating-sign edges of the profile going up from ``v_near`` (row, sign)."""
    p = np.nan_to_num(profile)
    mag = np.abs(p)
    peaks = [i for i in range(1, len(p) - 1) if mag[i] >= threshold and mag[i] >= mag[i - 1] and mag[i] > mag[i + 1]]
    found: list[tuple[float, int]] = []
    expected = first_sign
    for i in sorted(peaks, key=lambda i: -rows[i]):
        v = rows[i] + _subpixel(mag, i)
        if not found:
            if abs(v - v_near) > 2.5 or np.sign(p[i]) != first_sign:
                continue
        elif v >= found[-1][0] - 0.8:
            continue
        if np.sign(p[i]) != expected:
            break  # a missed edge: stop rather than count wrongly
        found.append((v, int(expected)))
        expected = -expected
        if len(found) == count:
            break
    return found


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


def measure_ribbon(
    image: np.ndarray,
    spec: RibbonSpec,
    *,
    layout: RibbonLayout = RibbonLayout(),
    source: str = "image",
    min_stripe_px: float = 1.8,
) -> RibbonMeasurement:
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

    def locate(chain: list[_Segment]):
        """Sides, edge tilt, first edges and near end of the ribbon along one chain."""
        chain = _trim_bottom(chain)

        # Coarse side lines from the segment ends; the edges' tilt from the near segments.
        coarse = _coarse_sides(chain)
        slope = float(np.median([seg.b for seg in chain[:8]]))
        v_top = min(seg.v_at(seg.uc) for seg in chain)
        v_bottom = chain[0].v_at(chain[0].uc)
        # Sides from the rows inside stripes (no transverse edge within a pixel: clean side steps).
        c_rows, c_prof = _centre_profile(gy, coarse, slope, v_top, v_bottom)
        quiet = np.abs(np.nan_to_num(c_prof)) < 0.3 * threshold
        quiet &= np.concatenate([[False], quiet[:-1]]) & np.concatenate([quiet[1:], [False]])
        interior = c_rows[quiet].astype(int)
        sides = _measure_sides(gx, coarse, v_top, v_bottom, rows=interior) if len(interior) >= 12 else None
        if sides is None:  # thin stripes: few quiet rows; use every row
            sides = _measure_sides(gx, coarse, v_top, v_bottom)
        if sides is None:
            raise _NotRibbon(f"{source}: the ribbon's long sides could not be measured (ribbon at the image border?)")

        def band_level(v_lo: float, v_hi: float) -> float:
            """Median grey of the ribbon's central band strictly between rows v_lo < v_hi."""
            vals = []
            for v in range(int(np.ceil(v_lo + 1.0)), int(np.floor(v_hi - 1.0)) + 1):
                ul, ur = _side_u(sides[0], v), _side_u(sides[1], v)
                inset = max(1.5, 0.15 * (ur - ul))
                a, b = int(np.ceil(ul + inset)), int(np.floor(ur - inset))
                if 0 <= v < h and b >= a:
                    vals.extend(grey[v, max(a, 0) : min(b, w - 1) + 1].tolist())
            if not vals and v_hi - v_lo >= 1.8:  # a thin stripe: its middle row
                v = int(round(0.5 * (v_lo + v_hi)))
                ul, ur = _side_u(sides[0], v), _side_u(sides[1], v)
                inset = max(1.5, 0.15 * (ur - ul))
                a, b = int(np.ceil(ul + inset)), int(np.floor(ur - inset))
                if 0 <= v < h and b >= a:
                    vals.extend(grey[v, max(a, 0) : min(b, w - 1) + 1].tolist())
            return float(np.median(vals)) if vals else np.nan

        # The profile along the ribbon's centre, from its far part down to the image bottom.
        prof_rows, profile = _centre_profile(gy, sides, slope, v_top, h - 2)
        peaks = _profile_peaks(prof_rows, profile, 0.4 * threshold)
        if len(peaks) < 3:
            raise _NotRibbon(f"{source}: too few stripe edges found ({len(peaks)}; need at least {MIN_EDGES})")
        # Stripe levels from the chain's tall stripes.
        chain_v = np.array([seg.v_at(seg.uc) for seg in chain])
        band = []  # the central band's pixels above the chain's two lowest edges (which may be floor)
        for v in range(int(np.ceil(v_top)), int(np.floor(chain_v[min(2, len(chain) - 1)])) + 1):
            ul, ur = _side_u(sides[0], v), _side_u(sides[1], v)
            inset = max(1.5, 0.15 * (ur - ul))
            a, b = int(np.ceil(ul + inset)), int(np.floor(ur - inset))
            if 0 <= v < h and b >= a:
                band.extend(grey[v, max(a, 0) : min(b, w - 1) + 1].tolist())
        if len(band) < 20:
            raise _NotRibbon(f"{source}: too few stripe edges found (the ribbon is too small in the image)")
        white, black = float(np.percentile(band, 95)), float(np.percentile(band, 5))
        contrast = white - black
        # The floor beside the ribbon over the same rows: black/white stripes must stand out from it.
        beside = []
        for v in range(int(np.ceil(v_top)), int(np.floor(chain_v[min(2, len(chain) - 1)])) + 1):
            ul, ur = _side_u(sides[0], v), _side_u(sides[1], v)
            wpx = max(3.0, ur - ul)
            for a, b in ((ul - 1.5 - wpx, ul - 1.5), (ur + 1.5, ur + 1.5 + wpx)):
                a, b = int(np.ceil(max(a, 0))), int(np.floor(min(b, w - 1)))
                if 0 <= v < h and b >= a:
                    beside.extend(grey[v, a : b + 1].tolist())
        floor_contrast = float(np.percentile(beside, 95) - np.percentile(beside, 5)) if len(beside) >= 20 else 0.0
        if contrast < 20 or contrast < 1.5 * floor_contrast:
            raise _NotRibbon(
                f"{source}: too few stripe edges found (no black and white ribbon standing out from the floor: "
                f"contrast {contrast:.0f} against the floor's {floor_contrast:.0f} grey levels)"
            )

        gx_abs = np.abs(gx)

        def side_strength(v_lo: float, v_hi: float) -> float:
            """Weaker side's mean |∂I/∂u| on the side lines between rows v_lo < v_hi (ribbon vs floor edge)."""
            vs = np.arange(int(np.ceil(v_lo + 0.5)), int(np.floor(v_hi - 0.5)) + 1)
            vs = vs[(vs >= 0) & (vs < h)]
            if len(vs) == 0:
                return np.nan
            means = []
            for side in sides:
                us = _side_u(side, vs)
                ui = np.clip(np.rint(us).astype(int), 1, w - 2)
                vals = np.max(np.stack([gx_abs[vs, ui - 1], gx_abs[vs, ui], gx_abs[vs, ui + 1]]), axis=0)
                means.append(float(np.mean(vals)))
            return min(means)

        def colour_of(level: float) -> str | None:
            if np.isfinite(level) and abs(level - white) < 0.3 * contrast:
                return "white"
            if np.isfinite(level) and abs(level - black) < 0.3 * contrast:
                return "black"
            return None

        # Walk down from a tall stripe of the chain through alternating, consistently coloured stripes:
        # the near end is the last edge above something that is not the next stripe.
        # Start at the chain's lowest edge (floor segments below the ribbon were trimmed off).
        pv = np.array([p[0] for p in peaks])
        cur = int(np.argmin(np.abs(pv - chain_v[0])))
        if abs(pv[cur] - chain_v[0]) > 2.5:
            raise _NotRibbon(f"{source}: too few stripe edges found (the stripe edges are not sharp)")
        # Side-edge strength of the ribbon's stripes just above the start, per colour.
        reference: dict[str, float] = {}
        for j in (cur - 1, cur - 2):
            if j >= 0:
                c = colour_of(band_level(pv[j], pv[j + 1]))
                if c is not None:
                    reference.setdefault(c, side_strength(pv[j], pv[j + 1]))
        prev_gap = pv[cur] - pv[cur - 1] if cur >= 1 else None
        while cur + 1 < len(peaks):
            nxt = cur + 1  # peaks sorted top to bottom
            gap = pv[nxt] - pv[cur]
            colour = colour_of(band_level(pv[cur], pv[nxt]))
            if peaks[nxt][1] == peaks[cur][1] or colour is None:
                break
            if colour not in reference or not side_strength(pv[cur], pv[nxt]) >= 0.4 * reference[colour]:
                break  # no ribbon side beside this "stripe" (as strong as beside the stripes above): floor
            if (peaks[cur][1] > 0) != (colour == "white"):  # brighter below the edge ⇔ white below
                break
            if prev_gap is not None and gap > 3.0 * prev_gap + 2.0:
                break
            prev_gap = gap
            cur = nxt
        v_near, near_sign = peaks[cur][0], peaks[cur][1]
        above = [p for p in peaks if p[0] < v_near - 0.8]
        first_height = v_near - above[-1][0] if above else 0.0
        first_colour = colour_of(band_level(above[-1][0], v_near)) if above else None
        # A ribbon shows a run of alternating black/white stripes above its near end; floor texture does not.
        confirmed, expected = 1, ("black" if first_colour == "white" else "white")
        for j in range(len(above) - 1, 0, -1):  # the stripes above the first one, nearest first
            c = colour_of(band_level(above[j - 1][0], above[j][0]))
            if c is None or c != expected or above[j][1] == above[j - 1][1]:
                break
            confirmed += 1
            expected = "black" if c == "white" else "white"
        if first_colour is None or confirmed < 3:
            raise _NotRibbon(
                f"{source}: too few stripe edges found (no run of black and white stripes; need at least "
                f"{MIN_EDGES} edges): is the ribbon in view, lit and in focus?"
            )
        if near_sign != edge_sign(spec, 0) or first_colour != spec.first:
            raise CalibrationError(
                f"{source}: near end of the ribbon not in view: the nearest stripe found (row {v_near:.0f}) is "
                f"{first_colour}, but the ribbon file says the first stripe is {spec.first}; "
                f"lay the ribbon so that its near end is visible, or check 'first'"
            )
        rows_below = (h - 1) - v_near
        if rows_below < 3:
            raise CalibrationError(
                f"{source}: near end of the ribbon not in view: the ribbon runs off the bottom of the image "
                f"(row {v_near:.1f} of {h}); tilt the camera down or lay the ribbon farther away and set start_cm"
            )
        below_colour = colour_of(band_level(v_near, min(h - 1.0, v_near + 2.5 + max(3.0, first_height))))
        if below_colour == spec.colour(1) and rows_below < 1.2 * first_height + 2:
            raise CalibrationError(
                f"{source}: near end of the ribbon not in view: below the nearest edge found (row {v_near:.1f}) the "
                f"image shows another {below_colour} stripe running off the bottom; lay the ribbon so that its "
                f"near end is visible"
            )
        first = _profile_edges(prof_rows, profile, v_near, edge_sign(spec, 0), 0.4 * threshold, BOOTSTRAP_EDGES)
        if len(first) < 3:
            raise CalibrationError(
                f"{source}: too few stripe edges found near the near end ({len(first)}; need at least {MIN_EDGES})"
            )
        uc_near = 0.5 * (_side_u(sides[0], v_near) + _side_u(sides[1], v_near))
        return sides, slope, first, v_near, uc_near

    # The strongest chains first: the first that proves to be a black/white ribbon is used.
    not_ribbon: CalibrationError | None = None
    for candidate in chains[:6]:
        try:
            sides, slope, first, v_near, uc_near = locate(candidate)
            break
        except _NotRibbon as exc:
            not_ribbon = not_ribbon or exc
    else:
        raise CalibrationError(str(not_ribbon)) from None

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

    # Bootstrap: the first edges as found on the profile, measured column by column.
    skipped: list[int] = []
    for k, (v_k, _) in enumerate(first):
        gaps = [abs(v_k - first[j][0]) for j in (k - 1, k + 1) if 0 <= j < len(first)]
        a_k = v_k - slope * uc_near
        result = _measure_edge(gy, sides, (a_k, slope), edge_sign(spec, k), 0.4 * min(gaps), 0.5 * threshold)
        if result is None:  # e.g. a near end of low contrast against the floor: skipped, not miscounted
            skipped.append(k)
            continue
        accept(k, result)
    if len(rows) < 3:
        raise CalibrationError(
            f"{source}: too few stripe edges found near the near end ({len(rows)}; need at least {MIN_EDGES})"
        )

    # Sequence-driven assignment: predict each edge with the current homography.
    next_k = len(first)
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
    H = _fit_h(np.array(floor_pts), np.array(image_pts))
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
