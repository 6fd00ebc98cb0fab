"""The ``v4l2:`` source's capture times and pairing without a camera: two MJPG video files stand
in for two free-running webcams, each exposing on its own schedule (30 fps, a phase offset apart)
and reporting each frame's time as the V4L2 backend does (``CAP_PROP_POS_MSEC``: the buffer's
CLOCK_MONOTONIC timestamp in ms). A late grab gets the newest frame, as a driver with one buffer
gives it (the frames in between are lost, as on a real camera)."""

from __future__ import annotations

import time

import cv2
import pytest

from service.io.cameras import V4L2Source
from service.io.cameras.v4l2 import capture_time_ns
from tests.support.cameras import real_views, wait_status, write_mjpg_video

PERIOD_NS = 33_333_333


class FreeRunningCapture:
    """A real capture (an MJPG file, looped) exposing frame k at ``t0 + phase + k·period`` on the
    monotonic clock; ``grab()`` waits for the next frame, or takes the newest one when late;
    ``skip(k)`` True: that frame is lost in the camera (never delivered)."""

    def __init__(self, path: str, t0_ns: int, phase_ns: int, skip=lambda k: False):
        self.path = path
        self.cap = cv2.VideoCapture(path)
        self.t0 = t0_ns + phase_ns
        self.skip = skip
        self.k = -1
        self.grabs = 0

    def isOpened(self):
        return self.cap.isOpened()

    def grab(self):
        now = time.monotonic_ns()
        k = max(self.k + 1, (now - self.t0) // PERIOD_NS)  # the newest frame done, else the next one
        while self.skip(k):
            k += 1
        due = self.t0 + k * PERIOD_NS
        if due > now:
            time.sleep((due - now) / 1e9)
        self.k = k
        self.grabs += 1
        if not self.cap.grab():  # the file's end: loop it (a camera runs on)
            self.cap.release()
            self.cap = cv2.VideoCapture(self.path)
            return self.cap.grab()
        return True

    def retrieve(self):
        return self.cap.retrieve()

    def set(self, prop, value):  # the file's own answer (a file takes no camera settings)
        return self.cap.set(prop, value)

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return (self.t0 + self.k * PERIOD_NS) / 1e6
        return self.cap.get(prop)

    def release(self):
        self.cap.release()


def _source(tmp_path, phase_ms: float, **skips):
    views = real_views(6)
    files = {
        "left": str(write_mjpg_video(tmp_path / "left.avi", [v[0] for v in views])),
        "right": str(write_mjpg_video(tmp_path / "right.avi", [v[1] for v in views])),
    }
    t0 = time.monotonic_ns()
    phases = {"left": 0, "right": round(phase_ms * 1e6)}

    def factory(device):
        side = "left" if device == files["left"] else "right"
        return FreeRunningCapture(device, t0, phases[side], skips.get(side, lambda k: False))

    return V4L2Source(files["left"], files["right"], fps=30.0, max_skew_ms=40.0, capture_factory=factory)


def _read(source, n, timeout_s=10.0):
    pairs, deadline = [], time.monotonic() + timeout_s
    while len(pairs) < n and time.monotonic() < deadline:
        pair = source.read(0.5)
        if pair is not None:
            pairs.append(pair)
    assert len(pairs) == n, source.status()
    return pairs


@pytest.mark.parametrize("phase_ms", [float(p) for p in range(0, 34, 3)] + [16.0, 16.5, 17.0, 25.5, 32.9])
def test_free_running_cameras_pair_the_nearer_frames(tmp_path, phase_ms):
    source = _source(tmp_path, phase_ms)
    try:
        pairs = _read(source, 12)
        expected_ns = round(phase_ms * 1e6) if phase_ms <= 16.67 else round(phase_ms * 1e6) - PERIOD_NS
        now = time.time_ns()
        for pair in pairs:
            assert pair.right_ns - pair.left_ns == pair.skew_ns
            assert abs(pair.skew_ns - expected_ns) <= 2_000  # the driver's µs timestamps
            assert abs(pair.skew_ns) <= 17_000_000
            assert pair.stamp_ns == pair.left_ns and abs(pair.left_ns - now) < 5e9  # UNIX ns
            assert abs((pair.left_ns - pair.mono_ns) - (time.time_ns() - time.monotonic_ns())) < 5_000_000
        gaps = [b.mono_ns - a.mono_ns for a, b in zip(pairs, pairs[1:])]
        assert all(g > 0 and min(g % PERIOD_NS, PERIOD_NS - g % PERIOD_NS) <= 2_000 for g in gaps), gaps  # whole frames
        status = source.status()
        assert status["clock"] == "driver" and status["dropped_skew"] == 0
        assert abs(status["skew_ms"] - expected_ns / 1e6) < 0.01
    finally:
        source.close()


def test_a_camera_losing_frames_costs_only_those_pairs(tmp_path):
    """The right camera loses every 4th frame: those pairs are missing, the left frames without a
    partner counted as unpaired, every pair still the nearer frames."""
    source = _source(tmp_path, 12.0, right=lambda k: k % 4 == 2)
    try:
        pairs = _read(source, 15)
        assert all(abs(p.skew_ns - 12_000_000) <= 2_000 for p in pairs)
        assert wait_status(source, lambda s: s["unpaired"] >= 3, 2.0), source.status()
    finally:
        source.close()


def test_the_capture_time_falls_back_to_the_grab_when_the_driver_gives_none():
    class NoStamp:
        def __init__(self, value):
            self.value = value

        def get(self, prop):
            return self.value

    grab, offset = time.monotonic_ns(), time.time_ns() - time.monotonic_ns()
    assert capture_time_ns(NoStamp(0.0), grab, offset) == (grab, False)  # before the first frame
    assert capture_time_ns(NoStamp(1234.5), grab, offset) == (grab, False)  # a video file's position
    assert capture_time_ns(object(), grab, offset) == (grab, False)  # no get() at all
    t, ok = capture_time_ns(NoStamp((grab - 20_000_000) / 1e6), grab, offset)
    assert ok and abs(t - (grab - 20_000_000)) < 1_000  # the buffer's monotonic time
    t, ok = capture_time_ns(NoStamp((grab - 20_000_000 + offset) / 1e6), grab, offset)
    assert ok and abs(t - (grab - 20_000_000)) < 1_000  # a driver stamping CLOCK_REALTIME
