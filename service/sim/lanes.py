"""Where the simulated balls may roll: the floor region where a ball is wholly in both views, in lanes.

The region is computed in closed form from the cameras (`BallRoom`); it is cut into depth bands
and each band into lateral slots (one ball diameter plus `GAP_CM` apart), one `Lane` per ball, so
that balls never interpenetrate (`service.sim.rig.SimRig` moves each ball inside its lane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from service.core.geometry import PinholeCamera

__all__ = ["GAP_CM", "EDGE_PX", "Lane", "BallRoom"]

GAP_CM = 5.0  # minimum clearance between balls in neighbouring lanes
EDGE_PX = 3.0  # a ball's silhouette stays this far inside both images


@dataclass(frozen=True)
class Lane:
    """One ball's lane: a depth band and, when balls share the band, its slot in it."""

    y_lo: float  # ball-centre Y range, cm
    y_hi: float
    slot: int  # this ball's slot among the band's `slots` balls (side by side, left to right)
    slots: int
    x_lo: float  # the band's lateral range visible at every Y of the band, cm (shared bands)
    x_hi: float


class BallRoom:
    """The floor region where a ball centre may be: per ball-centre Y (cm, 1 cm grid), the X range.

    Parameters
    ----------
    cameras : sequence of PinholeCamera
        The views the ball must stay inside.
    radius_cm : float
        Ball radius, cm (the ball rests on the floor: its centre is at ``z = radius_cm``).
    ball_view : {"whole", "lower-half"}
        ``whole``: the ball is wholly inside every image; ``lower-half``: its centre and lower
        half are (the top edge may cut off the rest).
    d_lo_cm, d_hi_cm : float
        Ground distances the ball centre keeps to, cm.
    """

    def __init__(
        self, cameras: Sequence[PinholeCamera], *, radius_cm: float, ball_view: str, d_lo_cm: float, d_hi_cm: float
    ):
        self.cameras = tuple(cameras)
        self.radius_cm = radius_cm
        self.ball_view = ball_view
        self.x_range = self._lateral_ranges(d_lo_cm, d_hi_cm)

    def _lateral_ranges(self, d_lo_cm: float, d_hi_cm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per ball-centre Y (cm, 1 cm grid): the X range (cm) where a ball is wholly in both views.

        Exact and closed-form: a sphere lies inside image column ``u >= e`` iff its centre is at
        least ``r`` on the inner side of the plane through the optical centre and that column's
        line; with the ball on the floor (``z = r``) each image edge is a linear bound on X.
        Ground distance: ``Y >= near`` (so ``hypot(X, Y) >= near``) and ``hypot(X, Y) <= far``.
        """
        r = self.radius_cm
        # Y <= 0.95 far: the far circle's steep tip (where its width collapses) stays out
        ys = np.arange(math.ceil(d_lo_cm), math.floor(0.95 * d_hi_cm) + 1.0, 1.0)
        x_lo = np.full(len(ys), -np.inf)
        x_hi = np.sqrt(np.maximum(d_hi_cm**2 - ys**2, 0.0))
        x_lo = np.maximum(x_lo, -x_hi)
        for cam in self.cameras:
            e = EDGE_PX
            w, h, f = cam.width, cam.height, cam.f_px
            normals_cam = [  # inner side of each image edge, camera frame
                (1.0, 0.0, -(e - cam.cx) / f),
                (-1.0, 0.0, (w - 1 - e - cam.cx) / f),
                (0.0, 1.0, -(e - cam.cy) / f),
                (0.0, -1.0, (h - 1 - e - cam.cy) / f),
            ]
            for edge, n_cam in enumerate(normals_cam):
                n = cam.world_to_camera.T @ (np.asarray(n_cam) / np.linalg.norm(n_cam))  # world frame
                # n·((X, Y, r) - C) >= m  <=>  n_x X >= m - n_y (Y - C_y) - n_z (r - C_z) + n_x C_x,
                # m = r (the whole sphere inside) or 0 at the top edge for "lower-half" (the centre)
                m = 0.0 if (edge == 2 and self.ball_view == "lower-half") else r
                rhs = m - n[1] * (ys - cam.position_cm[1]) - n[2] * (r - cam.position_cm[2]) + n[0] * cam.position_cm[0]
                if abs(n[0]) < 1e-12:
                    x_hi = np.where(rhs <= 0, x_hi, -np.inf)
                elif n[0] > 0:
                    x_lo = np.maximum(x_lo, rhs / n[0])
                else:
                    x_hi = np.minimum(x_hi, rhs / n[0])
        # drop the sharp tips of the region (less than 10 cm, or a third of its widest, across):
        # there the bounds swing fast with Y and a ball squeezed between them would dart sideways
        width = np.where(x_hi >= x_lo, x_hi - x_lo, -1.0)
        empty = width < min(10.0, width.max() / 3.0)
        x_lo[empty] = np.nan
        x_hi[empty] = np.nan
        return ys, x_lo, x_hi

    def _band_x(self, y_lo: float, y_hi: float) -> tuple[float, float]:
        """The X range (cm) where a ball is wholly visible at every Y in [y_lo, y_hi]."""
        ys, x_lo, x_hi = self.x_range
        inner = (ys >= math.floor(y_lo)) & (ys <= math.ceil(y_hi))
        inner &= (ys >= y_lo - 1.0) & (ys <= y_hi + 1.0)
        if not inner.any() or np.isnan(x_lo[inner]).any():
            return math.nan, math.nan
        return float(x_lo[inner].max()), float(x_hi[inner].min())

    def make_lanes(self, n: int) -> list[Lane]:
        """Lanes for ``n`` balls: of the band layouts that fit them, the one whose most cramped
        ball has the most room to roam."""
        if n == 0:
            return []
        ys, x_lo, _ = self.x_range
        usable = np.flatnonzero(~np.isnan(x_lo))
        if usable.size == 0:
            raise ValueError("no floor position keeps a ball wholly inside both views with this pose")
        y0, y1 = ys[usable[0]], ys[usable[-1]]
        diameter = 2 * self.radius_cm + GAP_CM
        best, best_room, capacity = None, -1.0, 0
        for bands in range(1, 32):
            if bands > 1 and (y1 - y0) / bands < 2 * diameter:
                break
            lanes, cap = self._band_layout(n, np.linspace(y0, y1, bands + 1), diameter)
            capacity = max(capacity, cap)
            if lanes is None:
                continue
            room = min(min(self.lane_x_span(lane), lane.y_hi - lane.y_lo) for lane in lanes)
            if room > best_room:
                best, best_room = lanes, room
        if best is None:
            raise ValueError(f"only {capacity} balls fit in the view with this pose, asked for {n}")
        return best

    def _band_layout(self, n: int, edges: np.ndarray, diameter: float) -> tuple[list[Lane] | None, int]:
        """Lanes for ``n`` balls over the depth bands ``edges`` (None if they do not fit), capacity."""
        ys, x_lo, _ = self.x_range
        bands = len(edges) - 1
        ranges, slots = [], []
        for b in range(bands):
            lo, hi = self._band_x(edges[b], edges[b + 1])
            ranges.append((lo, hi))
            inner = (ys >= edges[b]) & (ys <= edges[b + 1])
            alone = 1 if inner.any() and not np.isnan(x_lo[inner]).any() else 0  # roams x_bounds(y)
            # m balls side by side need (m - 1) diameters between the outer ones' centres
            slots.append(max(alone, 1 + int((hi - lo) // diameter)) if hi >= lo else alone)
        if sum(slots) < n:
            return None, sum(slots)
        # spread the balls over the bands (round-robin, near to far)
        counts = [0] * bands
        b = 0
        for _ in range(n):
            while counts[b] >= slots[b]:
                b = (b + 1) % bands
            counts[b] += 1
            b = (b + 1) % bands
        lanes = []
        for b in range(bands):
            y_lo, y_hi = float(edges[b]), float(edges[b + 1])
            if b > 0:  # half a diameter each side of a band edge: neighbours never touch
                y_lo += diameter / 2
            if b < bands - 1:
                y_hi -= diameter / 2
            for j in range(counts[b]):
                lanes.append(Lane(y_lo, y_hi, j, counts[b], *ranges[b]))
        return lanes, sum(slots)

    def lane_x_span(self, lane: Lane) -> float:
        """Largest lateral travel (cm) of a lane's ball."""
        if lane.slots > 1:
            return max(0.0, (lane.x_hi - lane.x_lo - (lane.slots - 1) * (2 * self.radius_cm + GAP_CM)) / lane.slots)
        ys, x_lo, x_hi = self.x_range
        inner = (ys >= lane.y_lo - 1.0) & (ys <= lane.y_hi + 1.0) & ~np.isnan(x_lo)
        return float(np.max(x_hi[inner] - x_lo[inner])) if inner.any() else 0.0

    def x_bounds(self, y: float) -> tuple[float, float]:
        """Visible X range (cm) of a ball centre at ``y``, interpolated between the 1 cm grid rows.

        The upper bound is a minimum of linear functions and a concave circle (the lower one the
        mirror image), so the chord between two rows stays inside the true range.
        """
        ys, x_lo, x_hi = self.x_range
        i = int(np.clip(np.searchsorted(ys, y), 1, len(ys) - 1))
        w = float(np.clip((y - ys[i - 1]) / (ys[i] - ys[i - 1]), 0.0, 1.0))
        lo0, lo1, hi0, hi1 = x_lo[i - 1], x_lo[i], x_hi[i - 1], x_hi[i]
        if np.isnan(lo0):  # a lane may end exactly on the first/last visible row
            lo0, hi0 = lo1, hi1
        if np.isnan(lo1):
            lo1, hi1 = lo0, hi0
        return float(lo0 + w * (lo1 - lo0)), float(hi0 + w * (hi1 - hi0))
