"""Issue 13, the set-up path's messages: each one line on stderr naming the file or key and saying
what to do, with its exit code; real `python -m service` processes (tests/faultkit.run_cli).

The Zenoh ones (a port in use, `listen --connect` with a bad port, nothing received) are in
tests/integration/test_zenoh_io.py, the cameras' (`record` with missing cameras) in tests/integration/test_camera.py.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from service.core.config import load_config
from service.core.errors import ConfigError
from service.core.fileio import NotWritableError, atomic_write_text, check_writable
from tests.support import faultkit as fk

TSUKUBA = fk.ROOT / "tests" / "data" / "middlebury" / "tsukuba"


# -- config keys: named, with their origin ----------------------------------------------------


@pytest.mark.system
def test_an_even_window_names_the_key_and_the_set_origin():
    line = fk.one_clear_error(fk.run_cli(["serve", "--demo", "--set", "stereo.window=4", "--duration", "1"]))
    assert line == (
        "ranging: error: stereo.window: must be odd (3, 5, ... 63; 13 is the default), got 4 (--set stereo.window=4)"
    )


@pytest.mark.system
def test_an_even_window_in_a_file_names_the_file(tmp_path):
    config = tmp_path / "ranging.toml"
    config.write_text("[stereo]\nwindow = 12\n")
    line = fk.one_clear_error(fk.run_cli(["serve", "--config", str(config), "--duration", "1"]))
    assert line == f"ranging: error: stereo.window: must be odd (3, 5, ... 63; 13 is the default), got 12 ({config})"


@pytest.mark.system
def test_the_unknown_key_list_does_not_offer_demo():
    line = fk.one_clear_error(fk.run_cli(["serve", "--set", "foo=4", "--duration", "1"]))
    known = "calibration, cameras, detect, foxglove, record, rig, robot_id,"
    assert line.startswith(f"ranging: error: foo: unknown key (known here: {known}")
    assert "demo" not in line and line.endswith("(--set foo=4)")


@pytest.mark.system
def test_demo_is_not_a_config_key(tmp_path):
    line = fk.one_clear_error(fk.run_cli(["serve", "--set", "demo=true", "--duration", "1"]))
    assert line == "ranging: error: demo: not a config key, use `ranging serve --demo` (--set demo=true)"
    config = tmp_path / "ranging.toml"
    config.write_text("demo = true\n")
    with pytest.raises(ConfigError, match=rf"^demo: not a config key, use `ranging serve --demo` \({config}\)$"):
        load_config(config)
    assert load_config(demo=True).demo  # --demo itself still sets it


# -- outputs that cannot be written: before the work, naming the folder ------------------------


def test_check_writable_accepts_a_new_folder_and_leaves_nothing(tmp_path):
    target = tmp_path / "new" / "deeper" / "rig.yaml"
    assert check_writable(target) == target
    assert list(tmp_path.iterdir()) == []  # nothing created, no probe left
    assert check_writable(tmp_path / "out", is_dir=True) == tmp_path / "out"


def test_check_writable_names_the_folder_of_a_pseudo_file_system():
    with pytest.raises(NotWritableError) as caught:
        check_writable("/proc/rig.yaml")
    text = str(caught.value)
    assert text.startswith("/proc: cannot write rig.yaml in this folder (")
    assert "choose a folder you can write, e.g. --out ~/ranging/rig.yaml" in text
    assert ".tmp" not in text and "\n" not in text
    assert isinstance(caught.value, OSError)  # the CLI's one-line path (exit 2)


def test_check_writable_file_and_folder_mix_ups(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(NotWritableError, match="afile: is a file, not a folder; rig.yaml cannot be written under it"):
        check_writable(tmp_path / "afile" / "rig.yaml")
    with pytest.raises(NotWritableError, match="is a folder; give a file name"):
        check_writable(tmp_path)
    with pytest.raises(NotWritableError, match="exists and is not a folder"):
        check_writable(tmp_path / "afile", is_dir=True)


def test_an_atomic_write_that_fails_names_the_folder_not_a_temp_file():
    with pytest.raises(OSError) as caught:
        atomic_write_text("/proc/rig.yaml", "x")
    assert str(caught.value).startswith("/proc: cannot write rig.yaml in this folder")
    assert ".rig.yaml." not in str(caught.value)


# The child imports the checkout while it may still read it, then gives up root: a clone inside a
# 0700 folder (a home folder, a private temporary folder) is unreadable to `nobody`, so a child
# started as `nobody` could not even import `service`. As another user it needs no file of the
# checkout (check_writable runs before the inputs are read).
_AS_NOBODY = """
import os, sys
from service.cli.main import build_parser, main
build_parser()  # imports every command module
if os.geteuid() == 0:
    os.setgroups([])
    os.setgid(65534)
    os.setuid(65534)
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.system
def test_a_state_folder_of_another_user_fails_before_the_work_naming_it():
    """/var/lib/ranging is ranging:ranging 0750: a user's --out there fails at once, naming it.

    As root the child drops to `nobody` after its imports; as any other user the folder is made
    read-only to its owner (0500), which the kernel refuses alike.
    """
    state = Path(tempfile.mkdtemp(prefix="ranging-state-"))  # 0700, as a service's folder
    state.chmod(0o750 if os.geteuid() == 0 else 0o500)
    try:
        args = ["disparity", str(TSUKUBA / "left.png"), str(TSUKUBA / "right.png"), "--out", str(state / "d.png")]
        env = dict(os.environ, PYTHONPATH=str(fk.ROOT), NUMBA_CACHE_DIR=tempfile.gettempdir(), HOME="/nonexistent")
        result = subprocess.run(
            [sys.executable, "-c", _AS_NOBODY, *args],
            cwd="/",
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            stdin=subprocess.DEVNULL,
        )
        line = fk.one_clear_error(result)
        assert line == (
            f"ranging: error: {state}: cannot write d.png in this folder (Permission denied); "
            f"choose a folder you can write, e.g. --out ~/ranging/d.png"
        )
        assert "wrote" not in result.stdout  # the disparity was not computed
        assert list(state.iterdir()) == []
    finally:
        state.chmod(0o700)
        shutil.rmtree(state)


@pytest.mark.system
def test_record_to_an_unwritable_folder_fails_before_opening_the_cameras():
    result = fk.run_cli(["record", "--left", "v4l2:/dev/video9", "--right", "v4l2:/dev/video8", "--out", "/proc/rec"])
    line = fk.one_clear_error(result)
    assert line.startswith("ranging: error: /proc: cannot write rec in this folder")
    assert "video9" not in result.stderr  # the cameras were never tried


@pytest.mark.system
def test_disparity_to_an_unwritable_folder_fails_before_the_work():
    result = fk.run_cli(["disparity", str(TSUKUBA / "left.png"), str(TSUKUBA / "right.png"), "--out", "/proc/d.png"])
    line = fk.one_clear_error(result)
    assert line.startswith("ranging: error: /proc: cannot write d.png in this folder")
    assert result.stdout == ""
