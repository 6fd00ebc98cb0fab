"""Locating the ribbon along one candidate chain of edge segments: its long sides, the tilt of its
stripe edges, the stripe colours, its near end and the first few edges above it.

A chain is accepted as the ribbon only when it proves to be one: black and white stripes standing
out from the floor beside them, alternating in colour with matching edge polarity, ribbon sides
beside every stripe, and a run of at least three confirmed stripes above the near end. A chain
that fails raises `NotRibbon` (the next candidate is tried); a ribbon whose near end is not in
view raises `CalibrationError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration_tables.ribbon import RibbonSpec
from calibration_tables.segments import Segment, coarse_sides, trim_bottom
from calibration_tables.subpixel import centre_profile, measure_sides, profile_edges, profile_peaks, side_u
from service.core.errors import CalibrationError

# Edges needed in one image: 4 bootstrap the homography, more make it robust.
MIN_EDGES = 6
BOOTSTRAP_EDGES = 5


class NotRibbon(CalibrationError):
    """A candidate chain that is not the ribbon (the next candidate is tried)."""


def edge_sign(spec: RibbonSpec, k: int) -> int:
    """Sign of dI/dv (v = row, down) at stripe edge ``k``: +1 when the side nearer the camera is brighter."""
    n = len(spec.stripes_cm)
    if k < n:  # above the edge (farther) lies stripe k
        return -1 if spec.colour(k) == "white" else 1
    return 1 if spec.colour(n - 1) == "white" else -1  # far end: last stripe below, floor above


@dataclass(frozen=True, eq=False)
class Gradients:
    """The grey image, its vertical and horizontal gradients and the edge threshold they imply.

    Attributes
    ----------
    grey : ndarray, H×W float32
    gy, gx : ndarray, H×W float32
        ∂I/∂v and ∂I/∂u (Sobel, scaled to grey levels per pixel).
    threshold : float
        Smallest |∂I/∂v| of a stripe edge: a quarter of the image's strongest edges, at least 6.
    """

    grey: np.ndarray
    gy: np.ndarray
    gx: np.ndarray
    threshold: float

    @classmethod
    def of(cls, grey: np.ndarray) -> "Gradients":
        """Gradients and threshold of a grey float32 image."""
        gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        top = float(np.percentile(np.abs(gy), 99.9))
        return cls(grey, gy, gx, max(6.0, 0.25 * top))

    @property
    def height(self) -> int:
        return self.grey.shape[0]

    @property
    def width(self) -> int:
        return self.grey.shape[1]


@dataclass(frozen=True)
class Located:
    """The ribbon found along one chain.

    Attributes
    ----------
    sides : ndarray, (2, 2)
        Left and right side lines ``u = c + d·v``.
    slope : float
        Tilt of the stripe edges, dv/du.
    first : list of (float, int)
        The first edges above the near end (row at the centre line, sign), near end first.
    v_near : float
        Row of the near end at the ribbon's centre line, px.
    uc_near : float
        Column of the centre line at that row, px.
    """

    sides: np.ndarray
    slope: float
    first: list[tuple[float, int]]
    v_near: float
    uc_near: float


@dataclass(frozen=True)
class StripeLevels:
    """Grey levels of the ribbon's white and black stripes (95th and 5th percentiles of its band)."""

    white: float
    black: float

    @property
    def contrast(self) -> float:
        return self.white - self.black

    def colour_of(self, level: float) -> str | None:
        """``"white"``, ``"black"`` or None (neither: floor, a shadow, a mixed band)."""
        if np.isfinite(level) and abs(level - self.white) < 0.3 * self.contrast:
            return "white"
        if np.isfinite(level) and abs(level - self.black) < 0.3 * self.contrast:
            return "black"
        return None


