"""``file:DIR``: a recording replayed as a frame source (one URL, both views).

``DIR/NNNNNN_L.png`` and ``DIR/NNNNNN_R.png`` (six-digit index from 000000, colour or grey),
optionally ``DIR/stamps.csv``: ``index,left_ns,right_ns`` lines (each view's capture time, UNIX
ns; what ``ranging record`` writes) or ``index,stamp_ns`` (both views at that time), an optional
header naming the columns. Replayed at ``cameras.fps`` (0 = as fast as read; None = the stamps,
else 30); at the end it starts over (``cameras.loop``: later loops' stamps move on by the
recording's length) or stays idle with state ``ended``. The pairs carry the recorded times
(``stamp_ns`` = ``left_ns``, ``skew_ns`` = ``right_ns - left_ns``) whatever the replay's pace;
without ``stamps.csv`` they are stamped 1/30 s apart from the replay's start.
"""

from __future__ import annotations

import csv
import logging
import re
import time
from pathlib import Path

import cv2
import numpy as np

from service.core.config import CamerasConfig, SimConfig
from service.core.errors import CameraError
from service.core.model import StereoPair
from service.io.cameras.base import DEFAULT_FPS, ReplaySource, check_timeout, strip_scheme

log = logging.getLogger(__name__)

__all__ = ["URL_FORM", "FileSource", "open_source", "read_capture_times", "read_stamps", "scan_recording"]

URL_FORM = "file:DIR"
_NAME = re.compile(r"^(\d{6})_([LR])\.png$")


def _as_image(image: np.ndarray) -> np.ndarray:
    """uint8 H×W or H×W×3 BGR from whatever a PNG held (16-bit, alpha)."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"unsupported pixel type {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    return image


def _same_layout(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # one grey and one colour view: give both three channels
    if left.ndim != right.ndim:
        left = left if left.ndim == 3 else cv2.cvtColor(left, cv2.COLOR_GRAY2BGR)
        right = right if right.ndim == 3 else cv2.cvtColor(right, cv2.COLOR_GRAY2BGR)
    return left, right


def scan_recording(directory: str | Path) -> list[int]:
    """The indices having both ``NNNNNN_L.png`` and ``NNNNNN_R.png`` in ``directory``, sorted."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CameraError(f"file:{directory}: not a directory")
    views: dict[int, set[str]] = {}
    for entry in directory.iterdir():
        match = _NAME.match(entry.name)
        if match:
            views.setdefault(int(match.group(1)), set()).add(match.group(2))
    indices = sorted(i for i, v in views.items() if v == {"L", "R"})
    if not indices:
        raise CameraError(f"file:{directory}: no NNNNNN_L.png / NNNNNN_R.png pairs")
    return indices


_FORMS = {2: ("index", "stamp_ns"), 3: ("index", "left_ns", "right_ns")}


def read_capture_times(path: str | Path) -> dict[int, tuple[int, int]]:
    """``stamps.csv``: ``{index: (left_ns, right_ns)}``.

    ``index,left_ns,right_ns`` lines, or the older ``index,stamp_ns`` (both views at that time);
    an optional header naming the columns; the first line fixes the form for the whole file.
    CameraError naming the file and line for anything else.
    """
    path = Path(path)
    times: dict[int, tuple[int, int]] = {}
    columns = None
    try:
        with open(path, newline="") as handle:
            for line_no, row in enumerate(csv.reader(handle), 1):
                if not row or all(not cell.strip() for cell in row):
                    continue
                cells = [c.strip() for c in row]
                if line_no == 1 and tuple(cells) in _FORMS.values():
                    columns = len(cells)
                    continue
                if columns is None:
                    columns = len(cells) if len(cells) in _FORMS else 2
                names = _FORMS[columns]
                text = ",".join(row)[:40]
                if len(cells) != columns:
                    raise CameraError(f"{path}:{line_no}: expected {','.join(names)}, got {text!r}")
                try:
                    values = [int(c) for c in cells]
                except ValueError:
                    listed = " and ".join((", ".join(names[:-1]), names[-1]))
                    raise CameraError(f"{path}:{line_no}: {listed} must be integers, got {text!r}") from None
                if any(v < 0 for v in values):
                    raise CameraError(f"{path}:{line_no}: negative index or stamp")
                times[values[0]] = (values[1], values[-1])
    except UnicodeDecodeError:
        raise CameraError(f"{path}: not a text file") from None
    except OSError as exc:
        raise CameraError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return times


def read_stamps(path: str | Path) -> dict[int, int]:
    """``stamps.csv``'s ``{index: stamp_ns}``: the left view's capture time (`read_capture_times`)."""
    return {index: left for index, (left, _) in read_capture_times(path).items()}


