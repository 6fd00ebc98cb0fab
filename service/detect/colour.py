"""Object detectors on the left rectified view: colour blobs in HSV and near obstacles from disparity.

Pure functions on arrays. Each returns `service.core.model.Detection`s in pixels; turning them into
distances is `service.fusion.estimate`'s job.

Colour classes
--------------
A class (`service.detect.classes.ColourClass`) is a label, one or more HSV boxes, a minimum blob
area and a kind:

- ``ball``: a sphere. The blob is fitted with a circle (least squares on its contour, points on
  the image border left out so a ball cut by the border still gets its true centre); ``u, v`` is the
  circle's centre, the image of the sphere's centre. Its floor contact point is the point below
  that centre; the image alone does not say where that is (it depends on the camera's height and
  pitch), so ``contact_v`` here is the circle's lowest row (u, v + radius), and `service.fusion.estimate`
  replaces it by the projection of the point below the 3-D centre once the rig's geometry is known.
- ``post``: an upright object standing on the floor (a goal post): ``u`` the blob's centre column,
  ``v`` its centroid row, ``contact_v`` its bottom row (the post's foot is on the floor there).
- ``blob``: anything else: the centroid; ``contact_v`` the bottom row (only meaningful if it
  rests on the floor, so fusion uses the table for it only when the class says so).

A ball blob's circle work (contour fit, disk support, the RANSAC split of touching balls) runs in
numba kernels (`service.detect.kernels`); `warm_kernels` loads them before the first frame.
"""

from __future__ import annotations

import math
import threading

import cv2
import numpy as np

from service.core.model import Detection
from service.detect import chroma_kernels, hsv_kernels
from service.detect import kernels as _kernels
from service.detect import mask_kernels as _mask_kernels
from service.detect.classes import DEFAULT_CLASSES, ORANGE_BGR, range_bounds

# Balls up to this radius (px) get the sub-pixel circle refinement (see detect_colour).
REFINE_MAX_RADIUS_PX = 20.0

# Class id of the obstacles found in disparity (serial link).
OBSTACLE_CLASS_ID = 0


def _as_bgr(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"colour detection needs an H×W×3 BGR image, got shape {image.shape}")
    return image


def fit_circle(points: np.ndarray) -> tuple[float, float, float] | None:
    """Least-squares circle (Kåsa) through 2-D points (N×2, x, y px): (cx, cy, radius) or None."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"fit_circle needs N×2 points (x, y), got shape {p.shape}")
    if len(p) < 5:
        return None
    ok, cx, cy, r = _kernels.kasa_fit(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), len(p))
    return (cx, cy, r) if ok else None


def _contour_points(contour: np.ndarray) -> np.ndarray:
    """A cv2 contour (N×1×2) as C-contiguous int32 N×2 (x, y px): the kernels' one point type."""
    return np.ascontiguousarray(contour.reshape(-1, 2), dtype=np.int32)


def _ball_geometry(contour: np.ndarray, area: float, width: int, height: int) -> tuple[float, float, float]:
    """Centre and radius (px) of a ball blob: a circle fitted to its contour off the image border.

    Contour pixels are the outermost *inside* pixels; the true silhouette lies half a pixel
    further out, hence the +0.5 on the radius. Points off the circle (a speck touching the ball)
    are dropped in two robust re-fits; a fit wildly off the blob (several balls touching, a
    shadow) falls back to the area-equivalent circle at the centroid (`detect_kernels.ball_geometry`).
    """
    pts = _contour_points(contour)
    moments = cv2.moments(contour)
    if moments["m00"] > 0:
        mx, my = moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]
    else:
        mx, my = float(pts[:, 0].mean()), float(pts[:, 1].mean())
    cx, cy, r, _ = _kernels.ball_geometry(pts, float(area), float(mx), float(my), int(width), int(height))
    return cx, cy, r


def _disk_support_counts(blob: np.ndarray, x: int, y: int, cx: float, cy: float, r: float, width: int, height: int):
    """(fill, bbox, mask, n_in) of a circle against a blob mask (uint8 or bool, bbox-sized, origin x, y).

    fill: share of the circle's in-image pixels that are blob pixels; mask: the circle's pixels
    that are blob pixels, in the circle's bbox (x1, y1 exclusive); n_in: their count.
    """
    if blob.dtype != np.uint8:
        blob = blob.view(np.uint8) if blob.dtype == np.bool_ else blob.astype(np.uint8)
    n_disk, n_in, x0, y0, x1, y1, mask = _kernels.disk_support(
        np.ascontiguousarray(blob), int(x), int(y), float(cx), float(cy), float(r), int(width), int(height)
    )
    fill = n_in / n_disk if n_disk else 0.0
    return fill, (x0, y0, x1, y1), mask, n_in


