"""Sub-pixel measurement of the ribbon in the image: edge lines, side lines, the profile along the
ribbon's centre, and the line and homography geometry they need.

Conventions: ``u`` column, ``v`` row (down), pixel centres at integers. A transverse stripe edge is
the line ``v = a + b·u``; a side of the ribbon the line ``u = c + d·v`` (``side = (c, d)``).
"""

from __future__ import annotations

import cv2
import numpy as np


def subpixel_offset(values: np.ndarray, i: int) -> float:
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


def robust_line(x: np.ndarray, y: np.ndarray, *, iterations: int = 3) -> tuple[float, float, float, np.ndarray]:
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


def side_u(side: np.ndarray, v):
    """Column of the side line ``u = c + d·v`` at row(s) ``v``."""
    return side[0] + side[1] * v


def measure_edge(
    gy: np.ndarray, sides: np.ndarray, line_ab: tuple[float, float], sign: int, radius: float, threshold: float
) -> tuple[float, float, int, float] | None:
    """Sub-pixel edge line near the predicted line ``v = a + b u`` between the side lines."""
    h, w = gy.shape
    a0, b0 = line_ab
    # Columns strictly inside the ribbon along the predicted line.
    uc = 0.5 * (side_u(sides[0], a0) + side_u(sides[1], a0))
    vc = a0 + b0 * uc
    ul, ur = side_u(sides[0], vc), side_u(sides[1], vc)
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
        off = subpixel_offset(profile, i + 1)
        v = lo + i + off
        if abs(v - v_pred) > r:
            continue
        us.append(float(u))
        vs.append(v)
    if len(us) < 3:
        return None
    a, b, rms, keep = robust_line(np.array(us), np.array(vs))
    if keep.sum() < max(3, 0.5 * len(cols)):
        return None
    return a, b, int(keep.sum()), rms


def measure_sides(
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
            u_pred = side_u(coarse[s], v)
            lo, hi = int(np.floor(u_pred - 3)), int(np.ceil(u_pred + 3))
            if lo < 1 or hi > w - 2:
                continue
            for sign in (1, -1):
                seg = np.maximum(sign * gx[v, lo - 1 : hi + 2], 0.0)
                i = int(np.argmax(seg[1:-1]))
                if seg[i + 1] <= 0:
                    continue
                us, vs, st = groups[sign]
                us.append(lo + i + subpixel_offset(seg, i + 1))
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
            c, d, rms, keep = robust_line(vs[good], us[good])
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


def centre_profile(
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
    ul, ur = side_u(sides[0], rows), side_u(sides[1], rows)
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


def profile_peaks(rows: np.ndarray, profile: np.ndarray, threshold: float) -> list[tuple[float, int]]:
    """Sub-pixel local extrema of ``|profile| ≥ threshold``, top to bottom, as (row, sign)."""
    p = np.nan_to_num(profile)
    mag = np.abs(p)
    out = []
    for i in range(1, len(p) - 1):
        if mag[i] >= threshold and mag[i] >= mag[i - 1] and mag[i] > mag[i + 1]:
            out.append((float(rows[i] + subpixel_offset(mag, i)), int(np.sign(p[i]))))
    return out


def profile_edges(
    rows: np.ndarray, profile: np.ndarray, v_near: float, first_sign: int, threshold: float, count: int
) -> list[tuple[float, int]]:
    """The first ``count`` alternating-sign edges of the profile going up from ``v_near`` (row, sign)."""
    p = np.nan_to_num(profile)
    mag = np.abs(p)
    peaks = [i for i in range(1, len(p) - 1) if mag[i] >= threshold and mag[i] >= mag[i - 1] and mag[i] > mag[i + 1]]
    found: list[tuple[float, int]] = []
    expected = first_sign
    for i in sorted(peaks, key=lambda i: -rows[i]):
        v = rows[i] + subpixel_offset(mag, i)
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


def plain_homography(floor: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Least-squares floor→image homography of point pairs (no outlier rejection), scaled to H[2, 2] = 1."""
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


def line_meets_side(a: float, b: float, side: np.ndarray) -> tuple[float, float]:
    """Intersection of ``v = a + b u`` with ``u = c + d v``."""
    c, d = side
    v = (a + b * c) / (1.0 - b * d)
    return c + d * v, v
