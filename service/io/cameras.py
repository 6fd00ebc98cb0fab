"""Frame sources by URL — the only module opening cameras.

- ``v4l2:/dev/...`` (``cameras.left`` and ``cameras.right``): two UVC webcams through OpenCV's
  V4L2 backend, MJPG requested explicitly, buffer size 1, paired ``grab()`` on both then
  ``retrieve()``; every pair carries its capture time (UNIX ns and monotonic ns, the mean of the
  two grabs) and its skew ``|t_grab_left - t_grab_right|``. Capture runs in a thread; a camera that
  vanishes makes the source ``degraded``, it is reopened with backoff and the pairs resume. Both
  devices are tried at each attempt and each one that cannot open is named (``left``/``right`` in
  the status: "ok" or the reason); when the cameras have not opened for ``cameras.fail_after_s``
  the state is ``failed`` (still retried: a camera plugged in later resumes the pairs).
- ``file:DIR`` (one URL, both views): ``DIR/NNNNNN_L.png`` and ``DIR/NNNNNN_R.png`` (six-digit
  index from 000000, colour or grey), optionally ``DIR/stamps.csv`` (``index,stamp_ns`` lines, an
  optional header). Replayed at ``cameras.fps`` (0 = as fast as read; None = the stamps, else 30);
  at the end it starts over (``cameras.loop``) or stays idle with state ``ended``.
- ``sim:`` (one URL, both views): :class:`service.sim.rig.SimRig` rendered at ``cameras.fps`` (None =
  30), paced on the monotonic clock without drift, truth attached (``StereoPair.truth``).

Frames of the wrong size (not ``cameras.width`` × ``cameras.height``) are counted and dropped.
"""

from __future__ import annotations

import csv
import logging
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from service.core.config import CamerasConfig, SimConfig
from service.core.errors import CameraError
from service.core.model import StereoPair, TruthObject
from service.io.memory import release_free_memory

log = logging.getLogger(__name__)

__all__ = ["PairSource", "FileSource", "SimSource", "V4L2Source", "open_pair_source", "scan_recording", "read_stamps"]

_NAME = re.compile(r"^(\d{6})_([LR])\.png$")
DEFAULT_FPS = 30.0


class PairSource(Protocol):
    def read(self, timeout_s: float) -> StereoPair | None: ...  # None: nothing within timeout
    def status(self) -> dict: ...  # {"state": "ok"|"degraded"|"ended"|"closed", "detail": str, ...}
    def close(self) -> None: ...


def _check_timeout(timeout_s: float) -> float:
    if not (timeout_s >= 0):  # also rejects NaN
        raise ValueError(f"timeout_s must be >= 0, got {timeout_s}")
    return float(timeout_s)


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


class _Pacer:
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


# --------------------------------------------------------------------------------------------
# file:DIR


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


def read_stamps(path: str | Path) -> dict[int, int]:
    """``stamps.csv``: ``index,stamp_ns`` per line (an ``index,stamp_ns`` header allowed)."""
    path = Path(path)
    stamps: dict[int, int] = {}
    try:
        with open(path, newline="") as handle:
            for line_no, row in enumerate(csv.reader(handle), 1):
                if not row or all(not cell.strip() for cell in row):
                    continue
                if line_no == 1 and [c.strip() for c in row] == ["index", "stamp_ns"]:
                    continue
                if len(row) != 2:
                    raise CameraError(f"{path}:{line_no}: expected index,stamp_ns, got {','.join(row)[:40]!r}")
                try:
                    index, stamp = int(row[0]), int(row[1])
                except ValueError:
                    raise CameraError(
                        f"{path}:{line_no}: index and stamp_ns must be integers, got {','.join(row)[:40]!r}"
                    ) from None
                if index < 0 or stamp < 0:
                    raise CameraError(f"{path}:{line_no}: negative index or stamp")
                stamps[index] = stamp
    except UnicodeDecodeError:
        raise CameraError(f"{path}: not a text file") from None
    except OSError as exc:
        raise CameraError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return stamps