class FileSource(ReplaySource):
    """Replays a ``file:DIR`` recording (see the module docstring)."""

    def __init__(
        self,
        directory: str | Path,
        *,
        fps: float | None = None,
        loop: bool = False,
        width: int = 320,
        height: int = 240,
    ):
        self.directory = Path(directory)
        self.indices = scan_recording(self.directory)
        stamps_path = self.directory / "stamps.csv"
        self.times = read_capture_times(stamps_path) if stamps_path.exists() else {}
        self.stamps = {index: left for index, (left, _) in self.times.items()}
        missing = [i for i in self.indices if i not in self.stamps]
        if self.stamps and missing:
            # a recorder killed between two stamps.csv updates leaves its last frames unstamped:
            # replay up to the last stamped one; a gap in the middle is an error
            last = max(self.stamps)
            if any(i < last for i in missing):
                first = next(i for i in missing if i < last)
                raise CameraError(f"{stamps_path}: no stamp for frame {first:06d} ({len(missing)} missing)")
            log.warning("%s: %d trailing frames without a stamp are not replayed", stamps_path, len(missing))
            self.indices = [i for i in self.indices if i in self.stamps]
            if not self.indices:
                raise CameraError(f"{stamps_path}: no stamp for any frame")
        if fps is not None and fps < 0:
            raise ValueError(f"fps must be >= 0, got {fps}")
        self.fps = fps
        self.loop = loop
        self.size = (width, height)
        # replay schedule: offsets from the first frame (ns)
        if fps is None and self.stamps:
            first = self.stamps[self.indices[0]]
            self._offsets = [max(0, self.stamps[i] - first) for i in self.indices]
            self.pacing = "stamps"
        else:
            rate = DEFAULT_FPS if fps is None else fps
            self._offsets = [0 if rate == 0 else round(k * 1e9 / rate) for k in range(len(self.indices))]
            self.pacing = "unpaced" if rate == 0 else f"{rate:g} fps"
        # one loop lasts the last offset plus one mean frame interval
        span = self._offsets[-1]
        self._period_ns = span + (
            span // max(1, len(self._offsets) - 1) if len(self._offsets) > 1 else round(1e9 / DEFAULT_FPS)
        )
        # the pairs' stamps: recorded, or 1/30 s apart; a later loop's move on by the recording's length
        if self.stamps:
            first = self.stamps[self.indices[0]]
            recorded = [self.stamps[i] - first for i in self.indices]
        else:
            first, recorded = None, [round(k * 1e9 / DEFAULT_FPS) for k in range(len(self.indices))]
        self._stamp_first = first
        self._stamp_offsets = recorded
        span = recorded[-1]
        self._stamp_loop_ns = span + (span // (len(recorded) - 1) if len(recorded) > 1 else round(1e9 / DEFAULT_FPS))
        self._start_replay(
            f"file:{self.directory}",
            len(self.indices),
            # more than one frame interval (at least 50 ms) behind schedule counts as late
            late_ns=max(50_000_000, self._period_ns // max(1, len(self._offsets))),
            counts={"frames": 0, "wrong_size": 0, "unreadable": 0, "late": 0},
        )

    def _load(self, index: int) -> tuple[np.ndarray, np.ndarray] | None:
        views = []
        for side in "LR":
            path = self.directory / f"{index:06d}_{side}.png"
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is None:
                self._counts["unreadable"] += 1
                self._last_problem = f"{path.name}: unreadable"
                return None
            try:
                views.append(_as_image(image))
            except ValueError as exc:
                self._counts["unreadable"] += 1
                self._last_problem = f"{path.name}: {exc}"
                return None
        left, right = _same_layout(*views)
        for side, image in zip("LR", (left, right)):
            if (image.shape[1], image.shape[0]) != self.size:
                self._counts["wrong_size"] += 1
                self._last_problem = (
                    f"{index:06d}_{side}.png is {image.shape[1]}x{image.shape[0]}, "
                    f"expected {self.size[0]}x{self.size[1]}"
                )
                return None
        return left, right

    def read(self, timeout_s: float) -> StereoPair | None:
        """The next pair when it is due (None within ``timeout_s`` otherwise, or after the end)."""
        timeout_s = check_timeout(timeout_s)
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        with self._lock:
            while not self._closed:
                if self._position >= len(self.indices):
                    if not self.loop:
                        self._ended = True
                        break
                    self._position = 0
                    self._loops += 1
                k = self._position
                if not self._wait_due(self._loops * self._period_ns + self._offsets[k], deadline):
                    return None
                self._position += 1
                index = self.indices[k]
                views = self._load(index)
                now_ns = time.monotonic_ns()
                if views is None:
                    self._last_drop_ns = now_ns
                    if now_ns >= deadline:
                        return None
                    continue
                self._counts["frames"] += 1
                self._last_good_ns = now_ns
                if self._stamp_first is None:  # no stamps: from the replay's start
                    self._stamp_first = time.time_ns() - self._stamp_offsets[k]
                moved = self._loops * self._stamp_loop_ns
                left_ns = self._stamp_first + moved + self._stamp_offsets[k]
                right_ns = None
                if index in self.times:
                    right_ns = left_ns + self.times[index][1] - self.times[index][0]
                self._skew_ns = 0 if right_ns is None else right_ns - left_ns
                return StereoPair(
                    views[0],
                    views[1],
                    stamp_ns=left_ns,
                    mono_ns=now_ns,
                    frame=index,
                    skew_ns=0 if right_ns is None else right_ns - left_ns,
                    left_ns=left_ns if right_ns is not None else None,
                    right_ns=right_ns,
                )
        self._idle_until(deadline)
        return None

    def close(self) -> None:
        """Stop replaying."""
        self._closed = True


def open_source(config: CamerasConfig, *, sim=None, sim_config: SimConfig | None = None) -> FileSource:
    """The recording named by ``config.left`` (``sim``, ``sim_config``: unused)."""
    directory = strip_scheme(config.left, "file")
    if not directory:
        raise CameraError('file: needs a directory, e.g. cameras.left = "file:/data/run1"')
    return FileSource(directory, fps=config.fps, loop=config.loop, width=config.width, height=config.height)
