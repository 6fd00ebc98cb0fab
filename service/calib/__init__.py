"""The stereo calibration: the file (load, save, parse), ideal rigs and rectification.

The public names, imported on first use."""

from __future__ import annotations

from typing import TYPE_CHECKING

import service  # the package root: its lazy_face (no stage of its own)

if TYPE_CHECKING:
    from service.calib.calibration import (
        Rectification,
        StereoCalibration,
        calibration_to_yaml,
        check_image_size,
        ideal_calibration,
        load_calibration,
        parse_calibration,
        rectify_left,
        rectify_left_points,
        rectify_pair,
        save_calibration,
    )

_PUBLIC = {
    "StereoCalibration": "calibration",
    "Rectification": "calibration",
    "load_calibration": "calibration",
    "save_calibration": "calibration",
    "parse_calibration": "calibration",
    "calibration_to_yaml": "calibration",
    "ideal_calibration": "calibration",
    "rectify_pair": "calibration",
    "rectify_left": "calibration",
    "rectify_left_points": "calibration",
    "check_image_size": "calibration",
}
# the keys of _PUBLIC (a literal list, so that linters and IDEs read it)
__all__ = [
    "Rectification",
    "StereoCalibration",
    "calibration_to_yaml",
    "check_image_size",
    "ideal_calibration",
    "load_calibration",
    "parse_calibration",
    "rectify_left",
    "rectify_left_points",
    "rectify_pair",
    "save_calibration",
]


__getattr__, __dir__ = service.lazy_face(globals(), _PUBLIC)