class FileSource:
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
        self.stamps = read_stamps(stamps_path) if stamps_path.exists() else {}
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
        self._pacer = _Pacer()
        self._position = 0
        self._loops = 0
        self._counts = {"frames": 0, "wrong_size": 0, "unreadable": 0, "late": 0}
        # more than one frame interval (at least 50 ms) behind schedule counts as late
        self._late_ns = max(50_000_000, self._period_ns // max(1, len(self._offsets)))
        self._ended = False
        self._closed = False
        self._last_good_ns = 0
        self._last_drop_ns = 0
        self._last_problem = ""
        self._lock = threading.Lock()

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
        timeout_s = _check_timeout(timeout_s)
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
                due = self._pacer.due_ns(self._loops * self._period_ns + self._offsets[k])
                remaining = (deadline - time.monotonic_ns()) / 1e9
                if not _Pacer.wait_until(due, max(0.0, remaining)):
                    return None
                late = time.monotonic_ns() - due
                if late > self._late_ns:  # the reader fell behind: re-anchor, no burst of frames
                    self._pacer.t0_ns += late  # type: ignore[operator]
                    self._counts["late"] += 1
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
                stamp = self.stamps.get(index) if self.stamps else None
                return StereoPair(
                    views[0],
                    views[1],
                    stamp_ns=stamp if stamp is not None else time.time_ns(),
                    mono_ns=now_ns,
                    frame=index,
                    skew_ns=0,
                )
        # ended (or closed): idle for the timeout so a caller's loop does not spin
        time.sleep(max(0.0, (deadline - time.monotonic_ns()) / 1e9))
        return None

    def status(self) -> dict:
        """State, counters and position."""
        if self._closed:
            state, detail = "closed", ""
        elif self._ended:
            state, detail = "ended", f"end of file:{self.directory} after {len(self.indices)} pairs (loop off)"
        elif self._last_drop_ns > self._last_good_ns:
            state, detail = "degraded", self._last_problem
        else:
            state, detail = "ok", f"file:{self.directory} ({self.pacing})"
        return {
            "state": state,
            "detail": detail,
            "source": f"file:{self.directory}",
            "pairs": len(self.indices),
            "position": self._position,
            "loops": self._loops,
            "skew_ms": 0.0,
            **self._counts,
        }

    def close(self) -> None:
        """Stop replaying."""
        self._closed = True


# --------------------------------------------------------------------------------------------
# sim:


def _make_sim(sim_config: SimConfig, width: int, height: int, fps: float | None):
    from service.sim.build import make_sim_rig

    try:
        return make_sim_rig(sim_config, width=width, height=height, fps=fps if fps else DEFAULT_FPS, cache=False)
    except ValueError as exc:  # e.g. more balls than fit in the view
        raise CameraError(f"sim: {exc}") from None


def _truth_tuple(truth: Any) -> tuple[TruthObject, ...] | None:
    if truth is None:
        return None
    return tuple(truth)


def _encode_views(left: np.ndarray, right: np.ndarray, quality: int) -> tuple[bytes, bytes] | None:
    """Both views as JPEG at ``quality`` (None when OpenCV cannot encode them)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    ok_l, jl = cv2.imencode(".jpg", left, params)
    ok_r, jr = cv2.imencode(".jpg", right, params)
    return (jl.tobytes(), jr.tobytes()) if ok_l and ok_r else None


def _prerender_worker(conn, rig_type, rig_args: dict, store, quality: int, indices: list[int]) -> None:
    """A prerender process: renders frames ``indices`` of ``rig_type(**rig_args)`` and sends
    ``("frames", [(j, left JPEG, right JPEG), ...])`` in batches, then ``("done", None)``;
    ``("error", text)`` when it fails."""
    try:
        rig = rig_type(**rig_args, background_store=store)
        for start in range(0, len(indices), 25):
            batch = []
            for j in indices[start : start + 25]:
                left, right, _ = rig.pair(j)
                views = _encode_views(left, right, quality)
                if views is None:
                    raise CameraError(f"sim loop frame {j}: JPEG encoding failed")
                batch.append((j, *views))
            conn.send(("frames", batch))
        conn.send(("done", None))
    except Exception as exc:  # reported to the parent, which falls back to rendering on demand
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class SimSource:
    """The simulated rig at a fixed rate on the monotonic clock; truth attached to every pair.

    Frame k is due at ``t0 + k/fps``. When the reader falls behind by more than a frame, the
    missed indices are skipped (counted as ``skipped``), as a camera with one buffer would.

    When the rig is periodic (``sim.loop_frames``, e.g. `service.sim.rig.SimRig`'s ``loop_s``), each
    loop frame is rendered once and kept as two JPEG images at ``cache_quality`` (what a UVC
    webcam delivers in MJPG mode; ~20 KB a view at 90, ~25 MB for a 600-frame loop); later
    passes only decode them (~0.45 ms a view instead of ~2.5 ms of rendering). Counters
    ``rendered`` and ``cached`` say which. ``cache_quality`` None: render every frame.

    ``store`` (default: the rig's ``background_store``) keeps the whole loop between runs: an
    object with ``load_arrays(key, prefix=...)`` and ``save_arrays(key, arrays, prefix=...)``
    (`service.sim.cache.BackgroundCache`), used when the rig names its frames (``frames_key``)
    and can say its truth (``truth(index)``). A stored loop is read at start (counter
    ``stored``: its frames; a restart renders nothing); a loop rendered in full is saved once,
    from a background thread. A stored image that does not decode is rendered again.

    ``prerender``: when no stored loop exists, render the whole loop at construction in
    ``prerender`` worker processes (True: one per core, at most 4) and store it, so that this
    process never renders while serving (the render kernels and their temporaries stay out of
    its CPU and RSS; a first start takes a few seconds longer, once). Needs a rig that can be
    rebuilt in another process (``rebuild_args``) and a picklable store; on any failure the
    loop is rendered on demand as without it. Counter ``prerendered``: frames rendered so.
    """

    _STORE_PREFIX = "sim_loop"

    def __init__(
        self,
        sim,
        *,
        fps: float | None = None,
        width: int = 320,
        height: int = 240,
        cache_quality: int | None = 90,
        store: Any = "rig",
        prerender: bool | int = False,
    ):
        if not hasattr(sim, "pair"):
            raise CameraError("sim: the rig object has no pair(index) method")
        rate = DEFAULT_FPS if fps is None else float(fps)
        if rate < 0:
            raise ValueError(f"fps must be >= 0, got {fps}")
        self.sim = sim
        self.fps = rate
        self.size = (width, height)
        self._period_ns = 0 if rate == 0 else round(1e9 / rate)
        self._pacer = _Pacer()
        self._next = 0
        self._counts = {"frames": 0, "skipped": 0, "wrong_size": 0}
        self._closed = False
        self._last_problem = ""
        self._last_good_ns = 0
        self._last_drop_ns = 0
        self._wall0_ns: int | None = None
        if cache_quality is not None and not (int(cache_quality) == cache_quality and 1 <= cache_quality <= 100):
            raise ValueError(f"cache_quality must be an integer 1-100 or None, got {cache_quality!r}")
        loop = getattr(sim, "loop_frames", None)
        self._loop = int(loop) if cache_quality is not None and isinstance(loop, (int, np.integer)) and loop > 0 else 0
        self._quality = None if cache_quality is None else int(cache_quality)
        self._cache: dict[
            int, tuple[Any, Any, Any]
        ] = {}  # loop index -> (left JPEG, right JPEG, truth); bytes or uint8 arrays
        self._counts.update(rendered=0, cached=0, stored=0, prerendered=0)
        if store == "rig":
            store = getattr(sim, "background_store", None)
        key = getattr(sim, "frames_key", None)
        usable = (
            self._loop
            and store is not None
            and isinstance(key, str)
            and callable(getattr(sim, "truth", None))
            and hasattr(store, "load_arrays")
            and hasattr(store, "save_arrays")
        )
        self._store = store if usable else None
        self._store_key = f"{key}|jpeg{self._quality}|{width}x{height}" if usable else ""
        self._complete = False  # every loop frame held
        self._saver: threading.Thread | None = None
        self._reader = None  # the stored loop's images, read when due (StoredBytes)
        if self._store is not None:
            self._load_loop()
            if prerender and not self._complete and isinstance(getattr(sim, "rebuild_args", None), dict):
                workers = min(4, os.cpu_count() or 1) if prerender is True else int(prerender)
                self._prerender(max(1, workers))

    def _prerender(self, workers: int) -> None:
        """Render the whole loop in worker processes, keep it and store it (failures: logged).

        The results are received in this (the calling) thread: images unpickled by a helper
        thread would sit in that thread's malloc arena, which glibc does not give back (RSS)."""
        import multiprocessing
        import multiprocessing.connection

        t0 = time.monotonic()
        context = multiprocessing.get_context("spawn")
        args = (type(self.sim), self.sim.rebuild_args, self._store, self._quality)
        log.info(
            "sim: rendering its %d-frame loop once in %d processes (first start; later starts read it)",
            self._loop,
            workers,
        )
        procs, pending, done = [], [], 0
        try:
            for k in range(workers):  # interleaved frames: even load
                receiver, sender = context.Pipe(duplex=False)
                proc = context.Process(
                    target=_prerender_worker,
                    args=(sender, *args, list(range(k, self._loop, workers))),
                    name=f"sim-prerender-{k}",
                    daemon=True,
                )
                proc.start()
                sender.close()
                procs.append(proc)
                pending.append(receiver)
            deadline = time.monotonic() + 600.0
            while pending:
                ready = multiprocessing.connection.wait(pending, timeout=max(0.0, deadline - time.monotonic()))
                if not ready:
                    raise TimeoutError("no frame from the workers for too long")
                for conn in ready:
                    try:
                        kind, body = conn.recv()
                    except EOFError:
                        raise RuntimeError("a worker process ended without its frames") from None
                    if kind == "error":
                        raise RuntimeError(body)
                    if kind == "done":
                        pending.remove(conn)
                        continue
                    for j, left, right in body:
                        self._cache[j] = (left, right, self.sim.truth(j))
                    done += len(body)
                    log.debug("sim: %d/%d loop frames rendered", done, self._loop)
        except Exception as exc:  # a cache: without it the frames are rendered on demand
            log.warning("sim: rendering the loop in worker processes failed (%s): rendering on demand", exc)
            self._cache.clear()
            return
        finally:
            for conn in pending:
                conn.close()
            for proc in procs:
                proc.join(timeout=5.0)
                if proc.is_alive():
                    proc.kill()
                    proc.join(timeout=1.0)
        self._counts["prerendered"] = done
        self._complete = len(self._cache) == self._loop
        if self._complete:
            self._save_loop()
            self._saver.join()  # at start-up: stored before the first frame (and no thread left writing)
            rendered = dict(self._cache)
            if not self._load_loop():  # serve from the file from now on (RSS); else from memory
                self._cache = rendered
            self._counts["stored"] = 0  # this run rendered them
        log.info("sim: loop rendered in %.1f s", time.monotonic() - t0)
        release_free_memory()

    def _load_loop(self) -> bool:
        """Fill the cache from the store (a missing or malformed entry: nothing, logged). With a
        store that can read a stored array piecewise (``open_bytes``), the JPEG images stay in
        the file and each is read when due (the page cache holds the loop, not this process)."""
        prefix = self._STORE_PREFIX
        reader = (
            self._store.open_bytes(self._store_key, "jpeg", prefix=prefix)
            if hasattr(self._store, "open_bytes")
            else None
        )
        data = self._store.load_arrays(self._store_key, prefix=prefix, **({"names": ("offsets",)} if reader else {}))
        if data is None:
            if reader is not None:
                reader.close()
            return False
        try:
            offsets = data["offsets"]
            if reader is None:
                blob = data["jpeg"]
                if blob.dtype != np.uint8 or blob.ndim != 1:
                    raise ValueError("the images are not a byte array")
            size = reader.size if reader is not None else blob.size
            if (
                offsets.ndim != 1
                or offsets.size != 2 * self._loop + 1
                or offsets[0] != 0
                or offsets[-1] != size
                or np.any(np.diff(offsets) <= 0)
            ):
                raise ValueError("sizes do not match the loop")
        except (KeyError, ValueError) as exc:
            log.warning("stored sim loop unusable (%s): rendering it", exc)
            if reader is not None:
                reader.close()
            return False
        cuts = offsets.tolist()
        for j in range(self._loop):  # file ranges, or views into the one loaded array (no copies: RSS)
            a, b, c = cuts[2 * j], cuts[2 * j + 1], cuts[2 * j + 2]
            views = (slice(a, b), slice(b, c)) if reader is not None else (blob[a:b], blob[b:c])
            self._cache[j] = (*views, self.sim.truth(j))
        if self._reader is not None:
            self._reader.close()
        self._reader = reader
        self._complete = True
        self._counts["stored"] = self._loop
        return True

    def _jpeg(self, held) -> Any:
        """A cache entry's image: bytes or an array in memory, or a slice of the stored file."""
        return self._reader.read(held.start, held.stop) if isinstance(held, slice) else held

    def _save_loop(self) -> None:
        """Once every loop frame is held: hand a snapshot to a background thread that stores it."""
        views = [self._cache[j][v] for j in range(self._loop) for v in (0, 1)]
        store, key = self._store, self._store_key

        def save() -> None:
            offsets = np.zeros(len(views) + 1, np.int64)
            np.cumsum([len(b) for b in views], out=offsets[1:])
            try:
                store.save_arrays(
                    key,
                    {"jpeg": np.frombuffer(b"".join(views), np.uint8), "offsets": offsets},
                    prefix=self._STORE_PREFIX,
                )
            except Exception as exc:  # a cache: the frames are still served from memory
                log.warning("cannot store the sim loop: %s", exc)

        self._saver = threading.Thread(target=save, name="sim-loop-store", daemon=True)
        self._saver.start()

    def _pair(self, k: int) -> tuple[np.ndarray, np.ndarray, Any]:
        """Frame ``k``: from the loop cache when held, else rendered (and kept when periodic)."""
        if not self._loop:
            self._counts["rendered"] += 1
            return self.sim.pair(k)
        j = k % self._loop
        held = self._cache.get(j)
        if held is not None:
            try:
                left = cv2.imdecode(np.frombuffer(self._jpeg(held[0]), np.uint8), cv2.IMREAD_COLOR)
                right = cv2.imdecode(np.frombuffer(self._jpeg(held[1]), np.uint8), cv2.IMREAD_COLOR)
            except OSError as exc:  # the stored file went away or cannot be read: render instead
                log.warning("sim loop frame %d unreadable (%s): rendering it again", j, exc)
                left = right = None
            if left is not None and right is not None:
                self._counts["cached"] += 1
                return left, right, held[2]
            log.warning("sim loop frame %d does not decode: rendering it again", j)
            del self._cache[j]
        left, right, truth = self.sim.pair(k)
        self._counts["rendered"] += 1
        views = _encode_views(left, right, self._quality)
        if views is None:
            return left, right, truth
        # what the pipeline sees is the same on every pass: the decoded JPEG
        self._cache[j] = (*views, truth)
        if len(self._cache) == self._loop and not self._complete:  # the first pass is over
            self._complete = True
            if self._store is not None:
                self._save_loop()
            release_free_memory()  # the render pass's temporaries (~90 MB glibc would keep: RSS)
        return (
            cv2.imdecode(np.frombuffer(views[0], np.uint8), cv2.IMREAD_COLOR),
            cv2.imdecode(np.frombuffer(views[1], np.uint8), cv2.IMREAD_COLOR),
            truth,
        )

    def read(self, timeout_s: float) -> StereoPair | None:
        """The next simulated pair when due (None when not due within ``timeout_s``)."""
        timeout_s = _check_timeout(timeout_s)
        if self._closed:
            time.sleep(timeout_s)
            return None
        if self._pacer.t0_ns is None:
            self._pacer.start()
            self._wall0_ns = time.time_ns()
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            k = self._next
            due = self._pacer.due_ns(k * self._period_ns)
            if not _Pacer.wait_until(due, max(0.0, (deadline - time.monotonic_ns()) / 1e9)):
                return None
            now = time.monotonic_ns()
            if self._period_ns:
                latest = (now - self._pacer.t0_ns) // self._period_ns  # type: ignore[operator]
                if latest > k:  # behind: take the newest frame, like a camera with one buffer
                    self._counts["skipped"] += latest - k
                    k = int(latest)
            self._next = k + 1
            left, right, truth = self._pair(k)
            if (left.shape[1], left.shape[0]) != self.size or left.shape[:2] != right.shape[:2]:
                self._counts["wrong_size"] += 1
                self._last_drop_ns = now
                self._last_problem = (
                    f"sim frame {k} is {left.shape[1]}x{left.shape[0]}, expected {self.size[0]}x{self.size[1]}"
                )
                if time.monotonic_ns() >= deadline:
                    return None
                continue
            # The capture instant is when the frame is available, as a camera's grab: after the
            # render (the sim's exposure and read-out), so latency measures the pipeline only.
            captured = time.monotonic_ns()
            self._counts["frames"] += 1
            self._last_good_ns = captured
            offset = captured - self._pacer.t0_ns  # type: ignore[operator]
            return StereoPair(
                left,
                right,
                stamp_ns=self._wall0_ns + offset,
                mono_ns=captured,
                frame=k,
                skew_ns=0,
                truth=_truth_tuple(truth),
            )

    def status(self) -> dict:
        """State and counters."""
        if self._closed:
            state, detail = "closed", ""
        elif self._last_drop_ns > self._last_good_ns:
            state, detail = "degraded", self._last_problem
        else:
            state, detail = "ok", f"sim: at {self.fps:g} fps" if self.fps else "sim: unpaced"
        return {"state": state, "detail": detail, "source": "sim:", "next": self._next, "skew_ms": 0.0, **self._counts}

    def close(self) -> None:
        """Stop (waits up to 1 s for a loop being stored, so no temporary file is left)."""
        self._closed = True
        if self._saver is not None:
            self._saver.join(timeout=1.0)
        if self._reader is not None:
            self._reader.close()


# --------------------------------------------------------------------------------------------
# v4l2:/dev/...


@dataclass
class _Grabbed:
    pair: StereoPair


def lock_controls(cap, *, exposure: float | None, gain: float | None, white_balance: float | None) -> dict[str, str]:
    """Set a V4L2 camera's exposure, gain and white balance (None: the camera's automatic mode)
    and read them back: ``{"exposure": "locked 150" | "auto" | "refused (reads 312)", ...}``.

    Both cameras get the same values, so that they expose alike where the driver allows; many
    UVC webcams ignore some of these (the read-back tells). ``cap``: an opened
    ``cv2.VideoCapture`` (anything with its ``set``/``get``).
    """
    out = {}
    for name, value, auto_prop, auto_on, auto_off, prop in (
        ("exposure", exposure, cv2.CAP_PROP_AUTO_EXPOSURE, 3, 1, cv2.CAP_PROP_EXPOSURE),  # V4L2: 1 manual, 3 auto
        ("gain", gain, None, None, None, cv2.CAP_PROP_GAIN),
        ("white_balance", white_balance, cv2.CAP_PROP_AUTO_WB, 1, 0, cv2.CAP_PROP_WB_TEMPERATURE),
    ):
        if value is None:
            if auto_prop is not None:
                cap.set(auto_prop, auto_on)
            out[name] = "auto"
            continue
        if auto_prop is not None:
            cap.set(auto_prop, auto_off)
        accepted = cap.set(prop, float(value))
        reads = cap.get(prop)
        if accepted and abs(float(reads) - float(value)) <= max(1.0, 0.02 * abs(float(value))):
            out[name] = f"locked {float(value):g}"
        else:
            out[name] = f"refused (reads {float(reads):g})"
    return out


def _controls_text(controls: dict[str, str]) -> str:
    """``exposure locked 150, gain auto, …`` for the status (empty before the camera opened)."""
    return ", ".join(f"{name} {state}" for name, state in controls.items())


class V4L2Source:
    """Two V4L2 webcams, captured by a background thread (latest pair kept, one slot).

    The thread opens both devices, grabs both (timestamps right after each grab), retrieves
    (decodes) both, and hands the pair over; pairs whose skew exceeds ``max_skew_ms`` are dropped
    and counted. Any failure closes both cameras, marks the source ``degraded`` and reopens them
    with exponential backoff (0.25 s … ``max_backoff_s``); it never raises into the pipeline.
    """

    STALL_S = 0.5  # open but no pair for this long: "degraded" (reported within 1 s)

    def __init__(
        self,
        left: str,
        right: str,
        *,
        width: int = 320,
        height: int = 240,
        fps: float | None = None,
        max_skew_ms: float = 20.0,
        exposure: float | None = None,
        white_balance: float | None = None,
        gain: float | None = None,
        fourcc: str = "MJPG",
        max_backoff_s: float = 5.0,
        read_timeout_ms: int = 1000,
        fail_after_s: float = 30.0,
        capture_factory=None,
    ):
        # capture_factory(device) -> an opened cv2.VideoCapture-like object, instead of the V4L2
        # backend (replaying video files through the same grab/retrieve/reopen path)
        self._factory = capture_factory
        self.devices = (left, right)
        self.size = (width, height)
        self.fps = DEFAULT_FPS if not fps else float(fps)
        self.max_skew_ns = int(max_skew_ms * 1e6)
        self.exposure = exposure
        self.gain = gain
        self.white_balance = white_balance
        self._controls: dict[str, dict] = {
            "left": {},
            "right": {},
        }  # per camera: control -> "locked …" / "auto" / "refused …"
        self.fourcc = fourcc
        self.max_backoff_s = max_backoff_s
        self.read_timeout_ms = read_timeout_ms
        if not fail_after_s >= 0:
            raise ValueError(f"fail_after_s must be >= 0, got {fail_after_s}")
        self.fail_after_s = float(fail_after_s)  # 0: never "failed"
        self._cond = threading.Condition()
        self._latest: StereoPair | None = None
        self._stop = threading.Event()
        self._state = "degraded"
        self._detail = "opening"
        self._counts = {
            "frames": 0,
            "dropped_skew": 0,
            "wrong_size": 0,
            "grab_failures": 0,
            "reopens": 0,
            "overwritten": 0,
        }
        self._skew_ms = 0.0
        self._frame = 0
        self._last_pair_ns = time.monotonic_ns()
        self._closed_since_ns: int | None = time.monotonic_ns()  # not open since (None: open)
        self._sides = {"left": "opening", "right": "opening"}  # per camera: "ok" or why not
        self._thread = threading.Thread(target=self._run, name="v4l2-capture", daemon=True)
        self._thread.start()

    # -- device handling ------------------------------------------------------------------------

    def _open_one(self, device: str) -> cv2.VideoCapture:
        if not Path(device).exists():
            raise CameraError(f"{device}: no such device")
        if self._factory is not None:
            cap = self._factory(device)
            if cap is None or not cap.isOpened():
                raise CameraError(f"{device}: cannot open")
            return cap
        cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{device}: cannot open with V4L2")
        # MJPG first: the format decides which sizes and rates the driver offers
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        # a hung camera should fail the grab; where the backend ignores this, the stall is still
        # reported ("degraded" after STALL_S) and the systemd watchdog restarts the service
        cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.read_timeout_ms)
        controls = lock_controls(cap, exposure=self.exposure, gain=self.gain, white_balance=self.white_balance)
        side = "left" if device == self.devices[0] else "right"
        self._controls[side] = controls
        refused = {k: v for k, v in controls.items() if v.startswith("refused")}
        if refused:
            log.warning(
                "%s: the driver does not hold %s: the two cameras may expose differently (the "
                "matcher's cost does not depend on it)",
                device,
                ", ".join(f"{k} ({v})" for k, v in refused.items()),
            )
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        code = int(cap.get(cv2.CAP_PROP_FOURCC))
        got_fourcc = "".join(chr((code >> 8 * i) & 0xFF) for i in range(4))
        if got != self.size or got_fourcc != self.fourcc:
            log.warning("%s: asked %dx%d %s, driver gives %dx%d %s", device, *self.size, self.fourcc, *got, got_fourcc)
        return cap

    def _open(self) -> tuple[cv2.VideoCapture, cv2.VideoCapture]:
        """Both cameras, or CameraError naming each one that cannot open (both if both)."""
        caps, problems = [], []
        for side, device in zip(("left", "right"), self.devices):
            try:
                caps.append(self._open_one(device))
                self._sides[side] = "ok"
            except CameraError as exc:
                self._sides[side] = str(exc)
                problems.append(f"{side} camera {exc}")
        if problems:
            for cap in caps:
                cap.release()
            raise CameraError("; ".join(problems))
        return caps[0], caps[1]

    def _set_state(self, state: str, detail: str) -> None:
        with self._cond:
            # one log line per new problem, not per retry ("...; retry in 0.50 s")
            if (state, detail.split("; retry in")[0]) != (self._state, self._detail.split("; retry in")[0]):
                (log.info if state == "ok" else log.warning)("cameras %s: %s", state, detail)
            self._state, self._detail = state, detail

    def _run(self) -> None:
        backoff = 0.25
        failed_logged = False
        while not self._stop.is_set():
            try:
                caps = self._open()
            except CameraError as exc:
                self._set_state("degraded", f"{exc}; retry in {backoff:.2f} s")
                self._counts["reopens"] += 1
                with self._cond:
                    since = self._closed_since_ns
                if (
                    not failed_logged
                    and self.fail_after_s
                    and since is not None
                    and time.monotonic_ns() - since >= self.fail_after_s * 1e9
                ):
                    log.error(
                        "cameras failed: %s (not open for %g s; still retrying every %g s at most)",
                        exc,
                        self.fail_after_s,
                        self.max_backoff_s,
                    )
                    failed_logged = True
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2, self.max_backoff_s)
                continue
            self._set_state("ok", f"{self.devices[0]} + {self.devices[1]}")
            failed_logged = False
            with self._cond:
                self._last_pair_ns = time.monotonic_ns()  # the stall clock starts at the open
                self._closed_since_ns = None
            try:
                self._capture(*caps)
                backoff = 0.25
            finally:
                for cap in caps:
                    cap.release()
                with self._cond:
                    self._closed_since_ns = time.monotonic_ns()

    def _capture(self, left: cv2.VideoCapture, right: cv2.VideoCapture) -> None:
        while not self._stop.is_set():
            ok_l = left.grab()
            t_l, m_l = time.time_ns(), time.monotonic_ns()
            ok_r = right.grab()
            t_r, m_r = time.time_ns(), time.monotonic_ns()
            if not (ok_l and ok_r):
                self._counts["grab_failures"] += 1
                failed = [d for d, ok in zip(self.devices, (ok_l, ok_r)) if not ok]
                for side, ok in zip(("left", "right"), (ok_l, ok_r)):
                    if not ok:
                        self._sides[side] = "grab failed"
                self._set_state("degraded", f"{', '.join(failed)}: grab failed (unplugged?); reopening")
                return
            ok_l, img_l = left.retrieve()
            ok_r, img_r = right.retrieve()
            if not (ok_l and ok_r) or img_l is None or img_r is None:
                self._counts["grab_failures"] += 1
                self._set_state("degraded", "retrieve failed; reopening")
                return
            skew = abs(t_l - t_r)
            self._skew_ms = skew / 1e6
            if skew > self.max_skew_ns:
                self._counts["dropped_skew"] += 1
                continue
            if any((img.shape[1], img.shape[0]) != self.size for img in (img_l, img_r)):
                self._counts["wrong_size"] += 1
                self._set_state(
                    "degraded", f"frames are {img_l.shape[1]}x{img_l.shape[0]}, expected {self.size[0]}x{self.size[1]}"
                )
                continue
            pair = StereoPair(
                img_l, img_r, stamp_ns=(t_l + t_r) // 2, mono_ns=(m_l + m_r) // 2, frame=self._frame, skew_ns=skew
            )
            self._frame += 1
            with self._cond:
                if self._latest is not None:
                    self._counts["overwritten"] += 1  # the pipeline was slower than the cameras
                self._latest = pair
                self._last_pair_ns = time.monotonic_ns()
                self._counts["frames"] += 1
                if self._state != "ok":
                    self._state, self._detail = "ok", f"{self.devices[0]} + {self.devices[1]}"
                self._cond.notify_all()

    # -- PairSource -----------------------------------------------------------------------------

    def read(self, timeout_s: float) -> StereoPair | None:
        """The newest pair not read yet, waiting up to ``timeout_s``."""
        timeout_s = _check_timeout(timeout_s)
        with self._cond:
            if self._latest is None:
                self._cond.wait(timeout_s)
            pair, self._latest = self._latest, None
        return pair

    def status(self) -> dict:
        """State ("ok" / "degraded"), detail, skew of the last pair, counters.

        Open cameras that delivered no pair for STALL_S (a stalled camera, or every pair over the
        skew bound) report "degraded" before the grab's own timeout fires.
        """
        with self._cond:
            state, detail = ("closed", "") if self._stop.is_set() else (self._state, self._detail)
            now = time.monotonic_ns()
            silent_s = (now - self._last_pair_ns) / 1e9
            if state == "ok" and silent_s > self.STALL_S:
                state, detail = "degraded", f"no pair for {silent_s:.1f} s"
            unopened_s = 0.0 if self._closed_since_ns is None else (now - self._closed_since_ns) / 1e9
            if state == "degraded" and self.fail_after_s and unopened_s >= self.fail_after_s:
                state = "failed"
                detail = (
                    f"{detail.split('; retry in')[0]}: not open for {unopened_s:.0f} s "
                    f"(cameras.fail_after_s = {self.fail_after_s:g}), still retrying"
                )
            return {
                "state": state,
                "detail": detail,
                "source": f"v4l2:{self.devices[0]},{self.devices[1]}",
                "left": self._sides["left"],
                "right": self._sides["right"],
                "controls_left": _controls_text(self._controls["left"]),
                "controls_right": _controls_text(self._controls["right"]),
                "skew_ms": round(self._skew_ms, 3),
                **self._counts,
            }

    def close(self) -> None:
        """Stop the capture thread and release the cameras."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=3.0)


# --------------------------------------------------------------------------------------------


def _strip(url: str, scheme: str) -> str:
    return url[len(scheme) :]


def open_pair_source(config: CamerasConfig, *, sim=None, sim_config: SimConfig | None = None) -> PairSource:
    """The source named by ``config.left`` (and ``config.right`` for ``v4l2:``).

    ``sim``: an existing rig (anything with ``pair(index) -> (left, right, truth)``) for ``sim:``;
    else one is built from ``sim_config``. Raises CameraError for a source that cannot exist
    (a missing recording); a missing camera device is not an error (degraded, retried).
    """
    url = config.left
    if url.startswith("file:"):
        directory = _strip(url, "file:")
        if not directory:
            raise CameraError('file: needs a directory, e.g. cameras.left = "file:/data/run1"')
        return FileSource(directory, fps=config.fps, loop=config.loop, width=config.width, height=config.height)
    if url.startswith("sim:"):
        rig = sim if sim is not None else _make_sim(sim_config or SimConfig(), config.width, config.height, config.fps)
        return SimSource(rig, fps=config.fps, width=config.width, height=config.height, prerender=True)
    if url.startswith("v4l2:"):
        if not config.right.startswith("v4l2:"):
            raise CameraError(f"cameras.right must be a v4l2: device with cameras.left = {url!r}")
        left, right = _strip(url, "v4l2:"), _strip(config.right, "v4l2:")
        if not left.startswith("/") or not right.startswith("/"):
            raise CameraError(f"v4l2: needs an absolute device path, got {url!r} and {config.right!r}")
        return V4L2Source(
            left,
            right,
            width=config.width,
            height=config.height,
            fps=config.fps,
            max_skew_ms=config.max_skew_ms,
            exposure=config.exposure,
            white_balance=config.white_balance,
            gain=config.gain,
            fourcc=config.fourcc,
            fail_after_s=config.fail_after_s,
        )
    raise CameraError(f"cameras.left: unknown source URL {url!r} (v4l2:/dev/..., file:DIR, sim:)")
