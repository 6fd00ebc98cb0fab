"""The simulator as a frame source: `SimSource` plays a simulated rig at a fixed rate.

A rig is anything with ``pair(index) -> (left, right, truth)`` (`service.sim.rig.SimRig`). A
periodic rig's loop is rendered once (in worker processes at a first start, `_prerender_worker`),
kept as JPEG and stored between runs (`service.sim.cache.BackgroundCache`); the ``sim:`` camera
URL (`service.io.cameras.sim`) opens it.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any

import cv2
import numpy as np

from service.core.buffers import BufferPool
from service.core.errors import CameraError
from service.core.memory import release_free_memory
from service.core.model import StereoPair, TruthObject
from service.core.yuyv import from_yuyv, from_yuyv_joined, to_yuyv, warm_kernels, yuyv_planes
from service.core.yuyv_kernels import yuyv_to_bgr_grey
from service.sim.pacing import DEFAULT_FPS, Pacer, check_timeout

log = logging.getLogger(__name__)

__all__ = ["SimSource"]


def _truth_tuple(truth: Any) -> tuple[TruthObject, ...] | None:
    if truth is None:
        return None
    return tuple(truth)


def _as_bytes(view) -> bytes:
    """A stored JPEG view (bytes, a memoryview or a uint8 array) as bytes."""
    return view if isinstance(view, bytes) else np.asarray(view, np.uint8).tobytes()


YUYV_MAX_PIXELS = 640 * 480  # the sim offers YUYV up to this size at up to 30 fps, as UVC webcams do
YUYV_MAX_FPS = 30.0


def offers_yuyv(width: int, height: int, fps: float | None) -> bool:
    """Whether the sim's camera delivers YUYV at this size and rate (``cameras.format = "auto"``)."""
    return width * height <= YUYV_MAX_PIXELS and (fps is None or fps <= YUYV_MAX_FPS)


def camera_format(cameras) -> str:
    """``yuyv`` or ``mjpg``: what the sim's camera delivers for ``cameras.format`` (a
    `service.core.config.CamerasConfig`; the older ``cameras.fourcc = "YUYV"`` counts as yuyv)."""
    fmt = cameras.format
    if fmt == "auto" and cameras.fourcc == "YUYV":
        fmt = "yuyv"
    if fmt == "auto":
        fmt = "yuyv" if offers_yuyv(cameras.width, cameras.height, cameras.fps) else "mjpg"
    return fmt


def _encode_views(left: np.ndarray, right: np.ndarray, quality: int | str) -> tuple[bytes, bytes] | None:
    """Both views as JPEG at ``quality``, or as YUYV (``quality == "yuyv"``); None when OpenCV
    cannot encode them."""
    if quality == "yuyv":
        return to_yuyv(left), to_yuyv(right)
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
                    raise CameraError(f"sim loop frame {j}: encoding failed")
                batch.append((j, *views))
            conn.send(("frames", batch))
        conn.send(("done", None))
    except Exception as exc:  # reported to the parent, which falls back to rendering on demand
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _joined_buffers(w: int, h: int) -> tuple:
    """A stored YUYV pair's buffers (raw, flat BGR, flat Y) and `from_yuyv_joined`'s views of them
    (the YUYV ones read-only, as when read into new bytes)."""
    raw = np.empty(4 * w * h, np.uint8)
    bgr, grey = np.empty((2 * h, w, 3), np.uint8), np.empty((2 * h, w), np.uint8)
    views, greys, yuyv = from_yuyv_joined(raw, w, h, out=(bgr, grey))  # (converts the zeros once)
    for view in yuyv:
        view.flags.writeable = False
    # the owners too: numpy's views (and views of views) refer to the array that owns the memory
    return (raw, bgr.reshape(-1), grey.reshape(-1), *views, *greys, *yuyv, bgr, grey)


