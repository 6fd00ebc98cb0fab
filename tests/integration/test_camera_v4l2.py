"""The ``v4l2:`` source without a camera: missing devices, the capture path on MJPG files, stalls,
skew, failing after ``cameras.fail_after_s``, control locking."""

from __future__ import annotations

import time

import cv2
import pytest

from service.core.config import CamerasConfig
from service.core.errors import CameraError
from service.io.cameras import V4L2Source, open_pair_source
from tests.support.cameras import real_views, run_cli, wait_status, write_mjpg_video

# --------------------------------------------------------------------------------------------
# v4l2: (no camera on this machine)


def test_v4l2_missing_device_degraded_and_retrying(tmp_path):
    left, right = tmp_path / "video98", tmp_path / "video99"
    source = open_pair_source(CamerasConfig(left=f"v4l2:{left}", right=f"v4l2:{right}", fps=30.0))
    assert isinstance(source, V4L2Source)
    try:
        t0 = time.monotonic()
        assert source.read(0.3) is None  # no raise, just nothing
        assert 0.25 < time.monotonic() - t0 < 1.0
        assert wait_status(source, lambda s: s["reopens"] >= 2, 0.6), source.status()  # by the former fixed wait
        status = source.status()
        assert status["state"] == "degraded"
        assert str(left) in status["detail"] and "no such device" in status["detail"] and "retry in" in status["detail"]
        assert status["reopens"] >= 2  # backoff 0.25, 0.5, ...
        # a device node that exists but is not a camera: still degraded, still retrying
        left.write_bytes(b"")
        right.write_bytes(b"")
        assert wait_status(source, lambda s: "cannot open" in s["detail"], 1.2), source.status()
        status = source.status()
        assert status["state"] == "degraded" and "cannot open" in status["detail"]
    finally:
        t0 = time.monotonic()
        source.close()
        assert time.monotonic() - t0 < 3.0
    assert source.status()["state"] == "closed"


def test_v4l2_needs_two_absolute_devices():
    with pytest.raises(CameraError, match="absolute device path"):
        open_pair_source(CamerasConfig(left="v4l2:video0", right="v4l2:video1"))


# --------------------------------------------------------------------------------------------
# the capture path: MJPG video files stand in for the cameras


def test_capture_path_grabs_pairs_and_resumes_after_the_devices_vanish(tmp_path):
    """The V4L2 source's grab/retrieve/reopen loop on real captures: MJPG video files opened with
    cv2.VideoCapture stand in for the two cameras. The end of a file is a failed grab (a camera
    unplugged): degraded, reopened with backoff, frames resume; files removed = devices gone."""
    views = real_views(8)
    left = write_mjpg_video(tmp_path / "left.avi", [left_view for left_view, _ in views])
    right = write_mjpg_video(tmp_path / "right.avi", [right_view for _, right_view in views])
    source = V4L2Source(str(left), str(right), max_skew_ms=1000.0, capture_factory=lambda d: cv2.VideoCapture(d))
    try:
        pairs = []
        deadline = time.monotonic() + 8
        while len(pairs) < 3 and time.monotonic() < deadline:
            pair = source.read(0.5)
            if pair is not None:
                pairs.append(pair)
        assert len(pairs) == 3, source.status()
        for pair in pairs:
            assert pair.left.shape == (240, 320, 3) and pair.right.shape == (240, 320, 3)
            assert 0 <= pair.skew_ns < 1e9  # measured between the two grabs
            assert abs(pair.stamp_ns - time.time_ns()) < 10e9
        assert [p.frame for p in pairs] == sorted({p.frame for p in pairs})  # increasing, never repeated
        # the files ended at least once in between: grab failed → reopened → frames again
        assert wait_status(source, lambda s: s["grab_failures"] >= 1, 5.0)
        # devices gone: degraded, retrying, no exception
        left.rename(tmp_path / "left.gone")
        right.rename(tmp_path / "right.gone")
        assert wait_status(source, lambda s: s["state"] == "degraded" and "no such device" in s["detail"], 5.0)
        retries = source.status()["reopens"]
        while source.read(0.0) is not None:
            pass
        assert source.read(0.3) is None
        assert wait_status(source, lambda s: s["reopens"] > retries, 3.0)
        # back: resumes
        (tmp_path / "left.gone").rename(left)
        (tmp_path / "right.gone").rename(right)
        pair = None
        deadline = time.monotonic() + 10
        while pair is None and time.monotonic() < deadline:
            pair = source.read(0.5)
        assert pair is not None and pair.frame > pairs[-1].frame
        assert source.status()["state"] == "ok"
    finally:
        source.close()


