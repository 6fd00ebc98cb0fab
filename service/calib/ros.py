"""ROS ``camera_info`` YAML files: parsed (ruamel.yaml), turned into a `StereoCalibration` (a left/right pair), and
written from one (projection matrices in metres, as ROS expects)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from service.calib.calibration import UNITS_CM, StereoCalibration, q_from_projections
from service.core.errors import CalibrationError

ROS_DISTORTION_MODELS = {"plumb_bob": (4, 5), "rational_polynomial": (8,)}


def _line(container, key) -> str:
    """`` line N`` of ``key`` (a mapping key or a sequence index) in the parsed YAML, 1-based; "" when unknown."""
    try:
        row = container.lc.key(key)[0] if isinstance(container, dict) else container.lc.item(key)[0]
    except (AttributeError, KeyError, IndexError, TypeError):
        return ""
    return f" line {row + 1}"


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _ros_matrix(doc: dict, key: str, shape: tuple[int, int] | None, source: str) -> np.ndarray:
    if key not in doc:
        raise CalibrationError(f"{source}: missing {key}")
    where = f"{source}{_line(doc, key)}"
    node = doc[key]
    data = node.get("data") if isinstance(node, dict) else node
    if isinstance(node, dict) and "data" in node:
        where = f"{source}{_line(node, 'data')}"
    if not isinstance(data, list):
        raise CalibrationError(f"{where}: {key} has no data list")
    for i, item in enumerate(data):
        if not _number(item):
            raise CalibrationError(f"{source}{_line(data, i) or _line(doc, key)}: {key} data[{i}] is not a number")
    arr = np.array([float(v) for v in data], dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: {key} has non-finite values")
    if shape is None:
        return arr
    if arr.size != shape[0] * shape[1]:
        raise CalibrationError(
            f"{where}: {key} must have {shape[0] * shape[1]} values ({shape[0]}x{shape[1]}), got {arr.size}"
        )
    return arr.reshape(shape)


def _load_yaml(text: str, source: str):
    """The YAML document (ruamel.yaml's round-trip loader: block and flow style, anchors and aliases,
    the line of every key kept); `CalibrationError` naming ``source`` and the line when it is not YAML."""
    from ruamel.yaml import YAML
    from ruamel.yaml.error import MarkedYAMLError, YAMLError

    body = text.lstrip("\ufeff")
    if body.startswith("%YAML:"):  # OpenCV FileStorage's directive, not YAML's: a comment (lines kept)
        body = "#" + body
    try:
        return YAML(typ="rt", pure=True).load(body)
    except MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        at = f" line {mark.line + 1}" if mark is not None else ""
        raise CalibrationError(f"{source}{at}: not a readable YAML file ({exc.problem or exc.context})") from None
    except (YAMLError, ValueError, RecursionError) as exc:
        raise CalibrationError(
            f"{source}: not a readable YAML file ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        ) from None


def parse_ros_camera_info(text: str, *, source: str = "camera_info") -> dict:
    """Parse a ROS ``camera_info`` YAML (as written by ``camera_calibration``, or any other YAML
    writer: block-style sequences, anchors and aliases are fine).

    Returns ``{"width", "height", "K" (3×3), "D" (1×N), "R" (3×3), "P" (3×4), "distortion_model",
    "camera_name"}``; `CalibrationError` naming ``source`` (and the line, where there is one) for
    anything missing or malformed.
    """
    doc = _load_yaml(text, source)
    if not isinstance(doc, dict):
        raise CalibrationError(f"{source}: not a ROS camera_info file")
    sizes = []
    for key in ("image_width", "image_height"):
        value = doc.get(key)
        if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
            raise CalibrationError(f"{source}{_line(doc, key)}: missing or bad {key}")
        sizes.append(int(value))
    model = doc.get("distortion_model")
    model = str(model) if isinstance(model, str) else "plumb_bob"
    camera_name = doc.get("camera_name")
    info = {
        "width": sizes[0],
        "height": sizes[1],
        "K": _ros_matrix(doc, "camera_matrix", (3, 3), source),
        "D": _ros_matrix(doc, "distortion_coefficients", None, source),
        "R": _ros_matrix(doc, "rectification_matrix", (3, 3), source),
        "P": _ros_matrix(doc, "projection_matrix", (3, 4), source),
        "distortion_model": model,
        "camera_name": str(camera_name) if isinstance(camera_name, str) else "",
    }
    if model not in ROS_DISTORTION_MODELS:
        raise CalibrationError(
            f"{source}{_line(doc, 'distortion_model')}: distortion_model {model!r} is not supported "
            f"(use {' or '.join(ROS_DISTORTION_MODELS)})"
        )
    d = info["D"]
    if d.size == 0:
        d = np.zeros(5)
    if d.size not in ROS_DISTORTION_MODELS[model]:
        raise CalibrationError(
            f"{source}{_line(doc, 'distortion_coefficients')}: {model} needs {ROS_DISTORTION_MODELS[model]} "
            f"coefficients, got {d.size}"
        )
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
