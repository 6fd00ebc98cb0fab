"""``mcap:FILE``: an MCAP recording replayed as a frame source (one URL, both views).

A recording of `service.io.mcap_files.McapRecorder` (``ranging record --out FILE.mcap``,
``ranging serve --record FILE.mcap``) read back by `service.io.mcap_files.McapReplay`: the pairs in
capture order, each view with its recorded capture time (``left_ns``, ``right_ns``; ``stamp_ns``
the left's, ``skew_ns`` the difference), whatever the replay's pace. Replayed at ``cameras.fps``
(0 = as fast as read; None = the recorded rate, from the capture times); at the end it starts over
(``cameras.loop``: later loops' stamps move on by the recording's length) or stays idle with state
``ended``, as ``file:``. The recording's attachments bring what a replay needs besides the
frames: `recorded_calibration` and `recorded_table` (used by `service.daemon.assemble` when the
config's ``calibration`` / ``table`` are empty) and, for a recording of the sim,
`recorded_sim_ball_radius` (the ball classes take it, as the live sim's did).
"""

from __future__ import annotations

import time
from pathlib import Path

from service.core.config import CamerasConfig, SimConfig
from service.core.errors import CameraError
from service.core.model import StereoPair
from service.io.cameras.base import DEFAULT_FPS, ReplaySource, check_timeout, strip_scheme
from service.io.mcap_files import McapReplay

__all__ = [
    "URL_FORM",
    "McapSource",
    "open_source",
    "recorded_calibration",
    "recorded_sim_ball_radius",
    "recorded_table",
    "recording_path",
]

URL_FORM = "mcap:FILE"


class McapSource(ReplaySource):
    """Replays an ``mcap:FILE`` recording (see the module docstring)."""

    def __init__(
        self,
        path: str | Path,
        *,
        fps: float | None = None,
        loop: bool = False,
        width: int = 320,
        height: int = 240,
    ):
        if fps is not None and fps < 0:
            raise ValueError(f"fps must be >= 0, got {fps}")
        self.path = Path(path)
        self._replay = McapReplay(self.path, fps=0)  # CameraError when missing, unfinished or corrupt
        if self._replay.count < 1:
            self._replay.close()
            raise CameraError(f"mcap:{self.path}: holds no stereo pairs")
        self.fps = fps
        self.loop = loop
        self.size = (width, height)
        self.count = self._replay.count
        span = max(0, self._replay.end_ns - self._replay.start_ns)
        recorded = span // max(1, self.count - 1) if self.count > 1 else round(1e9 / DEFAULT_FPS)
        # one loop of the recording lasts its span plus one mean frame interval (as file:): later
        # loops' stamps move on by that; measured on the left views at the end of the first loop
        # (the file's span also holds the right views, up to half a frame after the last left one)
        self._loop_ns = span + recorded
        self._left_span: list[int] = []  # the first and the last left stamp of the first loop
        if fps is None:
            self.pacing, interval = "recorded rate", recorded
        else:
            self.pacing = "unpaced" if fps == 0 else f"{fps:g} fps"
            interval = 0 if fps == 0 else round(1e9 / fps)
        self._start_replay(
            f"mcap:{self.path}",
            self.count,
            late_ns=max(50_000_000, interval),  # more than a frame (≥ 50 ms) behind counts as late
            counts={"frames": 0, "wrong_size": 0, "late": 0},
        )
        self._taken = 0  # pairs taken over all loops (the schedule at cameras.fps)
        self._pairs = None  # the replay's iterator of the current loop
        self._pending: tuple | None = None  # (left, right, left_ns, right_ns, due offset) read, not yet due
        self._first_ns: int | None = None

    def _next(self) -> tuple | None:
        """The next recorded pair (starting a loop over when asked to), or None at the end."""
        if self._pairs is None:
            self._pairs = self._replay.timed_pairs()
        item = next(self._pairs, None)
        if item is not None and self._loops == 0:
            self._left_span = [self._left_span[0] if self._left_span else item[2], item[2]]
        if item is None and self.loop and self._position:
            if self._loops == 0 and self._position > 1:
                first, last = self._left_span
                self._loop_ns = (last - first) + (last - first) // (self._position - 1)
            self._loops += 1
            self._position = 0
            self._pairs = self._replay.timed_pairs()
            item = next(self._pairs, None)
        return item

    def _offset_ns(self, stamp_ns: int) -> int:
        """When the pair is due, from the first one: its recorded time, or its place at ``fps``."""
        if self._first_ns is None:
            self._first_ns = stamp_ns
        if self.fps is None:
            return self._loops * self._loop_ns + max(0, stamp_ns - self._first_ns)
        return 0 if self.fps == 0 else round(self._taken * 1e9 / self.fps)

    def read(self, timeout_s: float) -> StereoPair | None:
        """The next pair when it is due (None within ``timeout_s`` otherwise, or after the end)."""
        timeout_s = check_timeout(timeout_s)
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        with self._lock:
            while not self._closed and not self._ended:
                if self._pending is None:
                    item = self._next()
                    if item is None:
                        self._ended = True
                        break
                    self._pending = (*item, self._offset_ns(item[2]))
                left, right, stamp, right_stamp, offset = self._pending
                if not self._wait_due(offset, deadline):
                    return None
                self._pending = None
                index = self._position
                self._position += 1
                self._taken += 1
                now_ns = time.monotonic_ns()
                if any((view.shape[1], view.shape[0]) != self.size for view in (left, right)):
                    self._counts["wrong_size"] += 1
                    self._last_drop_ns = now_ns
                    self._last_problem = (
                        f"pair {index} is {left.shape[1]}x{left.shape[0]}, expected {self.size[0]}x{self.size[1]}"
                    )
                    if now_ns >= deadline:
                        return None
                    continue
                self._counts["frames"] += 1
                self._last_good_ns = now_ns
                moved = self._loops * self._loop_ns
                self._skew_ns = int(right_stamp) - int(stamp)
                return StereoPair(
                    left,
                    right,
                    stamp_ns=int(stamp) + moved,
                    mono_ns=now_ns,
                    frame=index,
                    skew_ns=int(right_stamp) - int(stamp),
                    left_ns=int(stamp) + moved,
                    right_ns=int(right_stamp) + moved,
                )
        self._idle_until(deadline)
        return None

    def _more_status(self) -> dict:
        """The recording's unreadable pairs (counted by the replay)."""
        return {"unreadable": int(self._replay.counts["unreadable"])}

    def close(self) -> None:
        """Stop replaying and close the file."""
        with self._lock:
            self._closed = True
            self._pairs = None
            self._replay.close()