def test_capture_path_drops_pairs_over_the_skew_bound(tmp_path):
    views = real_views(4)
    left = write_mjpg_video(tmp_path / "left.avi", [left_view for left_view, _ in views])
    right = write_mjpg_video(tmp_path / "right.avi", [right_view for _, right_view in views])
    source = V4L2Source(str(left), str(right), max_skew_ms=0.0, capture_factory=lambda d: cv2.VideoCapture(d))
    try:
        # no two grabs happen at the same nanosecond: every pair is over a 0 ms bound
        assert wait_status(source, lambda s: s["dropped_skew"] >= 3, 8.0), source.status()
        assert source.status()["frames"] == 0 and source.status()["skew_ms"] > 0
    finally:
        source.close()


class StallingCapture:
    """A real capture (an MJPG file) whose grab() blocks like a hung camera after a few frames."""

    def __init__(self, path, frames_before_stall, release_event):
        self.cap = cv2.VideoCapture(path)
        self.left = frames_before_stall
        self.release_event = release_event

    def isOpened(self):
        return self.cap.isOpened()

    def grab(self):
        if self.left <= 0:
            self.release_event.wait(5.0)  # hung in the driver
            return False
        self.left -= 1
        return self.cap.grab()

    def retrieve(self):
        return self.cap.retrieve()

    def set(self, prop, value):  # the file's own answer (a file takes no camera settings)
        return self.cap.set(prop, value)

    def get(self, prop):
        return self.cap.get(prop)

    def release(self):
        self.cap.release()


def test_a_stalled_camera_is_degraded_within_a_second(tmp_path):
    import threading

    views = real_views(6)
    left = write_mjpg_video(tmp_path / "left.avi", [left_view for left_view, _ in views])
    right = write_mjpg_video(tmp_path / "right.avi", [right_view for _, right_view in views])
    unblock = threading.Event()
    source = V4L2Source(
        str(left), str(right), max_skew_ms=1000.0, capture_factory=lambda d: StallingCapture(d, 3, unblock)
    )
    try:
        assert source.read(3.0) is not None
        # frames stop; grab() hangs: degraded, reported within 1 s of the last pair
        t_stall = time.monotonic()
        assert wait_status(source, lambda s: s["state"] == "degraded", 1.5)
        assert time.monotonic() - t_stall < 1.2
        assert "no pair for" in source.status()["detail"]
        source.read(0.0)  # the last pair grabbed before the stall, if not read yet
        assert source.read(0.2) is None
    finally:
        unblock.set()
        source.close()


# --------------------------------------------------------------------------------------------
# a camera that cannot open: named (both if both), failed after cameras.fail_after_s


def test_both_missing_cameras_are_named_and_fail_after_the_configured_time(tmp_path):
    left, right = tmp_path / "video9", tmp_path / "video8"
    source = open_pair_source(CamerasConfig(left=f"v4l2:{left}", right=f"v4l2:{right}", fail_after_s=1.0))
    try:
        assert wait_status(source, lambda s: s["reopens"] >= 1, 2.0)
        status = source.status()
        assert status["state"] == "degraded"  # not yet failed
        assert f"left camera {left}: no such device" in status["detail"]
        assert f"right camera {right}: no such device" in status["detail"]
        assert status["left"] == f"{left}: no such device" and status["right"] == f"{right}: no such device"
        t0 = time.monotonic()
        assert wait_status(source, lambda s: s["state"] == "failed", 3.0), source.status()
        status = source.status()
        assert str(left) in status["detail"] and str(right) in status["detail"]
        assert "cameras.fail_after_s = 1" in status["detail"] and "still retrying" in status["detail"]
        reopens = status["reopens"]
        assert wait_status(source, lambda s: s["reopens"] > reopens, 3.0)  # still retried
    finally:
        source.close()
    assert time.monotonic() - t0 < 3.0


def test_one_missing_camera_is_named_alone_and_a_late_camera_resumes(tmp_path):
    views = real_views(6)
    left = write_mjpg_video(tmp_path / "left.avi", [left_view for left_view, _ in views])
    right = tmp_path / "right.avi"  # not there yet
    source = V4L2Source(
        str(left),
        str(right),
        max_skew_ms=1000.0,
        fail_after_s=0.8,
        max_backoff_s=0.3,
        capture_factory=lambda d: cv2.VideoCapture(d),
    )
    try:
        assert wait_status(source, lambda s: s["state"] == "failed", 3.0), source.status()
        status = source.status()
        assert status["left"] == "ok" and status["right"] == f"{right}: no such device"
        assert f"right camera {right}: no such device" in status["detail"] and "left camera" not in status["detail"]
        write_mjpg_video(right, [right_view for _, right_view in views])  # plugged in later
        pair = None
        deadline = time.monotonic() + 8
        while pair is None and time.monotonic() < deadline:
            pair = source.read(0.5)
        assert pair is not None, source.status()
        assert source.status()["state"] == "ok" and source.status()["right"] == "ok"
    finally:
        source.close()


