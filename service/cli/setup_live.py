"""The camera steps of ``ranging setup --left URL --right URL``: what the pair gives, which is left,
a ribbon photo grabbed through the left camera, a known-distance check at the end.

The captures come from `service.cli.calibrate.open_capture` (``v4l2:/dev/videoN``, or ``file:PATTERN``
for a recording such as ``pairs/%d_L.png``); the checks are functions on the frames.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from service.core.errors import CameraError


def board_disparity(left: np.ndarray, right: np.ndarray, pattern_size: tuple[int, int]) -> float | None:
    """Median x(left) - x(right) of the chessboard's corners, px; None when the board is not in both.

    A board in front of a correct pair sits further right in the left view (a positive value, about
    f·B/z); a negative one means the two cameras are exchanged.
    """
    corners = []
    for view in (left, right):
        grey = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY) if view.ndim == 3 else view
        found, points = cv2.findChessboardCorners(
            grey, pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not found:
            return None
        corners.append(points.reshape(-1, 2))
    first_l, last_l = corners[0][0], corners[0][-1]
    first_r, last_r = corners[1][0], corners[1][-1]
    if np.dot(last_l - first_l, last_r - first_r) < 0:  # the board found from its other end in one view
        corners[1] = corners[1][::-1]
    return float(np.median(corners[0][:, 0] - corners[1][:, 0]))


def read_pair(left_cap, right_cap, *, skip: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One pair from two opened captures (both grabbed, then decoded), after ``skip`` pairs."""
    for _ in range(skip + 1):
        if not (left_cap.grab() and right_cap.grab()):
            raise CameraError("the cameras gave no frame")
    ok_l, frame_l = left_cap.retrieve()
    ok_r, frame_r = right_cap.retrieve()
    if not (ok_l and ok_r):
        raise CameraError("the cameras gave no frame")
    return frame_l, frame_r


def camera_report(left_cap, right_cap, left_url: str, right_url: str, pattern_size: tuple[int, int]) -> list[str]:
    """Lines describing the pair (sizes, rates, which camera is left, from the chessboard when it
    is in view); a `CameraError` naming the problem when the sizes differ or the views are swapped."""
    frame_l, frame_r = read_pair(left_cap, right_cap)
    size_l = (frame_l.shape[1], frame_l.shape[0])
    size_r = (frame_r.shape[1], frame_r.shape[0])
    if size_l != size_r:
        raise CameraError(
            f"{left_url} gives {size_l[0]}x{size_l[1]} but {right_url} {size_r[0]}x{size_r[1]}: "
            "set both to the same --width/--height"
        )
    lines = []
    for url, cap, size in ((left_url, left_cap, size_l), (right_url, right_cap, size_r)):
        fps = cap.get(cv2.CAP_PROP_FPS)
        rate = f"{fps:.0f} fps" if math.isfinite(fps) and fps > 0 else "rate unknown"
        line = f"{url}: {size[0]}x{size[1]}, {rate}"
        if url.startswith("v4l2:"):  # what the driver reports; the service locks them (cameras.exposure, gain)
            mode = "auto" if cap.get(cv2.CAP_PROP_AUTO_EXPOSURE) == 3 else "manual"
            line += f", exposure {cap.get(cv2.CAP_PROP_EXPOSURE):g} ({mode}), gain {cap.get(cv2.CAP_PROP_GAIN):g}"
        lines.append(line)
    shift = board_disparity(frame_l, frame_r, pattern_size)
    if shift is None:
        lines.append("left/right: not checked yet (no chessboard in both views; the calibration checks it)")
    elif shift < 0:
        raise CameraError(
            f"{left_url} looks like the right camera: the chessboard sits {-shift:.0f} px further left in it "
            "than in the other view: swap --left and --right (or the udev names)"
        )
    else:
        lines.append(f"left/right: as given (the chessboard {shift:.0f} px further right in the left view)")
    return lines


def swapped_by_calibration(translation: np.ndarray) -> bool:
    """True when a stereo calibration's T puts the "right" camera on the left (T_x > 0 in OpenCV's
    left-to-right convention: a correct pair has T_x ≈ -baseline)."""
    return float(np.asarray(translation).ravel()[0]) > 0.0


def known_distance_error(measured_cm: float, true_cm: float) -> float:
    """Relative error of a check measurement, % (NaN when nothing was measured)."""
    if not (math.isfinite(measured_cm) and true_cm > 0):
        return math.nan
    return 100.0 * (measured_cm / true_cm - 1.0)