def recording_path(cameras: CamerasConfig) -> Path | None:
    """The recording of an ``mcap:`` source (None for any other source)."""
    if not cameras.left.startswith("mcap:"):
        return None
    path = strip_scheme(cameras.left, "mcap")
    if not path:
        raise CameraError('mcap: needs a file, e.g. cameras.left = "mcap:/data/run1.mcap"')
    return Path(path)


def recorded_calibration(cameras: CamerasConfig):
    """The calibration attached to an ``mcap:`` recording (`StereoCalibration`), or None (no
    attachment, or not an ``mcap:`` source); CameraError / CalibrationError when unreadable."""
    path = recording_path(cameras)
    if path is None:
        return None
    with McapReplay(path) as replay:
        return replay.load_calibration()


def recorded_table(cameras: CamerasConfig) -> tuple[str, bytes] | None:
    """``(source name, bytes)`` of the floor table attached to an ``mcap:`` recording, or None."""
    path = recording_path(cameras)
    if path is None:
        return None
    with McapReplay(path) as replay:
        data = replay.table
        return None if data is None else (f"{path}:{replay.table_name}", data)


def recorded_sim_ball_radius(cameras: CamerasConfig) -> float | None:
    """The sim's ball radius (cm) of an ``mcap:`` recording of the sim, or None."""
    path = recording_path(cameras)
    if path is None:
        return None
    with McapReplay(path) as replay:
        return replay.sim_ball_radius_cm


def open_source(config: CamerasConfig, *, sim=None, sim_config: SimConfig | None = None) -> McapSource:
    """The recording named by ``config.left`` (``sim``, ``sim_config``: unused)."""
    path = recording_path(config)
    return McapSource(path, fps=config.fps, loop=config.loop, width=config.width, height=config.height)
