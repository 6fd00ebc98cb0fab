"""The packages' faces (issue 2, issue 19 item 6): what a user imports, imported as a user does.

``from service import stereo; stereo.disparity(...)`` on the vendored Tsukuba pair, the distance
functions of ``service.fusion``, the calibration file of ``service.calib``, the frame codecs of
``firmware_link``; each face's ``__all__`` resolves, and importing a face loads neither the daemon
nor (until a name is used) the module behind it. A layout change that breaks them fails here.
"""

from __future__ import annotations

import importlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tests.conftest import ROOT, VENDORED

TSUKUBA = VENDORED / "middlebury" / "tsukuba"
FACES = ["service.stereo", "service.fusion", "service.calib", "firmware_link"]


@pytest.mark.parametrize("name", FACES)
def test_every_public_name_resolves_and_all_lists_them(name):
    face = importlib.import_module(name)
    assert sorted(face.__all__) == sorted(face._PUBLIC)
    for public in face.__all__:
        value = getattr(face, public)
        assert getattr(importlib.import_module(f"{name}.{face._PUBLIC[public]}"), public) is value
        assert public in dir(face)
    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        face.nonexistent  # noqa: B018


@pytest.mark.parametrize("name", FACES)
def test_importing_a_face_pulls_neither_the_daemon_nor_its_modules(name):
    code = (
        f"import sys, {name}; "
        "print(sorted(m for m in sys.modules if m.startswith(('service.', 'firmware_link.', 'numba', 'serial'))"
        f" and m != {name!r}))"
    )
    loaded = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert loaded.stdout.strip() == "[]", loaded.stdout


def test_stereo_disparity_as_a_user_calls_it_on_a_real_pair():
    from service import stereo

    left = cv2.imread(str(TSUKUBA / "left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(TSUKUBA / "right.png"), cv2.IMREAD_GRAYSCALE)
    truth = cv2.imread(str(TSUKUBA / "disp.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 16.0
    mask = cv2.imread(str(TSUKUBA / "nonocc.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert "cbma" in stereo.METHODS
    d = stereo.disparity(left, right, max_disparity=18)
    assert d.shape == left.shape and d.dtype == np.float32
    bad1 = float(np.mean(~(np.abs(d[mask] - truth[mask]) <= 1.0)))
    assert bad1 < 0.1124  # the CBMA paper's 13x13 figure on Tsukuba (tests/unit/stereo/test_stereo.py)
    stages = stereo.cbma_stages(left, right, max_disparity=18)
    assert isinstance(stages, stereo.CbmaResult)


def test_fusion_calib_and_the_codecs_as_a_user_calls_them(tmp_path):
    from firmware_link import FrameDecoder, encode_frame, pack_heartbeat
    from service import calib, fusion

    rig = calib.ideal_calibration(f_px=420.0, baseline_cm=10.0, width=320, height=240)
    path = calib.save_calibration(rig, tmp_path / "rig.yaml")
    loaded = calib.load_calibration(path)
    assert isinstance(loaded, calib.StereoCalibration) and loaded.image_size == (320, 240)
    grey = cv2.imread(str(TSUKUBA / "left.png"), cv2.IMREAD_GRAYSCALE)[:240, :320]
    left, right = calib.rectify_pair(loaded, grey, grey)
    assert np.array_equal(left, grey) and np.array_equal(right, grey)  # an ideal rig's identity
    assert fusion.depth_from_disparity(42.0, focal_px=420.0, baseline_cm=10.0) == pytest.approx(100.0)
    assert fusion.search_range_px(focal_px=420.0, baseline_cm=10.0, min_range_cm=30.0, width=320) == 142
    frame = encode_frame(0x02, 7, 1234, pack_heartbeat(1, 300, 0))
    (packet,) = FrameDecoder().feed(frame)
    assert (packet.type, packet.seq, packet.t_ms, packet.payload) == (0x02, 7, 1234, (1, 300, 0))
