"""Pairing two free-running cameras' frames by their capture times (pure: no clock, no device).

Two webcams expose on their own clocks, so a frame of one camera falls anywhere within a frame
period of the other's. `Pairer` is fed each camera's frames in that camera's capture order,
``feed(side, t_ns, frame)``, and emits `TimedPair`\\ s of the frames nearest in time: when the
next frame of the camera that is ahead in the pair would be nearer to the other camera's frame,
the earlier one is dropped (counted) and the nearer ones paired, so that with both cameras
running at a period T, |skew| stays within T/2. The choice is made on each camera's capture times
smoothed over its last frames (a phase-locked estimate: period times frame count, corrected by a
fraction of each frame's deviation), so that jitter in the timestamps (USB transfer, ±1-2 ms) does
not flip the pairing back and forth near T/2, each flip losing a frame; the pairs carry the raw
times. A pair is emitted as soon as it is certain (skew
at most half the camera's measured frame period: that camera's next frame cannot be nearer),
otherwise when that camera's next frame arrives (one frame of delay at most). A short queue per
camera (``max_queue``) bounds what is held when one camera stops delivering.

Used by the ``v4l2:`` source (driver buffer timestamps) and by the MCAP replay (each view's log
time), so that a recording re-pairs exactly as it was captured.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

__all__ = ["SIDES", "Pairer", "TimedPair"]

SIDES = ("left", "right")


@dataclass(frozen=True)
class TimedPair:
    """Two frames paired: each one's capture time (any clock, ns; the same for both) and data."""

    left_ns: int
    left: Any
    right_ns: int
    right: Any

    @property
    def skew_ns(self) -> int:
        """Signed: the right frame's capture time minus the left's."""
        return self.right_ns - self.left_ns


class Pairer:
    """Pairs the frames of two streams nearest in time (see the module docstring).

    Parameters
    ----------
    period_ns : int
        The cameras' nominal frame period, used until each camera's own is measured (the median
        of its last ``history`` frame intervals).
    max_queue : int
        Frames held per camera at most; beyond, the other camera is taken as silent: the oldest
        frame is paired with what there is, or dropped.
    history : int
        Frame intervals the measured period is the median of.
    tolerance : float
        The slack, as a fraction of the period: a pair up to half a period plus the slack apart is
        kept rather than a frame dropped for one at most the slack nearer (1 %: 0.33 ms at 30 fps,
        so that |skew| stays within 17 ms there).

    Attributes
    ----------
    counts : dict
        ``paired``; ``unpaired_left`` / ``unpaired_right`` (frames dropped: a nearer frame of
        the same camera was paired, the other camera delivered nothing near, or left over at
        `flush`); ``out_of_order_left`` / ``out_of_order_right`` (frames not later than that
        camera's previous one: dropped).
    """

    SMOOTHING = 0.25  # the share of a frame's deviation from its predicted time taken into the estimate

    def __init__(self, *, period_ns: int, max_queue: int = 3, history: int = 9, tolerance: float = 0.01):
        if not period_ns > 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if max_queue < 2:
            raise ValueError(f"max_queue must be >= 2, got {max_queue}")
        self.nominal_period_ns = int(period_ns)
        self.max_queue = int(max_queue)
        self.tolerance = float(tolerance)
        self._history = int(history)
        self.counts = {
            "paired": 0,
            "unpaired_left": 0,
            "unpaired_right": 0,
            "out_of_order_left": 0,
            "out_of_order_right": 0,
        }
        self.reset()

    def reset(self) -> None:
        """Forget the queued frames and the measured periods (the cameras were reopened); counts stay."""
        self._queues: dict[str, deque] = {side: deque() for side in SIDES}
        self._last: dict[str, int | None] = {side: None for side in SIDES}
        self._intervals: dict[str, deque] = {side: deque(maxlen=self._history) for side in SIDES}
        self._smooth: dict[str, float | None] = {side: None for side in SIDES}

    def period_ns(self, side: str) -> int:
        """``side``'s frame period: the median of its last intervals, else the nominal one."""
        intervals = self._intervals[side]
        if not intervals:
            return self.nominal_period_ns
        ordered = sorted(intervals)
        return ordered[len(ordered) // 2]

    def queued(self, side: str) -> int:
        """Frames of ``side`` held, not yet paired or dropped."""
        return len(self._queues[side])

    def feed(self, side: str, t_ns: int, frame: Any) -> list[TimedPair]:
        """One frame of ``side`` ("left" or "right") captured at ``t_ns``; the pairs now certain."""
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        t_ns = int(t_ns)
        last = self._last[side]
        if last is not None and t_ns <= last:
            self.counts[f"out_of_order_{side}"] += 1
            return []
        if last is not None:
            self._intervals[side].append(t_ns - last)
        self._last[side] = t_ns
        self._queues[side].append((self._smoothed(side, t_ns), t_ns, frame))
        return self._match(final=False)

    def _smoothed(self, side: str, t_ns: int) -> float:
        """``t_ns`` with its jitter smoothed out: the previous estimate plus whole periods, moved
        a fraction of the way to ``t_ns``; a jump of a quarter period or more starts over at ``t_ns``."""
        previous = self._smooth[side]
        period = self.period_ns(side)
        estimate = float(t_ns)
        if previous is not None:
            predicted = previous + max(1, round((t_ns - previous) / period)) * period
            error = t_ns - predicted
            if abs(error) < period / 4:
                estimate = predicted + self.SMOOTHING * error
        self._smooth[side] = estimate
        return estimate

    def flush(self) -> list[TimedPair]:
        """The end of both streams: pair what is held as well as it can be, drop the rest (counted)."""
        out = self._match(final=True)
        for side in SIDES:
            self.counts[f"unpaired_{side}"] += len(self._queues[side])
            self._queues[side].clear()
        return out

    def _match(self, *, final: bool) -> list[TimedPair]:
        out: list[TimedPair] = []
        queues = self._queues
        while True:
            left, right = queues["left"], queues["right"]
            if not left or not right:
                for side in SIDES:  # the other camera is silent: keep the newest frames only
                    while len(queues[side]) > self.max_queue:
                        queues[side].popleft()
                        self.counts[f"unpaired_{side}"] += 1
                return out
            # the camera whose head frame is earlier: its next frame may be nearer to the other's head
            # (compared on the smoothed times, entry[0]; entry[1] is the raw time)
            early = "left" if left[0][0] <= right[0][0] else "right"
            late = "right" if early == "left" else "left"
            ahead, other = queues[early], queues[late]
            t_a, t_b = ahead[0][0], other[0][0]
            gap = t_b - t_a
            period = self.period_ns(early)
            slack = self.tolerance * period
            if 2 * gap <= period + 2 * slack:  # its next frame cannot be nearer (by more than the slack)
                pass
            elif len(ahead) >= 2:
                if abs(ahead[1][0] - t_b) < gap - slack:  # the next frame is nearer: this one has no partner
                    ahead.popleft()
                    self.counts[f"unpaired_{early}"] += 1
                    continue
            elif not (final or len(other) > self.max_queue):
                return out  # wait for the early camera's next frame
            a, b = ahead.popleft(), other.popleft()
            lf, rf = (a, b) if early == "left" else (b, a)
            out.append(TimedPair(lf[1], lf[2], rf[1], rf[2]))
            self.counts["paired"] += 1
