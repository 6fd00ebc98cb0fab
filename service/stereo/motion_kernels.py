"""Compiled kernel of `service.stereo.motion` (numba ``@njit(cache=True)``, single-threaded).

`gauss_newton_shift`: `motion._refine`'s Gauss-Newton steps of a global shift between two reduced,
smoothed views in one pass per step instead of a dozen OpenCV and numpy calls (their call overheads
were most of its ~0.1 ms at 80×60): the previous view moved by the estimate (bilinear, exact; as
``cv2.warpAffine`` with ``BORDER_REFLECT``, which rounds the position to 1/32 px), the mean view's
Sobel gradients (3×3, ``BORDER_REFLECT_101``), the windowed normal equations, and the two views'
windowed normalised correlation as aligned, all in float64; the sums may be reordered (fastmath
``reassoc``/``contract`` only: vectorised, ~2.5× faster; results change in the 12th digit). Kept
apart from motion.py so that editing it does not invalidate numba's on-disk cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

FLAGS = {"reassoc", "contract"}  # the sums vectorised (reordered); no assumption about NaN or inf


@njit(cache=True)
def _reflect(i, n):
    """BORDER_REFLECT (…, 1, 0 | 0, 1, …, n-1 | n-1, n-2, …) for |overshoot| < n."""
    if i < 0:
        i = -i - 1
    if i >= n:
        i = 2 * n - i - 1
    return min(max(i, 0), n - 1)


@njit(cache=True, fastmath=FLAGS)
def gauss_newton_shift(previous, current, window, dx, dy, steps, tol):
    """Up to ``steps`` Gauss-Newton steps of the shift (dx, dy) taking ``previous`` onto ``current``
    (H×W float32, smoothed), weighted by ``window`` (H×W float32, zero on the border); stepping
    ends early after a step smaller than ``tol`` (px; 0: all the steps).

    Returns (dx, dy, match, last_step, residual): the shift after the steps (stepping stops when the
    system is singular or a step exceeds a pixel: then ``last_step`` is inf), the largest component
    of the last step added, and, with the two views aligned by the shift before that step (as
    `motion._refine`), their windowed normalised correlation and the windowed residual energy over
    the normal matrix's smaller eigenvalue (px²: the squared misalignment that would explain it).
    """
    h, w = current.shape
    warped = np.empty((h, w), np.float64)
    mean = np.empty((h, w), np.float64)
    xs0, xs1 = np.empty(w, np.int64), np.empty(w, np.int64)
    match, last_step, residual = 0.0, math.inf, math.inf
    for _ in range(steps):
        # current(x) = previous(x - d): sample previous at (x - dx, y - dy)
        ix, iy = math.floor(-dx), math.floor(-dy)
        ax, ay = -dx - ix, -dy - iy
        w00, w01, w10, w11 = (1 - ay) * (1 - ax), (1 - ay) * ax, ay * (1 - ax), ay * ax
        for x in range(w):
            xs0[x], xs1[x] = _reflect(x + ix, w), _reflect(x + ix + 1, w)
        for y in range(h):
            y0, y1 = _reflect(y + iy, h), _reflect(y + iy + 1, h)
            for x in range(w):
                x0, x1 = xs0[x], xs1[x]
                a = w00 * previous[y0, x0] + w01 * previous[y0, x1] + w10 * previous[y1, x0] + w11 * previous[y1, x1]
                warped[y, x] = a
                mean[y, x] = 0.5 * a + 0.5 * current[y, x]
        axx = axy = ayy = bx = by = 0.0
        sw = swa = swb = swaa = swbb = swab = 0.0
        for y in range(1, h - 1):  # the window is zero on the border rows and columns
            for x in range(1, w - 1):
                wt = float(window[y, x])
                gx = 0.125 * (
                    mean[y - 1, x + 1]
                    - mean[y - 1, x - 1]
                    + 2.0 * (mean[y, x + 1] - mean[y, x - 1])
                    + mean[y + 1, x + 1]
                    - mean[y + 1, x - 1]
                )
                gy = 0.125 * (
                    mean[y + 1, x - 1]
                    - mean[y - 1, x - 1]
                    + 2.0 * (mean[y + 1, x] - mean[y - 1, x])
                    + mean[y + 1, x + 1]
                    - mean[y - 1, x + 1]
                )
                a = warped[y, x]
                b = float(current[y, x])
                r = b - a
                wgx, wgy = wt * gx, wt * gy
                axx += wgx * gx
                axy += wgx * gy
                ayy += wgy * gy
                bx += wgx * r
                by += wgy * r
                sw += wt
                swa += wt * a
                swb += wt * b
                swaa += wt * a * a
                swbb += wt * b * b
                swab += wt * a * b
        if sw > 0.0:
            va = swaa - swa * swa / sw
            vb = swbb - swb * swb / sw
            cov = swab - swa * swb / sw
            denom = math.sqrt(max(va, 0.0) * max(vb, 0.0))
            match = cov / denom if denom > 0.0 else 0.0
        # sum w r² = (swbb - 2 swab + swaa); the smaller eigenvalue of [[axx, axy], [axy, ayy]]
        lmin = 0.5 * (axx + ayy) - math.sqrt(0.25 * (axx - ayy) ** 2 + axy * axy)
        residual = (swbb - 2.0 * swab + swaa) / lmin if lmin > 0.0 else math.inf
        last_step = math.inf
        det = axx * ayy - axy * axy
        if not det > 1e-9 * max(1.0, axx * ayy):
            break
        sx = -(ayy * bx - axy * by) / det
        sy = -(axx * by - axy * bx) / det
        if max(abs(sx), abs(sy)) > 1.0:
            break
        dx, dy = dx + sx, dy + sy
        last_step = max(abs(sx), abs(sy))
        if last_step < tol:
            break
    return dx, dy, match, last_step, residual


@njit(cache=True)
def reduce_blocks(grey, scale):
    """``grey`` (H×W uint8) averaged over ``scale``×``scale`` blocks (a power of two) and rounded
    half to even, float32 (H//scale × W//scale): `motion.reduce_view`'s exact halvings (every
    partial sum and the quotient are exact in float32, so the order of the sums does not matter)
    in one pass over the view, without its float32 copy."""
    h, w = grey.shape[0] // scale, grey.shape[1] // scale
    out = np.empty((h, w), np.float32)
    row = np.empty(w * scale, np.int32)
    inv = 1.0 / (scale * scale)
    for y in range(h):
        row[:] = 0
        for dy in range(scale):
            src = grey[y * scale + dy]
            for x in range(w * scale):
                row[x] += src[x]
        for x in range(w):
            s = 0
            for dx in range(scale):
                s += row[x * scale + dx]
            out[y, x] = np.rint(s * inv)
    return out


@njit(cache=True)
def reduce_blocks_contrast(grey, scale):
    """`reduce_blocks` and the reduced view's standard deviation in one call: ``cv2.meanStdDev``'s
    formula (sums times 1/n, sqrt(max(E[v²] − mean², 0))) on sums that are exact (whole grey
    levels: int64), so the same value on any machine (OpenCV's own accumulation differs between
    builds). Returns (view, std)."""
    out = reduce_blocks(grey, scale)
    total = 0
    squares = 0
    for v in out.flat:
        level = np.int64(v)
        total += level
        squares += level * level
    n = out.size
    scale_n = 1.0 / n if n else 0.0
    mean = np.float64(total) * scale_n
    return out, np.sqrt(max(np.float64(squares) * scale_n - mean * mean, 0.0))


@njit(cache=True)
def gauss_smooth(src, taps, out):
    """``out`` = ``src`` (H×W float32, H and W > the taps' half) filtered by the odd symmetric
    ``taps`` (float32) along the rows, then the columns, the border reflected (OpenCV's
    BORDER_REFLECT_101): each output a plain float32 sum in tap order, so the same value on every
    machine (cv2.GaussianBlur's own order, fused multiply-adds and IPP paths vary between builds
    and differ from it by a few units in the last place: 3 at 255 here)."""
    height, width = src.shape
    half = taps.size // 2
    if height <= half or width <= half or out.shape != src.shape or taps.size % 2 == 0:
        raise ValueError("gauss_smooth: odd taps, a view larger than their half, out of its shape")
    rows = np.empty((height, width), np.float32)
    line = np.empty(width + 2 * half, np.float32)
    for y in range(height):
        s = src[y]
        for x in range(width):
            line[half + x] = s[x]
        for k in range(1, half + 1):  # reflected: -k -> k, W-1+k -> W-1-k
            line[half - k] = s[k]
            line[half + width - 1 + k] = s[width - 1 - k]
        r = rows[y]
        for x in range(width):
            r[x] = np.float32(0.0)
        for k in range(taps.size):  # tap by tap over the row (vectorises), each sum in tap order
            tap = taps[k]
            part = line[k : k + width]
            for x in range(width):
                r[x] += tap * part[x]
    for y in range(height):
        o = out[y]
        for x in range(width):
            o[x] = np.float32(0.0)
        for k in range(taps.size):
            yy = y + k - half
            yy = -yy if yy < 0 else (2 * (height - 1) - yy if yy >= height else yy)
            src_row = rows[yy]
            tap = taps[k]
            for x in range(width):
                o[x] += tap * src_row[x]
    return out


@njit(cache=True)
def reduce_contrast_smooth(grey, scale, taps):
    """`reduce_blocks_contrast` and `gauss_smooth` of its view with ``taps``, in one call: (view,
    std, smoothed view)."""
    small, std = reduce_blocks_contrast(grey, scale)
    return small, std, gauss_smooth(small, taps, np.empty_like(small))
