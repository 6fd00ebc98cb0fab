"""Chessboard pairs rendered through a rig of known calibration, to try `ranging calibrate stereo`
and `ranging setup --pairs` on a clone that has no photographed pairs (``ranging sim chessboard``).

The rig is `service.sim.raw_rig`'s (the one behind ``calibration_tables/examples``: 320×240, strong
barrel distortion, f ≈ 230 px, baseline 8 cm, the right camera turned < 1°). A flat board is posed
in front of it (near and far, tilted, over the whole view) and each view is ray-cast through the
camera's lens model (supersampled), then made to look like a webcam's frame (blur, noise, JPEG).
What a calibration of these pairs should recover is ``rig.calibration``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.calib.calibration import StereoCalibration
from service.sim.degrade import degrade_webcam
from service.sim.raw_rig import raw_rig

BOARD = (7, 6)  # inner corners, columns x rows (the README's examples)
SQUARE_CM = 6.05
BLACK, WHITE, BACKGROUND = 30.0, 215.0, 120.0
DISTANCE_CM = (45.0, 110.0)  # board centre, along the left camera's axis
TILT_DEG = 35.0  # about the board's own x and y axes
ROLL_DEG = 15.0
MARGIN_PX = 6.0  # every outer corner of the board this far inside both views


@dataclass(frozen=True)
class BoardPose:
    """The board in the left camera's frame: ``origin`` (cm) is its top-left outer corner, ``axes`` rows
    are its x (along a row of squares) and y (down the columns) unit vectors."""

    origin: np.ndarray
    axes: np.ndarray


def _rays(K: np.ndarray, D: np.ndarray, size: tuple[int, int], supersample: int) -> np.ndarray:
    """Ray directions (camera frame, z = 1) of ``supersample``² points per pixel, shape (H, W, s², 3)."""
    width, height = size
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    du, dv = np.meshgrid(offsets, offsets)
    u = np.arange(width)[None, :, None] + du.ravel()[None, None, :]
    v = np.arange(height)[:, None, None] + dv.ravel()[None, None, :]
    u, v = np.broadcast_arrays(u, v)
    points = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2).astype(np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    norm = cv2.undistortPoints(points, K, D, None, None, None, criteria).reshape(-1, 2)
    rays = np.column_stack([norm, np.ones(len(norm))])
    return rays.reshape(height, width, supersample * supersample, 3)


def _board_corners(board: tuple[int, int], square_cm: float) -> tuple[np.ndarray, np.ndarray]:
    """The inner corners (N×3, board frame, cm) and the outer corners of the squares (4×3)."""
    cols, rows = board
    xs, ys = np.meshgrid(np.arange(1, cols + 1), np.arange(1, rows + 1))
    inner = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]) * square_cm
    w, h = (cols + 1) * square_cm, (rows + 1) * square_cm
    outer = np.array([[0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, h, 0.0], [0.0, h, 0.0]])
    return inner, outer


def _to_left(pose: BoardPose, points: np.ndarray) -> np.ndarray:
    return pose.origin + points @ pose.axes


def _in_view(cal: StereoCalibration, pose: BoardPose, outer: np.ndarray) -> bool:
    """Every outer corner in front of both cameras and ``MARGIN_PX`` inside both images."""
    width, height = cal.image_size
    left_points = _to_left(pose, outer)
    for K, D, R, T in ((cal.M1, cal.D1, np.eye(3), np.zeros(3)), (cal.M2, cal.D2, cal.R, cal.T.ravel())):
        cam = left_points @ R.T + T
        if np.any(cam[:, 2] < 10.0):
            return False
        uv, _ = cv2.projectPoints(cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
        uv = uv.reshape(-1, 2)
        if not (
            np.all(uv[:, 0] > MARGIN_PX)
            and np.all(uv[:, 0] < width - 1 - MARGIN_PX)
            and np.all(uv[:, 1] > MARGIN_PX)
            and np.all(uv[:, 1] < height - 1 - MARGIN_PX)
        ):
            return False
    return True


def random_poses(
    cal: StereoCalibration, count: int, rng: np.random.Generator, *, board=BOARD, square_cm: float = SQUARE_CM
) -> list[BoardPose]:
    """``count`` board poses wholly in view of both cameras, spread over the view, near and far, tilted."""
    _, outer = _board_corners(board, square_cm)
    centre = outer.mean(axis=0)
    width, height = cal.image_size
    K = cal.M1
    poses: list[BoardPose] = []
    for _ in range(200 * count):
        if len(poses) == count:
            break
        z = rng.uniform(*DISTANCE_CM)
        u, v = rng.uniform(0.15, 0.85) * width, rng.uniform(0.15, 0.85) * height
        at = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        tilt = np.radians([rng.uniform(-TILT_DEG, TILT_DEG), rng.uniform(-TILT_DEG, TILT_DEG), 0.0])
        tilt[2] = math.radians(rng.uniform(-ROLL_DEG, ROLL_DEG))
        axes = cv2.Rodrigues(tilt)[0].T  # rows: the board's x, y, normal (facing the camera: normal ~ +z)
        pose = BoardPose(at - centre @ axes, axes)
        if _in_view(cal, pose, outer):
            poses.append(pose)
    if len(poses) < count:
        raise RuntimeError(f"placed only {len(poses)} of {count} boards in view of both cameras")
    return poses


def _shade(points_board: np.ndarray, board: tuple[int, int], square_cm: float) -> np.ndarray:
    """Grey level at board-frame points (..., 2): the squares, a white border of one square; NaN off the paper."""
    cols, rows = board
    i = np.floor(points_board[..., 0] / square_cm)
    j = np.floor(points_board[..., 1] / square_cm)
    on_squares = (i >= 0) & (i <= cols) & (j >= 0) & (j <= rows)
    on_paper = (i >= -1) & (i <= cols + 1) & (j >= -1) & (j <= rows + 1)
    grey = np.where(on_paper, WHITE, np.nan)
    return np.where(on_squares & ((i + j) % 2 == 0), BLACK, grey)


def render_view(
    rays: np.ndarray,
    centre: np.ndarray,
    to_left: np.ndarray,
    pose: BoardPose,
    background: np.ndarray,
    *,
    board: tuple[int, int],
    square_cm: float,
) -> np.ndarray:
    """One camera's clean grey view (H×W float) of the board before ``background`` (H×W): ``rays`` (camera
    frame) cast from ``centre`` (left frame), turned into the left frame by ``to_left``."""
    directions = rays @ to_left.T
    normal = pose.axes[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((pose.origin - centre) @ normal) / (directions @ normal)
    hits = centre + t[..., None] * directions - pose.origin
    local = np.stack([hits @ pose.axes[0], hits @ pose.axes[1]], -1)
    grey = np.where(t > 0, _shade(local, board, square_cm), np.nan)
    grey = np.where(np.isnan(grey), background[..., None], grey)
    return grey.mean(axis=-1)


def render_pairs(
    count: int = 24,
    *,
    seed: int = 0,
    board: tuple[int, int] = BOARD,
    square_cm: float = SQUARE_CM,
    supersample: int = 3,
) -> tuple[list[tuple[np.ndarray, np.ndarray]], StereoCalibration]:
    """``count`` webcam-like BGR pairs of the board and the rig's true calibration (cm)."""
    cal = raw_rig().calibration
    rng = np.random.default_rng(seed)
    poses = random_poses(cal, count, rng, board=board, square_cm=square_cm)
    rays_left = _rays(cal.M1, cal.D1, cal.image_size, supersample)
    rays_right = _rays(cal.M2, cal.D2, cal.image_size, supersample)
    right_centre = -cal.R.T @ cal.T.ravel()  # X_right = R X_left + T
    background = _background(cal.image_size, rng)
    pairs = []
    for pose in poses:
        views = []
        for rays, centre, to_left in ((rays_left, np.zeros(3), np.eye(3)), (rays_right, right_centre, cal.R.T)):
            grey = render_view(rays, centre, to_left, pose, background, board=board, square_cm=square_cm)
            bgr = cv2.cvtColor(np.clip(np.rint(grey), 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
            views.append(degrade_webcam(bgr, rng=rng))
        pairs.append((views[0], views[1]))
    return pairs, cal


def _background(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A soft, uneven wall behind the board (no edges a corner detector could take)."""
    width, height = size
    coarse = rng.uniform(BACKGROUND - 25, BACKGROUND + 25, (6, 8)).astype(np.float32)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
