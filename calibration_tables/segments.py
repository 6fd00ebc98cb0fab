"""Coarse localisation of the ribbon: horizontal edge segments stacked with alternating polarity.

Every strong, mostly horizontal gradient run of the image becomes a `Segment` (a line
``v = a + b·u`` over its columns); `chains` links segments going up the image with alternating
sign, overlapping columns and smoothly moving ends, the strongest chain first: the ribbon's stack
of black and white stripe edges outweighs floor texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration_tables.subpixel import robust_line, side_u


@dataclass
class Segment:
    """A run of one sign of ∂I/∂v over columns ``u0..u1``: the line ``v = a + b·u``, mean |∂I/∂v| ``strength``."""

    sign: int
    u0: float
    u1: float
    a: float  # v = a + b u
    b: float
    strength: float

    def v_at(self, u):
        """Row of the segment's line at column(s) ``u``."""
        return self.a + self.b * u

    @property
    def uc(self) -> float:
        """Middle column."""
        return 0.5 * (self.u0 + self.u1)

    @property
    def length(self) -> float:
        """Columns covered."""
        return self.u1 - self.u0 + 1.0


def find_segments(gy: np.ndarray, gx: np.ndarray, threshold: float) -> list[Segment]:
    """Horizontal edge segments: row-wise peaks of |∂I/∂v| ≥ ``threshold`` (and stronger than ∂I/∂u).

    Parameters
    ----------
    gy, gx : ndarray, H×W float32
        ∂I/∂v and ∂I/∂u of the grey image.
    threshold : float
        Smallest |∂I/∂v| of an edge pixel, grey levels per pixel.

    Returns
    -------
    list of Segment
        Connected runs of one sign, split where their strength changes by 2x, fitted with lines and
        joined where collinear.
    """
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
                    Segment(sign, float(us.min()), float(us.max()), float(a), float(b), float(strength[sel].mean()))
                )
    return _merge_collinear(segments)


def _merge_collinear(segments: list[Segment]) -> list[Segment]:
    """Join same-sign segments that continue each other (an edge broken by texture or noise)."""
    out: list[Segment] = []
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
        merged = Segment(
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


def chains(segments: list[Segment]) -> list[list[Segment]]:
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


def coarse_sides(chain: list[Segment]) -> np.ndarray:
    """Side lines ``u = c + d v`` through the chain's segment ends (robust)."""
    vl = np.array([s.v_at(s.u0) for s in chain])
    vr = np.array([s.v_at(s.u1) for s in chain])
    left = robust_line(vl, np.array([s.u0 - 0.5 for s in chain]))[:2]
    right = robust_line(vr, np.array([s.u1 + 0.5 for s in chain]))[:2]
    return np.array([left, right])


def trim_bottom(chain: list[Segment]) -> list[Segment]:
    """Drop segments below the ribbon (floor edges that happened to link) whose ends miss its sides."""
    while len(chain) >= 5:
        sides = coarse_sides(chain[1:])
        s = chain[0]
        tol = 2.5 + 0.15 * s.length
        off_l = abs(s.u0 - 0.5 - side_u(sides[0], s.v_at(s.u0)))
        off_r = abs(s.u1 + 0.5 - side_u(sides[1], s.v_at(s.u1)))
        if max(off_l, off_r) <= tol:
            break
        chain = chain[1:]
    return chain
