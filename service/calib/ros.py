"""ROS ``camera_info`` YAML files: parsed, turned into a `StereoCalibration` (a left/right pair), and
written from one (projection matrices in metres, as ROS expects)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from service.calib.calibration import UNITS_CM, StereoCalibration, q_from_projections
from service.calib.filestorage import cv_reason
from service.core.errors import CalibrationError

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
        raise CalibrationError(f"{source}: not a readable YAML file ({cv_reason(exc.__cause__ or exc)})") from None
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
        Q=q_from_projections(p1, p2),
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