def test_fail_after_zero_never_fails(tmp_path):
    source = V4L2Source(str(tmp_path / "a"), str(tmp_path / "b"), fail_after_s=0.0, max_backoff_s=0.2)
    try:
        time.sleep(1.0)
        assert source.status()["state"] == "degraded"
    finally:
        source.close()
    with pytest.raises(ValueError, match="fail_after_s must be >= 0"):
        V4L2Source("/dev/null", "/dev/zero", fail_after_s=-1)


@pytest.mark.system
def test_record_on_missing_cameras_exits_1_with_0_pairs_naming_both(tmp_path):
    left, right = tmp_path / "video9", tmp_path / "video8"
    t0 = time.monotonic()
    result = run_cli(
        "record",
        "--left",
        f"v4l2:{left}",
        "--right",
        f"v4l2:{right}",
        "--out",
        str(tmp_path / "out"),
        "--set",
        "cameras.fail_after_s=1",
    )
    assert result.returncode == 1, result
    assert time.monotonic() - t0 < 30
    lines = [line for line in result.stderr.splitlines() if line.startswith("ranging record:")]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(
        f"ranging record: 0 pairs recorded to {tmp_path / 'out'} (failed: left camera {left}: "
        f"no such device; right camera {right}: no such device"
    )
    assert "Traceback" not in result.stderr and "recorded 0 pairs" not in result.stdout


@pytest.mark.system
def test_fail_after_is_a_checked_config_key():
    assert CamerasConfig().fail_after_s == 30.0
    result = run_cli(
        "record",
        "--left",
        "v4l2:/dev/video9",
        "--right",
        "v4l2:/dev/video8",
        "--out",
        "/tmp/x",
        "--set",
        "cameras.fail_after_s=-1",
    )
    assert result.returncode == 2
    assert (
        result.stderr.strip()
        == "ranging: error: cameras.fail_after_s: must be >= 0.0, got -1.0 (--set cameras.fail_after_s=-1)"
    )


class _Controls:
    """The property side of a V4L2 capture whose driver holds only some controls (no camera
    hardware on the build machine: the real backend is exercised on a robot)."""

    def __init__(self, holds: set[int]):
        self.holds = holds
        self.values: dict[int, float] = {}

    def set(self, prop: int, value: float) -> bool:
        if prop in self.holds:
            self.values[prop] = float(value)
            return True
        return False

    def get(self, prop: int) -> float:
        return self.values.get(prop, -1.0)


def test_lock_controls_reports_what_the_driver_holds():
    import cv2

    from service.io.cameras import lock_controls

    cap = _Controls({cv2.CAP_PROP_AUTO_EXPOSURE, cv2.CAP_PROP_EXPOSURE, cv2.CAP_PROP_AUTO_WB})
    got = lock_controls(cap, exposure=150.0, gain=20.0, white_balance=4500.0)
    assert got == {"exposure": "locked 150", "gain": "refused (reads -1)", "white_balance": "refused (reads -1)"}
    assert cap.values[cv2.CAP_PROP_AUTO_EXPOSURE] == 1  # V4L2's manual mode
    assert lock_controls(cap, exposure=None, gain=None, white_balance=None) == {
        "exposure": "auto",
        "gain": "auto",
        "white_balance": "auto",
    }
    assert cap.values[cv2.CAP_PROP_AUTO_EXPOSURE] == 3 and cap.values[cv2.CAP_PROP_AUTO_WB] == 1


class YuyvDriverCapture:
    """A real capture (an MJPG file) behind a driver that offers YUYV up to ``yuyv_fps``: the
    format, size and rate asked are read back as a UVC driver reports them, and with
    ``CAP_PROP_CONVERT_RGB`` off ``retrieve()`` gives the raw YUYV buffer (1 × 2·W·H bytes, as
    OpenCV's V4L2 backend does)."""

    def __init__(self, path, yuyv_fps):
        self.cap = cv2.VideoCapture(path)
        self.yuyv_fps = yuyv_fps
        self.props = {cv2.CAP_PROP_CONVERT_RGB: 1.0}

    def isOpened(self):
        return self.cap.isOpened()

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def get(self, prop):
        yuyv = self.props.get(cv2.CAP_PROP_FOURCC) == cv2.VideoWriter_fourcc(*"YUYV")
        if prop == cv2.CAP_PROP_FPS:
            return min(self.props.get(prop, 30.0), self.yuyv_fps) if yuyv else self.props.get(prop, 30.0)
        return self.props.get(prop, 0.0)

    def grab(self):
        return self.cap.grab()

    def retrieve(self):
        ok, image = self.cap.retrieve()
        raw = self.props.get(cv2.CAP_PROP_FOURCC) == cv2.VideoWriter_fourcc(*"YUYV")
        if ok and raw and not self.props[cv2.CAP_PROP_CONVERT_RGB]:
            return ok, cv2.cvtColor(image, cv2.COLOR_BGR2YUV_YUYV).reshape(1, -1)
        return ok, image

    def release(self):
        self.cap.release()


