"""Disparity of a rectified stereo pair: CBMA (Canny + block SAD) and OpenCV baselines.

Pure functions on arrays: nothing here opens a device or a file.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np

METHODS = ("cbma", "cbma-adaptive", "bm", "sgbm")


def _as_grey(image: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim != 2:
        raise ValueError(f"{name} must be H×W grey or H×W×3 colour, got shape {image.shape}")
    return image


def validate_pair(left: np.ndarray, right: np.ndarray, *, max_disparity: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Check a pair and the matcher's parameters; return both views as contiguous grey uint8."""
    left_grey = _as_grey(left, "left")
    right_grey = _as_grey(right, "right")
    if left_grey.shape != right_grey.shape:
        raise ValueError(f"left and right differ in size: {left_grey.shape[::-1]} vs {right_grey.shape[::-1]} (W×H)")
    height, width = left_grey.shape
    if not isinstance(window, (int, np.integer)) or window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd integer ≥ 3, got {window!r}")
    if not isinstance(max_disparity, (int, np.integer)) or max_disparity < 1:
        raise ValueError(f"max_disparity must be a positive integer, got {max_disparity!r}")
    if max_disparity >= width:
        raise ValueError(f"max_disparity ({max_disparity}) must be smaller than the image width ({width})")
    if window > min(height, width):
        raise ValueError(f"window ({window}) is larger than the image ({width}×{height})")
    if left_grey.min() == left_grey.max():
        warnings.warn("left image is blank (one grey level): no disparity can be found", RuntimeWarning, stacklevel=3)
    return np.ascontiguousarray(left_grey), np.ascontiguousarray(right_grey)


def _opencv_disparity(matcher, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    raw = matcher.compute(left, right)  # int16, 4 fractional bits
    disparity = raw.astype(np.float32) / 16.0
    disparity[raw <= matcher.getMinDisparity() * 16 - 1] = np.nan
    disparity[raw < 0] = np.nan
    return disparity


def disparity_bm(left: np.ndarray, right: np.ndarray, *, max_disparity: int = 64, window: int = 13, **options) -> np.ndarray:
    """OpenCV StereoBM behind this module's interface (float32 px, NaN invalid)."""
    num = int(np.ceil(max_disparity / 16.0) * 16)
    matcher = cv2.StereoBM_create(numDisparities=num, blockSize=max(5, window))
    for key, value in options.items():
        getattr(matcher, "set" + key[0].upper() + key[1:])(value)
    return _opencv_disparity(matcher, left, right)


def disparity_sgbm(left: np.ndarray, right: np.ndarray, *, max_disparity: int = 64, window: int = 5, **options) -> np.ndarray:
    """OpenCV StereoSGBM behind this module's interface (float32 px, NaN invalid)."""
    num = int(np.ceil(max_disparity / 16.0) * 16)
    channels = 1
    params = dict(
        minDisparity=0,
        numDisparities=num,
        blockSize=window,
        P1=8 * channels * window * window,
        P2=32 * channels * window * window,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        disp12MaxDiff=1,
        mode=cv2.STEREO_SGBM_MODE_SGBM,
    )
    params.update(options)
    matcher = cv2.StereoSGBM_create(**params)
    return _opencv_disparity(matcher, left, right)


def disparity(left: np.ndarray, right: np.ndarray, *, method: str = "cbma", max_disparity: int = 64, window: int = 13, **options) -> np.ndarray:
    """Disparity of the left view of a rectified pair.

    Parameters
    ----------
    left, right : numpy.ndarray
        Rectified views, uint8, H×W grey or H×W×3 BGR, of equal shape.
    method : {"cbma", "cbma-adaptive", "bm", "sgbm"}
        Matcher.
    max_disparity : int
        Disparities searched are 0 .. max_disparity - 1 px; must be below the width.
    window : int
        Odd SAD window side in pixels.
    **options
        Method-specific options.

    Returns
    -------
    numpy.ndarray
        float32, H×W, disparity in pixels (left x minus right x), NaN where invalid.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    left_grey, right_grey = validate_pair(left, right, max_disparity=max_disparity, window=window)
    if method == "bm":
        return disparity_bm(left_grey, right_grey, max_disparity=max_disparity, window=window, **options)
    if method == "sgbm":
        return disparity_sgbm(left_grey, right_grey, max_disparity=max_disparity, window=window, **options)
    raise NotImplementedError(f"method {method!r} is being written")
