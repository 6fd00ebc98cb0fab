"""`SkewCompensation`: the rig's motion over each pair's skew, for `FrameProcessor` (``[motion]``).

Per pair: the left camera's velocity (`service.stereo.motion.ImageMotion` on the rectified left
views, over their capture stamps; or the robot's yaw rate given on Zenoh, × f), times the pair's
signed skew: the displacement the right view shows that the left does not; the processor reads the
rectified right view through `service.stereo.motion.compensation_homography` (a turn about the
floor's up axis when the floor is known; `cv2.warpPerspective`, 0.2 ms at 320×240, only on the
pairs it compensates). A compensation under ``min_shift_px`` is not applied (the pair is
processed exactly as without), and a pair at least ``flag_skew_ms`` skewed whose motion is not
known (no previous view, a gap, a blank view, a cut, too fast, a weak correlation, no recent rate)
is flagged: its objects carry ``motion_flagged`` and half their confidence, and the status counts it.
A pair whose views were taken together (skew 0) costs nothing: no estimate (state ``unskewed``).
States: those of `service.stereo.motion.STATES`, ``unskewed``, and for the ``zenoh`` source
``no_rate`` (none received yet) and ``stale_rate`` (none for ``zenoh_timeout_ms``).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from service.stereo import motion as motion_mod


@dataclass(frozen=True)
class MotionSettings:
    """``[motion]`` (service.core.config.MotionConfig) as the processor uses it."""

    source: str = "image"
    scale: int = 4
    min_response: float = 0.1
    max_shift_fraction: float = 0.25
    max_gap_ms: float = 250.0
    min_shift_px: float = 0.25
    flag_skew_ms: float = 1.0
    zenoh_timeout_ms: float = 500.0
    twist_topic: str = ""

    @classmethod
    def from_config(cls, config) -> "MotionSettings | None":
        """From a `MotionConfig`; None when ``source = "off"``."""
        if config.source == "off":
            return None
        return cls(**{k: getattr(config, k) for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class PairMotion:
    """One pair's motion: the shift to remove (px, None: none applied) and whether it is flagged."""

    velocity_px_s: tuple[float, float] | None
    shift_px: tuple[float, float] | None
    flagged: bool
    state: str

    def flag(self, estimates: list) -> list:
        """The pair's object estimates, flagged (``motion_flagged``, half the confidence) when it is."""
        if not self.flagged:
            return estimates
        return [dataclasses.replace(e, confidence=0.5 * e.confidence, motion_flagged=True) for e in estimates]


