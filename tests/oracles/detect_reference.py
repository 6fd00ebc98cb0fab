"""The colour detector's ball path as it was before its kernels (service/detect/kernels.py): pure numpy.

Copied unchanged from service/detect/colour.py at commit 706561b (nothing renamed) so that
tests/unit/detect/test_detect_kernels.py can compare the compiled kernels and the bbox-only morphology
against the computations they replace (refine_circle, unchanged, is imported: its Kåsa fit is now
the kernel). Not used by the service.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from service.core.model import Detection
from service.detect.classes import DEFAULT_CLASSES, colour_mask
from service.detect.colour import _MORPH_PAD as MORPH_PAD
from service.detect.colour import REFINE_MAX_RADIUS_PX, _as_bgr, refine_circle
from service.detect.mask_kernels import open_close

_KERNEL3 = np.ones((3, 3), np.uint8)


def fit_circle(points: np.ndarray) -> tuple[float, float, float] | None:
    """Least-squares circle (Kåsa) through 2-D points (N×2, x, y px): (cx, cy, radius) or None."""
    if len(points) < 5:
        return None
    p = points.astype(np.float64)
    m = p.mean(axis=0)
    x = p[:, 0] - m[0]
    y = p[:, 1] - m[1]
    suu, svv, suv = x @ x, y @ y, x @ y
    zz = x * x + y * y
    su, sv = x @ zz, y @ zz
    det = suu * svv - suv * suv
    if abs(det) < 1e-9:
        return None
    # centred normal equations of x² + y² = 2a·x + 2b·y + c (the mean terms vanish)
    a = 0.5 * (su * svv - sv * suv) / det
    b = 0.5 * (sv * suu - su * suv) / det
    r2 = a * a + b * b + zz.mean()
    if not (r2 > 0):
        return None
    return float(a + m[0]), float(b + m[1]), float(math.sqrt(r2))


def _ball_geometry(contour: np.ndarray, area: float, width: int, height: int) -> tuple[float, float, float]:
    """Centre and radius (px) of a ball blob: a circle fitted to its contour off the image border.

    Contour pixels are the outermost *inside* pixels; the true silhouette lies half a pixel
    further out, hence the +0.5 on the radius.
    """
    pts = contour.reshape(-1, 2)
    inner = pts[(pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < width - 1) & (pts[:, 1] < height - 1)]
    equivalent_r = math.sqrt(area / math.pi)
    moments = cv2.moments(contour)
    if moments["m00"] > 0:
        mx, my = moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]
    else:
        mx, my = float(pts[:, 0].mean()), float(pts[:, 1].mean())
    fit = fit_circle(inner) if len(inner) >= max(8, 0.4 * len(pts)) else None
    for _ in range(2):  # robust: drop contour points off the circle (a speck touching the ball)
        if fit is None:
            break
        residual = np.abs(np.hypot(inner[:, 0] - fit[0], inner[:, 1] - fit[1]) - fit[2])
        keep = residual <= max(1.0, 2.5 * float(np.median(residual)))
        if keep.all() or keep.sum() < max(8, 0.4 * len(pts)):
            break
        inner = inner[keep]
        fit = fit_circle(inner)
    if fit is not None:
        cx, cy, r = fit
        # A fit wildly off the blob (a blob that is not round: several balls touching, a shadow)
        # falls back to the area-equivalent circle at the centroid.
        if abs(r + 0.5 - equivalent_r) < 0.5 * equivalent_r + 1.0 and math.hypot(cx - mx, cy - my) < equivalent_r:
            return cx, cy, r + 0.5
    return mx, my, equivalent_r


def _disk_support(blob: np.ndarray, x: int, y: int, cx: float, cy: float, r: float, width: int, height: int):
    """(fill, bbox, mask) of a circle against a blob mask (bbox-sized, origin x, y).

    fill: share of the circle's in-image pixels that are blob pixels; mask: the circle's pixels
    that are blob pixels, in the circle's bbox (x1, y1 exclusive).
    """
    x0, y0 = max(0, int(math.floor(cx - r))), max(0, int(math.floor(cy - r)))
    x1, y1 = min(width, int(math.ceil(cx + r)) + 1), min(height, int(math.ceil(cy + r)) + 1)
    if x1 <= x0 or y1 <= y0:
        return 0.0, (x0, y0, x0, y0), np.zeros((0, 0), bool)
    yy, xx = np.ogrid[y0:y1, x0:x1]
    disk = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    inside = np.zeros(disk.shape, bool)
    bh, bw = blob.shape
    ox0, oy0 = max(x0, x), max(y0, y)
    ox1, oy1 = min(x1, x + bw), min(y1, y + bh)
    if ox1 > ox0 and oy1 > oy0:
        inside[oy0 - y0 : oy1 - y0, ox0 - x0 : ox1 - x0] = blob[oy0 - y : oy1 - y, ox0 - x : ox1 - x]
    n_disk = int(disk.sum())
    mask = disk & inside
    fill = float(mask.sum()) / n_disk if n_disk else 0.0
    return fill, (x0, y0, x1, y1), mask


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
    """
    out = []
    pts = points.astype(np.float64)
    for _ in range(max_count):
        if len(pts) < 12:
            break
        # hypotheses are scored on at most 160 of the points (every k-th along the contour)
        sub = pts[:: max(1, len(pts) // 160)]
        idx = rng.integers(0, len(sub), size=(trials, 3))
        a, b, c = sub[idx[:, 0]], sub[idx[:, 1]], sub[idx[:, 2]]
        # circumcircle of each triple
        d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
        ok = np.abs(d) > 1e-6
        if not ok.any():
            break
        a, b, c, d = a[ok], b[ok], c[ok], d[ok]
        sa, sb, sc = (a**2).sum(1), (b**2).sum(1), (c**2).sum(1)
        ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
        uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
        rr = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
        good = (rr >= r_min) & (rr <= r_max)
        if not good.any():
            break
        ux, uy, rr = ux[good], uy[good], rr[good]
        res = np.abs(np.hypot(sub[None, :, 0] - ux[:, None], sub[None, :, 1] - uy[:, None]) - rr[:, None])
        counts = (res <= tol).sum(1)
        best = int(np.argmax(counts))
        fit = (float(ux[best]), float(uy[best]), float(rr[best]))
        inl = np.abs(np.hypot(pts[:, 0] - fit[0], pts[:, 1] - fit[1]) - fit[2]) <= tol
        for _ in range(2):
            refined = fit_circle(pts[inl])
            if refined is None:
                break
            fit = refined
            inl = np.abs(np.hypot(pts[:, 0] - fit[0], pts[:, 1] - fit[1]) - fit[2]) <= tol
        # an arc must cover a fair part of its circle to count (35 % of the circumference)
        if inl.sum() < max(12, 0.35 * 2 * math.pi * fit[2]):
            break
        out.append((fit[0], fit[1], fit[2], pts[inl]))
        pts = pts[np.abs(np.hypot(pts[:, 0] - fit[0], pts[:, 1] - fit[1]) - fit[2]) > 1.5 * tol]
    return out


def _balls_in_blob(contour, blob, x, y, width, height, *, min_area, min_fill, max_count):
    """Balls in one colour blob: one circle, or several when balls touch or hide each other.

    Yields (u, v, radius, score, bbox, mask); score = the share of the circle that is blob.
    Radii get +0.5 px: contour pixels are the outermost inside pixels, the silhouette lies half
    a pixel further out.
    """
    pts = contour.reshape(-1, 2)
    n_px = float(blob.sum())
    u, v, r = _ball_geometry(contour, n_px, width, height)
    fill, bbox, mask = _disk_support(blob, x, y, u, v, r, width, height)
    coverage = float(mask.sum()) / n_px if n_px else 0.0
    if fill >= max(min_fill, 0.85) and coverage >= 0.9:
        return [(u, v, r, fill, bbox, mask)]
    inner = pts[(pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < width - 1) & (pts[:, 1] < height - 1)]
    r_min = max(2.0, math.sqrt(min_area / math.pi))
    rng = np.random.default_rng(len(pts))  # deterministic per blob
    found = []
    for cu, cv_, cr, _ in _ransac_circles(
        inner, r_min=r_min, r_max=0.75 * max(blob.shape), max_count=max_count, rng=rng
    ):
        cr += 0.5
        f, bb, m = _disk_support(blob, x, y, cu, cv_, cr, width, height)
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
) -> list[Detection]:
    """Colour blobs of the given classes in a BGR image.

    Parameters
    ----------
    image : numpy.ndarray
        H×W×3 uint8 BGR (the left rectified view).
    classes : sequence of ColourClass
        What to look for.
    hsv : numpy.ndarray, optional
        The image already converted with ``cv2.COLOR_BGR2HSV`` (saves a conversion).
    min_fill : float
        A ``ball`` blob must fill at least this fraction of its fitted circle (rejects streaks).
    refine : bool
        Refine the circle of balls up to `REFINE_MAX_RADIUS_PX` to sub-pixel on a linear colour
        feature (`refine_circle`).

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
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    elif hsv.shape != image.shape or hsv.dtype != np.uint8:
        raise ValueError(f"hsv must match the image ({image.shape}, uint8), got {hsv.shape} {hsv.dtype}")
    detections: list[Detection] = []
    for colour_class in classes:
        mask = colour_mask(hsv, colour_class)
        # One opening pixel removes salt noise from JPEG chroma; a closing joins a ball split by
        # its specular highlight (desaturated) into one blob.
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _KERNEL3)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _KERNEL3)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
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
            filled = blob.astype(bool)
            n_px = float(filled.sum())
            if colour_class.kind == "ball":
                for u, v, r, score, bbox, mask in _balls_in_blob(
                    contour,
                    filled,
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


def _blob_contours(mask: np.ndarray, origin: tuple[int, int] = (0, 0)) -> tuple:
    """Outer contours (image coordinates; ``mask``'s pixel (0, 0) at ``origin`` there) of ``mask``
    (uint8, 0 or 255: `colour_mask`'s) after a 3×3 opening and closing.

    One opening pixel removes salt noise from JPEG chroma; a closing joins a ball split by its
    specular highlight (desaturated) into one blob. Both run on the bbox of the mask's nonzero
    pixels grown by `MORPH_PAD` only: the opening never grows the mask and the closing grows it
    by at most 1 px before it erodes, so the pixels the crop leaves out are zero either way and
    the contours are those of the whole-image operations (tests/unit/detect/test_detect_kernels.py checks).
    The opening and closing are one compiled call (`mask_kernels.open_close`: OpenCV's, bit for bit).
    `service.detect.colour._window_contours` as it was before `mask_kernels.class_mask_crop`
    (with `colour_mask` of the window), copied from colour.py at 6f7e449.
    """
    bx, by, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return ()
    height, width = mask.shape
    x0, y0 = max(0, bx - MORPH_PAD), max(0, by - MORPH_PAD)
    x1, y1 = min(width, bx + bw + MORPH_PAD), min(height, by + bh + MORPH_PAD)
    sub = open_close(mask, x0, y0, x1, y1)  # OpenCV's MORPH_OPEN then MORPH_CLOSE, exactly
    offset = (x0 + origin[0], y0 + origin[1])
    contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=offset)
    return contours
