"""Calibration files of rectified stereo datasets: Middlebury 2014 / ETH3D ``calib.txt`` and KITTI.

What they give is the rectified rig (focal length, principal points, baseline, maybe the image
size): `service.calib.calibration.rectified_calibration` turns it into a calibration file.
"""

from __future__ import annotations

import math
import re

import numpy as np

from service.core.errors import CalibrationError

# keys of a Middlebury 2014 calib.txt that ETH3D's two-view calib.txt does not have
_MIDDLEBURY_ONLY = {"isint", "vmin", "vmax", "dyavg", "dymax"}
# how a message names each format
FORMAT_NAMES = {"middlebury": "Middlebury 2014", "eth3d": "ETH3D", "kitti": "KITTI"}
_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"


def _numbers(text: str) -> list[float]:
    """Every number in ``text``."""
    return [float(x) for x in re.findall(_NUMBER, text)]


def parse_dataset_calibration(text: str, *, source: str = "calib.txt") -> dict:
    """A rectified dataset's calibration file → ``{"format", "f_px", "cx", "cy", "cx_right",
    "baseline_cm", "width", "height"}`` (``width``/``height`` None when the file does not say).

    Formats:

    * Middlebury 2014 / ETH3D two-view ``calib.txt``: ``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``cam1=[…]``,
      ``baseline=`` (mm), ``width=``, ``height=`` (``doffs`` = cam1's cx − cam0's). ``format`` is
      ``"eth3d"`` for ETH3D's layout (``ndisp`` but none of Middlebury's ``isint``, ``vmin``, ``vmax``,
      ``dyavg``, ``dymax``; cam0 = cam1), else ``"middlebury"``.
    * KITTI (``calib_cam_to_cam.txt`` or the per-frame ``calib.txt``): ``P_rect_02``, ``P_rect_03``
      (3×4, the baseline from their last columns: ``B = (P2[0,3] − P3[0,3]) / f``, metres), the
      size from ``S_rect_02`` when present.

    `CalibrationError` naming ``source`` and what is missing.
    """
    entries = _entries(text)
    if "cam0" in entries:  # "middlebury" or "eth3d": the same layout, told apart by their keys
        info = _middlebury(entries, source)
    elif "P_rect_02" in entries or "P2" in entries:
        info = _kitti(entries, source)
    else:
        raise CalibrationError(
            f"{source}: not a Middlebury/ETH3D calib.txt (cam0=, cam1=, baseline=) nor a KITTI "
            "calibration (P_rect_02, P_rect_03)"
        )
    if not (math.isfinite(info["f_px"]) and info["f_px"] > 0):
        raise CalibrationError(f"{source}: focal length must be > 0, got {info['f_px']:g}")
    if not (math.isfinite(info["baseline_cm"]) and info["baseline_cm"] > 0):
        raise CalibrationError(
            f"{source}: baseline must be > 0 (right camera to the right), got {info['baseline_cm']:g} cm"
        )
    return info


def _entries(text: str) -> dict[str, str]:
    """``name=value`` or ``name: value`` lines as {name: value text}; KITTI values may run on."""
    body = text.lstrip("\ufeff")
    entries: dict[str, str] = {}
    current = None
    for line in body.splitlines():
        match = re.match(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*[=:](.*)$", line)
        if match:
            current = match.group(1)
            entries[current] = match.group(2)
        elif current is not None and line.strip():
            entries[current] += " " + line  # KITTI values continued on the next lines
    return entries


def _middlebury(entries: dict[str, str], source: str) -> dict:
    """Middlebury 2014 / ETH3D: ``cam0``, ``cam1`` (3×3), ``baseline`` (mm), ``width``, ``height``."""

    def camera(name: str) -> np.ndarray:
        values = _numbers(entries.get(name, ""))
        if len(values) != 9:
            raise CalibrationError(
                f"{source}: {name} must be a 3x3 matrix [f 0 cx; 0 f cy; 0 0 1], got {len(values)} numbers"
            )
        return np.array(values).reshape(3, 3)

    k0 = camera("cam0")
    k1 = camera("cam1") if "cam1" in entries else k0
    if "baseline" not in entries or len(_numbers(entries["baseline"])) != 1:
        raise CalibrationError(f"{source}: no baseline= line (mm)")
    baseline_mm = _numbers(entries["baseline"])[0]
    size = []
    for key in ("width", "height"):
        values = _numbers(entries.get(key, ""))
        size.append(int(values[0]) if len(values) == 1 and values[0] == int(values[0]) and values[0] > 0 else None)
    if (
        abs(k0[0, 0] - k0[1, 1]) > 1e-6 * k0[0, 0]
        or abs(k1[0, 0] - k0[0, 0]) > 1e-6 * k0[0, 0]
        or abs(k1[1, 2] - k0[1, 2]) > 1e-6
    ):
        raise CalibrationError(f"{source}: cam0 and cam1 differ in focal length or cy (not a rectified pair)")
    eth3d = "ndisp" in entries and not _MIDDLEBURY_ONLY & entries.keys() and np.array_equal(k0, k1)
    return {
        "format": "eth3d" if eth3d else "middlebury",
        "f_px": float(k0[0, 0]),
        "cx": float(k0[0, 2]),
        "cy": float(k0[1, 2]),
        "cx_right": float(k1[0, 2]),
        "baseline_cm": baseline_mm / 10.0,
        "width": size[0],
        "height": size[1],
    }


def _kitti(entries: dict[str, str], source: str) -> dict:
    """KITTI: ``P_rect_02``/``P_rect_03`` (or ``P2``/``P3``), 3×4, metres; the size from ``S_rect_02``."""
    left_key, right_key = ("P_rect_02", "P_rect_03") if "P_rect_02" in entries else ("P2", "P3")
    if right_key not in entries:
        raise CalibrationError(f"{source}: {left_key} but no {right_key} (the right colour camera)")
    p2, p3 = (np.array(_numbers(entries[k])) for k in (left_key, right_key))
    for key, p in ((left_key, p2), (right_key, p3)):
        if p.size != 12:
            raise CalibrationError(f"{source}: {key} must hold 12 numbers (3x4), got {p.size}")
    p2, p3 = p2.reshape(3, 4), p3.reshape(3, 4)
    if abs(p2[0, 0] - p3[0, 0]) > 1e-6 * p2[0, 0] or abs(p2[1, 2] - p3[1, 2]) > 1e-6:
        raise CalibrationError(f"{source}: {left_key} and {right_key} differ in focal length or cy (not rectified)")
    baseline_m = (p2[0, 3] - p3[0, 3]) / p2[0, 0]
    size = [None, None]
    if "S_rect_02" in entries and len(_numbers(entries["S_rect_02"])) == 2:
        size = [int(round(x)) for x in _numbers(entries["S_rect_02"])]
    return {
        "format": "kitti",
        "f_px": float(p2[0, 0]),
        "cx": float(p2[0, 2]),
        "cy": float(p2[1, 2]),
        "cx_right": float(p3[0, 2]),
        "baseline_cm": float(baseline_m * 100.0),
        "width": size[0],
        "height": size[1],
    }
