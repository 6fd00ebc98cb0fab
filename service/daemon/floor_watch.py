"""`FloorWatch`: the floor the daemon measures obstacles and sectors on, and its check (issue 11).

Where the floor comes from, in this order: the floor table (`service.fusion.estimate
.geometry_from_table`), a known mount (``[rig] height_m``, ``pitch_deg``, ``roll_deg``), the
simulator's own pose, else the pair itself (`service.fusion.floor.fit_floor` on the matcher's
block grid, refined over frames by `service.fusion.floor_track.FloorTracker`). The pair's estimate
runs in every case: it *is* the floor without the others, and it checks them where they exist —
a converged estimate off by more than the tolerances (`floors_disagree`) means the camera moved
since the table was built or the mount measured: the status says *degraded: floor moved*
(`service.daemon.health`). The fit runs on every pair until the estimate has converged, then on
every 10th (every 30th when it only checks a table or a mount; about a millisecond per fit).

Pure apart from its own state; no device.
"""

from __future__ import annotations

import math

import numpy as np

from service.core.geometry import RigGeometry
from service.fusion.floor import fit_floor, floor_plane
from service.fusion.floor_track import FloorTrack, FloorTracker, floors_disagree

# where the floor in use came from (the status's floor.source)
SOURCES = ("table", "mount", "sim", "estimate")
# hypotheses of the fit are drawn from the rows below this fraction of the image height
FIT_MIN_ROW_FRACTION = 0.4
# good fits that must agree before the first estimate is used (`FloorTracker.confirm_frames`)
CONFIRM_FRAMES = 2
# once converged, the estimate that *is* the floor is refitted every 10th pair (FloorTracker's
# default); one that only checks a table or a mount every 30th (1 s at 30 fps: a knocked camera's
# first refused fit brings back a fit on every pair until it is settled again)
CHECK_EVERY = 30


def _round(value, digits: int):
    value = float(value)
    return round(value, digits) if math.isfinite(value) else None


