"""Chessboard stereo calibration: corner detection, the stereo fit with outlier rejection, and the
pure parts of live capture (when to take a pair, image coverage).

Everything here is a function of arrays; reading image files and cameras is done by
``service/cli/calibrate.py`` and ``service/cli/calibrate_live.py``. Conventions as in
``service/calib/calibration.py`` (OpenCV's ``stereoCalibrate``: ``X_right = R @ X_left + T``, T in
the unit of the square).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from typing import Callable, Sequence

import cv2
import numpy as np

from service.calib.calibration import StereoCalibration
from service.core.errors import CalibrationError

log = logging.getLogger(__name__)

# Detection runs on a copy whose longer side is at most this (px); corners are then refined at
# full resolution. findChessboardCorners' cost grows with the pixel count, its accuracy does not
# need more than this, and cornerSubPix recovers the full-resolution precision.
DETECT_MAX_SIDE = 800
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-7)
MIN_PAIRS = 5
# The consensus screen drops a pair only when it is off by more than this fraction of the image
# diagonal (and 3× the median): a different pose in each view, not a slightly biased prediction.
SCREEN_DIAGONAL_FRACTION = 0.01
# The joint refinement may move a focal length by at most this fraction of the single-camera value
# (a guard against divergence only: with poorly spread poses a single camera alone can be 5-10% off).
MAX_JOINT_FOCAL_CHANGE = 0.25


@dataclass(frozen=True)
class Board:
    """A chessboard: ``cols`` × ``rows`` inner corners, squares of ``square`` (in ``units``)."""

    cols: int
    rows: int
    square: float
    units: str = "cm"

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise ValueError(f"a board needs at least 2x2 inner corners, got {self.cols}x{self.rows}")
        if self.cols == self.rows:
            # a square board's corner order is ambiguous under 90° rotations
            raise ValueError(f"board {self.cols}x{self.rows}: inner corner counts must differ (e.g. 7x6)")
        if not (math.isfinite(self.square) and self.square > 0):
            raise ValueError(f"square size must be > 0, got {self.square}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> np.ndarray:
        """(N, 3) float32 corner positions on the board plane (z = 0), in ``units``, row-major."""
        grid = np.zeros((self.rows, self.cols, 3), np.float32)
        grid[..., 0] = np.arange(self.cols, dtype=np.float32)[None, :] * self.square
        grid[..., 1] = np.arange(self.rows, dtype=np.float32)[:, None] * self.square
        return grid.reshape(-1, 3)


def parse_board(text: str) -> tuple[int, int]:
    """``"7x6"`` → ``(7, 6)`` (inner corners, columns × rows); ``ValueError`` otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", str(text))
    if not match:
        raise ValueError(f"board must be COLSxROWS inner corners (e.g. 7x6), got {text!r}")
    return int(match.group(1)), int(match.group(2))