@pytest.mark.parametrize(
    ("pixel_format", "yuyv_fps", "raw"),
    [("auto", 30.0, True), ("auto", 10.0, False), ("yuyv", 10.0, True), ("mjpg", 30.0, False)],
)
def test_pixel_format_yuyv_gives_the_y_plane_and_auto_falls_back_to_mjpg(tmp_path, pixel_format, yuyv_fps, raw):
    """``cameras.format``: YUYV kept raw (the BGR view converted, the Y plane as ``grey``);
    ``auto`` takes MJPG when the driver gives YUYV only at a lower rate than asked."""
    from service.sim.render import Floor, render, stereo_rig

    views = [
        tuple(render(cam, [Floor(seed=k)], supersample=1) for cam in stereo_rig(f_px=293.0, baseline_cm=16.0))
        for k in range(2)
    ]  # rendered textured floors
    left = write_mjpg_video(tmp_path / "left.avi", [left_view for left_view, _ in views])
    right = write_mjpg_video(tmp_path / "right.avi", [right_view for _, right_view in views])
    source = V4L2Source(
        str(left),
        str(right),
        max_skew_ms=1000.0,
        pixel_format=pixel_format,
        capture_factory=lambda d: YuyvDriverCapture(d, yuyv_fps),
    )
    try:
        pair = source.read(5.0)
        assert pair is not None, source.status()
        status = source.status()
        assert status["format_left"] == status["format_right"] == ("YUYV" if raw else "MJPG")
        assert pair.left.shape == pair.right.shape == (240, 320, 3)
        if raw:
            for view, y in zip((pair.left, pair.right), pair.grey):
                assert y.shape == (240, 320) and y.dtype == "uint8"
                again = cv2.cvtColor(view, cv2.COLOR_BGR2YUV_YUYV)[:, :, 0]  # the view is the buffer's colour
                assert abs(again.astype(int) - y).mean() < 1.5
            for view, y, raw_view in zip((pair.left, pair.right), pair.grey, pair.yuyv):  # the buffers as delivered
                assert raw_view.shape == (240, 320, 2) and (raw_view[:, :, 0] == y).all()
                assert (cv2.cvtColor(raw_view, cv2.COLOR_YUV2BGR_YUYV) == view).all()
        else:
            assert pair.grey is None and pair.yuyv is None
    finally:
        source.close()


def test_camera_format_is_a_checked_config_key():
    from service.core.config import load_config
    from service.core.errors import ConfigError

    assert load_config(None, ["cameras.format=yuyv"]).cameras.format == "yuyv"
    assert load_config(None, []).cameras.format == "auto"
    with pytest.raises(ConfigError, match="cameras.format"):
        load_config(None, ["cameras.format=nv12"])


class RaisingCapture(StallingCapture):
    """A real capture (an MJPG file) whose retrieve() raises once, as OpenCV may on a corrupt buffer."""

    raised = False  # one surprise across both cameras and every reopen

    def retrieve(self):
        if not RaisingCapture.raised and self.left < 8:
            RaisingCapture.raised = True
            raise cv2.error("corrupt buffer (a test's)")
        return self.cap.retrieve()

    def grab(self):
        if not self.cap.grab():  # the file's end: loop it (a camera runs on)
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            return self.cap.grab()
        self.left -= 1
        return True


def test_an_exception_in_the_capture_is_counted_and_the_cameras_reopened(tmp_path):
    """An error no capture path expects ends neither the capture thread nor the pairs."""
    views = real_views(6)
    left = write_mjpg_video(tmp_path / "left.avi", [left_view for left_view, _ in views])
    right = write_mjpg_video(tmp_path / "right.avi", [right_view for _, right_view in views])
    RaisingCapture.raised = False
    source = V4L2Source(
        str(left), str(right), max_skew_ms=1000.0, capture_factory=lambda d: RaisingCapture(d, 10, None)
    )
    try:
        assert wait_status(source, lambda s: s["grab_failures"] >= 1, 5.0), source.status()
        assert RaisingCapture.raised
        got = [source.read(3.0) for _ in range(3)]  # the thread lives on: the cameras reopened, pairs again
        assert all(pair is not None for pair in got), source.status()
        assert source.status()["state"] == "ok" and source._thread.is_alive()
    finally:
        source.close()