class _Band:
    """Pixels of the ribbon between its measured side lines, and the floor beside them."""

    def __init__(self, grad: Gradients, sides: np.ndarray) -> None:
        self.grey = grad.grey
        self.gx_abs = np.abs(grad.gx)
        self.sides = sides
        self.h, self.w = grad.grey.shape

    def row(self, v: int) -> list[float]:
        """Row ``v`` of the ribbon's central band: at least 1.5 px and 15 % of its width inside each side."""
        ul, ur = side_u(self.sides[0], v), side_u(self.sides[1], v)
        inset = max(1.5, 0.15 * (ur - ul))
        a, b = int(np.ceil(ul + inset)), int(np.floor(ur - inset))
        if 0 <= v < self.h and b >= a:
            return self.grey[v, max(a, 0) : min(b, self.w - 1) + 1].tolist()
        return []

    def beside(self, v: int) -> list[float]:
        """Row ``v`` of the floor beside the ribbon: a ribbon's width on each side, 1.5 px off it."""
        ul, ur = side_u(self.sides[0], v), side_u(self.sides[1], v)
        wpx = max(3.0, ur - ul)
        vals: list[float] = []
        for a, b in ((ul - 1.5 - wpx, ul - 1.5), (ur + 1.5, ur + 1.5 + wpx)):
            a, b = int(np.ceil(max(a, 0))), int(np.floor(min(b, self.w - 1)))
            if 0 <= v < self.h and b >= a:
                vals.extend(self.grey[v, a : b + 1].tolist())
        return vals

    def level(self, v_lo: float, v_hi: float) -> float:
        """Median grey of the ribbon's central band strictly between rows v_lo < v_hi."""
        vals: list[float] = []
        for v in range(int(np.ceil(v_lo + 1.0)), int(np.floor(v_hi - 1.0)) + 1):
            vals.extend(self.row(v))
        if not vals and v_hi - v_lo >= 1.8:  # a thin stripe: its middle row
            vals.extend(self.row(int(round(0.5 * (v_lo + v_hi)))))
        return float(np.median(vals)) if vals else np.nan

    def side_strength(self, v_lo: float, v_hi: float) -> float:
        """Weaker side's mean |∂I/∂u| on the side lines between rows v_lo < v_hi (ribbon vs floor edge)."""
        vs = np.arange(int(np.ceil(v_lo + 0.5)), int(np.floor(v_hi - 0.5)) + 1)
        vs = vs[(vs >= 0) & (vs < self.h)]
        if len(vs) == 0:
            return np.nan
        means = []
        for side in self.sides:
            us = side_u(side, vs)
            ui = np.clip(np.rint(us).astype(int), 1, self.w - 2)
            g = self.gx_abs
            vals = np.max(np.stack([g[vs, ui - 1], g[vs, ui], g[vs, ui + 1]]), axis=0)
            means.append(float(np.mean(vals)))
        return min(means)


def locate(chain: list[Segment], grad: Gradients, spec: RibbonSpec, source: str) -> Located:
    """Sides, edge tilt, first edges and near end of the ribbon along one chain.

    Parameters
    ----------
    chain : list of Segment
        A candidate chain (lowest segment first), as `calibration_tables.segments.chains` gives it.
    grad : Gradients
        The image's grey levels and gradients.
    spec : RibbonSpec
        The ribbon laid (its first colour and edge polarities).
    source : str
        The image's name, for messages.

    Returns
    -------
    Located

    Raises
    ------
    NotRibbon
        The chain is not a black and white ribbon.
    CalibrationError
        It is, but its near end is not in view, or too few edges lie above it.
    """
    chain = trim_bottom(chain)
    sides, slope, v_top = _sides_along(chain, grad, source)
    band = _Band(grad, sides)
    # The profile along the ribbon's centre, from its far part down to the image bottom.
    prof_rows, profile = centre_profile(grad.gy, sides, slope, v_top, grad.height - 2)
    peaks = profile_peaks(prof_rows, profile, 0.4 * grad.threshold)
    if len(peaks) < 3:
        raise NotRibbon(f"{source}: too few stripe edges found ({len(peaks)}; need at least {MIN_EDGES})")
    chain_v = np.array([seg.v_at(seg.uc) for seg in chain])
    levels = _stripe_levels(band, v_top, chain_v, source)
    cur = _walk_to_near_end(peaks, chain_v[0], band, levels, source)
    v_near = _check_near_end(peaks, cur, band, levels, spec, grad.height, source)
    first = profile_edges(prof_rows, profile, v_near, edge_sign(spec, 0), 0.4 * grad.threshold, BOOTSTRAP_EDGES)
    if len(first) < 3:
        raise CalibrationError(
            f"{source}: too few stripe edges found near the near end ({len(first)}; need at least {MIN_EDGES})"
        )
    uc_near = 0.5 * (side_u(sides[0], v_near) + side_u(sides[1], v_near))
    return Located(sides, slope, first, v_near, uc_near)


