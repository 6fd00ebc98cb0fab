"""The camera steps of ``ranging setup --left URL --right URL``: what the pair gives, which is left,
a ribbon photo grabbed through the left camera, a known-distance check at the end.

The captures come from `service.cli.calibrate_live.open_capture` (``v4l2:/dev/videoN``, or
``file:PATTERN`` for a recording such as ``pairs/%d_L.png``); the checks are functions on the frames,
the steps (`check_cameras`, `grab_ribbon`, `check_distance`) open the pair for as long as they need it.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from service.calib.calibration import rectify_pair
from service.calib.chessboard import parse_board
from service.cli.calibrate_live import open_capture
from service.core.errors import CalibrationError, CameraError
from service.core.fileio import atomic_write_bytes, atomic_write_text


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


# -- the steps ----------------------------------------------------------------------------------------
CHECK_TOLERANCE_PCT = 5.0  # a set-up whose known-distance check is further off than this fails


def check_distance(args: argparse.Namespace, cal, say) -> int:
    """Last step of a live set-up: a target at a known distance measured through the new calibration."""
    from service.fusion import depth
    from service.stereo import matcher as stereo

    if not args.check_distance_cm > 0:
        raise ValueError(f"--check-distance-cm {args.check_distance_cm}: must be a positive distance")
    if sys.stdin.isatty():
        input(f"Put a textured target {args.check_distance_cm:g} cm ahead of the cameras, then press Enter ")
    with opened_pair(args) as (left_cap, right_cap):
        left, right = read_pair(left_cap, right_cap, skip=settle_frames(args))
    width, height = cal.image_size
    roi = (
        depth.parse_roi(args.check_roi)
        if args.check_roi
        else (width // 2 - 20, height // 2 - 20, width // 2 + 20, height // 2 + 20)
    )
    rect = cal.rectification()
    rect_left, rect_right = rectify_pair(cal, left, right)
    max_disparity = depth.search_range_px(
        focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, min_range_cm=0.8 * args.check_distance_cm, width=width
    )
    disparity = stereo.disparity(rect_left, rect_right, max_disparity=max_disparity, fill=False)
    result = depth.measure_roi(
        disparity, roi, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, cx=rect.cx, cy=rect.cy, clip=True
    )
    error = known_distance_error(result.depth_cm, args.check_distance_cm)
    if not math.isfinite(error):
        raise CalibrationError(f"check: nothing measured in ROI {roi} (a textured target there, in both views?)")
    say(
        f"check: the target measures {result.depth_cm:.1f} cm, {error:+.2f} % from {args.check_distance_cm:g} cm "
        f"(confidence {result.confidence:.2f})"
    )
    if abs(error) > CHECK_TOLERANCE_PCT:
        print(
            f"ranging: check failed: {error:+.1f} % off (more than {CHECK_TOLERANCE_PCT:g} %): calibrate again "
            "(more poses, the board flat and sharp) or check the distance",
            file=sys.stderr,
        )
        return 1
    return 0


@contextlib.contextmanager
def opened_pair(args: argparse.Namespace):
    """Both cameras of a live set-up, opened for one step and released after it."""
    left = open_capture(args.left, width=args.width, height=args.height)
    try:
        right = open_capture(args.right, width=args.width, height=args.height)
        try:
            yield left, right
        finally:
            right.release()
    finally:
        left.release()


def settle_frames(args: argparse.Namespace) -> int:
    """Frames to skip after opening: a webcam's first ones are still setting their exposure."""
    return 5 if args.left.startswith("v4l2:") else 0


def check_cameras(args: argparse.Namespace, out_dir: Path, say) -> None:
    """Step 0 of a live set-up: both cameras open, give one size, and are the right way round."""
    with opened_pair(args) as (left, right):
        lines = camera_report(left, right, args.left, args.right, parse_board(args.board))
    atomic_write_text(out_dir / "cameras.txt", "\n".join(lines) + "\n")
    say("0 cameras: " + "; ".join(lines))


def grab_ribbon(args: argparse.Namespace, out_dir: Path, say) -> Path:
    """Step 2 of a live set-up without --ribbon-photo: the ribbon as the left camera sees it."""
    photo = out_dir / "ribbon_left_raw.png"
    if photo.exists():
        say(f"   ribbon photo: {photo} exists, used (delete it to grab again)")
        return photo
    if sys.stdin.isatty():
        input(
            "Lay the ribbon straight ahead from the camera's foot point (README: Set up a robot, 2b), "
            "clear the view, then press Enter "
        )
    with opened_pair(args) as (left, right):
        frame, _ = read_pair(left, right, skip=settle_frames(args))
    ok, data = cv2.imencode(".png", frame)
    if not ok:
        raise OSError(f"{photo}: cannot encode the grabbed frame")
    atomic_write_bytes(photo, data.tobytes())
    say(f"   ribbon photo: grabbed from {args.left} into {photo}")
    return photo