class FloorWatch:
    """The floor in use (`geometry`) and the pair's own estimate of it.

    Parameters
    ----------
    rect : Rectification-like
        ``focal_px``, ``cx``, ``cy``, ``baseline_cm``, ``R1`` and ``identity`` of the rectified rig.
    shape : (H, W)
        Image size, px.
    fixed : RigGeometry, optional
        A floor known in advance (table, mount or sim); None: the estimate is the floor.
    source : str
        Where ``fixed`` comes from (`SOURCES`); ignored without it.
    estimate : bool
        Run the pair's estimate (off: a fixed floor is used unchecked, none is estimated).
    moved_height_cm, moved_angle_deg : float
        Tolerances of the check (`floors_disagree`).
    tracker : FloorTracker, optional
        Default: `FloorTracker`'s defaults with `CONFIRM_FRAMES` (and `CHECK_EVERY` with ``fixed``).
    """

    def __init__(
        self,
        rect,
        shape: tuple[int, int],
        *,
        fixed: RigGeometry | None = None,
        source: str = "table",
        estimate: bool = True,
        moved_height_cm: float = 4.0,
        moved_angle_deg: float = 1.5,
        tracker: FloorTracker | None = None,
    ) -> None:
        if fixed is not None and source not in SOURCES[:-1]:
            raise ValueError(f"source must be one of {', '.join(SOURCES[:-1])} with a fixed floor, got {source!r}")
        self.focal_px, self.cx, self.cy = float(rect.focal_px), float(rect.cx), float(rect.cy)
        self.baseline_cm = float(rect.baseline_cm)
        self.rect_rotation = None if getattr(rect, "identity", True) else rect.R1
        self.min_row_px = FIT_MIN_ROW_FRACTION * float(shape[0])
        self.fixed = fixed
        self.source = source if fixed is not None else "estimate"
        self.estimating = bool(estimate)
        self.moved_height_cm = float(moved_height_cm)
        self.moved_angle_deg = float(moved_angle_deg)
        if tracker is None:
            every = {"converged_every": CHECK_EVERY} if fixed is not None else {}
            tracker = FloorTracker(confirm_frames=CONFIRM_FRAMES, **every)
        self.tracker = tracker
        self.track: FloorTrack | None = None
        self.geometry: RigGeometry | None = fixed
        self.moved = False
        self.fits = 0
        self._since_fit = 0
        self._in_use = None  # the estimate or provisional fit `geometry` was made from
        self._fixed_plane = (
            None
            if fixed is None
            else floor_plane(
                fixed.height_cm,
                fixed.pitch_deg,
                fixed.roll_deg,
                focal_px=self.focal_px,
                baseline_cm=self.baseline_cm,
                rect_rotation=self.rect_rotation,
            )
        )

    def warm_up(self) -> None:
        """Load the fit's kernels (compiled once, then from numba's cache) on a synthetic floor."""
        plane = floor_plane(30.0, 15.0, focal_px=self.focal_px, baseline_cm=self.baseline_cm)
        vv, uu = np.mgrid[6 : 2 * self.cy : 13, 6 : 2 * self.cx : 13].astype(np.float64)
        d = plane[0] * (uu - self.cx) + plane[1] * (vv - self.cy) + plane[2]
        fit_floor(
            uu, vv, d, focal_px=self.focal_px, cx=self.cx, cy=self.cy, baseline_cm=self.baseline_cm, min_row_px=0.0
        )

    def reset(self) -> None:
        """Forget the estimate (the warm-up's synthetic pair says nothing about the floor)."""
        self.track, self.moved, self.fits, self._since_fit = None, False, 0, 0
        self.geometry, self._in_use = self.fixed, None

    def update(self, u, v, d) -> bool:
        """One pair's matched blocks (pixels u, v and disparities d, px): fit the floor when due.

        Returns True when `geometry` changed (a new estimate is in use).
        """
        if not self.estimating:
            return False
        self._since_fit += 1
        if not self.tracker.due(self.track, self._since_fit):
            return False
        self._since_fit = 0
        self.fits += 1
        estimate = None if self.track is None else self.track.estimate
        fit = fit_floor(
            u,
            v,
            d,
            focal_px=self.focal_px,
            cx=self.cx,
            cy=self.cy,
            baseline_cm=self.baseline_cm,
            rect_rotation=self.rect_rotation,
            min_row_px=self.min_row_px,
            prior=estimate if estimate is not None else self._fixed_plane,
        )
        self.track = self.tracker.update(self.track, fit)
        if self.fixed is not None:
            new = self.track.estimate
            if new is not None and self.track.converged:
                self.moved = floors_disagree(
                    new, self.fixed, self.moved_height_cm, self.moved_angle_deg, roll_tol_deg=self.moved_angle_deg
                )
            return False
        new = self.track.floor  # the estimate, or before it the provisional fit (warming up)
        if new is self._in_use:
            return False
        if new is None:  # a later fit contradicted the provisional one: no floor until one is seen again
            self.geometry, self._in_use = None, None
            return True
        try:
            geometry = new.geometry()
        except ValueError:  # not a floor below the camera (the tracker accepts plausible fits only)
            return False
        self.geometry, self._in_use = geometry, new
        return True

    def status(self) -> dict:
        """The status message's ``floor``: the floor in use and the pair's estimate (cm, degrees, px).

        ``source``: table, mount, sim or estimate (``none``: no floor yet); ``state``: the
        estimate's (none, warming_up: one pair's fit in use until a second confirms it, settling,
        converged, held: the floor hidden, the last estimate kept; ``off``); ``moved``: the
        estimate disagrees with the table's or the mount's floor; ``residual_px``,
        ``inlier_fraction`` and ``estimate``: the estimate's, or while warming up the provisional fit's.
        """
        g = self.geometry
        track = self.track
        est = None if track is None else track.floor
        out = {
            "source": self.source if g is not None else "none",
            "state": ("off" if not self.estimating else "none" if track is None else track.state),
            "height_cm": None if g is None else _round(g.height_cm, 2),
            "pitch_deg": None if g is None else _round(g.pitch_deg, 3),
            "roll_deg": None if g is None else _round(g.roll_deg, 3),
            "residual_px": None if est is None else _round(est.residual_px, 3),
            "inlier_fraction": None if est is None else _round(est.inlier_fraction, 3),
            "moved": bool(self.moved),
            "fits": int(self.fits),
        }
        if est is not None:
            out["estimate"] = {
                "height_cm": _round(est.height_cm, 2),
                "pitch_deg": _round(est.pitch_deg, 3),
                "roll_deg": _round(est.roll_deg, 3),
            }
        return out
