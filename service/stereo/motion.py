"""The rig's motion over a pair's skew: the global image velocity of the left camera, removed from the right view.

Two free-running webcams take a pair's views ``skew`` apart (right − left, signed); on a turning
robot the right view then comes from a slightly turned camera, which adds f·ω·skew straight onto
the disparity. `ImageMotion.update` measures the content's velocity (px/s, at the principal point)
from consecutive left views: phase correlation (`cv2.phaseCorrelate`, Hann window) of views
reduced ``scale`` times, its response the confidence, refined by Gauss-Newton steps
(`service.stereo.motion_kernels`), over the time between their capture stamps (never the replay
clock); after a near-still estimate, the Gauss-Newton steps from zero alone when they settle it
(no phase correlation: most pairs of a robot that is not turning). `compensation_homography`
turns the displacement over the skew (velocity × skew) into the rotation of the rig about the
floor's up axis (when the floor is known, else about the camera's own vertical axis) plus any
residual vertical shift, the homography the daemon reads the rectified right view through
(`service.daemon.motion`), as if taken at the left's time.

Conventions: image ``u`` right, ``v`` down; a velocity ``(vx, vy)`` is the content's motion
(positive ``vx``: the scene slides right, the robot turns left); the displacement over the skew is
``velocity × skew_s`` (a right view taken later, positive skew, shows the content that much further
along). A pair whose motion cannot be told (no previous view, a gap, a blank view, a cut, too fast,
a low response) gets no velocity and a ``state`` that says why.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.core.geometry import rig_orientation
from service.stereo.motion_kernels import (
    gauss_newton_shift,
    gauss_smooth,
    reduce_blocks,
    reduce_blocks_contrast,
    reduce_contrast_smooth,
)

__all__ = [
    "MotionEstimate",
    "ImageMotion",
    "reduce_view",
    "reduce_view_contrast",
    "motion_views",
    "view_shift",
    "smooth_view",
    "compensation_homography",
    "turn_constants",
    "turn_homography",
    "turn_velocity_px_s",
    "up_axis",
    "warm_kernels",
    "STATES",
]

# ok: measured; first: no previous view; gap: views too far apart in time (or not in order);
# blank: a view without texture; cut: the two views do not correlate (a scene change, a covered
# lens); too_fast: the shift is beyond what the reduced views can tell; low_confidence: a weak peak
STATES = ("ok", "first", "gap", "blank", "cut", "too_fast", "low_confidence")


@dataclass(frozen=True)
class MotionEstimate:
    """One left view's motion estimate.

    ``velocity_px_s``: the content's velocity at the principal point (vx, vy), px/s, None when
    not known (``state`` says why); ``response``: phase correlation's peak (0–1, the confidence);
    ``dt_s``: time since the previous view (s, NaN for the first).
    """

    velocity_px_s: tuple[float, float] | None
    response: float
    state: str
    dt_s: float = math.nan

    @property
    def ok(self) -> bool:
        return self.velocity_px_s is not None


def reduce_view(grey: np.ndarray, scale: int) -> np.ndarray:
    """``grey`` (H×W uint8) averaged over ``scale``×``scale`` blocks and rounded to whole levels
    (``cv2.INTER_AREA``), float32 (H//scale × W//scale)."""
    if not isinstance(grey, np.ndarray) or grey.ndim != 2:
        raise ValueError(f"grey must be an H×W array, got {getattr(grey, 'shape', type(grey).__name__)}")
    if scale < 1 or grey.shape[0] // scale < 8 or grey.shape[1] // scale < 8:
        raise ValueError(f"scale {scale} leaves fewer than 8×8 pixels of a {grey.shape[1]}×{grey.shape[0]} view")
    h, w = grey.shape[0] // scale, grey.shape[1] // scale
    if scale == 1:
        return grey.astype(np.float32)
    if scale < 4 or scale & (scale - 1):
        return cv2.resize(grey[: h * scale, : w * scale], (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    # 4, 8, …: the block means rounded half to even, as OpenCV's 4×4 area path on uint8 rounds
    # (every partial sum exact in float32, so exact halvings give the same values); for uint8 in
    # one compiled pass (`reduce_blocks`: no float32 copy of the view)
    if grey.dtype == np.uint8:
        return reduce_blocks(grey, scale)
    view = grey[: h * scale, : w * scale].astype(np.float32)
    while scale > 1:
        view = cv2.resize(view, (view.shape[1] // 2, view.shape[0] // 2), interpolation=cv2.INTER_AREA)
        scale //= 2
    return np.rint(view, out=view)


def _compiled_reduction(grey, scale: int) -> bool:
    """Whether `reduce_view` of ``grey`` is `motion_kernels.reduce_blocks` (uint8, scale 4, 8, …)."""
    return (
        isinstance(grey, np.ndarray)
        and grey.ndim == 2
        and grey.dtype == np.uint8
        and scale >= 4
        and not scale & (scale - 1)
        and grey.shape[0] // scale >= 8
        and grey.shape[1] // scale >= 8
    )


def reduce_view_contrast(grey: np.ndarray, scale: int) -> tuple[np.ndarray, float]:
    """`reduce_view` of ``grey`` and the reduced view's standard deviation (grey levels, as
    ``cv2.meanStdDev``): for uint8 views and scales of 4, 8, … one compiled pass
    (`motion_kernels.reduce_blocks_contrast`: exact sums, the same value on any machine)."""
    if _compiled_reduction(grey, scale):
        small, contrast = reduce_blocks_contrast(grey, scale)
        return small, float(contrast)
    small = reduce_view(grey, scale)
    return small, float(cv2.meanStdDev(small)[1][0, 0])


def motion_views(grey: np.ndarray, scale: int) -> tuple[np.ndarray, float, np.ndarray]:
    """`reduce_view_contrast` of ``grey`` and `smooth_view` of the reduced view: (view, contrast,
    smoothed view), for uint8 views and scales of 4, 8, … in one compiled call
    (`motion_kernels.reduce_contrast_smooth`; a stream's view needs all three)."""
    if _compiled_reduction(grey, scale):
        small, contrast, smoothed = reduce_contrast_smooth(grey, scale, SMOOTH_TAPS)
        return small, float(contrast), smoothed
    small, contrast = reduce_view_contrast(grey, scale)
    return small, contrast, smooth_view(small)


def view_shift(previous: np.ndarray, current: np.ndarray, window: np.ndarray | None = None, *, smoothed=None):
    """The content's shift from ``previous`` to ``current`` (reduced float32 views of one shape).

    Returns
    -------
    (dx, dy, response, match) : float
        Pixels of the reduced views (positive dx: the content moved right), the phase
        correlation's peak response (near 1: one clean shift; near 0: nothing in common) and, with
        a ``window``, the normalised correlation of the two views once aligned (under the window,
        views smoothed; near 1: the same scene moved, near 0: a cut; NaN without a window).
    smoothed : (previous, current), optional
        The two views already smoothed as `smooth_view` does (a stream smooths each view once).
    """
    if previous.shape != current.shape:
        raise ValueError(f"views differ in shape: {previous.shape} vs {current.shape}")
    (dx, dy), response = cv2.phaseCorrelate(previous, current, window)
    match = math.nan
    if window is not None and math.isfinite(dx) and math.isfinite(dy):
        if smoothed is None:
            smoothed = smooth_view(previous), smooth_view(current)
        dx, dy, match = _refine(*smoothed, dx, dy, window)
    return float(dx), float(dy), float(response), float(match)


# σ 1.5 px: OpenCV's taps for it (float32, its size for float images: 2·round(4σ) + 1 = 13)
SMOOTH_SIGMA = 1.5
SMOOTH_TAPS = cv2.getGaussianKernel(13, SMOOTH_SIGMA, cv2.CV_32F).ravel()


def smooth_view(small: np.ndarray) -> np.ndarray:
    """A reduced view smoothed (Gaussian, σ 1.5 px) for `view_shift`'s refinement: the brightness
    nearer linear in the shift. float32; ``cv2.GaussianBlur(small, (0, 0), 1.5)`` within a few
    units in the last place (3 at 255 here), computed in a fixed order (`motion_kernels.gauss_smooth`: the same
    value on every machine, one compiled call)."""
    view = np.ascontiguousarray(small, np.float32)
    if view.ndim != 2 or min(view.shape) <= SMOOTH_TAPS.size // 2:  # smaller than the taps' reach
        return cv2.GaussianBlur(view, (0, 0), SMOOTH_SIGMA)
    return gauss_smooth(view, SMOOTH_TAPS, np.empty_like(view))


def _refine(previous: np.ndarray, current: np.ndarray, dx: float, dy: float, window: np.ndarray):
    """Two Gauss-Newton steps of the global shift (phase correlation's peak centroid leans towards
    whole pixels, by up to a fifth of a pixel) on views smoothed to be nearer linear in the shift:
    the previous view moved by the estimate, the rest from the brightness gradients under the
    window; and the two views' normalised correlation as aligned before the last step
    (`service.stereo.motion_kernels.gauss_newton_shift`)."""
    dx, dy, match, _, _ = gauss_newton_shift(previous, current, window, float(dx), float(dy), 2, 0.0)
    return dx, dy, match


def warm_kernels() -> None:
    """Load the compiled kernels `ImageMotion` calls (numba's cache) now rather than on the first
    skewed pair."""
    view = np.zeros((8, 8), np.float32)
    gauss_newton_shift(view, view, view, 0.0, 0.0, 1, 0.0)
    # only the stream's kernel (`motion_views`): each kernel loaded costs the daemon's RSS ~0.3-1 MB
    reduce_contrast_smooth(np.zeros((32, 32), np.uint8), 4, SMOOTH_TAPS)


class ImageMotion:
    """The left camera's global image velocity from consecutive views (see the module docstring).

    Parameters
    ----------
    scale : int
        Views are reduced this many times before the correlation (4: 320×240 → 80×60).
    min_response : float
        Below this peak response the estimate is ``low_confidence`` (below a fifth of it: ``cut``).
    max_shift_fraction : float
        A shift beyond this fraction of the reduced view's width or height is ``too_fast``.
    max_gap_s : float
        Views further apart in time give no velocity (``gap``).
    min_contrast : float
        A view whose grey levels' standard deviation is below this is ``blank``.
    min_match : float
        Two views whose normalised correlation once aligned is below this are a ``cut``.
    still_shift : float
        Near-still views: when the previous estimate moved at most this much (px of the reduced
        views), the shift is first sought by Gauss-Newton steps from zero alone; kept (without the
        phase correlation, its ``response`` then the views' aligned correlation) when it converges
        within this bound, the views once aligned differ by no more than ``still_residual`` px² of
        misalignment would explain, and they match; else measured as any other.
    still_residual : float
        See ``still_shift``.
    """

    def __init__(
        self,
        *,
        scale: int = 4,
        min_response: float = 0.1,
        max_shift_fraction: float = 0.25,
        max_gap_s: float = 0.25,
        min_contrast: float = 4.0,
        min_match: float = 0.6,
        still_shift: float = 0.5,
        still_residual: float = 0.3,
    ) -> None:
        if int(scale) < 1:
            raise ValueError(f"scale must be >= 1, got {scale!r}")
        self.scale = int(scale)
        self.min_response = float(min_response)
        self.max_shift_fraction = float(max_shift_fraction)
        self.max_gap_s = float(max_gap_s)
        self.min_contrast = float(min_contrast)
        self.min_match = float(min_match)
        self.still_shift = float(still_shift)
        self.still_residual = float(still_residual)
        self._moving = True  # the last estimate moved more than still_shift (or none was made)
        self._previous: np.ndarray | None = None
        self._previous_ns: int | None = None
        self._window: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous view (the next one is ``first``)."""
        self._previous = self._previous_ns = None
        self._moving = True

    def _still_shift(self, previous: np.ndarray, current: np.ndarray):
        """(dx, dy, response, match) of near-still smoothed views by Gauss-Newton steps from zero
        (``still_shift``), or None when they do not settle it."""
        dx, dy, match, last_step, residual = gauss_newton_shift(previous, current, self._window, 0.0, 0.0, 2, 0.05)
        if last_step <= 0.05 and residual <= self.still_residual and math.hypot(dx, dy) <= self.still_shift:
            return dx, dy, match, match
        return None

    def update(self, grey: np.ndarray, stamp_ns: int) -> MotionEstimate:
        """The velocity between the previous view and ``grey`` (H×W uint8, captured at ``stamp_ns``)."""
        small, contrast, smoothed_now = motion_views(grey, self.scale)
        previous, previous_ns = self._previous, self._previous_ns
        # (view, its contrast, smoothed: all three in one compiled call)
        self._previous, self._previous_ns = [small, contrast, smoothed_now], int(stamp_ns)
        if previous is None or previous[0].shape != small.shape:
            return MotionEstimate(None, 0.0, "first")
        dt_s = (int(stamp_ns) - previous_ns) * 1e-9
        if not 0.0 < dt_s <= self.max_gap_s:
            return MotionEstimate(None, 0.0, "gap", dt_s)
        if contrast < self.min_contrast or previous[1] < self.min_contrast:
            return MotionEstimate(None, 0.0, "blank", dt_s)
        if self._window is None or self._window.shape != small.shape:
            self._window = cv2.createHanningWindow(small.shape[::-1], cv2.CV_32F)
        smoothed = (previous[2], smoothed_now)
        still = None if self._moving else self._still_shift(*smoothed)
        if still is not None:
            dx, dy, response, match = still
        else:
            dx, dy, response, match = view_shift(previous[0], small, self._window, smoothed=smoothed)
        self._moving = not (math.isfinite(dx) and math.isfinite(dy) and math.hypot(dx, dy) <= self.still_shift)
        if response < 0.2 * self.min_response or not match >= self.min_match:
            return MotionEstimate(None, response, "cut", dt_s)
        if response < self.min_response:
            return MotionEstimate(None, response, "low_confidence", dt_s)
        h, w = small.shape
        if abs(dx) > self.max_shift_fraction * w or abs(dy) > self.max_shift_fraction * h:
            return MotionEstimate(None, response, "too_fast", dt_s)
        return MotionEstimate((dx * self.scale / dt_s, dy * self.scale / dt_s), response, "ok", dt_s)


def up_axis(*, pitch_deg: float, roll_deg: float = 0.0, rect_rotation: np.ndarray | None = None) -> np.ndarray:
    """The floor's up direction in the (rectified) camera frame of a camera pitched and rolled so."""
    w2c = rig_orientation(pitch_deg=pitch_deg, roll_deg=roll_deg)
    if rect_rotation is not None:
        w2c = np.asarray(rect_rotation, np.float64) @ w2c
    return w2c @ np.array([0.0, 0.0, 1.0])


def compensation_homography(
    shift_px: tuple[float, float],
    *,
    focal_px: float,
    cx: float,
    cy: float,
    size: tuple[int, int],
    axis: np.ndarray | None = None,
    vertical: bool = True,
) -> np.ndarray:
    """The homography from the right view as at the left's capture time to the right view taken.

    Parameters
    ----------
    shift_px : (sx, sy)
        The content's displacement over the skew (velocity × skew), px: as `ImageMotion` measures
        it, the mean over the view under phase correlation's Hann window.
    focal_px, cx, cy : float
        The rectified camera, px.
    size : (width, height)
        The view's size, px.
    axis : (3,) array, optional
        The axis the rig turns about, in the camera frame (`up_axis`: the floor's up); None: the
        camera's own vertical axis.
    vertical : bool
        Apply what the turn does not explain of ``sy`` as a vertical shift.

    Returns
    -------
    (3, 3) float64 H with ``p_taken ~ H @ p_at_left_time`` (homogeneous pixels): the turn about
    ``axis`` whose mean displacement under the window is ``sx`` along the rows, then the rest of
    ``sy`` as a vertical shift. Zero shift gives the identity.
    """
    return turn_homography(shift_px, turn_constants(focal_px=focal_px, cx=cx, cy=cy, size=size, axis=axis), vertical)


def turn_constants(*, focal_px: float, cx: float, cy: float, size: tuple[int, int], axis: np.ndarray | None = None):
    """What `compensation_homography` needs of the camera and the axis alone (its parameters;
    read-only, cached): for `turn_homography`, once per floor rather than once per pair."""
    axis_key = None if axis is None else tuple(float(c) for c in np.asarray(axis, np.float64).ravel())
    return _turn_constants(float(focal_px), float(cx), float(cy), tuple(size), axis_key)


def turn_homography(shift_px: tuple[float, float], constants, vertical: bool = True) -> np.ndarray:
    """`compensation_homography` of ``shift_px`` with the camera's and the axis' `turn_constants`."""
    sx, sy = float(shift_px[0]), float(shift_px[1])
    a, k, k_inv, gain_u, gain_v = constants
    beta = sx / gain_u if abs(gain_u) > 1e-9 else 0.0
    rot, _ = cv2.Rodrigues(beta * a)
    h = k @ rot @ k_inv
    if vertical:
        h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, sy - beta * gain_v], [0.0, 0.0, 1.0]]) @ h
    return h / h[2, 2]


@functools.lru_cache(maxsize=64)
def _turn_constants(focal_px: float, cx: float, cy: float, size: tuple[int, int], axis: tuple | None):
    """What `compensation_homography` needs of the camera and the axis alone (the same each pair
    until the floor changes; cached: read-only arrays): the unit axis, K, K⁻¹ and `_window_gain`."""
    a = np.array([0.0, -1.0, 0.0]) if axis is None else np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    if abs(a[1]) < 0.3:  # looking along the axis (straight down): a turn is a roll; take the camera's vertical
        a = np.array([0.0, -1.0, 0.0])
    k = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    k_inv = np.array([[1.0 / focal_px, 0.0, -cx / focal_px], [0.0, 1.0 / focal_px, -cy / focal_px], [0.0, 0.0, 1.0]])
    gain_u, gain_v = _window_gain(k, k_inv, a, size)
    for array in (a, k, k_inv):
        array.flags.writeable = False
    return a, k, k_inv, gain_u, gain_v


def _window_gain(k: np.ndarray, k_inv: np.ndarray, axis: np.ndarray, size: tuple[int, int]) -> tuple[float, float]:
    """The Hann-weighted mean displacement (du, dv) per radian of a small turn about ``axis``.

    A turn ε about the unit axis a moves the ray r = (x, y, 1) by ε a×r, the pixel by
    du = f (a_y (1 + x²) - a_z y - a_x x y), dv = f (a_z x - a_x (1 + y²) + a_y x y) per radian:
    linear in the axis, so the mean under the window is the window's moments of x, y (cached by
    the camera) against the axis.
    """
    f = float(k[0, 0])
    mx, my, mxx, myy, mxy = _window_moments(round(f, 3), round(float(k[0, 2]), 3), round(float(k[1, 2]), 3), *size)
    ax, ay, az = (float(c) for c in axis)
    return f * (ay * (1.0 + mxx) - az * my - ax * mxy), f * (az * mx - ax * (1.0 + myy) + ay * mxy)


@functools.lru_cache(maxsize=64)
def _window_moments(f: float, cx: float, cy: float, width: int, height: int) -> tuple[float, ...]:
    """Means of x, y, x², y², x·y (normalised image coordinates) under the Hann window, sampled on
    a 33 × 25 grid over the view."""
    x = (np.linspace(0.0, width - 1.0, 33) - cx) / f
    y = (np.linspace(0.0, height - 1.0, 25) - cy) / f
    weight = np.outer(np.sin(np.linspace(0, np.pi, 25)) ** 2, np.sin(np.linspace(0, np.pi, 33)) ** 2)
    xx, yy = np.meshgrid(x, y)
    total = weight.sum()
    return tuple(float((weight * m).sum() / total) for m in (xx, yy, xx * xx, yy * yy, xx * yy))


def turn_velocity_px_s(
    yaw_rate_rad_s: float,
    *,
    focal_px: float,
    cx: float,
    cy: float,
    size: tuple[int, int],
    axis: np.ndarray | None = None,
) -> tuple[float, float]:
    """The content's velocity (px/s, as `ImageMotion` measures it: the mean under the Hann window)
    of a rig turning at ``yaw_rate_rad_s`` about ``axis`` (positive: counter-clockwise seen from
    above, REP 103; the scene then slides right, +u)."""
    a = np.array([0.0, -1.0, 0.0]) if axis is None else np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    gain_u, gain_v = _window_gain(k, np.linalg.inv(k), a, size)
    # the camera turning by +w·t about the up axis turns the scene's points by -w·t in its frame
    return -float(yaw_rate_rad_s) * gain_u, -float(yaw_rate_rad_s) * gain_v
