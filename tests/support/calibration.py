"""Shared by the calibration tests (tests/unit/calib/test_calibration_*.py): rig1's published
calibration, and ``python -m service`` run as a subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from service.calib.calibration import StereoCalibration
from tests.conftest import ROOT, shared_path

RIG1 = ("calibration", "rig1")


def reference_rig1() -> tuple[StereoCalibration, dict]:
    """The calibration published with rig1's images (T in mm)."""
    ref = json.loads((shared_path(*RIG1) / "reference-rig.json").read_text())
    cal = StereoCalibration(
        image_size=tuple(ref["res1"]),
        M1=ref["intrinsic1"],
        D1=ref["distCoeffs1"],
        M2=ref["intrinsic2"],
        D2=ref["distCoeffs2"],
        R=ref["R"],
        T=ref["T"],
        units="mm",
    )
    return cal, ref


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