# -- corner detection ----------------------------------------------------------------------------
def _grey(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(
            f"image must be an H×W or H×W×3 uint8 array, got {getattr(image, 'dtype', type(image).__name__)} "
            f"{getattr(image, 'shape', '')}"
        )
    if image.ndim == 3:
        if image.shape[2] == 1:
            return image[..., 0]
        if image.shape[2] != 3:
            raise ValueError(f"colour image must have 3 channels, got {image.shape}")
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


def _corner_spacing(corners: np.ndarray, pattern_size: tuple[int, int]) -> float:
    """Smallest distance between neighbouring corners (px)."""
    cols, rows = pattern_size
    grid = corners.reshape(rows, cols, 2)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    return float(min(dx.min(), dy.min()))


def find_corners(
    image: np.ndarray, pattern_size: tuple[int, int], *, max_side: int = DETECT_MAX_SIDE
) -> np.ndarray | None:
    """Find a chessboard's inner corners with sub-pixel accuracy.

    Parameters
    ----------
    image : numpy.ndarray
        H×W or H×W×3 uint8.
    pattern_size : (int, int)
        Inner corners (columns, rows).
    max_side : int
        Detection runs on a copy scaled so its longer side is at most this (px); the corners are
        then refined with ``cornerSubPix`` on the full-resolution image.

    Returns
    -------
    (N, 2) float32 corner positions (u, v) in px, in OpenCV's order, or None when not found.
    Tries ``findChessboardCorners`` on the small copy, then at full resolution, then
    ``findChessboardCornersSB`` (more robust to blur and uneven light).
    """
    grey = _grey(image)
    h, w = grey.shape
    scale = min(1.0, max_side / max(h, w))
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    corners = None
    if scale < 1.0:
        small = cv2.resize(grey, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        sx, sy = w / small.shape[1], h / small.shape[0]
        found, c = cv2.findChessboardCorners(small, pattern_size, flags=flags)
        if found:
            c = c.reshape(-1, 2).astype(np.float64)
            # pixel centres at integers: a small-image coordinate x maps to (x + 0.5) * s - 0.5
            c[:, 0] = (c[:, 0] + 0.5) * sx - 0.5
            c[:, 1] = (c[:, 1] + 0.5) * sy - 0.5
            corners = c.astype(np.float32)
    if corners is None:
        found, c = cv2.findChessboardCorners(grey, pattern_size, flags=flags)
        if found:
            corners = c.reshape(-1, 2).astype(np.float32)
    if corners is None:
        sb_flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        found, c = cv2.findChessboardCornersSB(grey, pattern_size, flags=sb_flags)
        if not found:
            return None
        return c.reshape(-1, 2).astype(np.float32)  # SB is already sub-pixel
    spacing = _corner_spacing(corners, pattern_size)
    half = int(np.clip(round(0.4 * spacing), 2, 11))  # window half-size, within one square
    refined = cv2.cornerSubPix(grey, corners.reshape(-1, 1, 2).copy(), (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return refined.reshape(-1, 2)


def match_orientation(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Right corners in the left's order: reversed when the detector started at the opposite end.

    For a board with one odd and one even corner count OpenCV's order is unique up to a 180°
    turn; two views of a near-parallel rig see the board the same way up, so the first→last
    vectors point the same way unless one view's order was reversed.
    """
    dl = left[-1] - left[0]
    dr = right[-1] - right[0]
    return right[::-1].copy() if float(np.dot(dl, dr)) < 0 else right


# -- the stereo fit ------------------------------------------------------------------------------
@dataclass
class PairCorners:
    """One pair's corners (px, (N, 2) float32), by name (e.g. the file stem's number)."""

    name: str
    left: np.ndarray
    right: np.ndarray


@dataclass
class StereoFit:
    """Result of `calibrate_stereo`."""

    calibration: StereoCalibration
    rms_px: float  # stereo re-projection RMS over the used pairs (both views)
    rms_left_px: float  # single-camera RMS
    rms_right_px: float
    per_pair_px: dict[str, tuple[float, float]]  # used pairs: (left, right) RMS of the final fit
    pairs_used: list[str]
    pairs_dropped: dict[str, float] = field(default_factory=dict)  # gross outliers: name → RMS when dropped
    jointly_refined: bool = False  # intrinsics refined with the pair (else fixed at the single-camera fit)
    focal_std_px: tuple[float, float, float, float] = (
        math.nan,
    ) * 4  # σ of fx, fy (left), fx, fy (right), each camera alone
    coverage: float = math.nan  # share of the left image's 8×6 grid cells holding a corner

    @property
    def poorly_constrained(self) -> bool:
        """True when a single camera's focal length is uncertain by more than 1% (poses too alike:
        tilt the board more, and vary its distance)."""
        fx = (
            self.calibration.M1[0, 0],
            self.calibration.M1[1, 1],
            self.calibration.M2[0, 0],
            self.calibration.M2[1, 1],
        )
        return any(s > 0.01 * f for s, f in zip(self.focal_std_px, fx))

    def summary(self) -> dict:
        rect = self.calibration.rectification()
        cal = self.calibration
        return {
            "rms_px": self.rms_px,
            "rms_left_px": self.rms_left_px,
            "rms_right_px": self.rms_right_px,
            "pairs_used": list(self.pairs_used),
            "pairs_dropped": dict(self.pairs_dropped),
            "jointly_refined": self.jointly_refined,
            "focal_std_px": list(self.focal_std_px),
            "poorly_constrained": self.poorly_constrained,
            "coverage": self.coverage,
            "per_pair_px": {k: list(v) for k, v in self.per_pair_px.items()},
            "baseline": cal.baseline,
            "units": cal.units,
            "baseline_cm": rect.baseline_cm,
            "fx": float(cal.M1[0, 0]),
            "fy": float(cal.M1[1, 1]),
            "fx_right": float(cal.M2[0, 0]),
            "fy_right": float(cal.M2[1, 1]),
            "image_size": list(cal.image_size),
            "T": cal.T.ravel().tolist(),
            "rectified_focal_px": rect.focal_px,
        }


@dataclass(frozen=True, eq=False)
class _PairFit:
    """One stereo fit: the RMS (stereo, each camera alone, px), the rig, per-pair (left, right) RMS."""

    rms: float
    rms_left: float
    rms_right: float
    m1: np.ndarray
    d1: np.ndarray
    m2: np.ndarray
    d2: np.ndarray
    rot: np.ndarray
    t: np.ndarray
    per_view: np.ndarray
    refined: bool  # the joint refinement was kept
    focal_std: tuple[float, float, float, float]  # σ of (fx, fy) left, then right, each camera alone


def _fit_once(obj: np.ndarray, pairs: Sequence[PairCorners], image_size: tuple[int, int]) -> _PairFit:
    """Each camera alone, then the pair with those intrinsics fixed, then (when it helps) all refined jointly."""
    objs = [obj] * len(pairs)
    pts_l = [p.left.reshape(-1, 1, 2) for p in pairs]
    pts_r = [p.right.reshape(-1, 1, 2) for p in pairs]
    rms_l, m1, d1, _, _, std_l = cv2.calibrateCameraExtended(
        objs, pts_l, image_size, None, None, criteria=_CALIB_CRITERIA
    )[:6]
    rms_r, m2, d2, _, _, std_r = cv2.calibrateCameraExtended(
        objs, pts_r, image_size, None, None, criteria=_CALIB_CRITERIA
    )[:6]
    # standard deviations of (fx, fy) of each camera alone: how well the poses pin the focal length
    focal_std = (float(std_l.ravel()[0]), float(std_l.ravel()[1]), float(std_r.ravel()[0]), float(std_r.ravel()[1]))
    # The pair with each camera's intrinsics fixed (robust: 6 unknowns) ...
    out = cv2.stereoCalibrateExtended(
        objs,
        pts_l,
        pts_r,
        m1,
        d1,
        m2,
        d2,
        image_size,
        None,
        None,
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=_CALIB_CRITERIA,
    )
    out, refined = _refine_jointly(objs, pts_l, pts_r, image_size, out, m1, m2)
    rms, m1, d1, m2, d2, rot, t = out[:7]
    per_view = np.asarray(out[-1], dtype=np.float64).reshape(len(pairs), 2)
    return _PairFit(float(rms), float(rms_l), float(rms_r), m1, d1, m2, d2, rot, t, per_view, refined, focal_std)


def _refine_jointly(objs, pts_l, pts_r, image_size, fixed, m1_mono: np.ndarray, m2_mono: np.ndarray) -> tuple:
    """``stereoCalibrateExtended``'s result refined from the fixed-intrinsics fit ``fixed``, or ``fixed``.

    The stereo constraint pins down what one camera alone leaves loose (focal length against
    distance), which moves T_z and hence the rectification. Kept only when it lowers the RMS and
    the focal lengths stay near the single-camera ones (no divergence). Returns (result, refined).
    """
    joint = cv2.stereoCalibrateExtended(
        objs,
        pts_l,
        pts_r,
        fixed[1].copy(),
        fixed[2].copy(),
        fixed[3].copy(),
        fixed[4].copy(),
        image_size,
        fixed[5].copy(),
        fixed[6].copy(),
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS,
        criteria=_CALIB_CRITERIA,
    )
    f_mono = np.array([m1_mono[0, 0], m1_mono[1, 1], m2_mono[0, 0], m2_mono[1, 1]])
    f_joint = np.array([joint[1][0, 0], joint[1][1, 1], joint[3][0, 0], joint[3][1, 1]])
    refined = bool(
        joint[0] <= fixed[0]
        and np.all(np.abs(f_joint / f_mono - 1.0) < MAX_JOINT_FOCAL_CHANGE)
        and np.all(np.isfinite(joint[2]))
        and np.all(np.isfinite(joint[4]))
    )
    return (joint, True) if refined else (fixed, False)


def consensus_errors(obj: np.ndarray, pairs: Sequence[PairCorners], image_size: tuple[int, int]) -> np.ndarray:
    """Per pair, the right view's re-projection RMS (px) when its board pose is predicted from
    the left view's pose and the median left→right pose of all pairs.

    A cheap, robust screen before the least-squares fit: a pair whose two views show different
    poses (unsynchronised grab, a mismatched file) disagrees with the consensus by many pixels,
    and would otherwise drag the stereo fit (and slow its convergence) before being found.
    """
    objs = [obj] * len(pairs)
    _, m1, d1, rv1, tv1 = cv2.calibrateCamera(
        objs, [p.left.reshape(-1, 1, 2) for p in pairs], image_size, None, None, criteria=_CALIB_CRITERIA
    )
    _, m2, d2, rv2, tv2 = cv2.calibrateCamera(
        objs, [p.right.reshape(-1, 1, 2) for p in pairs], image_size, None, None, criteria=_CALIB_CRITERIA
    )
    rel_r, rel_t = [], []
    for a, b, c, d in zip(rv1, tv1, rv2, tv2):
        rl, rr = cv2.Rodrigues(a)[0], cv2.Rodrigues(c)[0]
        r = rr @ rl.T
        rel_r.append(cv2.Rodrigues(r)[0].ravel())
        rel_t.append((d - r @ b).ravel())
    r_med = cv2.Rodrigues(np.median(np.array(rel_r), axis=0))[0]
    t_med = np.median(np.array(rel_t), axis=0).reshape(3, 1)
    errors = np.empty(len(pairs))
    for i, (a, b) in enumerate(zip(rv1, tv1)):
        rl = cv2.Rodrigues(a)[0]
        rv, tv = cv2.Rodrigues(r_med @ rl)[0], r_med @ b + t_med
        proj, _ = cv2.projectPoints(obj, rv, tv, m2, d2)
        errors[i] = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - pairs[i].right) ** 2, axis=1))))
    return errors


def gross_outlier_threshold(errors_px: np.ndarray) -> float:
    """Per-pair RMS above which a pair is a gross outlier: 3× the median, and at least 1 px."""
    return max(3.0 * float(np.median(errors_px)), 1.0)


def calibrate_stereo(
    pairs: Sequence[PairCorners],
    board: Board,
    image_size: tuple[int, int],
    *,
    max_rounds: int = 3,
    progress: Callable[[str], None] | None = None,
) -> StereoFit:
    """Calibrate each camera, then the pair (intrinsics fixed, then all refined jointly), then rectify.

    Gross outliers are dropped (never below `MIN_PAIRS` pairs): first pairs whose views disagree
    with the consensus rig (`consensus_errors` above `gross_outlier_threshold`), then, after each
    fit, pairs whose own RMS (worse of the two views) is above the threshold, and the whole fit is
    repeated (at most ``max_rounds`` times).

    Parameters
    ----------
    pairs : sequence of PairCorners
        Corners of the board seen in both views (px).
    board : Board
        The board; its square size and units become T's unit.
    image_size : (int, int)
        (width, height) of the images, px.
    """
    pairs = list(pairs)
    if len(pairs) < MIN_PAIRS:
        raise CalibrationError(
            f"only {len(pairs)} pair(s) with the board in both views; at least {MIN_PAIRS} are needed"
        )
    for p in pairs:
        if p.left.shape != (board.n_corners, 2) or p.right.shape != (board.n_corners, 2):
            raise ValueError(f"pair {p.name}: expected {board.n_corners} corners per view")
    obj = board.object_points()
    dropped: dict[str, float] = {}
    pairs = _screen_pairs(obj, pairs, image_size, dropped)
    fit, pairs = _fit_dropping_outliers(obj, pairs, image_size, dropped, max_rounds=max_rounds, progress=progress)
    m1, d1, m2, d2, rot, t = fit.m1, fit.d1, fit.m2, fit.d2, fit.rot, fit.t
    cal = StereoCalibration(image_size=tuple(image_size), M1=m1, D1=d1, M2=m2, D2=d2, R=rot, T=t, units=board.units)
    rect = cal.rectification()
    cal = cal.replace(R1=rect.R1.copy(), R2=rect.R2.copy(), P1=rect.P1.copy(), P2=rect.P2.copy(), Q=rect.Q.copy())
    return StereoFit(
        calibration=cal,
        rms_px=fit.rms,
        rms_left_px=fit.rms_left,
        rms_right_px=fit.rms_right,
        per_pair_px={p.name: (float(e[0]), float(e[1])) for p, e in zip(pairs, fit.per_view)},
        pairs_used=[p.name for p in pairs],
        pairs_dropped=dropped,
        jointly_refined=fit.refined,
        focal_std_px=fit.focal_std,
        coverage=coverage_fraction(coverage_grid([p.left for p in pairs], image_size)),
    )


def _screen_pairs(
    obj: np.ndarray, pairs: list[PairCorners], image_size: tuple[int, int], dropped: dict[str, float]
) -> list[PairCorners]:
    """The pairs without those whose views disagree with the consensus rig (noted in ``dropped``)."""
    screen = consensus_errors(obj, pairs, image_size)
    # Lenient: single-camera intrinsics from poorly spread poses bias the prediction by a few px
    # for the pairs that differ most (the informative ones); a mismatched pair is off by far more.
    limit = max(gross_outlier_threshold(screen), SCREEN_DIAGONAL_FRACTION * math.hypot(*image_size))
    bad = [i for i in np.argsort(-screen) if screen[i] > limit][: max(0, len(pairs) - MIN_PAIRS)]
    for i in bad:
        dropped[pairs[i].name] = float(screen[i])
        log.info(
            "pair %s dropped: its views disagree with the others' rig by %.2f px (> %.2f px)",
            pairs[i].name,
            screen[i],
            limit,
        )
    return [p for i, p in enumerate(pairs) if i not in set(bad)]


def _fit_dropping_outliers(
    obj: np.ndarray,
    pairs: list[PairCorners],
    image_size: tuple[int, int],
    dropped: dict[str, float],
    *,
    max_rounds: int,
    progress: Callable[[str], None] | None,
) -> tuple[_PairFit, list[PairCorners]]:
    """The stereo fit, repeated without the pairs whose own RMS is a gross outlier (noted in ``dropped``)."""
    for round_ in range(max_rounds + 1):
        if progress:
            progress(f"fitting {len(pairs)} pairs (round {round_ + 1})")
        fit = _fit_once(obj, pairs, image_size)
        worst = fit.per_view.max(axis=1)
        limit = gross_outlier_threshold(worst)
        bad = [i for i in np.argsort(-worst) if worst[i] > limit]
        bad = bad[: max(0, len(pairs) - MIN_PAIRS)]
        if not bad or round_ == max_rounds:
            break
        for i in bad:
            dropped[pairs[i].name] = float(worst[i])
            log.info("pair %s dropped: RMS %.3f px > %.3f px", pairs[i].name, worst[i], limit)
        keep = set(range(len(pairs))) - set(bad)
        pairs = [p for i, p in enumerate(pairs) if i in keep]
    return fit, pairs


# -- live capture: the pure parts ------------------------------------------------------------------
def board_moved(
    previous: np.ndarray | None, current: np.ndarray, *, min_fraction: float = 0.05, image_size: tuple[int, int]
) -> bool:
    """True when the board has moved since ``previous`` (a taken view) by more than
    ``min_fraction`` of the image diagonal, as the mean corner displacement, or changed its
    apparent size (tilt, distance) by more than that fraction."""
    if previous is None:
        return True
    diag = math.hypot(*image_size)
    shift = float(np.mean(np.linalg.norm(current - previous, axis=1)))
    # the same board turned 180° gives reversed order: compare with both orders
    shift = min(shift, float(np.mean(np.linalg.norm(current - previous[::-1], axis=1))))
    return shift > min_fraction * diag


def board_still(previous_frame: np.ndarray | None, current: np.ndarray, *, max_px: float = 2.0) -> bool:
    """True when the board barely moved since the previous frame (mean corner shift ≤ ``max_px``):
    no motion blur, and the two unsynchronised cameras saw the same pose."""
    if previous_frame is None or previous_frame.shape != current.shape:
        return False
    return float(np.mean(np.linalg.norm(current - previous_frame, axis=1))) <= max_px


@dataclass
class PairTaker:
    """Decides, frame by frame, when to take a pair in live mode.

    A pair is taken when the board is found in both views, both are still (compared with the
    previous frame; ``still_px`` ≤ 0 turns this check off, e.g. for a recording of distinct poses)
    and the board has moved since every pair already taken (so the set covers poses, not one pose
    many times).
    """

    image_size: tuple[int, int]
    min_move_fraction: float = 0.05
    still_px: float = 2.0
    taken: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    _last: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def offer(self, left: np.ndarray | None, right: np.ndarray | None) -> bool:
        """Offer one frame's corners (None: board not found in that view); True when taken."""
        if left is None or right is None:
            self._last = None
            return False
        last, self._last = self._last, (left, right)
        if self.still_px > 0 and (
            last is None
            or not (
                board_still(last[0], left, max_px=self.still_px) and board_still(last[1], right, max_px=self.still_px)
            )
        ):
            return False
        for prev_l, _ in self.taken:
            if not board_moved(prev_l, left, min_fraction=self.min_move_fraction, image_size=self.image_size):
                return False
        self.taken.append((left, right))
        return True


def coverage_grid(
    corner_sets: Sequence[np.ndarray], image_size: tuple[int, int], *, cols: int = 8, rows: int = 6
) -> np.ndarray:
    """How many corners fell in each cell of a ``rows`` × ``cols`` grid over the image.

    Parameters
    ----------
    corner_sets : sequence of (N, 2) arrays
        Corner positions (u, v) in px of every view taken.
    image_size : (int, int)
        (width, height), px.

    Returns
    -------
    (rows, cols) int array of counts.
    """
    width, height = image_size
    grid = np.zeros((rows, cols), np.int64)
    for corners in corner_sets:
        c = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
        inside = (c[:, 0] >= -0.5) & (c[:, 0] < width - 0.5) & (c[:, 1] >= -0.5) & (c[:, 1] < height - 0.5)
        c = c[inside]
        gx = np.clip(((c[:, 0] + 0.5) * cols / width).astype(int), 0, cols - 1)
        gy = np.clip(((c[:, 1] + 0.5) * rows / height).astype(int), 0, rows - 1)
        np.add.at(grid, (gy, gx), 1)
    return grid


def coverage_fraction(grid: np.ndarray) -> float:
    """Fraction of grid cells holding at least one corner."""
    return float(np.count_nonzero(grid)) / grid.size


def format_coverage(grid: np.ndarray, *, title: str = "") -> str:
    """The coverage grid as text: ``.`` empty, ``1``–``9`` corners seen, ``#`` for 10 or more."""
    lines = [title] if title else []
    border = "+" + "-" * grid.shape[1] + "+"
    lines.append(border)
    for row in grid:
        lines.append("|" + "".join("." if n == 0 else (str(n) if n < 10 else "#") for n in row) + "|")
    lines.append(border)
    lines.append(f"{coverage_fraction(grid) * 100:.0f}% of the image covered")
    return "\n".join(lines)
