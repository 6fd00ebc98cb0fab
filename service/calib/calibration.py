"""The stereo calibration file (OpenCV FileStorage YAML), its cached rectification, and imports.

File format (OpenCV FileStorage YAML, as ``cv2.FileStorage.write`` stores numpy arrays):

``image_size``
    1×2 integer matrix ``[width, height]`` (pixels).
``M1``, ``D1``, ``M2``, ``D2``
    3×3 camera matrices and 1×N distortion coefficients (N in 4, 5, 8, 12, 14) of the left (1)
    and right (2) cameras.
``R``, ``T``
    OpenCV's ``stereoCalibrate`` convention: ``X_right = R @ X_left + T``; a right camera 16 cm to
    the right of the left one has ``T = [-16, 0, 0]``. ``T`` is in ``units``.
``units`` (optional string, default ``"cm"``)
    The unit of ``T`` (the unit of the chessboard square): ``mm``, ``cm`` or ``m``.
``R1``, ``R2``, ``P1``, ``P2``, ``Q`` (optional)
    ``stereoRectify`` outputs; computed when absent (``P2[0, 3]`` and ``Q`` are in ``units``).
``regression_*`` (optional)
    The fitted distance–disparity model (``service.fusion.regression.DistanceRegression.to_dict()``), one node
    per key: ``regression_<key>``. Strings, integers, reals and numeric lists/arrays are stored as
    FileStorage scalars and matrices; anything else as JSON text in ``regression_<key>_json``.

On writing, the required nodes ``M1 … T`` come after the optional ones, so a file truncated
anywhere loses a required node (or breaks the YAML) and is refused rather than read short.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.core.errors import CalibrationError
from service.core.fileio import atomic_write_text

log = logging.getLogger(__name__)

# Length of one unit of `units`, in cm.
UNITS_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
REQUIRED_NODES = ("image_size", "M1", "D1", "M2", "D2", "R", "T")
RECTIFY_NODES = ("R1", "R2", "P1", "P2", "Q")
REGRESSION_PREFIX = "regression_"
_JSON_SUFFIX = "_json"

# stereoRectify's free-scaling parameter: 0 keeps only valid pixels (no black borders, which would
# put false edges into the Canny-gated matcher), at the cost of a slight zoom.
RECTIFY_ALPHA = 0.0

_rect_lock = threading.Lock()


@dataclass(frozen=True, eq=False)
class Rectification:
    """Rectification of one calibration (left/right maps for ``cv2.remap`` and the rectified rig).

    ``maps1``/``maps2`` are ``(map_xy CV_16SC2, map_interp CV_16UC1)`` pairs, or ``None`` when the
    rig is already rectified and distortion-free (``identity``: images are passed through as is).
    ``focal_px``, ``cx``, ``cy``: of the rectified left camera (``P1``), pixels; ``baseline_cm``:
    from ``P2[0, 3] = -focal_px * B``, converted from the file's units to cm.
    """

    maps1: tuple[np.ndarray, np.ndarray] | None
    maps2: tuple[np.ndarray, np.ndarray] | None
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    focal_px: float
    baseline_cm: float
    cx: float
    cy: float
    identity: bool


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A stereo rig's calibration (see the module docstring for the conventions).

    ``image_size`` is ``(width, height)`` in pixels; ``T`` is in ``units``; ``regression`` is the
    optional ``DistanceRegression.to_dict()``; ``source`` is the file it was read from (messages).
    """

    image_size: tuple[int, int]
    M1: np.ndarray
    D1: np.ndarray
    M2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    units: str = "cm"
    R1: np.ndarray | None = None
    R2: np.ndarray | None = None
    P1: np.ndarray | None = None
    P2: np.ndarray | None = None
    Q: np.ndarray | None = None
    regression: dict | None = None
    source: str | None = field(default=None, repr=False)
    _rect: Rectification | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        where = self.source or "calibration"
        try:
            width, height = (int(v) for v in self.image_size)
        except (TypeError, ValueError):
            raise CalibrationError(f"{where}: image_size must be (width, height), got {self.image_size!r}") from None
        if width <= 0 or height <= 0:
            raise CalibrationError(f"{where}: image_size must be positive, got {width}x{height}")
        object.__setattr__(self, "image_size", (width, height))
        if self.units not in UNITS_CM:
            raise CalibrationError(f"{where}: units must be one of {sorted(UNITS_CM)}, got {self.units!r}")
        for name, shapes in (("M1", [(3, 3)]), ("M2", [(3, 3)]), ("R", [(3, 3)]), ("T", [(3, 1), (1, 3), (3,)])):
            arr = _as_matrix(getattr(self, name), name, where)
            if arr.shape not in shapes:
                raise CalibrationError(f"{where}: {name} must be {' or '.join(map(str, shapes))}, got {arr.shape}")
            object.__setattr__(self, name, arr.reshape(3, 1) if name == "T" else arr)
        for name in ("D1", "D2"):
            arr = _as_matrix(getattr(self, name), name, where)
            if arr.ndim > 2 or (arr.ndim == 2 and min(arr.shape) != 1) or arr.size not in DISTORTION_LENGTHS:
                raise CalibrationError(
                    f"{where}: {name} must hold {'/'.join(map(str, DISTORTION_LENGTHS))} coefficients, "
                    f"got shape {arr.shape}"
                )
            object.__setattr__(self, name, arr.reshape(1, -1))
        for name in ("M1", "M2"):
            m = getattr(self, name)
            if not (m[0, 0] > 0 and m[1, 1] > 0 and np.allclose(m[2], [0.0, 0.0, 1.0]) and m[1, 0] == 0.0):
                raise CalibrationError(
                    f"{where}: {name} is not a camera matrix (fx, fy > 0, last row 0 0 1): {m.tolist()}"
                )
        r = self.R
        if not (np.allclose(r @ r.T, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0):
            raise CalibrationError(f"{where}: R is not a rotation matrix: {r.tolist()}")
        if not np.linalg.norm(self.T) > 0:
            raise CalibrationError(f"{where}: T is zero (no baseline)")
        for name, shape in (("R1", (3, 3)), ("R2", (3, 3)), ("P1", (3, 4)), ("P2", (3, 4)), ("Q", (4, 4))):
            value = getattr(self, name)
            if value is None:
                continue
            arr = _as_matrix(value, name, where)
            if arr.shape != shape:
                raise CalibrationError(f"{where}: {name} must be {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        given = [getattr(self, n) is not None for n in ("R1", "R2", "P1", "P2")]
        if any(given) and not all(given):
            raise CalibrationError(f"{where}: R1, R2, P1 and P2 must be given together (or none of them)")
        if self.regression is not None and not isinstance(self.regression, dict):
            raise CalibrationError(f"{where}: regression must be a dict, got {type(self.regression).__name__}")

    # -- derived -------------------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def baseline(self) -> float:
        """|T| in ``units``."""
        return float(np.linalg.norm(self.T))

    def rectification(self) -> Rectification:
        """The rectification maps and rectified rig, computed on first use and cached."""
        rect = self._rect
        if rect is None:
            with _rect_lock:
                rect = self._rect
                if rect is None:
                    rect = _compute_rectification(self)
                    object.__setattr__(self, "_rect", rect)
        return rect

    def check_image(self, image: np.ndarray, *, name: str = "image") -> None:
        """Raise `CalibrationError` unless ``image`` (H×W or H×W×C) has this calibration's size."""
        check_image_size(self, image, name=name)

    def replace(self, **changes: Any) -> "StereoCalibration":
        """A copy with some fields changed (the rectification is recomputed when needed)."""
        values = {n: getattr(self, n) for n in (*REQUIRED_NODES, "units", *RECTIFY_NODES, "regression", "source")}
        values.update(changes)
        return StereoCalibration(**values)


def _as_matrix(value: Any, name: str, where: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: {name} is not numeric") from None
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: {name} has non-finite values: {arr.tolist()}")
    return arr


def check_image_size(calibration: StereoCalibration, image: np.ndarray, *, name: str = "image") -> None:
    """Raise `CalibrationError` unless ``image`` is ``calibration.image_size`` (width, height)."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
        raise ValueError(f"{name} must be an H×W or H×W×C array, got {getattr(image, 'shape', type(image).__name__)}")
    height, width = image.shape[:2]
    if (width, height) != calibration.image_size:
        cw, ch = calibration.image_size
        where = calibration.source or "the calibration"
        raise CalibrationError(f"{name} is {width}x{height} but {where} is for {cw}x{ch} images")


def _is_ideal(cal: StereoCalibration) -> bool:
    """Distortion-free, identical cameras, no rotation, baseline along +x: already rectified."""
    return (
        not np.any(cal.D1)
        and not np.any(cal.D2)
        and np.array_equal(cal.M1, cal.M2)
        and cal.M1[0, 0] == cal.M1[1, 1]
        and cal.M1[0, 1] == 0.0
        and np.array_equal(cal.R, np.eye(3))
        and cal.T[1, 0] == 0.0
        and cal.T[2, 0] == 0.0
        and cal.T[0, 0] < 0.0
    )


def _q_from_projections(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """stereoRectify's Q for a horizontal rig, from P1 and P2 (Tx = P2[0,3] / P2[0,0], in units)."""
    f, cx1, cy = p1[0, 0], p1[0, 2], p1[1, 2]
    cx2 = p2[0, 2]
    tx = p2[0, 3] / p2[0, 0]
    return np.array(
        [[1, 0, 0, -cx1], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1.0 / tx, (cx1 - cx2) / tx]], dtype=np.float64
    )


def _compute_rectification(cal: StereoCalibration) -> Rectification:
    where = cal.source or "calibration"
    size = cal.image_size
    identity = False
    if cal.R1 is not None:
        r1, r2, p1, p2 = cal.R1, cal.R2, cal.P1, cal.P2
        q = cal.Q if cal.Q is not None else _q_from_projections(p1, p2)
    elif _is_ideal(cal):
        # Exact identity: keep the rig's own geometry (no zoom, no resampling).
        identity = True
        r1 = r2 = np.eye(3)
        p1 = np.hstack([cal.M1, np.zeros((3, 1))])
        p2 = p1.copy()
        p2[0, 3] = cal.M1[0, 0] * cal.T[0, 0]
        q = _q_from_projections(p1, p2)
    else:
        if abs(cal.T[1, 0]) > abs(cal.T[0, 0]):
            raise CalibrationError(f"{where}: vertical rig (|T_y| > |T_x|); a horizontal rig is needed")
        r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
            cal.M1,
            cal.D1,
            cal.M2,
            cal.D2,
            size,
            cal.R,
            cal.T,
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=RECTIFY_ALPHA,
            newImageSize=size,
        )
    if abs(p2[1, 3]) > 1e-9 * max(1.0, abs(p2[0, 3])) or p2[0, 3] == 0.0:
        raise CalibrationError(f"{where}: rectification is not horizontal (P2 = {p2.tolist()})")
    focal = float(p1[0, 0])
    baseline_units = -float(p2[0, 3]) / float(p2[0, 0])
    if baseline_units <= 0:
        raise CalibrationError(
            f"{where}: the right camera is left of the left one (T[0] = {cal.T[0, 0]:g} > 0): cameras swapped?"
        )
    if identity:
        maps1 = maps2 = None
    else:
        maps1 = cv2.initUndistortRectifyMap(cal.M1, cal.D1, r1, p1, size, cv2.CV_16SC2)
        maps2 = cv2.initUndistortRectifyMap(cal.M2, cal.D2, r2, p2, size, cv2.CV_16SC2)
    for arr in (r1, r2, p1, p2, q):
        arr.setflags(write=False)
    return Rectification(
        maps1=maps1,
        maps2=maps2,
        R1=r1,
        R2=r2,
        P1=p1,
        P2=p2,
        Q=q,
        focal_px=focal,
        baseline_cm=baseline_units * UNITS_CM[cal.units],
        cx=float(p1[0, 2]),
        cy=float(p1[1, 2]),
        identity=identity,
    )


def rectify_pair(calibration: StereoCalibration, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectify a raw pair with the calibration's cached maps.

    Parameters
    ----------
    calibration : StereoCalibration
    left, right : numpy.ndarray
        Raw images, H×W or H×W×3 uint8, of the calibration's image size.

    Returns
    -------
    (left, right) rectified, same shape and dtype; the inputs themselves for an identity rig.
    """
    if not isinstance(left, np.ndarray) or not isinstance(right, np.ndarray) or left.shape != right.shape:
        raise ValueError(
            "left and right must be arrays of equal shape, "
            f"got {getattr(left, 'shape', None)} and {getattr(right, 'shape', None)}"
        )
    check_image_size(calibration, left, name="left image")
    rect = calibration.rectification()
    if rect.identity:
        return left, right
    out_l = cv2.remap(left, rect.maps1[0], rect.maps1[1], cv2.INTER_LINEAR)
    out_r = cv2.remap(right, rect.maps2[0], rect.maps2[1], cv2.INTER_LINEAR)
    return out_l, out_r


def right_maps_with_row_offset(calibration: StereoCalibration, offset_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The right view's rectification maps (``cv2.remap`` form) moved by ``offset_px`` rows.

    A right camera knocked since calibration sees a left point at row y at y + offset; these
    maps read each rectified row that much lower (or higher), so the pair is aligned again.
    """
    rect = calibration.rectification()
    width, height = calibration.image_size
    if rect.identity:
        map_x, map_y = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    else:
        map_x, map_y = cv2.convertMaps(rect.maps2[0], rect.maps2[1], cv2.CV_32FC1)
    return cv2.convertMaps(map_x, map_y + np.float32(offset_px), cv2.CV_16SC2)


def rectify_left(calibration: StereoCalibration, image: np.ndarray) -> np.ndarray:
    """Rectify one raw image of the left camera with the calibration's cached left map.

    The result is in the rectified left camera's pixel frame (``P1``: ``focal_px``, ``cx``, ``cy`` of
    `Rectification`), the frame the daemon measures in: a floor table built from it matches the
    rectified pairs. ``image``: H×W or H×W×3 uint8 of the calibration's size; returned as is for an
    identity rig.
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be an array, got {type(image).__name__}")
    check_image_size(calibration, image, name="left image")
    rect = calibration.rectification()
    if rect.identity:
        return image
    return cv2.remap(image, rect.maps1[0], rect.maps1[1], cv2.INTER_LINEAR)


def rectify_left_points(calibration: StereoCalibration, points) -> np.ndarray:
    """Raw left-camera pixel coordinates (N×2, u = column, v = row) → rectified left pixels (N×2)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    rect = calibration.rectification()
    if rect.identity or len(pts) == 0:
        return pts.copy()
    # iterated to convergence: OpenCV's default (5 fixed steps) is visibly off in the corners of a
    # strongly distorting lens
    out = cv2.undistortPoints(
        pts.reshape(-1, 1, 2),
        calibration.M1,
        calibration.D1,
        None,
        rect.R1,
        rect.P1,
        (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10),
    )
    return out.reshape(-1, 2)


def ideal_calibration(
    *, f_px: float, baseline_cm: float, width: int, height: int, cx: float | None = None, cy: float | None = None
) -> StereoCalibration:
    """A distortion-free, already rectified rig (its rectification is an exact identity).

    Parameters
    ----------
    f_px : float
        Focal length, pixels (both axes, both cameras).
    baseline_cm : float
        Distance between the optical centres, cm (right camera to the right: ``T = [-B, 0, 0]``).
    width, height : int
        Image size, pixels.
    cx, cy : float, optional
        Principal point, pixels; default the image centre ``((width - 1) / 2, (height - 1) / 2)``.
    """
    if not (math.isfinite(f_px) and f_px > 0):
        raise ValueError(f"f_px must be > 0, got {f_px}")
    if not (math.isfinite(baseline_cm) and baseline_cm > 0):
        raise ValueError(f"baseline_cm must be > 0, got {baseline_cm}")
    if int(width) != width or int(height) != height or width <= 0 or height <= 0:
        raise ValueError(f"width and height must be positive integers, got {width}x{height}")
    cx = (width - 1) / 2.0 if cx is None else float(cx)
    cy = (height - 1) / 2.0 if cy is None else float(cy)
    m = np.array([[f_px, 0.0, cx], [0.0, f_px, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
    return StereoCalibration(
        image_size=(int(width), int(height)),
        M1=m,
        D1=np.zeros((1, 5)),
        M2=m.copy(),
        D2=np.zeros((1, 5)),
        R=np.eye(3),
        T=np.array([[-float(baseline_cm)], [0.0], [0.0]]),
        units="cm",
    )


def rectified_calibration(
    *,
    f_px: float,
    baseline_cm: float,
    width: int,
    height: int,
    cx: float | None = None,
    cy: float | None = None,
    cx_right: float | None = None,
) -> StereoCalibration:
    """An already rectified rig whose right camera may have its own principal point column.

    With ``cx_right`` equal to ``cx`` (or None) this is `ideal_calibration` (identity rectification).
    Otherwise (Middlebury's ``doffs = cx_right - cx``) the rectification keeps the left view as is and
    shifts the right one by ``doffs`` columns, so that disparity is ``f·B/z`` as everywhere else in
    this project (``R1 = R2 = I``, ``P1 = P2`` but for the baseline column).
    """
    cal = ideal_calibration(f_px=f_px, baseline_cm=baseline_cm, width=width, height=height, cx=cx, cy=cy)
    if cx_right is None or float(cx_right) == float(cal.M1[0, 2]):
        return cal
    if not math.isfinite(cx_right):
        raise ValueError(f"cx_right must be finite, got {cx_right}")
    m2 = cal.M1.copy()
    m2[0, 2] = float(cx_right)
    p1 = np.hstack([cal.M1, np.zeros((3, 1))])
    p2 = p1.copy()
    p2[0, 3] = -cal.M1[0, 0] * float(baseline_cm)
    return cal.replace(M2=m2, R1=np.eye(3), R2=np.eye(3), P1=p1, P2=p2, Q=_q_from_projections(p1, p2))


# -- dataset calibration files (already rectified pairs) ----------------------------------------
_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"


def _numbers(text: str) -> list[float]:
    import re

    return [float(x) for x in re.findall(_NUMBER, text)]


def parse_dataset_calibration(text: str, *, source: str = "calib.txt") -> dict:
    """A rectified dataset's calibration file → ``{"format", "f_px", "cx", "cy", "cx_right",
    "baseline_cm", "width", "height"}`` (``width``/``height`` None when the file does not say).

    Formats:

    * Middlebury 2014 / ETH3D two-view ``calib.txt``: ``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``cam1=[…]``,
      ``baseline=`` (mm), ``width=``, ``height=`` (``doffs`` = cam1's cx − cam0's).
    * KITTI (``calib_cam_to_cam.txt`` or the per-frame ``calib.txt``): ``P_rect_02``, ``P_rect_03``
      (3×4, the baseline from their last columns: ``B = (P2[0,3] − P3[0,3]) / f``, metres), the
      size from ``S_rect_02`` when present.

    `CalibrationError` naming ``source`` and what is missing.
    """
    import re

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
    if "cam0" in entries:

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
        info = {
            "format": "middlebury",
            "f_px": float(k0[0, 0]),
            "cx": float(k0[0, 2]),
            "cy": float(k0[1, 2]),
            "cx_right": float(k1[0, 2]),
            "baseline_cm": baseline_mm / 10.0,
            "width": size[0],
            "height": size[1],
        }
    elif "P_rect_02" in entries or "P2" in entries:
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
        info = {
            "format": "kitti",
            "f_px": float(p2[0, 0]),
            "cx": float(p2[0, 2]),
            "cy": float(p2[1, 2]),
            "cx_right": float(p3[0, 2]),
            "baseline_cm": float(baseline_m * 100.0),
            "width": size[0],
            "height": size[1],
        }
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


# -- file I/O ------------------------------------------------------------------------------------
def calibration_to_yaml(calibration: StereoCalibration) -> str:
    """The calibration as OpenCV FileStorage YAML text."""
    fs = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    cal = calibration
    fs.write("image_size", np.array([list(cal.image_size)], dtype=np.int32))
    fs.write("units", cal.units)
    for name in RECTIFY_NODES:
        value = getattr(cal, name)
        if value is not None:
            fs.write(name, np.asarray(value, dtype=np.float64))
    if cal.regression:
        for key, value in cal.regression.items():
            _write_regression_value(fs, str(key), value)
    for name in ("M1", "D1", "M2", "D2", "R", "T"):
        fs.write(name, np.asarray(getattr(cal, name), dtype=np.float64))
    return fs.releaseAndGetString()


def _write_regression_value(fs: cv2.FileStorage, key: str, value: Any) -> None:
    if not key.isidentifier():
        raise ValueError(f"regression key {key!r} is not a valid node name")
    node = REGRESSION_PREFIX + key
    if isinstance(value, str):
        fs.write(node, value)
        return
    if isinstance(value, (bool, np.bool_)):
        fs.write(node + _JSON_SUFFIX, json.dumps(bool(value)))
        return
    if isinstance(value, (int, np.integer)) and -(2**31) <= int(value) < 2**31:
        fs.write(node, int(value))
        return
    if isinstance(value, (float, np.floating)):
        fs.write(node, float(value))
        return
    if isinstance(value, (list, tuple, np.ndarray)):
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.ndim in (1, 2) and arr.size > 0 and np.all(np.isfinite(arr)):
            fs.write(node, arr.reshape(1, -1) if arr.ndim == 1 else arr)
            return
    fs.write(node + _JSON_SUFFIX, json.dumps(value, default=_json_default))


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot store {type(value).__name__} in a calibration file")


def _read_node(node: cv2.FileNode, name: str, where: str) -> Any:
    if node.isString():
        return node.string()
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isMap():
        try:
            mat = node.mat()
        except cv2.error as exc:
            raise CalibrationError(f"{where}: node {name} is a broken matrix ({_cv_reason(exc)})") from None
        if mat is None:
            raise CalibrationError(f"{where}: node {name} is not a matrix")
        return mat
    if node.isSeq():
        return [_read_node(node.at(i), f"{name}[{i}]", where) for i in range(node.size())]
    raise CalibrationError(f"{where}: node {name} is empty or of an unknown type")


def _cv_reason(exc: BaseException) -> str:
    """What OpenCV's parser found, without its source paths: "line 13: missing , between the elements"."""
    import re

    text = " ".join(str(exc).split())
    match = re.search(r"in function '\((\d+)\): (.*)'\s*$", text)
    if match:
        what = match.group(2).strip().rstrip(".")
        return f"line {match.group(1)}: {what[:1].lower() + what[1:]}"
    match = re.search(r"error: \([-\d]+:[^)]*\) (.*)$", text)
    if match:
        text = match.group(1)
    text = re.sub(r"\s*in function '[^']*'", "", text).strip()
    return text or type(exc).__name__


def parse_calibration(text: str, *, source: str = "calibration") -> StereoCalibration:
    """Parse FileStorage YAML text; `CalibrationError` naming ``source`` for anything wrong."""
    if not text.strip():
        raise CalibrationError(f"{source}: empty file")
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as exc:
        cause = exc.__cause__ or exc
        raise CalibrationError(
            f"{source}: broken calibration file ({_cv_reason(cause)}; truncated? write it again "
            "with `ranging calibrate`)"
        ) from None
    try:
        if not fs.isOpened():
            raise CalibrationError(f"{source}: not a readable OpenCV YAML file")
        root = fs.root()
        if not root.isMap():
            raise CalibrationError(f"{source}: not a calibration file (top level is not a map)")
        keys = list(root.keys())
        missing = [n for n in REQUIRED_NODES if n not in keys]
        if missing:
            raise CalibrationError(
                f"{source}: missing node(s) {', '.join(missing)} (truncated, or not a calibration "
                "file? write it again with `ranging calibrate`)"
            )
        values: dict[str, Any] = {}
        for name in (*REQUIRED_NODES, *RECTIFY_NODES):
            if name in keys:
                value = _read_node(fs.getNode(name), name, source)
                if name == "image_size" and isinstance(value, list):
                    value = np.array(value) if all(isinstance(v, (int, float)) for v in value) else None
                if not isinstance(value, np.ndarray):
                    raise CalibrationError(
                        f"{source}: node {name} must be a matrix, got {value!r} (truncated? write "
                        "it again with `ranging calibrate`)"
                    )
                values[name] = value
        size = values.pop("image_size")
        # written as a 1x2 integer matrix; a [w, h] sequence or integral reals are accepted too
        if (
            size.size != 2
            or size.dtype.kind not in "iuf"
            or not np.all(np.isfinite(size))
            or np.any(size != np.round(size))
        ):
            raise CalibrationError(
                f"{source}: image_size must be a 1x2 integer matrix [width, height], got {size.tolist()}"
            )
        units = "cm"
        if "units" in keys:
            units = _read_node(fs.getNode("units"), "units", source)
            if not isinstance(units, str):
                raise CalibrationError(f"{source}: units must be a string, got {units!r}")
        regression: dict[str, Any] = {}
        for key in keys:
            if not key.startswith(REGRESSION_PREFIX):
                continue
            value = _read_node(fs.getNode(key), key, source)
            name = key[len(REGRESSION_PREFIX) :]
            if name.endswith(_JSON_SUFFIX) and isinstance(value, str):
                try:
                    value = json.loads(value)
                except json.JSONDecodeError as exc:
                    raise CalibrationError(f"{source}: node {key} is not valid JSON ({exc})") from None
                name = name[: -len(_JSON_SUFFIX)]
            elif isinstance(value, np.ndarray):
                if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                    raise CalibrationError(f"{source}: node {key} has non-finite values")
                value = value.ravel().tolist() if value.shape[0] == 1 else value.tolist()
            elif isinstance(value, float) and not math.isfinite(value):
                raise CalibrationError(f"{source}: node {key} is not finite")
            regression[name] = value
    finally:
        fs.release()
    width, height = (int(v) for v in size.ravel())
    return StereoCalibration(
        image_size=(width, height), units=units, regression=regression or None, source=source, **values
    )


def load_calibration(path: str | os.PathLike) -> StereoCalibration:
    """Read a calibration file; `CalibrationError` naming the file when missing, corrupt or invalid."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except IsADirectoryError:
        raise CalibrationError(f"{path}: is a folder, not a calibration file") from None
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read calibration file ({exc.strerror or exc})") from None
    expected = "expected the YAML file `ranging calibrate` writes"
    if data.startswith(b"PK"):  # a zip: a floor table (.npz) given as the calibration
        kind = "a floor table (.npz)" if b"header.npy" in data[:4096] else "a zip archive"
        raise CalibrationError(f"{path}: is {kind}, not a calibration file ({expected})")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: not a calibration file (binary data; {expected})") from None
    if "\x00" in text:
        raise CalibrationError(f"{path}: not a calibration file (binary data; {expected})")
    return parse_calibration(text, source=str(path))


def save_calibration(calibration: StereoCalibration, path: str | os.PathLike) -> Path:
    """Write the calibration atomically (temp file in the same folder, fsync, rename)."""
    text = calibration_to_yaml(calibration)
    # Check it reads back before replacing anything.
    parse_calibration(text, source=str(path))
    return atomic_write_text(path, text)


# -- ROS camera_info ---------------------------------------------------------------------------
ROS_DISTORTION_MODELS = {"plumb_bob": (4, 5), "rational_polynomial": (8,)}


def _ros_matrix(fs: cv2.FileStorage, key: str, shape: tuple[int, int] | None, where: str) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationError(f"{where}: missing {key}")
    data_node = node.getNode("data") if node.isMap() else node
    if not data_node.isSeq():
        raise CalibrationError(f"{where}: {key} has no data list")
    values = []
    for i in range(data_node.size()):
        item = data_node.at(i)
        if not (item.isReal() or item.isInt()):
            raise CalibrationError(f"{where}: {key} data[{i}] is not a number")
        values.append(item.real())
    arr = np.array(values, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: {key} has non-finite values")
    if shape is None:
        return arr
    if arr.size != shape[0] * shape[1]:
        raise CalibrationError(
            f"{where}: {key} must have {shape[0] * shape[1]} values ({shape[0]}x{shape[1]}), got {arr.size}"
        )
    return arr.reshape(shape)


def parse_ros_camera_info(text: str, *, source: str = "camera_info") -> dict:
    """Parse a ROS ``camera_info`` YAML (as written by ``camera_calibration``).

    Returns ``{"width", "height", "K" (3×3), "D" (1×N), "R" (3×3), "P" (3×4), "distortion_model",
    "camera_name"}``; `CalibrationError` naming ``source`` for anything missing or malformed.
    """
    body = text.lstrip("\ufeff")
    if not body.lstrip().startswith("%YAML"):
        body = "%YAML:1.0\n" + body  # FileStorage needs the directive; ROS files have none
    try:
        fs = cv2.FileStorage(body, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as exc:
        raise CalibrationError(f"{source}: not a readable YAML file ({_cv_reason(exc.__cause__ or exc)})") from None
    try:
        if not fs.isOpened() or not fs.root().isMap():
            raise CalibrationError(f"{source}: not a ROS camera_info file")
        sizes = []
        for key in ("image_width", "image_height"):
            node = fs.getNode(key)
            if not node.isInt() or node.real() <= 0:
                raise CalibrationError(f"{source}: missing or bad {key}")
            sizes.append(int(node.real()))
        model_node = fs.getNode("distortion_model")
        model = model_node.string() if model_node.isString() else "plumb_bob"
        info = {
            "width": sizes[0],
            "height": sizes[1],
            "K": _ros_matrix(fs, "camera_matrix", (3, 3), source),
            "D": _ros_matrix(fs, "distortion_coefficients", None, source),
            "R": _ros_matrix(fs, "rectification_matrix", (3, 3), source),
            "P": _ros_matrix(fs, "projection_matrix", (3, 4), source),
            "distortion_model": model,
            "camera_name": fs.getNode("camera_name").string() if fs.getNode("camera_name").isString() else "",
        }
    finally:
        fs.release()
    if model not in ROS_DISTORTION_MODELS:
        raise CalibrationError(
            f"{source}: distortion_model {model!r} is not supported (use {' or '.join(ROS_DISTORTION_MODELS)})"
        )
    d = info["D"]
    if d.size == 0:
        d = np.zeros(5)
    if d.size not in ROS_DISTORTION_MODELS[model]:
        raise CalibrationError(f"{source}: {model} needs {ROS_DISTORTION_MODELS[model]} coefficients, got {d.size}")
    info["D"] = d.reshape(1, -1)
    return info


def load_ros_camera_info(path: str | os.PathLike) -> dict:
    """Read a ROS ``camera_info`` YAML file (see `parse_ros_camera_info`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: camera_info file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read camera_info file ({exc})") from None
    return parse_ros_camera_info(text, source=str(path))


def calibration_from_ros(
    left: dict, right: dict, *, units: str = "cm", source: str = "camera_info"
) -> StereoCalibration:
    """A `StereoCalibration` from a left/right pair of parsed ROS camera_info dicts.

    ROS's projection matrices are in metres: ``P2[0, 3] = -fx' · B``. The rig's ``R``, ``T``
    follow from the rectifying rotations: ``R = R2ᵀ R1``, ``T = R2ᵀ [Tx, Ty, 0]`` with
    ``Tx = P2[0, 3] / fx'``; T, P2's last column and Q are converted to ``units``. R1, R2, P1, P2
    are kept so the rectification is exactly ROS's.
    """
    if units not in UNITS_CM:
        raise ValueError(f"units must be one of {sorted(UNITS_CM)}, got {units!r}")
    if (left["width"], left["height"]) != (right["width"], right["height"]):
        raise CalibrationError(
            f"{source}: left is {left['width']}x{left['height']} but right is {right['width']}x{right['height']}"
        )
    metre = 100.0 / UNITS_CM[units]  # one metre in `units`
    p1 = left["P"].copy()
    p2 = right["P"].copy()
    p1[:, 3] *= metre
    p2[:, 3] *= metre
    if p1[0, 3] != 0.0:
        raise CalibrationError(
            f"{source}: the left camera_info has P[0,3] != 0 (it is a right camera): left and right swapped?"
        )
    if p2[0, 3] == 0.0:
        raise CalibrationError(
            f"{source}: the right camera_info has no baseline (P[0,3] = 0); is it the right camera of a stereo pair?"
        )
    if p2[0, 3] > 0.0:
        raise CalibrationError(
            f"{source}: the right camera_info has P[0,3] > 0 (right camera left of the left one): "
            "left and right swapped?"
        )
    r1, r2 = left["R"], right["R"]
    t_rect = np.array([[p2[0, 3] / p2[0, 0]], [p2[1, 3] / p2[1, 1]], [0.0]])
    rot = r2.T @ r1
    t = r2.T @ t_rect
    return StereoCalibration(
        image_size=(left["width"], left["height"]),
        M1=left["K"],
        D1=left["D"],
        M2=right["K"],
        D2=right["D"],
        R=rot,
        T=t,
        units=units,
        R1=r1,
        R2=r2,
        P1=p1,
        P2=p2,
        Q=_q_from_projections(p1, p2),
        source=source,
    )


def ros_camera_info_yaml(calibration: StereoCalibration, side: str, *, camera_name: str | None = None) -> str:
    """One camera of the calibration as a ROS ``camera_info`` YAML (``side``: "left" or "right";
    projection matrices in metres, as ROS expects)."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    rect = calibration.rectification()
    metre = 100.0 / UNITS_CM[calibration.units]
    k, d, r, p = (
        (calibration.M1, calibration.D1, rect.R1, rect.P1)
        if side == "left"
        else (calibration.M2, calibration.D2, rect.R2, rect.P2)
    )
    p = np.array(p, dtype=np.float64)
    p[:, 3] /= metre
    model = "plumb_bob" if d.size in (4, 5) else "rational_polynomial"
    if d.size not in (4, 5, 8):
        raise ValueError(f"ROS camera_info cannot hold {d.size} distortion coefficients")

    def block(name: str, arr: np.ndarray) -> str:
        arr = np.atleast_2d(arr)
        values = ", ".join(repr(float(v)) for v in arr.ravel())
        return f"{name}:\n  rows: {arr.shape[0]}\n  cols: {arr.shape[1]}\n  data: [{values}]\n"

    width, height = calibration.image_size
    return (
        f"image_width: {width}\nimage_height: {height}\ncamera_name: {camera_name or side}\n"
        + block("camera_matrix", k)
        + f"distortion_model: {model}\n"
        + block("distortion_coefficients", d)
        + block("rectification_matrix", r)
        + block("projection_matrix", p)
    )
