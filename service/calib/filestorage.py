"""OpenCV FileStorage nodes of the calibration files: opening and typed reading, the regression's
values, and OpenCV's parse errors as one readable line."""

from __future__ import annotations

import json
import math
import re
from typing import Any

import cv2
import numpy as np

from service.core.errors import CalibrationError

REGRESSION_PREFIX = "regression_"
JSON_SUFFIX = "_json"


def write_regression_value(fs: cv2.FileStorage, key: str, value: Any) -> None:
    """Store one regression value as node ``regression_<key>``: a scalar or matrix, else JSON (``…_json``)."""
    if not key.isidentifier():
        raise ValueError(f"regression key {key!r} is not a valid node name")
    node = REGRESSION_PREFIX + key
    if isinstance(value, str):
        fs.write(node, value)
        return
    if isinstance(value, (bool, np.bool_)):
        fs.write(node + JSON_SUFFIX, json.dumps(bool(value)))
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
    fs.write(node + JSON_SUFFIX, json.dumps(value, default=_json_default))


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot store {type(value).__name__} in a calibration file")


def read_node(node: cv2.FileNode, name: str, where: str) -> Any:
    """A node's value: str, int, float, matrix (ndarray) or a list of those; `CalibrationError` naming it."""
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
            raise CalibrationError(f"{where}: node {name} is a broken matrix ({cv_reason(exc)})") from None
        if mat is None:
            raise CalibrationError(f"{where}: node {name} is not a matrix")
        return mat
    if node.isSeq():
        return [read_node(node.at(i), f"{name}[{i}]", where) for i in range(node.size())]
    raise CalibrationError(f"{where}: node {name} is empty or of an unknown type")


def cv_reason(exc: BaseException) -> str:
    """What OpenCV's parser found, without its source paths: "line 13: missing , between the elements"."""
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


def open_storage(text: str, source: str) -> cv2.FileStorage:
    """The text opened as an in-memory FileStorage; `CalibrationError` for empty or broken YAML."""
    if not text.strip():
        raise CalibrationError(f"{source}: empty file")
    try:
        return cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as exc:
        cause = exc.__cause__ or exc
        raise CalibrationError(
            f"{source}: broken calibration file ({cv_reason(cause)}; truncated? write it again "
            "with `ranging calibrate`)"
        ) from None


def top_level_keys(fs: cv2.FileStorage, required: tuple[str, ...], source: str) -> list[str]:
    """The file's top-level node names; `CalibrationError` unless it is a map holding every required node."""
    if not fs.isOpened():
        raise CalibrationError(f"{source}: not a readable OpenCV YAML file")
    root = fs.root()
    if not root.isMap():
        raise CalibrationError(f"{source}: not a calibration file (top level is not a map)")
    keys = list(root.keys())
    missing = [n for n in required if n not in keys]
    if missing:
        raise CalibrationError(
            f"{source}: missing node(s) {', '.join(missing)} (truncated, or not a calibration "
            "file? write it again with `ranging calibrate`)"
        )
    return keys


def read_matrices(fs: cv2.FileStorage, keys: list[str], names: tuple[str, ...], source: str) -> dict[str, np.ndarray]:
    """The nodes ``names`` present in ``keys``, each a matrix (``image_size`` also as a list)."""
    values: dict[str, np.ndarray] = {}
    for name in names:
        if name in keys:
            value = read_node(fs.getNode(name), name, source)
            if name == "image_size" and isinstance(value, list):
                value = np.array(value) if all(isinstance(v, (int, float)) for v in value) else None
            if not isinstance(value, np.ndarray):
                raise CalibrationError(
                    f"{source}: node {name} must be a matrix, got {value!r} (truncated? write "
                    "it again with `ranging calibrate`)"
                )
            values[name] = value
    return values


def image_size_of(size: np.ndarray, source: str) -> tuple[int, int]:
    """``(width, height)`` of the image_size node: written as a 1x2 integer matrix; a [w, h] sequence or
    integral reals are accepted too."""
    integral = size.dtype.kind in "iuf" and np.all(np.isfinite(size)) and not np.any(size != np.round(size))
    if size.size != 2 or not integral:
        raise CalibrationError(
            f"{source}: image_size must be a 1x2 integer matrix [width, height], got {size.tolist()}"
        )
    width, height = (int(v) for v in size.ravel())
    return width, height


def regression_item(name: str, value: Any, source: str) -> tuple[str, Any]:
    """One ``regression_<name>`` node as the regression dict's (key, value): JSON decoded, matrices as lists."""
    key = REGRESSION_PREFIX + name
    if name.endswith(JSON_SUFFIX) and isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{source}: node {key} is not valid JSON ({exc})") from None
        name = name[: -len(JSON_SUFFIX)]
    elif isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            raise CalibrationError(f"{source}: node {key} has non-finite values")
        value = value.ravel().tolist() if value.shape[0] == 1 else value.tolist()
    elif isinstance(value, float) and not math.isfinite(value):
        raise CalibrationError(f"{source}: node {key} is not finite")
    return name, value