def _sides_along(chain: list[Segment], grad: Gradients, source: str) -> tuple[np.ndarray, float, float]:
    """The ribbon's side lines measured along the chain, the edges' tilt and the chain's top row."""
    # Coarse side lines from the segment ends; the edges' tilt from the near segments.
    coarse = coarse_sides(chain)
    slope = float(np.median([seg.b for seg in chain[:8]]))
    v_top = min(seg.v_at(seg.uc) for seg in chain)
    v_bottom = chain[0].v_at(chain[0].uc)
    # Sides from the rows inside stripes (no transverse edge within a pixel: clean side steps).
    c_rows, c_prof = centre_profile(grad.gy, coarse, slope, v_top, v_bottom)
    quiet = np.abs(np.nan_to_num(c_prof)) < 0.3 * grad.threshold
    quiet &= np.concatenate([[False], quiet[:-1]]) & np.concatenate([quiet[1:], [False]])
    interior = c_rows[quiet].astype(int)
    sides = measure_sides(grad.gx, coarse, v_top, v_bottom, rows=interior) if len(interior) >= 12 else None
    if sides is None:  # thin stripes: few quiet rows; use every row
        sides = measure_sides(grad.gx, coarse, v_top, v_bottom)
    if sides is None:
        raise NotRibbon(f"{source}: the ribbon's long sides could not be measured (ribbon at the image border?)")
    return sides, slope, v_top


def _stripe_levels(band: _Band, v_top: float, chain_v: np.ndarray, source: str) -> StripeLevels:
    """White and black from the chain's tall stripes; `NotRibbon` unless they stand out from the floor."""
    # The central band's pixels above the chain's two lowest edges (which may be floor).
    rows = range(int(np.ceil(v_top)), int(np.floor(chain_v[min(2, len(chain_v) - 1)])) + 1)
    pixels = [x for v in rows for x in band.row(v)]
    if len(pixels) < 20:
        raise NotRibbon(f"{source}: too few stripe edges found (the ribbon is too small in the image)")
    levels = StripeLevels(float(np.percentile(pixels, 95)), float(np.percentile(pixels, 5)))
    # The floor beside the ribbon over the same rows: black/white stripes must stand out from it.
    beside = [x for v in rows for x in band.beside(v)]
    floor_contrast = float(np.percentile(beside, 95) - np.percentile(beside, 5)) if len(beside) >= 20 else 0.0
    if levels.contrast < 20 or levels.contrast < 1.5 * floor_contrast:
        raise NotRibbon(
            f"{source}: too few stripe edges found (no black and white ribbon standing out from the floor: "
            f"contrast {levels.contrast:.0f} against the floor's {floor_contrast:.0f} grey levels)"
        )
    return levels


