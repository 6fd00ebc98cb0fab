"""Frame sources: file: replay (real Middlebury images), sim: pacing and truth, v4l2 without a camera."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.core.config import CamerasConfig, load_config
from service.core.errors import CameraError
from service.core.model import TruthObject
from service.io.cameras import FileSource, SimSource, V4L2Source, open_pair_source, read_stamps, scan_recording
from service.sim.rig import SimRig
from tests.conftest import shared_path

SCENES = ("tsukuba", "venus", "teddy", "cones", "sawtooth", "bull", "poster", "barn1")


def real_views(count: int, *, grey: bool = False, size=(320, 240)) -> list[tuple[np.ndarray, np.ndarray]]:
    """Distinct real stereo pairs: Middlebury scenes cropped to ``size`` (one scene per frame)."""
    out = []
    for k in range(count):
        folder = shared_path("middlebury", SCENES[k % len(SCENES)])
        flag = cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR
        left = cv2.imread(str(folder / "left.png"), flag)
        right = cv2.imread(str(folder / "right.png"), flag)
        w, h = size
        y0 = (k // len(SCENES)) * 4  # later laps: shifted crops, still distinct
        out.append((np.ascontiguousarray(left[y0 : y0 + h, :w]), np.ascontiguousarray(right[y0 : y0 + h, :w])))
    return out


def write_recording(directory: Path, views, *, stamps=None, start=0) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for k, (left, right) in enumerate(views, start):
        assert cv2.imwrite(str(directory / f"{k:06d}_L.png"), left)
        assert cv2.imwrite(str(directory / f"{k:06d}_R.png"), right)
    if stamps is not None:
        lines = ["index,stamp_ns"] + [f"{k},{s}" for k, s in enumerate(stamps, start)]
        (directory / "stamps.csv").write_text("\n".join(lines) + "\n")
    return directory


def read_n(source, n, timeout_s=2.0):
    pairs = []
    for _ in range(n):
        pair = source.read(timeout_s)
        assert pair is not None, source.status()
        pairs.append(pair)
    return pairs


# --------------------------------------------------------------------------------------------
# file:


@pytest.mark.parametrize("grey", [False, True])
def test_file_replay_order_content_and_stamps(tmp_path, grey):
    views = real_views(5, grey=grey)
    stamps = [1_700_000_000_000_000_000 + k * 33_333_333 for k in range(5)]
    directory = write_recording(tmp_path / "rec", views, stamps=stamps)
    source = open_pair_source(CamerasConfig(left=f"file:{directory}", right="", fps=0))
    pairs = read_n(source, 5)
    assert [p.frame for p in pairs] == [0, 1, 2, 3, 4]
    assert [p.stamp_ns for p in pairs] == stamps
    for pair, (left, right) in zip(pairs, views):
        assert pair.left.shape == left.shape and pair.left.dtype == np.uint8
        assert (pair.left.ndim == 2) == grey
        np.testing.assert_array_equal(pair.left, left)  # PNG is lossless
        np.testing.assert_array_equal(pair.right, right)
    assert source.status()["state"] == "ok"
    # the end without loop: idle, says so, keeps answering None
    t0 = time.monotonic()
    assert source.read(0.1) is None
    assert 0.08 < time.monotonic() - t0 < 0.5  # waits the timeout instead of spinning
    status = source.status()
    assert status["state"] == "ended" and "loop off" in status["detail"] and status["frames"] == 5
    source.close()


def test_file_loop_starts_over(tmp_path):
    directory = write_recording(tmp_path / "rec", real_views(3))
    source = FileSource(directory, fps=0, loop=True)
    pairs = read_n(source, 8)
    assert [p.frame for p in pairs] == [0, 1, 2, 0, 1, 2, 0, 1]
    np.testing.assert_array_equal(pairs[3].left, pairs[0].left)
    assert source.status()["loops"] == 2 and source.status()["state"] == "ok"


def test_indices_need_not_be_contiguous_and_unpaired_views_are_ignored(tmp_path):
    views = real_views(3)
    directory = tmp_path / "rec"
    write_recording(directory, views[:2])
    cv2.imwrite(str(directory / "000007_L.png"), views[2][0])
    cv2.imwrite(str(directory / "000007_R.png"), views[2][1])
    cv2.imwrite(str(directory / "000009_L.png"), views[2][0])  # no right view
    (directory / "notes.txt").write_text("x")
    assert scan_recording(directory) == [0, 1, 7]


@pytest.mark.parametrize("fps", [10.0, 25.0])
def test_file_fps_pacing(tmp_path, fps):
    directory = write_recording(tmp_path / "rec", real_views(4))
    source = FileSource(directory, fps=fps, loop=True)
    n = 8
    pairs = read_n(source, n)
    gaps = np.diff([p.mono_ns for p in pairs]) / 1e9
    # frame k due at t0 + k/fps: the mean interval is the period, no drift over the run
    assert abs((pairs[-1].mono_ns - pairs[0].mono_ns) / 1e9 - (n - 1) / fps) < 0.3 / fps + 0.02
    assert np.all(gaps > 0.5 / fps)


def test_file_default_pacing_follows_the_stamps(tmp_path):
    # irregular recorded intervals: 0, 50, 150, 200 ms
    offsets_ms = [0, 50, 150, 200]
    stamps = [1_000_000_000_000 + o * 1_000_000 for o in offsets_ms]
    directory = write_recording(tmp_path / "rec", real_views(4), stamps=stamps)
    source = FileSource(directory, fps=None)
    assert source.pacing == "stamps"
    pairs = read_n(source, 4)
    got_ms = [(p.mono_ns - pairs[0].mono_ns) / 1e6 for p in pairs]
    assert np.allclose(got_ms, offsets_ms, atol=25), got_ms


def test_file_default_pacing_without_stamps_is_30_fps(tmp_path):
    directory = write_recording(tmp_path / "rec", real_views(4))
    source = FileSource(directory)
    assert source.pacing == "30 fps"
    pairs = read_n(source, 4)
    assert abs((pairs[-1].mono_ns - pairs[0].mono_ns) / 1e9 - 0.1) < 0.03
    # no stamps: the stamp is the replay's wall time
    assert abs(pairs[0].stamp_ns - time.time_ns()) < 5e9


def test_read_timeout_when_the_next_frame_is_not_due(tmp_path):
    directory = write_recording(tmp_path / "rec", real_views(2))
    source = FileSource(directory, fps=2.0)
    assert source.read(1.0) is not None
    t0 = time.monotonic()
    assert source.read(0.05) is None  # next one due in 0.5 s
    assert time.monotonic() - t0 < 0.3
    assert source.read(1.0).frame == 1  # still delivered on time, not skipped


def test_wrong_size_frames_are_counted_and_dropped(tmp_path):
    good = real_views(4)
    small = real_views(1, size=(300, 200))[0]
    views = [good[0], small, good[1], (good[2][0], small[1]), good[3]]
    directory = write_recording(tmp_path / "rec", views)
    source = FileSource(directory, fps=0)
    pairs = read_n(source, 3)
    assert [p.frame for p in pairs] == [0, 2, 4]
    status = source.status()
    assert status["wrong_size"] == 2 and status["frames"] == 3
    source2 = FileSource(directory, fps=0)
    read_n(source2, 1)
    source2.read(0.0)  # hits frame 1: wrong size, dropped
    s2 = source2.status()
    assert s2["state"] == "degraded" and "000001_L.png is 300x200, expected 320x240" in s2["detail"]


def test_a_corrupt_png_is_counted_not_fatal(tmp_path):
    directory = write_recording(tmp_path / "rec", real_views(3))
    (directory / "000001_R.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    source = FileSource(directory, fps=0)
    assert [p.frame for p in read_n(source, 2)] == [0, 2]
    assert source.status()["unreadable"] == 1


def test_grey_and_colour_views_mixed_become_colour(tmp_path):
    colour = real_views(1)[0]
    directory = write_recording(tmp_path / "rec", [(colour[0], cv2.cvtColor(colour[1], cv2.COLOR_BGR2GRAY))])
    pair = FileSource(directory, fps=0).read(1.0)
    assert pair.left.shape == pair.right.shape == (240, 320, 3)


def test_bad_recordings_are_clear_errors(tmp_path):
    with pytest.raises(CameraError, match="not a directory"):
        FileSource(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="no NNNNNN_L.png / NNNNNN_R.png pairs"):
        FileSource(tmp_path / "empty")
    directory = write_recording(tmp_path / "rec", real_views(2), stamps=[5, 6])
    (directory / "stamps.csv").write_text("0,5\n1,soon\n")
    with pytest.raises(CameraError, match=r"stamps.csv:2: index and stamp_ns must be integers"):
        FileSource(directory)
    (directory / "stamps.csv").write_text("1,5\n")
    with pytest.raises(CameraError, match="no stamp for frame 000000"):
        FileSource(directory)
    # trailing frames without stamps (a recorder killed midway): replayed up to the last stamp
    (directory / "stamps.csv").write_text("0,5\n")
    assert FileSource(directory).indices == [0]
    with pytest.raises(CameraError, match="file: needs a directory"):
        open_pair_source(CamerasConfig(left="file:", right=""))


def test_read_stamps_formats(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("0,100\n\n2,300\n")
    assert read_stamps(path) == {0: 100, 2: 300}
    path.write_text("index,stamp_ns\n0,100\n")
    assert read_stamps(path) == {0: 100}
    path.write_bytes(b"\xff\xfe\xfa")
    with pytest.raises(CameraError, match="not a text file"):
        read_stamps(path)


def test_config_to_file_source(tmp_path):
    directory = write_recording(tmp_path / "rec", real_views(2))
    config = load_config(overrides=[f"cameras.left=file:{directory}", "cameras.fps=0", "cameras.loop=true"]).cameras
    source = open_pair_source(config)
    assert isinstance(source, FileSource) and source.loop and source.fps == 0


# --------------------------------------------------------------------------------------------
# sim:


class RenderedRig:
    """A real rendered scene (service.sim.render): a ball rolling towards the rig on a textured floor.

    Poses are rendered once (cheap tests); ``pair(k)`` returns pose ``k % n`` with its truth.
    """

    def __init__(self, n=4, size=(320, 240)):
        from service.sim import render

        left_cam, right_cam = render.stereo_rig(f_px=300.0, baseline_cm=6.0, width=size[0], height=size[1])
        floor = render.Floor(seed=3)
        self.frames = []
        for k in range(n):
            y = 150.0 - 20.0 * k
            ball = render.Sphere(centre_cm=np.array([10.0, y, 6.0]), radius_cm=6.0)
            left = render.render(left_cam, [floor, ball], supersample=1)
            right = render.render(right_cam, [floor, ball], supersample=1)
            truth = [
                TruthObject(
                    id=1, label="ball", distance_m=float(np.hypot(10.0, y)) / 100, x_cm=10.0, y_cm=y, radius_cm=6.0
                )
            ]
            self.frames.append((left, right, truth))
        self.calls = []

    def pair(self, index):
        self.calls.append(index)
        return self.frames[index % len(self.frames)]


@pytest.fixture(scope="module")
def rig():
    return RenderedRig()


def test_sim_pacing_without_drift_and_truth(rig):
    rig.calls.clear()
    source = SimSource(rig, fps=30.0)
    pairs = read_n(source, 16)
    assert [p.frame for p in pairs] == list(range(16)) == rig.calls
    span = (pairs[-1].mono_ns - pairs[0].mono_ns) / 1e9
    assert abs(span - 15 / 30) < 0.02, span
    # capture stamps: when each frame became available (after its render, as a camera's grab),
    # wall and monotonic stamps moving together, on average exactly 1/fps apart
    stamps = np.array([p.stamp_ns for p in pairs])
    monos = np.array([p.mono_ns for p in pairs])
    assert np.all(np.diff(stamps) > 0)
    assert np.array_equal(np.diff(stamps), np.diff(monos))
    assert abs((stamps[-1] - stamps[0]) / 15 - 1e9 / 30) < 2e6
    for pair in pairs:
        assert pair.truth is not None and isinstance(pair.truth, tuple)
        assert pair.truth[0].distance_m == rig.frames[pair.frame % 4][2][0].distance_m
        assert pair.left.shape == (240, 320, 3) and pair.skew_ns == 0
    status = source.status()
    assert status["state"] == "ok" and status["frames"] == 16 and status["skipped"] == 0


def test_sim_skips_frames_when_the_reader_is_slow(rig):
    source = SimSource(rig, fps=50.0)
    first = source.read(1.0)
    time.sleep(0.2)  # ten frame periods without reading
    second = source.read(1.0)
    assert second.frame >= first.frame + 8  # the newest frame, like a camera with one buffer
    assert source.status()["skipped"] == second.frame - first.frame - 1
    # still on the original grid: each stamp lies within one period after its frame's due time
    expected = (second.frame - first.frame) * round(1e9 / 50)
    assert abs((second.stamp_ns - first.stamp_ns) - expected) < round(1e9 / 50)


def test_sim_unpaced(rig):
    source = SimSource(rig, fps=0)
    t0 = time.monotonic()
    pairs = read_n(source, 20)
    assert time.monotonic() - t0 < 0.5
    assert [p.frame for p in pairs] == list(range(20))


def test_sim_wrong_size_counted(rig):
    source = SimSource(rig, fps=0, width=640, height=480)
    assert source.read(0.05) is None
    status = source.status()
    assert status["wrong_size"] >= 1 and status["state"] == "degraded"


def test_sim_url_with_a_given_rig(rig):
    source = open_pair_source(CamerasConfig(left="sim:", right="", fps=15.0), sim=rig)
    assert isinstance(source, SimSource) and source.fps == 15.0
    assert source.read(1.0).truth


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
        time.sleep(0.6)
        status = source.status()
        assert status["state"] == "degraded"
        assert str(left) in status["detail"] and "no such device" in status["detail"] and "retry in" in status["detail"]
        assert status["reopens"] >= 2  # backoff 0.25, 0.5, ...
        # a device node that exists but is not a camera: still degraded, still retrying
        left.write_bytes(b"")
        right.write_bytes(b"")
        time.sleep(1.2)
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


def test_bad_timeouts_are_value_errors(tmp_path, rig):
    with pytest.raises(ValueError, match="timeout_s must be >= 0"):
        SimSource(rig).read(-1)
    with pytest.raises(ValueError, match="timeout_s must be >= 0"):
        SimSource(rig).read(float("nan"))


# --------------------------------------------------------------------------------------------
# ranging record → file: round trip


def run_cli(*argv, timeout=60):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    return subprocess.run(
        [sys.executable, "-m", "service", *argv], cwd=root, capture_output=True, text=True, timeout=timeout
    )


def test_record_from_a_file_source_round_trips(tmp_path):
    from service.cli.tools import record

    views = real_views(6)
    stamps = [1_600_000_000_000_000_000 + 40_000_000 * k for k in range(6)]
    src_dir = write_recording(tmp_path / "src", views, stamps=stamps)
    summary = record(FileSource(src_dir, fps=0), tmp_path / "out")
    assert summary["pairs"] == 6 and summary["source"]["state"] == "ended"
    replay = FileSource(tmp_path / "out", fps=0)
    pairs = read_n(replay, 6)
    assert [p.frame for p in pairs] == list(range(6))
    assert [p.stamp_ns for p in pairs] == stamps  # the capture stamps travel into stamps.csv
    for pair, (left, right) in zip(pairs, views):
        np.testing.assert_array_equal(pair.left, left)
        np.testing.assert_array_equal(pair.right, right)
    # and the recording replays at its recorded rate by default
    assert FileSource(tmp_path / "out").pacing == "stamps"


def test_record_from_sim_keeps_truth_and_renumbers(tmp_path, rig):
    from service.cli.tools import record

    source = SimSource(rig, fps=0)
    source.read(1.0)  # start mid-run: the recording still starts at 000000
    summary = record(source, tmp_path / "out", count=5)
    assert summary["pairs"] == 5
    assert scan_recording(tmp_path / "out") == [0, 1, 2, 3, 4]
    truth_lines = (tmp_path / "out" / "truth.csv").read_text().splitlines()
    assert truth_lines[0] == "index,id,label,distance_m,x_cm,y_cm,radius_cm"
    # frames 1..5 of the rig became 0..4; their truth goes with them
    expected = [rig.frames[(k + 1) % 4][2][0].distance_m for k in range(5)]
    got = [float(line.split(",")[3]) for line in truth_lines[1:]]
    assert np.allclose(got, expected, atol=1e-6)
    replay = read_n(FileSource(tmp_path / "out", fps=0), 5)
    np.testing.assert_array_equal(replay[0].left, rig.frames[1][0])


def test_record_seconds_limit_and_refuses_to_overwrite(tmp_path, rig):
    from service.cli.tools import record

    t0 = time.monotonic()
    summary = record(SimSource(rig, fps=20.0), tmp_path / "out", seconds=0.5)
    assert time.monotonic() - t0 < 1.5
    assert 6 <= summary["pairs"] <= 12
    with pytest.raises(CameraError, match="already holds a recording"):
        record(SimSource(rig, fps=0), tmp_path / "out", count=1)
    with pytest.raises(ValueError, match="--count must be >= 1"):
        record(SimSource(rig, fps=0), tmp_path / "out2", count=0)


@pytest.mark.system
def test_record_cli_round_trip(tmp_path):
    views = real_views(4)
    src_dir = write_recording(tmp_path / "src", views)
    result = run_cli("record", "--left", f"file:{src_dir}", "--out", str(tmp_path / "out"), "--fps", "0")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"recorded 4 pairs to {tmp_path / 'out'}"
    pairs = read_n(FileSource(tmp_path / "out", fps=0), 4)
    for pair, (left, _) in zip(pairs, views):
        np.testing.assert_array_equal(pair.left, left)
    # bad input: one line, exit 2, no traceback
    bad = run_cli("record", "--left", f"file:{tmp_path / 'nothere'}", "--out", str(tmp_path / "o2"))
    assert bad.returncode == 2 and "not a directory" in bad.stderr and "Traceback" not in bad.stderr
    bad = run_cli("record", "--left", "rtsp://x", "--out", str(tmp_path / "o3"))
    assert bad.returncode == 2 and "cameras.left: must be a source URL" in bad.stderr


@pytest.mark.system
def test_record_cli_from_sim(tmp_path):
    pytest.importorskip("service.sim.rig", reason="service/sim/rig.py not written yet")
    result = run_cli("record", "--left", "sim:", "--out", str(tmp_path / "out"), "--count", "3", "--fps", "0")
    assert result.returncode == 0, result.stderr
    # the project's rig built from the config (sim: URL, SimConfig): three pairs with their truth
    assert scan_recording(tmp_path / "out") == [0, 1, 2]
    pairs = read_n(FileSource(tmp_path / "out", fps=0), 3)
    assert all(p.left.shape == (240, 320, 3) for p in pairs)
    truth = (tmp_path / "out" / "truth.csv").read_text().splitlines()[1:]
    assert {int(line.split(",")[0]) for line in truth} == {0, 1, 2}
    assert all(0.3 < float(line.split(",")[3]) < 5.0 for line in truth)  # balls at 0.6-4 m


def write_mjpg_video(path: Path, frames) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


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


def wait_status(source, predicate, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate(source.status()):
            return True
        time.sleep(0.05)
    return predicate(source.status())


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


def test_sim_loop_cache_renders_each_loop_frame_once():
    from service.sim.rig import SimRig

    sim = SimRig(supersample=1, loop_s=0.2, fps=30.0)  # a 6-frame loop
    assert sim.loop_frames == 6
    source = SimSource(sim, fps=0)
    pairs = [source.read(1.0) for _ in range(13)]
    counts = source.status()
    assert counts["rendered"] == 6 and counts["cached"] == 7 and counts["frames"] == 13
    for p in pairs[6:]:
        first = pairs[p.frame % 6]
        assert np.array_equal(p.left, first.left) and np.array_equal(p.right, first.right)  # the same every pass
        assert p.truth == first.truth
    # the JPEG (quality 90) adds little to the sim's own degradation (noise sigma 2, MJPEG 75)
    left, right, truth = sim.pair(3)
    assert np.abs(pairs[3].left.astype(int) - left).mean() < 1.5
    assert np.abs(pairs[3].right.astype(int) - right).mean() < 1.5
    assert pairs[3].truth == tuple(truth)
    plain = SimSource(sim, fps=0, cache_quality=None)
    for _ in range(8):
        plain.read(1.0)
    assert plain.status()["rendered"] == 8 and plain.status()["cached"] == 0
    with pytest.raises(ValueError, match="cache_quality"):
        SimSource(sim, cache_quality=0)


def _read_loop(sim, n):
    source = SimSource(sim, fps=0)
    pairs = [source.read(1.0) for _ in range(n)]
    source.close()
    return source, pairs


def test_sim_loop_is_stored_and_a_restart_renders_nothing(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    first, pairs = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 7)
    assert first.status()["rendered"] == 6 and first.status()["stored"] == 0
    assert len(list(tmp_path.glob("sim_loop_*.npz"))) == 1 and not list(tmp_path.glob(".*.tmp"))
    again, replayed = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 7)
    status = again.status()
    assert status["rendered"] == 0 and status["stored"] == 6 and status["cached"] == 7
    for a, b in zip(pairs, replayed):  # the same frames and truth as the run that rendered them
        assert a.frame == b.frame and a.truth == b.truth
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    # another rig (another seed) is another loop: rendered, not taken from the store
    other, _ = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=5, background_store=store), 2)
    assert other.status()["stored"] == 0 and other.status()["rendered"] == 2


def test_a_damaged_stored_sim_loop_is_rendered_again(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    _, pairs = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    (path,) = tmp_path.glob("sim_loop_*.npz")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a truncated file
    source, again = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    assert source.status()["stored"] == 0 and source.status()["rendered"] == 6
    assert all(np.array_equal(a.left, b.left) for a, b in zip(pairs, again))
    # a stored image that does not decode: that frame alone is rendered again
    with np.load(path) as stored:
        data = {name: stored[name] for name in stored.files}
    blob = data["jpeg"].copy()
    blob[data["offsets"][2] : data["offsets"][3]] = 0  # frame 1's left view
    store.save_arrays(source._store_key, {"jpeg": blob, "offsets": data["offsets"]}, prefix="sim_loop")
    source, again = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    assert source.status()["stored"] == 6 and source.status()["rendered"] == 1
    assert all(np.array_equal(a.left, b.left) and a.truth == b.truth for a, b in zip(pairs, again))


def test_sim_loop_prerendered_in_worker_processes_matches_the_in_process_render(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    rig = SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store)
    source = SimSource(rig, fps=0, prerender=2)
    status = source.status()
    assert status["prerendered"] == 6 and status["rendered"] == 0  # this process rendered nothing
    assert len(list(tmp_path.glob("sim_loop_*.npz"))) == 1  # stored before the first frame
    pairs = [source.read(1.0) for _ in range(8)]
    assert source.status()["rendered"] == 0 and source.status()["cached"] == 8
    _, reference = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3), 8)  # no store: rendered here
    for a, b in zip(pairs, reference):
        assert a.frame == b.frame and a.truth == b.truth
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    # a restart reads the stored loop: no workers, nothing rendered
    again = SimSource(SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store), fps=0, prerender=2)
    assert again.status()["stored"] == 6 and again.status()["prerendered"] == 0


def test_stored_sim_loop_is_read_from_its_file_and_survives_the_file_shrinking(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    _, pairs = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    (path,) = tmp_path.glob("sim_loop_*.npz")
    source = SimSource(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), fps=0)
    assert source.status()["stored"] == 6
    first = source.read(1.0)  # frame 0, read from the file
    assert np.array_equal(first.left, pairs[0].left)
    with open(path, "r+b") as handle:  # the file loses its second half while the source runs
        handle.truncate(path.stat().st_size // 2)
    again = [source.read(1.0) for _ in range(5)]
    source.close()
    status = source.status()
    assert status["rendered"] >= 1 and status["cached"] + status["rendered"] == 6  # unreadable frames rendered
    for a, b in zip(pairs[1:], again):
        assert a.frame == b.frame and a.truth == b.truth
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)


class _UnrebuildableRig(SimRig):
    """A rig whose copy in a worker process cannot be built (its constructor gets an unknown argument)."""

    @property
    def rebuild_args(self) -> dict:
        return {**super().rebuild_args, "no_such_argument": 1}


def test_sim_prerender_failing_in_the_workers_falls_back_to_rendering_on_demand(tmp_path, caplog):
    from service.sim.cache import BackgroundCache

    store = BackgroundCache(tmp_path)
    rig = _UnrebuildableRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store)
    with caplog.at_level("WARNING", logger="service.sim.source"):
        source = SimSource(rig, fps=0, prerender=2)
    assert "rendering on demand" in caplog.text and "no_such_argument" in caplog.text  # the worker's error
    assert source.status()["prerendered"] == 0
    pairs = [source.read(1.0) for _ in range(7)]
    source.close()
    assert source.status()["rendered"] == 6 and source.status()["cached"] == 1
    assert all(p is not None and p.left.shape == (240, 320, 3) for p in pairs)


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
