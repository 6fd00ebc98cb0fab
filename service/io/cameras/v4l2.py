"""``v4l2:/dev/...``: two UVC webcams as a frame source (``cameras.left`` and ``cameras.right``).

Through OpenCV's V4L2 backend, the pixel format of ``cameras.format`` requested explicitly (YUYV:
the raw buffer kept, its Y plane the matcher's grey view, nothing decoded; ``auto``: YUYV when the
driver gives it at the size and rate asked, else MJPG), buffer size 1, ``grab()`` then
``retrieve()`` of whichever camera is behind in time. Each frame's capture time is the driver's
buffer timestamp (below), mapped from the monotonic clock to UNIX ns; the frames are paired by
those times (`service.io.cameras.pairing.Pairer`: the nearer frames, |skew| within half a frame
period, frames without a near partner counted as ``unpaired``), and every pair carries both
(``left_ns``, ``right_ns``; ``stamp_ns`` and ``mono_ns`` are the left view's) and the signed skew
``right_ns - left_ns``. Capture runs in a thread; a camera that vanishes makes the source
``degraded``, it is reopened with backoff and the pairs resume. Both devices are tried at each
attempt and each one that cannot open is named (``left``/``right`` in the status: "ok" or the
reason); when the cameras have not opened for ``cameras.fail_after_s`` the state is ``failed``
(still retried: a camera plugged in later resumes the pairs). Exposure, gain and white balance
are locked and read back (`lock_controls`).

The capture time: OpenCV's ``CAP_PROP_POS_MSEC``, which on the V4L2 backend is the dequeued
``v4l2_buffer.timestamp`` (copied in ``read_frame_v4l2`` at each ``grab()``; µs resolution, on
CLOCK_MONOTONIC for uvcvideo: the first USB packet of the frame), rather than our own
``VIDIOC_DQBUF`` through ioctls: the same number with no second capture path beside OpenCV's
(its buffer handling, MJPG decoding and the controls stay as they are). A timestamp that is not
a plausible recent time on the monotonic (or the realtime) clock — a backend or driver without
one, a video file standing in for a camera — falls back to the time ``grab()`` returned; the
status says which (``clock``: ``driver`` or ``grab``).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import cv2

from service.core.config import CamerasConfig, SimConfig
from service.core.errors import CameraError
from service.core.model import StereoPair
from service.core.yuyv import from_yuyv, warm_kernels, yuyv_planes
from service.io.cameras.base import DEFAULT_FPS, check_timeout, strip_scheme
from service.io.cameras.pairing import Pairer, TimedPair

log = logging.getLogger(__name__)

__all__ = ["URL_FORM", "V4L2Source", "lock_controls", "open_source"]

URL_FORM = "v4l2:/dev/..."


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


def capture_time_ns(cap, grab_mono_ns: int, wall_minus_mono_ns: int) -> tuple[int, bool]:
    """The frame just grabbed by ``cap``: its capture time on the monotonic clock (ns) and whether
    it is the driver's buffer timestamp (``CAP_PROP_POS_MSEC``) or, when that is no plausible time
    within 2 s before the grab on the monotonic or the realtime clock, ``grab_mono_ns``."""
    try:
        stamp = round(float(cap.get(cv2.CAP_PROP_POS_MSEC)) * 1e6)
    except (AttributeError, TypeError, ValueError, OverflowError, cv2.error):
        return grab_mono_ns, False
    for clock_offset in (0, wall_minus_mono_ns):  # CLOCK_MONOTONIC, or CLOCK_REALTIME (old drivers)
        mono = stamp - clock_offset
        if stamp > 0 and -1_000_000 <= grab_mono_ns - mono <= 2_000_000_000:
            return min(mono, grab_mono_ns), True
    return grab_mono_ns, False


def wall_minus_mono_ns() -> int:
    """UNIX ns minus monotonic ns, now (maps the driver's timestamps to UNIX time): of three
    readings the one whose two wall-clock reads bracket the monotonic one most tightly (a
    preemption between the reads would shift it)."""
    best = None
    for _ in range(3):
        before = time.time_ns()
        mono = time.monotonic_ns()
        after = time.time_ns()
        if best is None or after - before < best[0]:
            best = (after - before, (before + after) // 2 - mono)
    return best[1]


def _controls_text(controls: dict[str, str]) -> str:
    """``exposure locked 150, gain auto, …`` for the status (empty before the camera opened)."""
    return ", ".join(f"{name} {state}" for name, state in controls.items())


class V4L2Source:
    """Two V4L2 webcams, captured by a background thread (latest pair kept, one slot).

    The thread opens both devices, grabs and retrieves (decodes) a frame of the camera that is
    behind, pairs the frames by capture time (`Pairer`) and hands each pair over; pairs whose
    |skew| exceeds ``max_skew_ms`` are dropped and counted. Any failure closes both cameras,
    marks the source ``degraded`` and reopens them with exponential backoff (0.25 s …
    ``max_backoff_s``); it never raises into the pipeline.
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
        pixel_format: str | None = None,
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
        # pixel_format "auto" | "yuyv" | "mjpg" (None: from the older fourcc)
        self.pixel_format = pixel_format or ("yuyv" if fourcc == "YUYV" else "mjpg")
        self.fourcc = "MJPG" if self.pixel_format == "mjpg" else "YUYV"
        self._raw = {"left": False, "right": False}  # per camera: delivering raw YUYV
        self._formats = {"left": "", "right": ""}  # per camera: the fourcc the driver gives (status)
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
            "unpaired": 0,
        }
        self._pairer = Pairer(period_ns=round(1e9 / self.fps))
        self._clock = "none yet"  # "driver" (buffer timestamps) or "grab" (the grab's return time)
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
            self._negotiate(cap, device)
            return cap
        cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{device}: cannot open with V4L2")
        fourcc = self._negotiate(cap, device)  # the format first: it decides the sizes and rates offered
        side = "left" if device == self.devices[0] else "right"
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        # a hung camera should fail the grab; where the backend ignores this, the stall is still
        # reported ("degraded" after STALL_S) and the systemd watchdog restarts the service
        cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.read_timeout_ms)
        controls = lock_controls(cap, exposure=self.exposure, gain=self.gain, white_balance=self.white_balance)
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
        if got != self.size or (fourcc != self.fourcc and self.pixel_format != "auto"):
            log.warning("%s: asked %dx%d %s, driver gives %dx%d %s", device, *self.size, self.fourcc, *got, fourcc)
        return cap

    def _negotiate(self, cap, device: str) -> str:
        """Set the pixel format (``auto``: YUYV, else MJPG when YUYV is not offered at the size
        and rate); with YUYV the raw buffer is kept (no conversion by OpenCV). The fourcc given."""
        side = "left" if device == self.devices[0] else "right"
        fourcc = self._set_format(cap, self.fourcc)
        if fourcc != "YUYV" and self.pixel_format == "auto":
            fourcc = self._set_format(cap, "MJPG")  # not offered at this size and rate
        self._raw[side] = fourcc == "YUYV" and bool(cap.set(cv2.CAP_PROP_CONVERT_RGB, 0))
        self._formats[side] = ("YUYV" if self._raw[side] else fourcc) or "?"
        if self._raw[side]:
            warm_kernels()  # the conversion's compiled code loaded now, not on the first pair
        return fourcc

    def _set_format(self, cap, fourcc: str) -> str:
        """Ask ``fourcc`` at the configured size and rate; the fourcc the driver then gives
        ("" when it gives a lower rate than asked: what ``auto`` takes as "not offered")."""
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        code = int(cap.get(cv2.CAP_PROP_FOURCC))
        got = "".join(chr((code >> 8 * i) & 0xFF) for i in range(4))
        rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if self.pixel_format == "auto" and got == "YUYV" and 0 < rate < self.fps - 0.5:
            return ""
        return got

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
            except (
                Exception
            ) as exc:  # a driver's or OpenCV's surprise: counted, reported, reopened — never the thread's end
                self._counts["grab_failures"] += 1
                self._set_state("degraded", f"capture failed ({type(exc).__name__}: {exc}); reopening")
                log.warning("cameras: capture failed (%s: %s); reopening", type(exc).__name__, exc)
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2, self.max_backoff_s)
            finally:
                for cap in caps:
                    cap.release()
                with self._cond:
                    self._closed_since_ns = time.monotonic_ns()

    def _capture(self, left: cv2.VideoCapture, right: cv2.VideoCapture) -> None:
        """Grab, time, retrieve and pair frames until a failure (then return: the caller reopens).

        With the driver's timestamps the camera behind in time is grabbed next and the frames are
        paired by `Pairer`; once a frame comes without one (this open), the cameras are grabbed
        left, right, left, ... and each right frame paired with the left one grabbed before it
        (their grab times say nothing about when the cameras exposed: nothing to choose by).
        """
        caps = {"left": left, "right": right}
        devices = dict(zip(("left", "right"), self.devices))
        last: dict[str, int | None] = {"left": None, "right": None}
        offset, offset_due = 0, 0
        by_grab = False
        held = None  # grab pairing: the left frame waiting for its right one
        self._pairer.reset()
        while not self._stop.is_set():
            if by_grab:
                side = "left" if held is None else "right"
            else:  # the camera behind in time next (left first): the frames arrive in capture order
                behind = last["left"] is None or (last["right"] is not None and last["left"] <= last["right"])
                side = "left" if behind else "right"
            cap = caps[side]
            ok = cap.grab()
            grab_mono = time.monotonic_ns()
            if not ok:
                self._counts["grab_failures"] += 1
                self._sides[side] = "grab failed"
                self._set_state("degraded", f"{devices[side]}: grab failed (unplugged?); reopening")
                return
            if grab_mono >= offset_due:  # the wall clock may be stepped or slewed: read again each second
                offset, offset_due = wall_minus_mono_ns(), grab_mono + 1_000_000_000
            t_mono, from_driver = capture_time_ns(cap, grab_mono, offset)
            ok, image = cap.retrieve()
            if not ok or image is None:
                self._counts["grab_failures"] += 1
                self._set_state("degraded", f"{devices[side]}: retrieve failed; reopening")
                return
            if not from_driver and not by_grab:
                by_grab = True
                self._pairer.reset()  # what it held is dropped: the next pair starts at a left frame
                if side == "right":
                    continue
            self._clock = "grab" if by_grab else "driver"
            last[side] = t_mono
            if by_grab:
                if side == "left":
                    held = (t_mono, image)
                else:
                    self._deliver(TimedPair(held[0], held[1], t_mono, image), offset)
                    held = None
                continue
            for pair in self._pairer.feed(side, t_mono, image):
                self._deliver(pair, offset)
            counts = self._pairer.counts
            self._counts["unpaired"] = sum(counts[k] for k in counts if k != "paired")

    def _deliver(self, timed: TimedPair, wall_minus_mono_ns: int) -> None:
        """A pair of frames (monotonic capture times) handed over, unless over the skew bound or of the wrong size."""
        img_l, img_r = timed.left, timed.right
        skew = timed.skew_ns
        self._skew_ms = skew / 1e6
        if abs(skew) > self.max_skew_ns:
            self._counts["dropped_skew"] += 1
            return
        grey = yuyv = None
        if self._raw["left"] or self._raw["right"]:  # raw YUYV: the BGR view, its Y plane, the buffer
            raw = [
                yuyv_planes(img, *self.size) if self._raw[s] else None for s, img in (("left", img_l), ("right", img_r))
            ]
            views = [
                from_yuyv(img, *self.size) if self._raw[s] else (img, None)
                for s, img in (("left", img_l), ("right", img_r))
            ]
            if views[0] is None or views[1] is None:
                self._counts["wrong_size"] += 1
                return
            (img_l, y_l), (img_r, y_r) = views
            grey = (y_l, y_r) if y_l is not None and y_r is not None else None
            yuyv = (raw[0], raw[1]) if grey is not None else None
        if any((img.shape[1], img.shape[0]) != self.size for img in (img_l, img_r)):
            self._counts["wrong_size"] += 1
            self._set_state(
                "degraded", f"frames are {img_l.shape[1]}x{img_l.shape[0]}, expected {self.size[0]}x{self.size[1]}"
            )
            return
        left_ns, right_ns = timed.left_ns + wall_minus_mono_ns, timed.right_ns + wall_minus_mono_ns
        pair = StereoPair(
            img_l,
            img_r,
            stamp_ns=left_ns,
            mono_ns=timed.left_ns,
            frame=self._frame,
            skew_ns=skew,
            left_ns=left_ns,
            right_ns=right_ns,
            grey=grey,
            yuyv=yuyv,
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
        timeout_s = check_timeout(timeout_s)
        with self._cond:
            if self._latest is None:
                self._cond.wait(timeout_s)
            pair, self._latest = self._latest, None
        return pair

    def status(self) -> dict:
        """State ("ok" / "degraded"), detail, the last pair's signed skew, the capture times' clock, counters.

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
                "format_left": self._formats["left"],
                "format_right": self._formats["right"],
                "skew_ms": round(self._skew_ms, 3),
                "clock": self._clock,
                **self._counts,
            }

    def close(self) -> None:
        """Stop the capture thread and release the cameras."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=3.0)


def open_source(config: CamerasConfig, *, sim=None, sim_config: SimConfig | None = None) -> V4L2Source:
    """The two devices of ``config.left`` and ``config.right`` (``sim``, ``sim_config``: unused)."""
    url = config.left
    if not config.right.startswith("v4l2:"):
        raise CameraError(f"cameras.right must be a v4l2: device with cameras.left = {url!r}")
    left, right = strip_scheme(url, "v4l2"), strip_scheme(config.right, "v4l2")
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
        pixel_format=config.format if config.format != "auto" or config.fourcc != "YUYV" else "yuyv",
        fail_after_s=config.fail_after_s,
    )
