"""OpenCV's StereoBM and StereoSGBM behind the matcher's interface: the baselines CBMA is measured against.

Pure functions on validated grey views (`service.stereo.matcher.validate_pair`); float32 px, NaN invalid.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np


def _opencv_disparity(matcher, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    raw = matcher.compute(left, right)  # int16, 4 fractional bits
    disparity = raw.astype(np.float32) / 16.0
    disparity[raw <= matcher.getMinDisparity() * 16 - 1] = np.nan
    disparity[raw < 0] = np.nan
    return disparity


def _opencv_num_disparities(max_disparity: int, width: int) -> int:
    """OpenCV's numDisparities: a multiple of 16 covering ``max_disparity``, but below the width.

    Rounding 319 up to 320 in a 320-px image makes StereoBM return garbage, so the search is cut
    to the largest multiple of 16 that fits (with a warning when that is short of the request).
    """
    num = int(np.ceil(max_disparity / 16.0) * 16)
    if num >= width:
        num = (width - 1) // 16 * 16
        if num < 16:
            raise ValueError(f"OpenCV's matchers need an image wider than 16 px, got {width}")
        if num < max_disparity:
            warnings.warn(
                f"OpenCV searches disparities below {num} px only ({max_disparity} asked, image {width} px wide)",
                RuntimeWarning,
                stacklevel=3,
            )
    return num


def disparity_bm(
    left: np.ndarray, right: np.ndarray, *, max_disparity: int = 64, window: int = 13, **options
) -> np.ndarray:
    """OpenCV StereoBM behind this module's interface (float32 px, NaN invalid)."""
    num = _opencv_num_disparities(max_disparity, left.shape[1])
    matcher = cv2.StereoBM_create(numDisparities=num, blockSize=max(5, window))
    for key, value in options.items():
        getattr(matcher, "set" + key[0].upper() + key[1:])(value)
    return _opencv_disparity(matcher, left, right)


def disparity_sgbm(
    left: np.ndarray, right: np.ndarray, *, max_disparity: int = 64, window: int = 5, **options
) -> np.ndarray:
    """OpenCV StereoSGBM behind this module's interface (float32 px, NaN invalid)."""
    num = _opencv_num_disparities(max_disparity, left.shape[1])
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
