"""`service.daemon.assemble.assemble(config) -> Parts`: the daemon's parts from its configuration and
files, without a device (no camera, no Zenoh session, no serial port); bad files fail as the
daemon's set-up fails."""

from __future__ import annotations

import inspect
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
import serial
import zenoh

from calibration_tables.table import save_table
from service.calib.calibration import ideal_calibration, save_calibration
from service.core.config import load_config
from service.core.errors import CalibrationError, ConfigError
from service.core.model import StereoPair
from service.daemon.assemble import Parts, assemble
from service.daemon.loop import Daemon
from service.daemon.processor import FrameProcessor
from service.detect.classes import classes_from_config
from service.fusion import depth
from service.io import cameras
from tests.conftest import ROOT
from tests.support import daemon_scenes as scenes


@pytest.fixture
def no_devices(monkeypatch):
    """Opening a camera, the frame source, a Zenoh session or a serial port fails the test."""

    def refuse(what):
        def opened(*args, **kwargs):
            raise AssertionError(f"assemble opened {what}")

        return opened

    monkeypatch.setattr(zenoh, "open", refuse("a Zenoh session"))
    monkeypatch.setattr(serial, "serial_for_url", refuse("a serial port"))
    monkeypatch.setattr(serial, "Serial", refuse("a serial port"))
    monkeypatch.setattr(cv2, "VideoCapture", refuse("a camera"))
    monkeypatch.setattr(cameras, "open_pair_source", refuse("the frame source"))


def _file_config(*overrides: str):
    """A ``file:`` source that does not exist: opening it would fail."""
    return load_config(None, ["cameras.left=file:/nonexistent/recording", "cameras.right=", *overrides])


def _rig_files(tmp_path, index: int = 1):
    setup = scenes.rig(index)
    save_calibration(setup["calibration"], tmp_path / "cal.yaml")
    save_table(setup["table"], tmp_path / "table.npz")
    return setup, tmp_path / "cal.yaml", tmp_path / "table.npz"


def test_the_demo_config_gives_the_sim_its_calibration_table_and_floor(no_devices):
    config = load_config(None, [], demo=True)
    parts = assemble(config)
    assert isinstance(parts, Parts) and parts.sim is not None
    assert parts.image_size == (config.cameras.width, config.cameras.height)
    assert parts.table is not None and parts.geometry is not None
    assert all(c.radius_cm == pytest.approx(parts.sim.radius_cm) for c in parts.classes if c.kind == "ball")
    rect = parts.rect
    assert parts.max_disparity == depth.search_range_px(
        focal_px=rect.focal_px,
        baseline_cm=rect.baseline_cm,
        min_range_cm=100.0 * config.stereo.min_range_m,
        width=config.cameras.width,
    )
    assert parts.settings.method == config.stereo.method
    assert parts.settings.stereo_options == {"cost": config.stereo.cost}
    # the parts make a working processor: the sim's balls are measured where the sim put them
    left, right, truth = parts.sim.pair(10)
    result = parts.processor().process(StereoPair(left, right, 0, 0, 10, truth=truth))
    balls = sorted(e.distance_m for e in result.estimates if e.label == "ball")
    assert len(balls) == len(truth)
    for measured, true in zip(balls, sorted(t.distance_m for t in truth)):
        assert measured == pytest.approx(true, rel=0.05)
    assert result.scan is not None


