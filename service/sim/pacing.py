"""Frame pacing on the monotonic clock, shared by the frame sources (``file:`` and ``sim:``).

Frame k is due at a fixed offset from the first frame's instant, so a slow reader never makes
the schedule drift. Here (not in `service.io.cameras`) because the simulator's source uses it
and `service.sim` does not import `service.io`.
"""

from __future__ import annotations

import time

__all__ = ["DEFAULT_FPS", "Pacer", "check_timeout"]

DEFAULT_FPS = 30.0  # a source's rate when the configuration leaves it open


def check_timeout(timeout_s: float) -> float:
    """``timeout_s`` as a float; ValueError when negative or NaN."""
    if not (timeout_s >= 0):  # also rejects NaN
        raise ValueError(f"timeout_s must be >= 0, got {timeout_s}")
    return float(timeout_s)


class Pacer:
    """Frame k is due at ``t0 + offset_k`` on the monotonic clock (no accumulated drift)."""

    def __init__(self) -> None:
        self.t0_ns: int | None = None

    def start(self, now_ns: int | None = None) -> None:
        self.t0_ns = time.monotonic_ns() if now_ns is None else now_ns

    def due_ns(self, offset_ns: int) -> int:
        if self.t0_ns is None:
            self.start()
        return self.t0_ns + offset_ns  # type: ignore[operator]

    @staticmethod
    def wait_until(due_ns: int, timeout_s: float) -> bool:
        """Sleep until ``due_ns`` if that is within ``timeout_s``; True when due now."""
        now = time.monotonic_ns()
        if due_ns <= now:
            return True
        wait_s = (due_ns - now) / 1e9
        if wait_s > timeout_s:
            time.sleep(timeout_s)
            return False
        time.sleep(wait_s)
        return True
