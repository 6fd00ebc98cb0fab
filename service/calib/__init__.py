"""The stereo calibration: the file (load, save, parse), ideal rigs and rectification.

The public names, imported on first use."""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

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


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
