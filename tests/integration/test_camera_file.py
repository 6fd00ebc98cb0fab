"""The ``file:`` source: replay of real Middlebury images (order, pacing, stamps, bad recordings);
``ranging record`` from it."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from service.core.config import CamerasConfig, load_config
from service.core.errors import CameraError
from service.io.cameras import FileSource, open_pair_source, read_stamps, scan_recording
from tests.support.cameras import read_n, real_views, run_cli, write_recording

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
# ranging record → file: round trip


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


# --------------------------------------------------------------------------------------------
# each view's capture time (issue 18)


def _two_view_recording(directory, count, *, start_ns=1_700_000_000_000_000_000, skews_ms=(12, -7, 0, 15, -16)):
    """A recording whose stamps.csv gives each view's time: left every 33.3 ms, right a skew apart."""
    write_recording(directory, real_views(count))
    times = [
        (start_ns + k * 33_333_333, start_ns + k * 33_333_333 + skews_ms[k % len(skews_ms)] * 1_000_000)
        for k in range(count)
    ]
    text = "index,left_ns,right_ns\n" + "".join(f"{k},{left},{right}\n" for k, (left, right) in enumerate(times))
    (directory / "stamps.csv").write_text(text)
    return times


def test_file_replay_carries_both_capture_times(tmp_path):
    times = _two_view_recording(tmp_path / "rec", 5)
    pairs = read_n(FileSource(tmp_path / "rec", fps=0), 5)
    assert [(p.left_ns, p.right_ns) for p in pairs] == times
    assert [p.stamp_ns for p in pairs] == [t[0] for t in times]
    assert [p.skew_ns for p in pairs] == [right - left for left, right in times]


def test_the_older_stamps_mean_both_views_at_once(tmp_path):
    stamps = [1_000_000_000_000 + k * 40_000_000 for k in range(3)]
    directory = write_recording(tmp_path / "rec", real_views(3), stamps=stamps)
    pairs = read_n(FileSource(directory, fps=0), 3)
    assert [(p.left_ns, p.right_ns, p.skew_ns) for p in pairs] == [(s, s, 0) for s in stamps]


def test_time_between_pairs_comes_from_the_stamps_not_the_replay_pace(tmp_path):
    """A 30 fps recording replayed at 5 fps, unpaced, or looped: the same times between pairs."""
    times = _two_view_recording(tmp_path / "rec", 4)
    slow = read_n(FileSource(tmp_path / "rec", fps=5.0), 4, timeout_s=1.0)
    fast = read_n(FileSource(tmp_path / "rec", fps=0), 4)
    assert [(p.left_ns, p.right_ns) for p in slow] == [(p.left_ns, p.right_ns) for p in fast] == times
    looped = read_n(FileSource(tmp_path / "rec", fps=0, loop=True), 9)
    gaps = np.diff([p.left_ns for p in looped])
    assert np.all(gaps == 33_333_333)  # the second loop follows on one frame after the first's end
    assert [p.skew_ns for p in looped[4:8]] == [p.skew_ns for p in looped[:4]]


def test_without_stamps_the_pairs_are_stamped_a_30th_apart(tmp_path):
    directory = write_recording(tmp_path / "rec", real_views(3))
    pairs = read_n(FileSource(directory, fps=0, loop=True), 7)
    assert np.all(np.abs(np.diff([p.stamp_ns for p in pairs]) - 33_333_333) <= 1)  # rounded to ns
    assert all(p.left_ns is None and p.right_ns is None and p.skew_ns == 0 for p in pairs)


def test_bad_two_view_stamps_are_one_clear_error(tmp_path):
    _two_view_recording(tmp_path / "rec", 3)
    (tmp_path / "rec" / "stamps.csv").write_text("index,left_ns,right_ns\n0,1,2\n1,3\n2,5,6\n")
    with pytest.raises(CameraError, match=r"stamps.csv:3: expected index,left_ns,right_ns, got '1,3'"):
        FileSource(tmp_path / "rec")


def test_record_writes_and_replays_both_capture_times(tmp_path):
    from service.cli.tools import record

    times = _two_view_recording(tmp_path / "src", 6)
    summary = record(FileSource(tmp_path / "src", fps=0), tmp_path / "out")
    assert summary["pairs"] == 6
    lines = (tmp_path / "out" / "stamps.csv").read_text().splitlines()
    assert lines[0] == "index,left_ns,right_ns"
    assert lines[1:] == [f"{k},{left},{right}" for k, (left, right) in enumerate(times)]
    pairs = read_n(FileSource(tmp_path / "out", fps=0), 6)
    assert [(p.left_ns, p.right_ns) for p in pairs] == times
    # an older recording re-recorded: both views at its stamp
    stamps = [5_000_000_000 + 50_000_000 * k for k in range(3)]
    write_recording(tmp_path / "old", real_views(3), stamps=stamps)
    record(FileSource(tmp_path / "old", fps=0), tmp_path / "out2")
    assert (tmp_path / "out2" / "stamps.csv").read_text().splitlines()[1:] == [
        f"{k},{s},{s}" for k, s in enumerate(stamps)
    ]


@pytest.mark.system
def test_record_cli_on_bad_two_view_stamps_is_one_line(tmp_path):
    _two_view_recording(tmp_path / "src", 2)
    (tmp_path / "src" / "stamps.csv").write_text("index,left_ns,right_ns\n0,1,2\n1,x,3\n")
    bad = run_cli("record", "--left", f"file:{tmp_path / 'src'}", "--out", str(tmp_path / "out"), "--fps", "0")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    where = tmp_path / "src" / "stamps.csv"
    assert bad.stderr.strip().splitlines() == [
        f"ranging: error: {where}:3: index, left_ns and right_ns must be integers, got '1,x,3'"
    ]