class SimSource:
    """The simulated rig at a fixed rate on the monotonic clock; truth attached to every pair.

    Frame k is due at ``t0 + k/fps``. When the reader falls behind by more than a frame, the
    missed indices are skipped (counted as ``skipped``), as a camera with one buffer would.

    When the rig is periodic (``sim.loop_frames``, e.g. `service.sim.rig.SimRig`'s ``loop_s``), each
    loop frame is rendered once and kept as two JPEG images at ``cache_quality`` (what a UVC
    webcam delivers in MJPG mode); later passes only decode them, which is much cheaper than
    rendering. Counters ``rendered`` and ``cached`` say which. ``cache_quality`` None: render
    every frame. ``pixel_format = "yuyv"``: the loop is kept as YUYV instead (what a UVC webcam
    delivers uncompressed), served as the BGR view plus its Y plane (``StereoPair.grey``): nothing
    is decoded per pair.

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
        pixel_format: str = "jpeg",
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
        self._pacer = Pacer()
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
        if pixel_format not in ("jpeg", "yuyv"):
            raise ValueError(f"pixel_format must be 'jpeg' or 'yuyv', got {pixel_format!r}")
        self.pixel_format = pixel_format
        if pixel_format == "yuyv":
            warm_kernels()  # the conversion's compiled code loaded now, not on the first pair
        self._quality = None if cache_quality is None else int(cache_quality)
        self._encoding = "yuyv" if pixel_format == "yuyv" else self._quality  # what _encode_views makes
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
        kind = "yuyv" if pixel_format == "yuyv" else f"jpeg{self._quality}"
        self._store_key = f"{key}|{kind}|{width}x{height}" if usable else ""
        self._blob = "yuyv" if pixel_format == "yuyv" else "jpeg"  # the stored array's name
        self._complete = False  # every loop frame held
        self._saver: threading.Thread | None = None
        self._reader = None  # the stored loop's images, read when due (StoredBytes)
        self._buffers: BufferPool | None = None  # the stored YUYV pairs' memory (`_read_joined`)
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
        args = (type(self.sim), self.sim.rebuild_args, self._store, self._encoding)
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
            self._store.open_bytes(self._store_key, self._blob, prefix=prefix)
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
                blob = data[self._blob]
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
                    {self._blob: np.frombuffer(b"".join(views), np.uint8), "offsets": offsets},
                    prefix=self._STORE_PREFIX,
                )
            except Exception as exc:  # a cache: the frames are still served from memory
                log.warning("cannot store the sim loop: %s", exc)

        self._saver = threading.Thread(target=save, name="sim-loop-store", daemon=True)
        self._saver.start()

    def _pair(self, k: int) -> tuple[np.ndarray, np.ndarray, Any, tuple[bytes, bytes] | None, Any]:
        """Frame ``k``: from the loop cache when held, else rendered (and kept when periodic);
        with its two stored views when the pixels are their decoding, and the Y planes and YUYV
        arrays (YUYV: `_decode`)."""
        if not self._loop:
            self._counts["rendered"] += 1
            left, right, truth = self.sim.pair(k)
            if self.pixel_format == "yuyv" and left.shape == right.shape == (self.size[1], self.size[0], 3):
                left, right, planes = self._decode((to_yuyv(left), to_yuyv(right)))  # as the camera delivers it
                return left, right, truth, None, planes
            return left, right, truth, None, None
        j = k % self._loop
        held = self._cache.get(j)
        if held is not None:
            try:
                if self._joined(held):  # both views back to back in the file: one read, one conversion pass
                    encoded = None
                    left, right, planes = self._read_joined(held[0].start, held[1].stop)
                else:
                    encoded = (_as_bytes(self._jpeg(held[0])), _as_bytes(self._jpeg(held[1])))
                    left, right, planes = self._decode(encoded)
            except OSError as exc:  # the stored file went away or cannot be read: render instead
                log.warning("sim loop frame %d unreadable (%s): rendering it again", j, exc)
                left = right = None
            if left is not None and right is not None:
                self._counts["cached"] += 1
                return left, right, held[2], encoded, planes
            log.warning("sim loop frame %d does not decode: rendering it again", j)
            del self._cache[j]
        left, right, truth = self.sim.pair(k)
        self._counts["rendered"] += 1
        views = _encode_views(left, right, self._encoding)
        if views is None:
            return left, right, truth, None, None
        # what the pipeline sees is the same on every pass: the decoded JPEG
        self._cache[j] = (*views, truth)
        if len(self._cache) == self._loop and not self._complete:  # the first pass is over
            self._complete = True
            if self._store is not None:
                self._save_loop()
            release_free_memory()  # the render pass's temporaries (~90 MB glibc would keep: RSS)
        left, right, planes = self._decode(views)
        return left, right, truth, views, planes

    def _joined(self, held) -> bool:
        """Whether a cache entry's two YUYV views are equal ranges of the stored file, one after
        the other."""
        if self.pixel_format != "yuyv" or not isinstance(held[0], slice) or not isinstance(held[1], slice):
            return False
        return held[0].stop == held[1].start and held[0].stop - held[0].start == held[1].stop - held[1].start

    def _read_joined(self, start: int, stop: int) -> tuple[Any, Any, Any]:
        """`_decode_joined` of the file's bytes ``start:stop``, read and converted into buffers and
        views made once and reused once the pairs holding them are gone (`BufferPool`)."""
        w, h = self.size
        if stop - start != 4 * w * h:
            return self._decode_joined(self._reader.read(start, stop))
        if self._buffers is None:
            self._buffers = BufferPool(lambda: _joined_buffers(w, h))
        raw, bgr, grey, left, right, grey_l, grey_r, yuyv_l, yuyv_r, _, _ = self._buffers.take()
        self._reader.read_into(start, raw)
        yuyv_to_bgr_grey(raw, bgr, grey)  # what from_yuyv_joined does, into the kept views
        return left, right, ((grey_l, grey_r), (yuyv_l, yuyv_r))

    def _decode_joined(self, data: bytes) -> tuple[Any, Any, Any]:
        """`_decode` of two YUYV views stored back to back (`from_yuyv_joined`)."""
        got = from_yuyv_joined(data, *self.size)
        if got is None:
            return None, None, None
        return got[0][0], got[0][1], (got[1], got[2])

    def _decode(self, views: tuple[bytes, bytes]) -> tuple[Any, Any, Any]:
        """(left, right, planes) of two stored views: JPEG decoded (planes None), or YUYV converted
        (planes: the Y planes and the two YUYV arrays, ``StereoPair.grey`` and ``.yuyv``); None
        views when they do not decode."""
        if self.pixel_format == "yuyv":
            got = [from_yuyv(v, *self.size) for v in views]
            if got[0] is None or got[1] is None:
                return None, None, None
            raw = tuple(yuyv_planes(v, *self.size) for v in views)
            return got[0][0], got[1][0], ((got[0][1], got[1][1]), raw)
        left = cv2.imdecode(np.frombuffer(views[0], np.uint8), cv2.IMREAD_COLOR)
        right = cv2.imdecode(np.frombuffer(views[1], np.uint8), cv2.IMREAD_COLOR)
        return left, right, None

    def read(self, timeout_s: float) -> StereoPair | None:
        """The next simulated pair when due (None when not due within ``timeout_s``)."""
        timeout_s = check_timeout(timeout_s)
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
            if not Pacer.wait_until(due, max(0.0, (deadline - time.monotonic_ns()) / 1e9)):
                return None
            now = time.monotonic_ns()
            if self._period_ns:
                latest = (now - self._pacer.t0_ns) // self._period_ns  # type: ignore[operator]
                if latest > k:  # behind: take the newest frame, like a camera with one buffer
                    self._counts["skipped"] += latest - k
                    k = int(latest)
            self._next = k + 1
            left, right, truth, encoded, planes = self._pair(k)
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
            stamps = self._stamps(k)
            return StereoPair(
                left,
                right,
                stamp_ns=self._wall0_ns + offset if stamps is None else stamps[0],
                mono_ns=captured,
                frame=k,
                skew_ns=0 if stamps is None else stamps[1] - stamps[0],
                left_ns=None if stamps is None else stamps[0],
                right_ns=None if stamps is None else stamps[1],
                truth=_truth_tuple(truth),
                encoded=encoded if self.pixel_format == "jpeg" else None,
                grey=None if planes is None else planes[0],
                yuyv=None if planes is None else planes[1],
            )

    def _stamps(self, k: int) -> tuple[int, int] | None:
        """A turning or skewed rig's capture times of frame ``k`` (UNIX ns: the scene's own time, as a
        camera driver stamps its buffers; the right view its skew later); None for a still rig."""
        skew_ns = int(getattr(self.sim, "skew_ns", 0) or 0)
        if getattr(self.sim, "schedule", None) is None and not skew_ns:
            return None
        left_ns = self._wall0_ns + round(k * 1e9 / float(getattr(self.sim, "fps", self.fps or 30.0)))
        return left_ns, left_ns + skew_ns

    def status(self) -> dict:
        """State and counters."""
        if self._closed:
            state, detail = "closed", ""
        elif self._last_drop_ns > self._last_good_ns:
            state, detail = "degraded", self._last_problem
        else:
            state, detail = "ok", f"sim: at {self.fps:g} fps" if self.fps else "sim: unpaced"
        skew_ms = int(getattr(self.sim, "skew_ns", 0) or 0) / 1e6
        return {
            "state": state,
            "detail": detail,
            "source": "sim:",
            "next": self._next,
            "skew_ms": skew_ms,
            **self._counts,
        }

    def close(self) -> None:
        """Stop (waits up to 1 s for a loop being stored, so no temporary file is left)."""
        self._closed = True
        if self._saver is not None:
            self._saver.join(timeout=1.0)
        if self._reader is not None:
            self._reader.close()
