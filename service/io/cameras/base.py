"""What every frame source shares: the `PairSource` protocol and the scheme modules' contract.

A scheme module (``service/io/cameras/<scheme>.py``, found by the URL's scheme) defines
``URL_FORM`` (how its URL looks, for messages) and
``open_source(config, *, sim=None, sim_config=None) -> PairSource``. The replay sources
(``file:``, ``mcap:``) share `ReplaySource`: their schedule's wait, end-of-stream idling and status.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

from service.core.model import StereoPair
from service.sim.pacing import DEFAULT_FPS, Pacer, check_timeout

__all__ = ["DEFAULT_FPS", "Pacer", "PairSource", "ReplaySource", "capture_times", "check_timeout", "strip_scheme"]


class PairSource(Protocol):
    def read(self, timeout_s: float) -> StereoPair | None: ...  # None: nothing within timeout
    def status(self) -> dict: ...  # {"state": "ok"|"degraded"|"ended"|"closed", "detail": str, ...}
    def close(self) -> None: ...


def capture_times(pair: StereoPair) -> tuple[int, int]:
    """A pair's two capture times, UNIX ns: its ``left_ns`` / ``right_ns``, else ``stamp_ns`` and
    ``stamp_ns + skew_ns`` (what a recording keeps of each view)."""
    left = int(pair.stamp_ns if pair.left_ns is None else pair.left_ns)
    right = int(left + pair.skew_ns if pair.right_ns is None else pair.right_ns)
    return left, right


def strip_scheme(url: str, scheme: str) -> str:
    """``url`` without its leading ``scheme:``."""
    return url[len(scheme) + 1 :]


class ReplaySource:
    """What the replay sources share: the pacing, the counters, the end of the stream, the status.

    A subclass calls `_start_replay` in its ``__init__`` and sets ``pacing`` (for the status); its
    ``read`` waits for each pair with `_wait_due`, marks a dropped pair's ``_last_drop_ns`` and a
    good one's ``_last_good_ns`` and ``_skew_ns`` (its recorded signed skew), sets ``_ended`` at
    the end (loop off) and then calls `_idle_until`; ``_position`` (pairs taken in this loop) and
    ``_loops`` are its to advance.
    """

    pacing: str

    def _start_replay(self, url: str, pairs: int, *, late_ns: int, counts: dict[str, int]) -> None:
        """The replay's state: ``url`` and ``pairs`` for the status, ``late_ns`` behind schedule
        counts as late, ``counts`` the counters (``frames``, ``late`` among them)."""
        self._url = url
        self._pair_count = pairs
        self._late_ns = late_ns
        self._pacer = Pacer()
        self._position = 0
        self._loops = 0
        self._counts = counts
        self._ended = False
        self._closed = False
        self._last_good_ns = 0
        self._last_drop_ns = 0
        self._last_problem = ""
        self._skew_ns = 0  # the last pair's signed skew (the status' skew_ms)
        self._lock = threading.Lock()

    def _wait_due(self, offset_ns: int, deadline_ns: int) -> bool:
        """Sleep until the pair ``offset_ns`` after the first is due; False when not by ``deadline_ns``."""
        due = self._pacer.due_ns(offset_ns)
        if not Pacer.wait_until(due, max(0.0, (deadline_ns - time.monotonic_ns()) / 1e9)):
            return False
        late = time.monotonic_ns() - due
        if late > self._late_ns:  # the reader fell behind: re-anchor, no burst of frames
            self._pacer.t0_ns += late  # type: ignore[operator]
            self._counts["late"] += 1
        return True

    @staticmethod
    def _idle_until(deadline_ns: int) -> None:
        """Ended (or closed): idle for the timeout so a caller's loop does not spin."""
        time.sleep(max(0.0, (deadline_ns - time.monotonic_ns()) / 1e9))

    def _more_status(self) -> dict:
        """Counters of the subclass's own, listed before ``_counts`` in the status."""
        return {}

    def status(self) -> dict:
        """State, counters and position."""
        if self._closed:
            state, detail = "closed", ""
        elif self._ended:
            state, detail = "ended", f"end of {self._url} after {self._pair_count} pairs (loop off)"
        elif self._last_drop_ns > self._last_good_ns:
            state, detail = "degraded", self._last_problem
        else:
            state, detail = "ok", f"{self._url} ({self.pacing})"
        return {
            "state": state,
            "detail": detail,
            "source": self._url,
            "pairs": self._pair_count,
            "position": self._position,
            "loops": self._loops,
            "skew_ms": round(self._skew_ns / 1e6, 3),
            **self._more_status(),
            **self._counts,
        }
