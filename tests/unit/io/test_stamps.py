"""``stamps.csv`` parsing (`service.io.cameras.file.read_capture_times`, `read_stamps`): the
two-view form ``index,left_ns,right_ns``, the older ``index,stamp_ns``, and bad files named by line."""

from __future__ import annotations

import pytest

from service.core.errors import CameraError
from service.io.cameras import read_capture_times, read_stamps


def _write(tmp_path, text: str):
    path = tmp_path / "stamps.csv"
    path.write_text(text)
    return path


def test_the_two_view_form_with_and_without_header(tmp_path):
    path = _write(tmp_path, "index,left_ns,right_ns\n0,100,112\n1,133,120\n\n3,200,200\n")
    assert read_capture_times(path) == {0: (100, 112), 1: (133, 120), 3: (200, 200)}
    assert read_stamps(path) == {0: 100, 1: 133, 3: 200}  # the left view's
    path = _write(tmp_path, "0,100,112\n1,133,120\n")
    assert read_capture_times(path) == {0: (100, 112), 1: (133, 120)}


def test_the_older_form_means_both_views_at_the_same_time(tmp_path):
    path = _write(tmp_path, "index,stamp_ns\n0,100\n2,300\n")
    assert read_capture_times(path) == {0: (100, 100), 2: (300, 300)}
    assert read_stamps(_write(tmp_path, "0,100\n\n2,300\n")) == {0: 100, 2: 300}


@pytest.mark.parametrize(
    "text, message",
    [
        ("index,left_ns,right_ns\n0,1,2\n1,5\n", r"stamps.csv:3: expected index,left_ns,right_ns, got '1,5'"),
        ("0,1\n1,2,3\n", r"stamps.csv:2: expected index,stamp_ns, got '1,2,3'"),
        ("0,1,2\n1,2,soon\n", r"stamps.csv:2: index, left_ns and right_ns must be integers, got '1,2,soon'"),
        ("0,5\n1,soon\n", r"stamps.csv:2: index and stamp_ns must be integers"),
        ("index,left,right\n0,1,2\n", r"stamps.csv:1: index, left_ns and right_ns must be integers"),
        ("0,1,2\n1,-4,2\n", r"stamps.csv:2: negative index or stamp"),
        ("0,1,2,3\n", r"stamps.csv:1: expected index,stamp_ns, got '0,1,2,3'"),
    ],
)
def test_bad_files_name_the_line(tmp_path, text, message):
    with pytest.raises(CameraError, match=message):
        read_capture_times(_write(tmp_path, text))


def test_not_text_or_unreadable(tmp_path):
    path = tmp_path / "stamps.csv"
    path.write_bytes(b"\xff\xfe\xfa")
    with pytest.raises(CameraError, match="not a text file"):
        read_capture_times(path)
    with pytest.raises(CameraError, match="cannot read"):
        read_capture_times(tmp_path / "missing.csv")
