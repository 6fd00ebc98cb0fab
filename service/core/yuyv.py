"""The YUYV (YUY2) camera format: what a UVC webcam delivers uncompressed, two bytes a pixel.

`to_yuyv` makes it from a BGR view (the sim's camera); `from_yuyv` gives the BGR view (OpenCV's
BT.601 conversion, chroma repeated over each pixel pair, bit for bit) and the Y plane, the
matcher's grey view as it came, in one numba pass (`service.core.yuyv_kernels`). Nothing is
decoded: both views of a 320×240 pair cost ≈ 0.06 ms against ≈ 0.7 ms to decode two JPEG views
(bench/bench_frame_path.py).
"""

from __future__ import annotations

import cv2
import numpy as np

from service.core.yuyv_kernels import yuyv_to_bgr_grey


def to_yuyv(image: np.ndarray) -> bytes:
    """A BGR view (H×W×3 uint8, W even) as YUYV bytes (BT.601 video range)."""
    return cv2.cvtColor(image, cv2.COLOR_BGR2YUV_YUYV).tobytes()


def yuyv_planes(data, width: int, height: int) -> np.ndarray | None:
    """A YUYV buffer (bytes or any uint8 array of 2·W·H bytes) as an H×W×2 uint8 array (no copy
    when it is contiguous): channel 0 Y, channel 1 U at even columns and V at odd ones (each
    pixel pair's); None when its size does not match."""
    raw = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else np.ascontiguousarray(data).reshape(-1)
    if raw.dtype != np.uint8 or raw.size != 2 * width * height or width % 2:
        return None
    return raw.reshape(height, width, 2)


def from_yuyv(data, width: int, height: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(BGR view, Y plane) of a YUYV buffer (`yuyv_planes`); None when its size does not match."""
    yuyv = yuyv_planes(data, width, height)
    if yuyv is None:
        return None
    bgr = np.empty((height, width, 3), np.uint8)
    grey = np.empty((height, width), np.uint8)
    yuyv_to_bgr_grey(yuyv.reshape(-1), bgr.reshape(-1), grey.reshape(-1))  # cv2.cvtColor's pixels
    return bgr, grey


def from_yuyv_joined(data, width: int, height: int, out=None):
    """Both views of a pair stored back to back (left then right, 2·W·H bytes each) in one pass:
    ``((left BGR, right BGR), (left Y, right Y), (left YUYV, right YUYV))``, each what `from_yuyv`
    and `yuyv_planes` give for its half (C-contiguous halves of one array each); None when the
    size does not match. ``out``: ``(bgr, grey)`` arrays to write (2H×W×3 and 2H×W uint8)."""
    raw = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else np.ascontiguousarray(data).reshape(-1)
    n = 2 * width * height
    if raw.dtype != np.uint8 or raw.size != 2 * n or width % 2:
        return None
    if out is None:
        bgr = np.empty((2 * height, width, 3), np.uint8)
        grey = np.empty((2 * height, width), np.uint8)
    else:
        bgr, grey = out
    yuyv_to_bgr_grey(raw, bgr.reshape(-1), grey.reshape(-1))
    return (
        (bgr[:height], bgr[height:]),
        (grey[:height], grey[height:]),
        (raw[:n].reshape(height, width, 2), raw[n:].reshape(height, width, 2)),
    )


def warm_kernels() -> None:
    """Load the conversion's compiled code (from numba's disk cache, else compiled) for both kinds of
    buffer a source hands it (bytes read from a file; a capture's writable array), so that a YUYV
    source's first pair does not pay it."""
    from_yuyv_joined(bytes(8), 2, 1)
    from_yuyv(np.zeros(4, np.uint8), 2, 1)
