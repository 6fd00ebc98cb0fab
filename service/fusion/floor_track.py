"""The floor over frames: `FloorTracker` refines per-frame fits (`service.fusion.floor.fit_floor`)
slowly and robustly, holds the last good floor while it is hidden and says when it has converged;
`floors_disagree` compares two floors (the estimate and a table's or a known mount's: *degraded:
floor moved*).

Pure (the tracker's state is an immutable `FloorTrack`), cm and degrees (issue 11).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from statistics import median

from service.fusion.floor import FloorEstimate, floor_plane

__all__ = ["FloorTrack", "FloorTracker", "floors_disagree"]


@dataclass(frozen=True)
class FloorTrack:
    """The tracker's state (immutable; `FloorTracker.update` returns the next one).

    ``estimate``: the smoothed floor (None before the first good fit); ``good_frames``: fits
    accepted since the (re)start; ``held_frames``: consecutive frames with no usable fit (the
    floor hidden: the estimate is held); ``rejected_frames``: consecutive fits refused as too far
    from the estimate; ``recent``: the last accepted fits' (height_cm, pitch_deg, roll_deg);
    ``rejected``: the refused ones since the last accepted (a restart starts from them);
    ``converged``: the estimate is settled (see `FloorTracker`); ``provisional``: before the
    first estimate, the latest good fit still waiting for a second one to confirm it (``confirm_frames``
    > 1): what the floor looks like now, to be used until confirmed or replaced (state ``warming_up``).
    """

    estimate: FloorEstimate | None = None
    good_frames: int = 0
    held_frames: int = 0
    rejected_frames: int = 0
    recent: tuple[tuple[float, float, float], ...] = ()
    rejected: tuple[tuple[float, float, float], ...] = ()
    converged: bool = False
    provisional: FloorEstimate | None = None

    @property
    def floor(self) -> FloorEstimate | None:
        """The floor to use now: the estimate, else the provisional fit (None: no floor seen yet)."""
        return self.estimate if self.estimate is not None else self.provisional

    @property
    def state(self) -> str:
        """``"none"`` (no floor yet), ``"warming_up"`` (only a provisional fit, not yet confirmed),
        ``"held"`` (floor hidden now), ``"converged"`` or ``"settling"``."""
        if self.estimate is None:
            return "none" if self.provisional is None else "warming_up"
        if self.held_frames:
            return "held"
        return "converged" if self.converged else "settling"


# plain Python on the tracker's few values (at most `FloorTracker.window`): numpy's per-call cost
# would be most of the update's


def _median3(rows) -> tuple[float, float, float]:
    return tuple(float(median(float(r[k]) for r in rows)) for k in range(3))


def _mad(values) -> float:
    values = [float(v) for v in values]
    centre = median(values)
    return float(median(abs(v - centre) for v in values))


@dataclass(frozen=True)
class FloorTracker:
    """Slow, robust refinement of per-frame floor fits (pure: the state is a `FloorTrack`).

    The first ``warmup_frames`` good fits give the component-wise median; after that a fit within
    the gate (height ``gate_height_cm``, pitch and roll ``gate_angle_deg`` of the estimate, or
    ``gate_sigmas`` × the recent spread when that is wider) moves the estimate by a gain of
    1/(accepted fits), never below ``min_gain`` (a running mean that turns into a slow exponential
    average). A fit outside the gate is refused; ``restart_frames`` refusals in a row restart the
    estimate from them (the camera moved). A frame without a usable fit (``fit.ok`` False, or
    None) holds the estimate. Converged: at least ``warmup_frames`` fits accepted and the
    median absolute deviation of the last ``window`` of them within ``converged_height_cm`` and
    ``converged_angle_deg``. `due` says when to fit: every frame until converged, then every
    ``converged_every``-th.

    ``confirm_frames`` > 1 asks for that many good fits agreeing within the gate (height
    ``gate_height_cm``, angles ``gate_angle_deg``) before a first estimate, and before a restart
    (the unconfirmed ones wait in ``rejected``); the warm-up's fits are then gated too. Where the
    matcher finds little floor (a camera low over it, a floor at a grazing angle), a single
    plausible plane through a wall and a box top can pass for the floor; it does not recur. Until
    confirmed, the latest good fit is kept as ``provisional`` (`FloorTrack.floor`): the floor is
    usable from the first pair that shows it. It is dropped when a later fit, even one with too
    few inliers to be used, puts the height or the pitch outside the gate around it: a wrong first fit (a wall
    and box tops, where the matcher finds little floor) lasts until the next pair says otherwise.
    """

    warmup_frames: int = 5
    window: int = 15
    min_gain: float = 0.05
    gate_height_cm: float = 4.0
    gate_angle_deg: float = 1.5
    gate_sigmas: float = 4.0
    restart_frames: int = 15
    converged_height_cm: float = 1.0
    converged_angle_deg: float = 0.3
    converged_every: int = 10
    confirm_frames: int = 1

    def __post_init__(self) -> None:
        if self.warmup_frames < 1 or self.window < self.warmup_frames:
            raise ValueError("warmup_frames must be ≥ 1 and window ≥ warmup_frames")
        if not 0 < self.min_gain <= 1:
            raise ValueError(f"min_gain must be in (0, 1], got {self.min_gain!r}")
        if self.restart_frames < 1:
            raise ValueError(f"restart_frames must be ≥ 1, got {self.restart_frames!r}")
        if self.converged_every < 1:
            raise ValueError(f"converged_every must be ≥ 1, got {self.converged_every!r}")
        if not 1 <= self.confirm_frames <= self.window:
            raise ValueError(f"confirm_frames must be within 1..window, got {self.confirm_frames!r}")

    def _near(self, a, b) -> bool:
        """Two poses (height_cm, pitch_deg, roll_deg) within the gate."""
        return (
            abs(a[0] - b[0]) <= self.gate_height_cm
            and abs(a[1] - b[1]) <= self.gate_angle_deg
            and abs(a[2] - b[2]) <= self.gate_angle_deg
        )

    def _contradicts(self, fit: FloorEstimate, floor: FloorEstimate) -> bool:
        """Whether a fit (finite, usable or not) puts the height or the pitch outside the gate around
        ``floor``'s. Not the roll: a weak fit's inliers lie in a narrow strip of the floor, whose
        rows still give height and pitch but hardly the roll."""
        h, p = float(fit.height_cm), float(fit.pitch_deg)
        if not (math.isfinite(h) and math.isfinite(p)):
            return False
        return abs(h - floor.height_cm) > self.gate_height_cm or abs(p - floor.pitch_deg) > self.gate_angle_deg

    def due(self, track: FloorTrack | None, frames_since_fit: int) -> bool:
        """Whether to fit this frame: every frame until converged (and while the floor is hidden or
        fits are refused), then every ``converged_every``-th (the fit costs about a millisecond;
        a converged floor moves only when the camera is knocked)."""
        if track is None or not track.converged or track.held_frames or track.rejected_frames:
            return True
        return frames_since_fit >= self.converged_every

    def update(self, track: FloorTrack | None, fit: FloorEstimate | None) -> FloorTrack:
        """The state after one frame's fit (None or ``fit.ok`` False: no floor seen this frame)."""
        track = FloorTrack() if track is None else track
        if fit is None or not fit.ok:
            provisional = track.provisional
            if provisional is not None and fit is not None and self._contradicts(fit, provisional):
                provisional = None  # even a weak fit elsewhere says the provisional one was a fluke
            return replace(track, held_frames=track.held_frames + 1, provisional=provisional)
        m = (float(fit.height_cm), float(fit.pitch_deg), float(fit.roll_deg))
        confirm = self.confirm_frames > 1
        if track.estimate is None and confirm:
            waiting = (*track.rejected, m)[-self.window :]
            agree = tuple(c for c in waiting if self._near(c, m))
            if len(agree) < self.confirm_frames:
                return replace(track, held_frames=0, rejected=waiting, provisional=fit)
            return self._with(track, fit, _median3(agree), agree, len(agree), rejected=())
        est = track.estimate
        if est is None or track.good_frames < self.warmup_frames:
            if not confirm or self._near(m, (est.height_cm, est.pitch_deg, est.roll_deg)):
                recent = (*track.recent, m)[-self.window :]
                return self._with(track, fit, _median3(recent), recent, len(recent), rejected=())
        dev = (m[0] - est.height_cm, m[1] - est.pitch_deg, m[2] - est.roll_deg)
        spread_h = _mad([r[0] for r in track.recent]) * 1.4826
        spread_p = _mad([r[1] for r in track.recent]) * 1.4826
        spread_r = _mad([r[2] for r in track.recent]) * 1.4826
        inside = (
            abs(dev[0]) <= max(self.gate_height_cm, self.gate_sigmas * spread_h)
            and abs(dev[1]) <= max(self.gate_angle_deg, self.gate_sigmas * spread_p)
            and abs(dev[2]) <= max(self.gate_angle_deg, self.gate_sigmas * spread_r)
        )
        if not inside:
            rejected = (*track.rejected, m)[-self.window :]
            if track.rejected_frames + 1 >= self.restart_frames:  # the floor moved: start again from those
                recent = tuple(c for c in rejected if not confirm or self._near(c, m))[-self.warmup_frames :]
                if len(recent) >= self.confirm_frames:
                    return self._with(track, fit, _median3(recent), recent, len(recent), rejected=())
            return replace(track, held_frames=0, rejected_frames=track.rejected_frames + 1, rejected=rejected)
        good = track.good_frames + 1
        gain = max(1.0 / good, self.min_gain)
        pose = tuple(e + gain * dv for e, dv in zip((est.height_cm, est.pitch_deg, est.roll_deg), dev))
        recent = (*track.recent, m)[-self.window :]
        return self._with(track, fit, pose, recent, good, rejected=())

    def _with(self, track: FloorTrack, fit: FloorEstimate, pose, recent, good: int, *, rejected) -> FloorTrack:
        height, pitch, roll = pose
        plane = floor_plane(
            height, pitch, roll, focal_px=fit.focal_px, baseline_cm=fit.baseline_cm, rect_rotation=fit.rect_rotation
        )
        estimate = replace(fit, height_cm=height, pitch_deg=pitch, roll_deg=roll, plane=plane)
        converged = (
            good >= self.warmup_frames
            and len(recent) >= self.warmup_frames
            and _mad([r[0] for r in recent]) <= self.converged_height_cm
            and _mad([r[1] for r in recent]) <= self.converged_angle_deg
            and _mad([r[2] for r in recent]) <= self.converged_angle_deg
        )
        return FloorTrack(estimate, good, 0, 0, tuple(recent), tuple(rejected), bool(converged))


def floors_disagree(
    a, b, height_tol_cm: float = 4.0, pitch_tol_deg: float = 1.5, *, roll_tol_deg: float | None = None
) -> bool:
    """Whether two floors differ beyond the tolerances (e.g. this estimate vs a table's: the camera moved).

    ``a``, ``b``: anything with ``height_cm``, ``pitch_deg`` and ``roll_deg`` (a `FloorEstimate`,
    a `RigGeometry`); ``roll_tol_deg`` defaults to ``pitch_tol_deg``. A floor with a NaN field
    (none seen) never disagrees: there is nothing to compare.
    """
    roll_tol = pitch_tol_deg if roll_tol_deg is None else roll_tol_deg
    dh = abs(float(a.height_cm) - float(b.height_cm))
    dp = abs(float(a.pitch_deg) - float(b.pitch_deg))
    dr = abs(float(a.roll_deg) - float(b.roll_deg))
    if not all(math.isfinite(x) for x in (dh, dp, dr)):
        return False
    return dh > height_tol_cm or dp > pitch_tol_deg or dr > roll_tol
