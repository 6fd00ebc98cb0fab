"""Atomic writes: content, mode, and the previous file intact when a write fails."""

import os
import stat

import pytest

from service.core.fileio import atomic_write_bytes, atomic_write_text


def test_new_file_gets_the_umask_mode_and_no_temp_files(tmp_path):
    old = os.umask(0o022)
    try:
        target = atomic_write_text(tmp_path / "sub" / "a.txt", "hello")
    finally:
        os.umask(old)
    assert target.read_text() == "hello"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.txt"]


def test_existing_mode_is_kept(tmp_path):
    target = tmp_path / "t.bin"
    target.write_bytes(b"old")
    target.chmod(0o640)
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new" and stat.S_IMODE(target.stat().st_mode) == 0o640


def test_failed_write_leaves_the_previous_file(tmp_path):
    target = tmp_path / "t.bin"
    target.write_bytes(b"previous")
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # type: ignore[arg-type]
    assert target.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["t.bin"]
