"""The stereo calibration file (OpenCV FileStorage YAML), its cached rectification, and ideal rigs.

Other formats come in through `service.calib.ros` (ROS camera_info) and `service.calib.datasets`
(Middlebury / ETH3D / KITTI calibration files); `service.calib.filestorage` reads and writes the nodes.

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

import logging
import math
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.calib.filestorage import (
    REGRESSION_PREFIX,
    image_size_of,
    open_storage,
    read_matrices,
    read_node,
    regression_item,
    top_level_keys,
    write_regression_value,
)
from service.core.errors import CalibrationError
from service.core.fileio import atomic_write_text

log = logging.getLogger(__name__)

# Length of one unit of `units`, in cm.
UNITS_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
REQUIRED_NODES = ("image_size", "M1", "D1", "M2", "D2", "R", "T")
RECTIFY_NODES = ("R1", "R2", "P1", "P2", "Q")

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


def q_from_projections(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """stereoRectify's Q for a horizontal rig, from P1 and P2 (Tx = P2[0,3] / P2[0,0], in units)."""
    f, cx1, cy = p1[0, 0], p1[0, 2], p1[1, 2]
    cx2 = p2[0, 2]
    tx = p2[0, 3] / p2[0, 0]
    return np.array(
        [[1, 0, 0, -cx1], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1.0 / tx, (cx1 - cx2) / tx]], dtype=np.float64
    )


def _rectifying_transforms(
    cal: StereoCalibration,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """R1, R2, P1, P2, Q and whether the rig is an exact identity: the file's own when given, the
    rig's geometry for an ideal rig, else OpenCV's ``stereoRectify``."""
    where = cal.source or "calibration"
    size = cal.image_size
    identity = False
    if cal.R1 is not None:
        r1, r2, p1, p2 = cal.R1, cal.R2, cal.P1, cal.P2
        q = cal.Q if cal.Q is not None else q_from_projections(p1, p2)
    elif _is_ideal(cal):
        # Exact identity: keep the rig's own geometry (no zoom, no resampling).
        identity = True
        r1 = r2 = np.eye(3)
        p1 = np.hstack([cal.M1, np.zeros((3, 1))])
        p2 = p1.copy()
        p2[0, 3] = cal.M1[0, 0] * cal.T[0, 0]
        q = q_from_projections(p1, p2)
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
    return r1, r2, p1, p2, q, identity


def _compute_rectification(cal: StereoCalibration) -> Rectification:
    """The rectified rig of ``cal`` and its remap tables; `CalibrationError` for a rig that is not horizontal."""
    where = cal.source or "calibration"
    size = cal.image_size
    r1, r2, p1, p2, q, identity = _rectifying_transforms(cal)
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
    return cal.replace(M2=m2, R1=np.eye(3), R2=np.eye(3), P1=p1, P2=p2, Q=q_from_projections(p1, p2))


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
            write_regression_value(fs, str(key), value)
    for name in ("M1", "D1", "M2", "D2", "R", "T"):
        fs.write(name, np.asarray(getattr(cal, name), dtype=np.float64))
    return fs.releaseAndGetString()


def parse_calibration(text: str, *, source: str = "calibration") -> StereoCalibration:
    """Parse FileStorage YAML text; `CalibrationError` naming ``source`` for anything wrong."""
    fs = open_storage(text, source)
    try:
        keys = top_level_keys(fs, REQUIRED_NODES, source)
        values = read_matrices(fs, keys, (*REQUIRED_NODES, *RECTIFY_NODES), source)
        size = image_size_of(values.pop("image_size"), source)
        units = "cm"
        if "units" in keys:
            units = read_node(fs.getNode("units"), "units", source)
            if not isinstance(units, str):
                raise CalibrationError(f"{source}: units must be a string, got {units!r}")
        regression = dict(
            regression_item(key[len(REGRESSION_PREFIX) :], read_node(fs.getNode(key), key, source), source)
            for key in keys
            if key.startswith(REGRESSION_PREFIX)
        )
    finally:
        fs.release()
    return StereoCalibration(image_size=size, units=units, regression=regression or None, source=source, **values)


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