def _walk_to_near_end(
    peaks: list[tuple[float, int]], v_lowest: float, band: _Band, levels: StripeLevels, source: str
) -> int:
    """Index in ``peaks`` of the ribbon's near end.

    Walks down from the chain's lowest edge ``v_lowest`` (floor segments below the ribbon were
    trimmed off) through alternating, consistently coloured stripes with ribbon sides beside them:
    the near end is the last edge above something that is not the next stripe.
    """
    pv = np.array([p[0] for p in peaks])
    cur = int(np.argmin(np.abs(pv - v_lowest)))
    if abs(pv[cur] - v_lowest) > 2.5:
        raise NotRibbon(f"{source}: too few stripe edges found (the stripe edges are not sharp)")
    # Side-edge strength of the ribbon's stripes just above the start, per colour.
    reference: dict[str, float] = {}
    for j in (cur - 1, cur - 2):
        if j >= 0:
            c = levels.colour_of(band.level(pv[j], pv[j + 1]))
            if c is not None:
                reference.setdefault(c, band.side_strength(pv[j], pv[j + 1]))
    prev_gap = pv[cur] - pv[cur - 1] if cur >= 1 else None
    while cur + 1 < len(peaks):
        nxt = cur + 1  # peaks sorted top to bottom
        gap = pv[nxt] - pv[cur]
        colour = levels.colour_of(band.level(pv[cur], pv[nxt]))
        if peaks[nxt][1] == peaks[cur][1] or colour is None:
            break
        if colour not in reference or not band.side_strength(pv[cur], pv[nxt]) >= 0.4 * reference[colour]:
            break  # no ribbon side beside this "stripe" (as strong as beside the stripes above): floor
        if (peaks[cur][1] > 0) != (colour == "white"):  # brighter below the edge ⇔ white below
            break
        if prev_gap is not None and gap > 3.0 * prev_gap + 2.0:
            break
        prev_gap = gap
        cur = nxt
    return cur


def _check_near_end(
    peaks: list[tuple[float, int]],
    cur: int,
    band: _Band,
    levels: StripeLevels,
    spec: RibbonSpec,
    height: int,
    source: str,
) -> float:
    """Row of the near end ``peaks[cur]``, once it is confirmed as a ribbon's near end in view.

    `NotRibbon` without a run of three black and white stripes above it; `CalibrationError` when
    it is a ribbon but not the ribbon file's near end (wrong first colour, or more ribbon below).
    """
    v_near, near_sign = peaks[cur][0], peaks[cur][1]
    above = [p for p in peaks if p[0] < v_near - 0.8]
    first_height = v_near - above[-1][0] if above else 0.0
    first_colour = levels.colour_of(band.level(above[-1][0], v_near)) if above else None
    # A ribbon shows a run of alternating black/white stripes above its near end; floor texture does not.
    confirmed, expected = 1, ("black" if first_colour == "white" else "white")
    for j in range(len(above) - 1, 0, -1):  # the stripes above the first one, nearest first
        c = levels.colour_of(band.level(above[j - 1][0], above[j][0]))
        if c is None or c != expected or above[j][1] == above[j - 1][1]:
            break
        confirmed += 1
        expected = "black" if c == "white" else "white"
    if first_colour is None or confirmed < 3:
        raise NotRibbon(
            f"{source}: too few stripe edges found (no run of black and white stripes; need at least "
            f"{MIN_EDGES} edges): is the ribbon in view, lit and in focus?"
        )
    if near_sign != edge_sign(spec, 0) or first_colour != spec.first:
        raise CalibrationError(
            f"{source}: near end of the ribbon not in view: the nearest stripe found (row {v_near:.0f}) is "
            f"{first_colour}, but the ribbon file says the first stripe is {spec.first}; "
            f"lay the ribbon so that its near end is visible, or check 'first'"
        )
    h = height
    rows_below = (h - 1) - v_near
    if rows_below < 3:
        raise CalibrationError(
            f"{source}: near end of the ribbon not in view: the ribbon runs off the bottom of the image "
            f"(row {v_near:.1f} of {h}); tilt the camera down or lay the ribbon farther away and set start_cm"
        )
    below_colour = levels.colour_of(band.level(v_near, min(h - 1.0, v_near + 2.5 + max(3.0, first_height))))
    if below_colour == spec.colour(1) and rows_below < 1.2 * first_height + 2:
        raise CalibrationError(
            f"{source}: near end of the ribbon not in view: below the nearest edge found (row {v_near:.1f}) the "
            f"image shows another {below_colour} stripe running off the bottom; lay the ribbon so that its "
            f"near end is visible"
        )
    return v_near