def _disk_support(blob: np.ndarray, x: int, y: int, cx: float, cy: float, r: float, width: int, height: int):
    """(fill, bbox, mask) of a circle against a blob mask (bbox-sized, origin x, y).

    fill: share of the circle's in-image pixels that are blob pixels; mask: the circle's pixels
    that are blob pixels, in the circle's bbox (x1, y1 exclusive).
    """
    fill, bbox, mask, _ = _disk_support_counts(blob, x, y, cx, cy, r, width, height)
    return fill, bbox, mask


def _ransac_circles(
    points: np.ndarray,
    *,
    r_min: float,
    r_max: float,
    max_count: int,
    rng: np.random.Generator,
    trials: int = 64,
    tol: float = 1.0,
) -> list[tuple[float, float, float, np.ndarray]]:
    """Circles through a contour made of several circular arcs (touching or overlapping balls).

    Greedy RANSAC: the circle with the most contour points within ``tol`` px, refined by a
    least-squares fit of those points, removed, repeated. Returns (cx, cy, r, inlier points).
    The triples are drawn here from ``rng`` (so a seed gives the same circles as ever); each
    round's scoring and refinement is `detect_kernels.ransac_step`.
    """
    out = []
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    for _ in range(max_count):
        if len(pts) < 12:
            break
        # hypotheses are scored on at most 160 of the points (every k-th along the contour)
        step = max(1, len(pts) // 160)
        n_sub = (len(pts) + step - 1) // step
        idx = rng.integers(0, n_sub, size=(trials, 3))
        status, cx, cy, r, inl, rest = _kernels.ransac_step(pts, step, idx, float(r_min), float(r_max), float(tol))
        if not status:
            break
        out.append((cx, cy, r, pts[inl]))
        pts = np.ascontiguousarray(pts[rest])
    return out


def refine_circle(image: np.ndarray, u: float, v: float, r: float, *, blob=None) -> tuple[float, float, float] | None:
    """Sub-pixel circle of a uniformly coloured disc: the 50 % crossings of a linear colour feature.

    A threshold mask is biased where the ball is shaded (its dark underside mixes with the floor
    into pixels the threshold drops first). Mixing is linear in BGR, so along radial profiles of
    the feature f = pixel · (ball colour − background colour) the silhouette is where f crosses
    half-way between the local inside and outside values, whatever the shading. Profiles whose
    outside looks like the inside (another ball, the border) are skipped. Returns (u, v, r) or
    None when too few profiles are usable.
    """
    height, width = image.shape[:2]
    if r < 3.0:
        return None
    reach = 3.0
    x0, y0 = max(0, int(math.floor(u - r - reach - 1))), max(0, int(math.floor(v - r - reach - 1)))
    x1, y1 = min(width, int(math.ceil(u + r + reach + 2))), min(height, int(math.ceil(v + r + reach + 2)))
    roi = image[y0:y1, x0:x1].astype(np.float32)
    n = int(np.clip(2 * math.pi * r / 2.0, 24, 64))  # profiles ~2 px apart, at most 64
    angles = np.linspace(0, 2 * math.pi, n, endpoint=False)
    t = np.arange(-reach, reach + 1e-9, 0.25)
    ca, sa = np.cos(angles)[:, None], np.sin(angles)[:, None]
    px = (u + (r + t)[None, :] * ca - x0).astype(np.float32)
    py = (v + (r + t)[None, :] * sa - y0).astype(np.float32)
    # BGR along the radial profiles (NaN off the image), then the feature along the colour contrast
    prof_bgr = cv2.remap(roi, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(np.nan,) * 3)
    inner = prof_bgr[:, :3].reshape(-1, 3)
    outer = prof_bgr[:, -3:].reshape(-1, 3)
    inner, outer = inner[np.all(np.isfinite(inner), 1)], outer[np.all(np.isfinite(outer), 1)]
    if len(inner) < 8 or len(outer) < 8:
        return None
    w = inner.mean(axis=0) - np.median(outer, axis=0)
    norm = float(np.linalg.norm(w))
    if norm < 10.0:
        return None
    prof = prof_bgr @ (w / norm)
    f_in = prof[:, :3].mean(axis=1)  # t = -3 .. -2.5
    f_out = prof[:, -3:].mean(axis=1)  # t = +2.5 .. +3
    contrast = f_in - f_out
    good = np.all(np.isfinite(prof), axis=1)
    if good.sum() < max(8, n // 3):
        return None
    good &= contrast > 0.5 * np.median(contrast[good])
    level = 0.5 * (f_in + f_out)
    above = prof >= level[:, None]
    crossing = above[:, :-1] & ~above[:, 1:]  # inside sample j, outside sample j + 1
    score = np.where(crossing, np.abs(t[:-1])[None, :], np.inf)
    j = score.argmin(axis=1)
    good &= np.isfinite(score[np.arange(n), j])
    if good.sum() < max(8, n // 3):
        return None
    rows = np.flatnonzero(good)
    j = j[rows]
    a, b = prof[rows, j], prof[rows, j + 1]
    tc = t[j] + 0.25 * (a - level[rows]) / np.where(a != b, a - b, 1.0)
    points = np.column_stack([u + (r + tc) * ca[rows, 0], v + (r + tc) * sa[rows, 0]])
    pts = points
    fit = fit_circle(pts)
    if fit is None:
        return None
    res = np.abs(np.hypot(pts[:, 0] - fit[0], pts[:, 1] - fit[1]) - fit[2])
    keep = res <= max(0.5, 3.0 * float(np.median(res)))
    if keep.sum() >= 8 and not keep.all():
        fit = fit_circle(pts[keep]) or fit
    if math.hypot(fit[0] - u, fit[1] - v) > 1.5 or abs(fit[2] - r) > 1.5:
        return None  # not the same circle: keep the mask's
    return fit


_RNG_STATES: dict[int, dict] = {}  # np.random.default_rng(seed)'s initial state per seed
_RNG_LOCAL = threading.local()


def _seeded_rng(seed: int) -> np.random.Generator:
    """A generator in the state of ``np.random.default_rng(seed)`` (its draws the same), without
    its ~10 µs of seeding: the state is kept per seed and loaded into this thread's one generator
    (valid until this thread's next call)."""
    state = _RNG_STATES.get(seed)
    if state is None:
        if len(_RNG_STATES) > 4096:
            _RNG_STATES.clear()
        state = _RNG_STATES[seed] = np.random.default_rng(seed).bit_generator.state
    rng = getattr(_RNG_LOCAL, "rng", None)
    if rng is None:
        rng = _RNG_LOCAL.rng = np.random.Generator(np.random.PCG64(0))
    rng.bit_generator.state = state
    return rng


def _balls_in_blob(contour, blob, x, y, width, height, *, min_area, min_fill, max_count, n_px=None):
    """Balls in one colour blob: one circle, or several when balls touch or hide each other.

    ``blob``: the blob's bbox-sized mask (bool, or uint8 nonzero inside) at origin ``x, y``;
    ``n_px``: ignored (the blob's pixel count is counted with the fit, `kernels.ball_blob`).
    Yields (u, v, radius, score, bbox, mask); score = the share of the circle that is blob. Radii
    get +0.5 px: contour pixels are the outermost inside pixels, the silhouette lies half a pixel further out.
    """
    if blob.dtype != np.uint8:
        blob = blob.view(np.uint8) if blob.dtype == np.bool_ else blob.astype(np.uint8)
    pts = _contour_points(contour)
    # the pixel count, the centroid (cv2.moments' m10/m00, m01/m00), `_ball_geometry` and
    # `_disk_support_counts`, in one compiled call
    n_px, u, v, r, n_disk, n_in, x0, y0, x1, y1, mask = _kernels.ball_blob(
        pts, np.ascontiguousarray(blob), int(x), int(y), int(width), int(height)
    )
    n_px = float(n_px)
    fill, bbox = (n_in / n_disk if n_disk else 0.0), (x0, y0, x1, y1)
    coverage = n_in / n_px if n_px else 0.0
    # One round blob: the circle is mostly blob and holds nearly all of it. Touching or
    # overlapping balls fail this (fill ~0.7 and coverage ~0.8 for two overlapping balls in the
    # demo) and go to the RANSAC split below.
    if fill >= max(min_fill, 0.85) and coverage >= 0.9:
        return [(u, v, r, fill, bbox, mask)]
    inner = pts[(pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < width - 1) & (pts[:, 1] < height - 1)]
    r_min = max(2.0, math.sqrt(min_area / math.pi))
    rng = _seeded_rng(len(pts))  # deterministic per blob
    found = []
    for cu, cv_, cr, _ in _ransac_circles(
        inner, r_min=r_min, r_max=0.75 * max(blob.shape), max_count=max_count, rng=rng
    ):
        cr += 0.5
        f, bb, m, _ = _disk_support_counts(blob, x, y, cu, cv_, cr, width, height)
        if f >= max(min_fill, 0.8):
            found.append((cu, cv_, cr, f, bb, m))
    if found:
        return found
    # a single, less round blob (cut by the border, a shadow): the plain fit, if it fills enough
    _, r_enc = cv2.minEnclosingCircle(contour)
    r_enc += 0.5
    if n_px / (math.pi * r_enc * r_enc) >= min_fill and 0.7 * r_enc <= r <= 1.3 * r_enc and fill >= min_fill:
        return [(u, v, r, fill, bbox, mask)]
    return []


def detect_colour(
    image: np.ndarray,
    classes=DEFAULT_CLASSES,
    *,
    hsv: np.ndarray | None = None,
    min_fill: float = 0.55,
    refine: bool = True,
    windows=None,
) -> list[Detection]:
    """Colour blobs of the given classes in a BGR image.

    Parameters
    ----------
    image : numpy.ndarray
        H×W×3 uint8 BGR (the left rectified view).
    classes : sequence of ColourClass
        What to look for.
    hsv : numpy.ndarray, optional
        The image already converted (`service.detect.hsv_kernels.bgr_to_hsv`, or ``cv2.COLOR_BGR2HSV``:
        the same values on x86; saves a conversion).
    min_fill : float
        A ``ball`` blob must fill at least this fraction of its fitted circle (rejects streaks).
    refine : bool
        Refine the circle of balls up to `REFINE_MAX_RADIUS_PX` to sub-pixel on a linear colour
        feature (`refine_circle`).
    windows : sequence of (x0, y0, x1, y1), optional
        Look only inside these rectangles (px, x1 and y1 exclusive; disjoint): ``hsv`` is read
        only there. A blob whose pixels stay at least `_MORPH_PAD` px off a window's sides that
        are not the image's gives exactly the detection of the whole image (the image arrays are
        still whole-image: coordinates, the border rule and the refinement are the whole view's);
        one cut by a window's side is seen cut (`service.daemon.colour_inputs` checks).

    Returns
    -------
    list of Detection
        Per class at most ``max_count``, largest first; ``bbox`` in pixels (x1, y1 exclusive),
        ``u, v, contact_v`` as described in the module docstring, ``score`` = fill ratio (0–1),
        ``mask`` the bbox-sized bool mask of the blob.
    """
    image = _as_bgr(image)
    height, width = image.shape[:2]
    if hsv is None:
        hsv = hsv_kernels.bgr_to_hsv(image)  # OpenCV's values, the same on every machine
    elif hsv.shape != image.shape or hsv.dtype != np.uint8:
        raise ValueError(f"hsv must match the image ({image.shape}, uint8), got {hsv.shape} {hsv.dtype}")
    detections: list[Detection] = []
    for colour_class in classes:
        if windows is None:  # the whole view: one window
            contours = _window_contours(hsv, colour_class, (0, 0, width, height))
        else:
            contours = [c for window in windows for c in _window_contours(hsv, colour_class, window)]
        # pixel area incl. the border ring; only the largest few candidates are examined further
        # (a colour-cast floor can give hundreds of specks: the frame time must stay bounded)
        sized = [(cv2.contourArea(c) + 0.5 * len(c), c) for c in contours]
        sized = [item for item in sized if item[0] >= colour_class.min_area_px]
        sized.sort(key=lambda item: -item[0])
        found = []
        for area, contour in sized[: 3 * colour_class.max_count]:
            x, y, w, h = cv2.boundingRect(contour)
            blob = np.zeros((h, w), np.uint8)
            cv2.drawContours(blob, [contour], -1, 255, thickness=cv2.FILLED, offset=(-x, -y))
            if colour_class.kind == "ball":
                for u, v, r, score, bbox, mask in _balls_in_blob(
                    contour,
                    blob,
                    x,
                    y,
                    width,
                    height,
                    min_area=colour_class.min_area_px,
                    min_fill=min_fill,
                    max_count=colour_class.max_count,
                ):
                    # the mask's shading bias (~0.4 px) matters for small, far balls (the floor
                    # table's slope is steep there); a near ball's large radius makes it negligible
                    refined = refine_circle(image, u, v, r) if refine and r <= REFINE_MAX_RADIUS_PX else None
                    if refined is not None:
                        u, v, r = refined
                    found.append(
                        (
                            math.pi * r * r,
                            Detection(
                                label=colour_class.label, bbox=bbox, u=u, v=v, contact_v=v + r, mask=mask, score=score
                            ),
                        )
                    )
                continue
            else:
                n_px = float(cv2.countNonZero(blob))
                filled = blob.astype(bool)
                ys, xs = np.nonzero(filled)
                u = float(xs.mean() + x)
                v = float(ys.mean() + y)
                if colour_class.kind == "post":
                    # the foot: the centre of the blob's lowest rows
                    bottom = ys >= ys.max() - 1
                    u = float(xs[bottom].mean() + x)
                contact_v = float(y + h - 0.5)
                score = min(1.0, n_px / float(w * h))
            found.append(
                (
                    n_px,
                    Detection(
                        label=colour_class.label,
                        bbox=(x, y, x + w, y + h),
                        u=u,
                        v=v,
                        contact_v=contact_v,
                        mask=filled,
                        score=score,
                    ),
                )
            )
        found.sort(key=lambda item: -item[0])
        detections.extend(det for _, det in found[: colour_class.max_count])
    return detections


# Margin (px) around the mask's nonzero pixels inside which the opening and closing run: both
# reach 1 px per step, so beyond 3 px the result is zero either way (see `_window_contours`).
_MORPH_PAD = 4


def _window_contours(hsv: np.ndarray, colour_class, window) -> tuple:
    """Outer contours (image coordinates) of the class's blobs in ``window`` (x0, y0, x1, y1 of
    ``hsv``; clipped to it) after a 3×3 opening and closing.

    One opening pixel removes salt noise from JPEG chroma; a closing joins a ball split by its
    specular highlight (desaturated) into one blob. Both run on the bbox of the mask's set pixels
    grown by `_MORPH_PAD` only: the opening never grows the mask and the closing grows it by at
    most 1 px before it erodes, so the pixels the crop leaves out are zero either way and the
    contours are those of the whole-image operations (tests/unit/detect/test_detect_kernels.py
    checks). The mask, its bounding box and the opening and closing are one compiled call
    (`mask_kernels.class_mask_crop`: OpenCV's ``inRange``, ``boundingRect`` and morphology, bit
    for bit; tests/oracles/detect_reference.py keeps the three calls it replaced)."""
    height, width = hsv.shape[:2]
    x0, y0 = max(0, int(window[0])), max(0, int(window[1]))  # inside the view, as a slice would be
    x1, y1 = min(width, int(window[2])), min(height, int(window[3]))
    if x1 <= x0 or y1 <= y0:
        return ()
    lows, highs = range_bounds(colour_class)
    hsv = hsv if hsv.flags.c_contiguous else np.ascontiguousarray(hsv)  # the kernel reads it flat
    crop, cx, cy = _mask_kernels.class_mask_crop(hsv, lows, highs, x0, y0, x1, y1, _MORPH_PAD)
    if crop.size == 0:
        return ()
    contours, _ = cv2.findContours(crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(x0 + cx, y0 + cy))
    return contours


def warm_kernels() -> list[Detection]:
    """Load (or, on a fresh install, compile: ~6 s) the ball kernels of `service.detect.kernels` now.

    numba's ``cache=True`` keeps the machine code on disk, yet loading it costs the first ball
    pair ~20 ms in the daemon and the first touching pair ~10 ms more (measured on the demo; in a
    bare process with OpenCV cold too, the first call took ~0.2 s); a daemon calls this before it
    reports ready. Two overlapping discs exercise
    every kernel (the single-circle fit, the disk support, the RANSAC split, the Kåsa fit); the
    YUYV chroma interpolation (`chroma_kernels`) runs once on a tiny array; the discs' HSV, converted
    by `hsv_kernels` as every view is, loads that kernel.
    Returns the two discs' detections (r = 15 px, centres (30, 30) and (52, 30)).
    """
    image = np.zeros((60, 90, 3), np.uint8)
    for cx in (30, 52):
        cv2.circle(image, (cx, 30), 15, ORANGE_BGR, thickness=-1)
    fit_circle(np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [0.7, 0.7]]))
    chroma_kernels.yuyv_to_bgr_interpolated(np.zeros((2, 4, 2), np.uint8), 0, 0, 4, 2, np.empty((2, 4, 3), np.uint8))
    return detect_colour(image, DEFAULT_CLASSES, refine=True)


def detect_obstacles(
    disparity: np.ndarray,
    *,
    min_disparity: float,
    tolerance_px: float = 1.5,
    min_points: int = 25,
    max_count: int = 4,
    exclude: np.ndarray | None = None,
    join_px: int = 5,
) -> list[Detection]:
    """The nearest obstacles: connected regions of similar, close disparity.

    Parameters
    ----------
    disparity : numpy.ndarray
        float32 H×W disparity of the left view, px, NaN where invalid (CBMA: sparse, on edges).
    min_disparity : float
        Only disparities ≥ this count as close (px; z = f·B/d, so this is a maximum range).
    tolerance_px : float
        Points of one region differ from its median disparity by at most this (px).
    min_points : int
        Regions with fewer valid points are noise.
    max_count : int
        At most this many regions, nearest (largest disparity) first.
    exclude : numpy.ndarray, optional
        Bool H×W mask of pixels to ignore (e.g. the floor, or objects already detected by colour).
    join_px : int
        Sparse edge points closer than this (px) join into one region.

    Returns
    -------
    list of Detection
        label ``"obstacle"``; bbox of the region's points; ``u`` its centre column, ``v`` the row of
        its median point, ``contact_v`` its lowest row; ``mask`` the bbox-sized bool mask of the
        points that belong to it; ``score`` the fraction of the region's points within tolerance.
    """
    if not isinstance(disparity, np.ndarray) or disparity.ndim != 2:
        raise ValueError(f"disparity must be a 2-D array, got {getattr(disparity, 'shape', type(disparity).__name__)}")
    if not np.issubdtype(disparity.dtype, np.floating):
        raise ValueError(f"disparity must be float (NaN invalid), got {disparity.dtype}")
    if not (min_disparity > 0):
        raise ValueError(f"min_disparity must be positive, got {min_disparity!r}")
    if exclude is not None and exclude.shape != disparity.shape:
        raise ValueError(f"exclude must have the disparity's shape {disparity.shape}, got {exclude.shape}")
    with np.errstate(invalid="ignore"):
        close = disparity >= min_disparity
    if exclude is not None:
        close &= ~exclude
    if int(close.sum()) < min_points:
        return []
    # Quantise disparity into overlapping bands so that regions of similar disparity connect and
    # regions at different depths (a box in front of a wall) stay apart.
    grown = cv2.dilate(close.view(np.uint8), np.ones((join_px, join_px), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(grown, connectivity=8)
    found = []
    ys_all, xs_all = np.nonzero(close)
    lab_all = labels[ys_all, xs_all]
    d_all = disparity[ys_all, xs_all]
    order = np.argsort(lab_all, kind="stable")
    lab_sorted = lab_all[order]
    starts = np.searchsorted(lab_sorted, np.arange(1, count + 1))
    for index in range(1, count):
        sel = order[starts[index - 1] : starts[index]]
        if len(sel) < min_points:
            continue
        d = d_all[sel]
        # the nearest coherent layer: the median of the points within tolerance of the upper part
        ref = float(np.percentile(d, 75))
        layer = np.abs(d - ref) <= tolerance_px
        if layer.sum() < min_points:
            continue
        ref = float(np.median(d[layer]))
        layer = np.abs(d - ref) <= tolerance_px
        xs = xs_all[sel][layer]
        ys = ys_all[sel][layer]
        x0, x1 = int(xs.min()), int(xs.max()) + 1
        y0, y1 = int(ys.min()), int(ys.max()) + 1
        mask = np.zeros((y1 - y0, x1 - x0), bool)
        mask[ys - y0, xs - x0] = True
        found.append(
            (
                ref,
                Detection(
                    label="obstacle",
                    bbox=(x0, y0, x1, y1),
                    u=float(0.5 * (x0 + x1 - 1)),
                    v=float(np.median(ys)),
                    contact_v=float(y1 - 1),
                    mask=mask,
                    score=float(layer.mean()),
                ),
            )
        )
    found.sort(key=lambda item: -item[0])
    return [det for _, det in found[:max_count]]