def test_assembling_the_demo_imports_no_device_module():
    """In a fresh interpreter: after `assemble`, neither Zenoh, pyserial, the serial link nor any
    `service.io` module (cameras, Zenoh output, systemd) has been imported."""
    code = (
        "import sys\n"
        "from service.core.config import load_config\n"
        "from service.daemon.assemble import assemble\n"
        "assemble(load_config(None, [], demo=True))\n"
        "device = ('zenoh', 'serial', 'firmware_link.link', 'service.io')\n"
        "print(sorted(m for m in sys.modules if m in device or m.startswith(tuple(d + '.' for d in device))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_calibration_and_table_files_give_the_parts(tmp_path, no_devices):
    setup, cal, table = _rig_files(tmp_path)
    config = _file_config(f"calibration={cal}", f"table={table}", "stereo.max_disparity=96")
    parts = assemble(config)
    assert parts.sim is None
    assert parts.image_size == (scenes.WIDTH, scenes.HEIGHT)
    assert parts.rect.focal_px == pytest.approx(setup["calibration"].rectification().focal_px)
    assert parts.table.image_size == (scenes.WIDTH, scenes.HEIGHT)
    # the floor is fitted to the table, as the rig's own fit
    assert parts.geometry.height_cm == pytest.approx(setup["geometry"].height_cm, abs=0.5)
    assert parts.geometry.pitch_deg == pytest.approx(setup["geometry"].pitch_deg, abs=0.1)
    assert parts.classes == classes_from_config(config.detect.colours)
    assert parts.max_disparity == 96
    # every setting is a FrameProcessor parameter of the same name
    assert set(parts.settings.kwargs()) <= set(inspect.signature(FrameProcessor).parameters)
    proc = parts.processor()
    assert proc.max_disparity == 96 and proc.geometry is parts.geometry and proc.table is parts.table
    rng = np.random.default_rng(5)
    centre = np.array([10.0, 200.0, scenes.RADIUS_CM])
    left, right = scenes.render_pair(setup, [centre], rng)
    ball = next(e for e in proc.process(StereoPair(left, right, 0, 0, 0)).estimates if e.label == "ball")
    assert ball.distance_m == pytest.approx(math.hypot(centre[0], centre[1]) / 100.0, rel=0.05)


def test_a_calibration_without_a_table_gives_stereo_only_parts(tmp_path, no_devices):
    save_calibration(ideal_calibration(f_px=300.0, baseline_cm=10.0, width=320, height=240), tmp_path / "cal.yaml")
    config = load_config(
        None,
        [
            "cameras.left=v4l2:/nonexistent/video9",
            "cameras.right=v4l2:/nonexistent/video8",
            f"calibration={tmp_path / 'cal.yaml'}",
        ],
    )
    parts = assemble(config)
    assert parts.table is None and parts.geometry is None and parts.sim is None
    assert parts.max_disparity == depth.search_range_px(
        focal_px=300.0, baseline_cm=10.0, min_range_cm=100.0 * config.stereo.min_range_m, width=320
    )
    assert parts.processor().obstacles is False  # obstacles need the floor


def _bad_case(tmp_path, case: str):
    if case == "no calibration":
        return (
            _file_config(),
            ConfigError,
            "a calibration file is needed.*e.g. --set calibration=/var/lib/ranging/rig.yaml",
        )
    if case == "missing calibration":
        return _file_config(f"calibration={tmp_path / 'missing.yaml'}"), CalibrationError, "calibration file not found"
    if case == "calibration of another size":
        save_calibration(ideal_calibration(f_px=600.0, baseline_cm=10.0, width=640, height=480), tmp_path / "cal.yaml")
        return (
            _file_config(f"calibration={tmp_path / 'cal.yaml'}"),
            CalibrationError,
            "is for 640x480 images, cameras are 320x240",
        )
    save_calibration(ideal_calibration(f_px=300.0, baseline_cm=10.0, width=320, height=240), tmp_path / "cal.yaml")
    if case == "missing table":
        table = tmp_path / "missing.npz"
        message = "no such file"
    else:  # not a table
        table = tmp_path / "table.npz"
        table.write_bytes(b"not a floor table")
        message = "not a floor table"
    return _file_config(f"calibration={tmp_path / 'cal.yaml'}", f"table={table}"), CalibrationError, message


@pytest.mark.parametrize(
    "case", ["no calibration", "missing calibration", "calibration of another size", "missing table", "bad table"]
)
def test_bad_files_fail_as_the_daemon_fails(tmp_path, case, no_devices):
    config, error, message = _bad_case(tmp_path, case)
    with pytest.raises(error, match=message) as from_assemble:
        assemble(config)
    daemon = Daemon(config, env={})
    with pytest.raises(error) as from_daemon:
        daemon.setup()
    assert str(from_daemon.value) == str(from_assemble.value)
    assert daemon.processor is None and daemon.source is None and daemon.zenoh is None and daemon.link is None