class SkewCompensation:
    """The per-pair motion of the rig over the skew (see the module docstring).

    ``yaw_rate(rate_rad_s)`` feeds the ``zenoh`` source (any thread: Zenoh, ROS 2); ``for_pair`` runs in
    the processing loop.
    """

    def __init__(self, settings: MotionSettings, rect, size: tuple[int, int]) -> None:
        self.settings = settings
        self.rect = rect  # service.calib.calibration.Rectification
        self.camera = dict(focal_px=float(rect.focal_px), cx=float(rect.cx), cy=float(rect.cy), size=tuple(size))
        self._axis = (None, None)  # (the floor it belongs to, the floor's up in the camera frame)
        self._constants = (None, None)  # (the floor they belong to, `turn_constants` of its axis)
        self.image = motion_mod.ImageMotion(
            scale=settings.scale,
            min_response=settings.min_response,
            max_shift_fraction=settings.max_shift_fraction,
            max_gap_s=settings.max_gap_ms / 1e3,
        )
        motion_mod.warm_kernels()  # the estimate's kernel, loaded now rather than on the first skewed pair
        self._lock = threading.Lock()
        self._rate: tuple[float, int] | None = None  # (yaw rate rad/s, time.monotonic_ns() received)
        self.reset()

    def reset(self) -> None:
        self.image.reset()
        self._previous_velocity = None  # (its time, UNIX ns; the velocity, px/s) of the last measurement
        self.counts = {"compensated": 0, "flagged": 0}
        self.states: collections.Counter = collections.Counter()
        self.last: PairMotion | None = None

    def yaw_rate(self, rate_rad_s: float, received_ns: int | None = None) -> None:
        """The robot's yaw rate (rad/s, positive counter-clockwise seen from above: REP 103)."""
        rate = float(rate_rad_s)
        if not math.isfinite(rate):
            raise ValueError(f"yaw_rate_rad_s must be finite, got {rate_rad_s!r}")
        with self._lock:
            self._rate = (rate, time.monotonic_ns() if received_ns is None else int(received_ns))

    def axis(self, geometry) -> np.ndarray | None:
        """The floor's up direction in the rectified camera frame (``geometry``: the floor in use,
        a `RigGeometry`; None: not known)."""
        if geometry is None:
            return None
        if self._axis[0] is not geometry:
            up = motion_mod.up_axis(
                pitch_deg=geometry.pitch_deg, roll_deg=geometry.roll_deg, rect_rotation=geometry.rect_rotation
            )
            self._axis = (geometry, up)
        return self._axis[1]

    def right_view(self, right: np.ndarray, motion: PairMotion, geometry) -> tuple[np.ndarray, np.ndarray]:
        """The rectified right view ``right`` read through ``motion``'s homography (as if taken at the
        left's time; outside the view: black), and its grey levels."""
        if self._constants[0] is not geometry or self._constants[1] is None:  # once per floor
            self._constants = (geometry, motion_mod.turn_constants(axis=self.axis(geometry), **self.camera))
        homography = motion_mod.turn_homography(motion.shift_px, self._constants[1], vertical=False)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        out = cv2.warpPerspective(right, homography, self.camera["size"], flags=flags, borderMode=cv2.BORDER_CONSTANT)
        return out, cv2.cvtColor(out, cv2.COLOR_BGR2GRAY) if out.ndim == 3 else out

    def apply(self, pair, left_grey, right, right_grey, geometry) -> tuple[np.ndarray, np.ndarray]:
        """`for_pair`, then the rectified right view and its grey levels: compensated (`right_view`)
        when a shift is to be removed, else ``right`` and ``right_grey`` as they are."""
        motion = self.for_pair(pair, left_grey, geometry)
        if motion.shift_px is None:
            return right, right_grey
        return self.right_view(right, motion, geometry)

    @staticmethod
    def applied(compensation: "SkewCompensation | None", pair, left_grey, right, right_grey, geometry):
        """`apply` with a compensation, else ``right`` and ``right_grey`` as they are ([motion] off)."""
        if compensation is None:
            return right, right_grey
        return compensation.apply(pair, left_grey, right, right_grey, geometry)

    @staticmethod
    def flagged(compensation: "SkewCompensation | None", estimates: list) -> list:
        """The last pair's object estimates, flagged when its motion was not known (`PairMotion.flag`)."""
        if compensation is None or compensation.last is None:
            return estimates
        return compensation.last.flag(estimates)

    @staticmethod
    def status_part(compensation: "SkewCompensation | None") -> dict:
        """``{"motion": compensation.status()}``, or ``{}`` without one ([motion] off)."""
        return {} if compensation is None else {"motion": compensation.status()}

    def _predicted(self, est, stamp_ns: int, skew_ns: int):
        """The measured velocity (the mean over the last two views, at their midpoint) carried to
        the middle of the skew, from the change since the previous measurement (a turn speeding up
        or slowing down); half the larger speed at most."""
        if est.velocity_px_s is None:
            self._previous_velocity = None
            return None
        mid_ns = stamp_ns - 0.5e9 * est.dt_s
        previous, self._previous_velocity = self._previous_velocity, (mid_ns, est.velocity_px_s)
        if previous is None or not 0 < mid_ns - previous[0] <= self.settings.max_gap_ms * 1e6:
            return est.velocity_px_s
        span = (stamp_ns + 0.5 * skew_ns - mid_ns) / (mid_ns - previous[0])
        out = []
        for v, pv in zip(est.velocity_px_s, previous[1]):
            limit = 0.5 * max(abs(v), abs(pv))
            out.append(v + min(limit, max(-limit, (v - pv) * span)))
        return tuple(out)

    def _zenoh_velocity(self, axis) -> tuple[tuple[float, float] | None, str]:
        with self._lock:
            rate = self._rate
        if rate is None:
            return None, "no_rate"
        if (time.monotonic_ns() - rate[1]) / 1e6 > self.settings.zenoh_timeout_ms:
            return None, "stale_rate"
        return motion_mod.turn_velocity_px_s(rate[0], axis=axis, **self.camera), "ok"

    def for_pair(self, pair, left_grey: np.ndarray, geometry=None) -> PairMotion:
        """The motion to remove from ``pair``'s right view (``left_grey``: its rectified left view;
        ``geometry``: the floor in use, None: not known)."""
        s = self.settings
        if pair.skew_ns == 0:  # views taken together (synchronised cameras, a still sim): nothing to remove
            self.last = PairMotion(None, None, False, "unskewed")
            return self.last
        if s.source == "image":
            stamp = pair.left_ns if pair.left_ns is not None else pair.stamp_ns
            est = self.image.update(left_grey, stamp)
            velocity, state = self._predicted(est, stamp, pair.skew_ns), est.state
        else:
            velocity, state = self._zenoh_velocity(self.axis(geometry))
        skew_s = pair.skew_ns * 1e-9
        shift = None
        if velocity is not None:
            sx, sy = velocity[0] * skew_s, velocity[1] * skew_s
            if math.hypot(sx, sy) >= s.min_shift_px and s.min_shift_px >= 0:
                shift = (sx, sy)
        flagged = velocity is None and abs(pair.skew_ns) >= s.flag_skew_ms * 1e6
        self.states[state] += 1
        if shift is not None:
            self.counts["compensated"] += 1
        if flagged:
            self.counts["flagged"] += 1
        self.last = PairMotion(velocity, shift, flagged, state)
        return self.last

    def status(self) -> dict:
        """``source``, ``state`` (the last pair's), ``motion_px_s`` ([vx, vy] or None),
        ``skew_compensation_px`` (the last pair's horizontal shift removed, 0 none), the pairs
        ``compensated`` and ``flagged`` since the start, and ``states`` (pairs per estimate state)."""
        last = self.last
        velocity = None if last is None or last.velocity_px_s is None else [round(v, 1) for v in last.velocity_px_s]
        shift = 0.0 if last is None or last.shift_px is None else round(last.shift_px[0], 3)
        return {
            "source": self.settings.source,
            "state": "none" if last is None else last.state,
            "motion_px_s": velocity,
            "skew_compensation_px": shift,
            "compensated": int(self.counts["compensated"]),
            "flagged": int(self.counts["flagged"]),
            "states": {k: int(v) for k, v in sorted(self.states.items())},
        }


def motion_status(compensation: SkewCompensation | None) -> dict:
    """`SkewCompensation.status_part`: ``{"motion": …}``, or ``{}`` without one ([motion] off)."""
    return SkewCompensation.status_part(compensation)
