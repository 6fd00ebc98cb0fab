"""Disparity of a rectified stereo pair: CBMA (Canny + block SAD) and OpenCV baselines.

Pure functions on arrays: nothing here opens a device or a file.

CBMA (Thaher & Hussein 2015, ``../shared/papers/cbma-…txt``) in four stages:

1. **Canny** edge map of the left view (Gaussian σ, T_high a fraction of the largest gradient
   magnitude as in MATLAB's ``edge``, T_low = 0.4·T_high). A block with no edge pixel carries no
   texture to match: it is not matched, the interpolation fills it.
2. **Block SAD**: the window moves block by block (``step`` = window unless given); the SAD
   minimum of the block's centre is given to the whole block. Beyond the paper: equiangular
   sub-pixel refinement of the minimum (SAD costs are V-shaped, a parabola pixel-locks), a
   uniqueness test and an optional left-right check mark unreliable blocks invalid.
3. **Interpolation**: a median filter over the block grid (by default replacing only blocks
   more than 4 px from their neighbourhood's median: outliers), then bilinear (or 1st/2nd order
   polynomial) interpolation from the block centres to every pixel, so the map is dense.
4. NaN only where nothing can be inferred (no reliable block at all).

The dense map cannot tell a matched pixel from a filled one. ``fill=False`` (or the ``measured``
mask of `cbma_stages`, or `measured_mask`) keeps only the step×step cells of matched blocks, the
rest NaN: a ROI with no matched block then measures nothing instead of its neighbours' values
(e.g. a board nearer than the rig can see, or an untextured wall).

``cbma-adaptive`` (Wang, Jia & Feng) lets the Canny map choose the window per block: a small one
where edges are dense, a large one in low texture; every block is matched.

Where the interpolation blends blocks of different depth (a cell whose four block centres
differ by more than 2 px and holds a Canny edge), each pixel takes the corner disparity whose
5×5 SAD is lowest (``refine``): block matching's resolution is a block, discontinuities need a
pixel.

The kernels are numba ``@njit(cache=True)``, single-threaded: the block SAD measured 5.2× faster
than the same costs with whole-image OpenCV operations, the Canny 3.5× faster than cv2.Canny
(bench/README.md). The machine code is cached on disk: a fresh install compiles once (~20 s),
later imports load it in well under a second; `warm_up` does that before the first frame.
"""

from __future__ import annotations

import threading
import time
import warnings

import cv2
import numpy as np
from numba import njit

METHODS = ("cbma", "cbma-adaptive", "bm", "sgbm")
INTERPOLATIONS = ("linear", "poly1", "poly2")
SUBPIXEL = {"none": 0, "equiangular": 1, "parabola": 2, False: 0, True: 1}

# CBMA defaults (paper: sigma 0.5-5, T_high 0.01-0.2, its best 0.05 at sigma 1; T_high 0.02 and
# the outlier-only median were chosen on the mean over the 11 Middlebury scenes, bench/README.md).
CBMA_DEFAULTS = dict(
    sigma=1.0,  # Gaussian σ of the Canny smoothing, px
    t_high=0.02,  # Canny high threshold, fraction of the largest gradient magnitude (paper: 0.01-0.2)
    min_edges=1,  # edge pixels a block needs to be matched (cbma)
    uniqueness=10.0,  # %: second-best SAD (beyond ±1 px) must exceed best·(1 + u/100)
    lr_check=False,  # left-right consistency of each block (doubles the SAD work)
    lr_tolerance=1.0,  # px
    subpixel="equiangular",  # fit of the SAD minimum: "equiangular" | "parabola" | "none"
    median=3,  # median filter over the block grid (blocks; 0/1 = off)
    median_threshold=4.0,  # px: > 0 replaces only blocks this far from the median (outliers)
    interpolation="linear",
    poly_block=3,  # neighbourhood (blocks) of the polynomial fits
    refine=True,  # per-pixel choice among neighbour disparities where blocks disagree
    refine_radius=2,  # px: (2r+1)² SAD window of that choice
    refine_threshold=2.0,  # px: neighbour spread that marks a block as straddling a discontinuity
    fill=True,  # False: NaN outside the cells of matched blocks (no value filled from neighbours)
)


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
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd integer ≥ 3, got {window!r}")
    if isinstance(max_disparity, bool) or not isinstance(max_disparity, (int, np.integer)) or max_disparity < 1:
        raise ValueError(f"max_disparity must be a positive integer, got {max_disparity!r}")
    if max_disparity >= width:
        raise ValueError(f"max_disparity ({max_disparity}) must be smaller than the image width ({width})")
    if window > min(height, width):
        raise ValueError(f"window ({window}) is larger than the image ({width}×{height})")
    low, high, _, _ = cv2.minMaxLoc(left_grey)
    if low == high:
        warnings.warn("left image is blank (one grey level): no disparity can be found", RuntimeWarning, stacklevel=3)
    return np.ascontiguousarray(left_grey), np.ascontiguousarray(right_grey)


# --------------------------------------------------------------------------------------------
# OpenCV baselines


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
            warnings.warn(f"OpenCV searches disparities below {num} px only ({max_disparity} asked, image {width} px wide)",
                          RuntimeWarning, stacklevel=3)
    return num


def disparity_bm(left: np.ndarray, right: np.ndarray, *, max_disparity: int = 64, window: int = 13, **options) -> np.ndarray:
    """OpenCV StereoBM behind this module's interface (float32 px, NaN invalid)."""
    num = _opencv_num_disparities(max_disparity, left.shape[1])
    matcher = cv2.StereoBM_create(numDisparities=num, blockSize=max(5, window))
    for key, value in options.items():
        getattr(matcher, "set" + key[0].upper() + key[1:])(value)
    return _opencv_disparity(matcher, left, right)


def disparity_sgbm(left: np.ndarray, right: np.ndarray, *, max_disparity: int = 64, window: int = 5, **options) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------
# CBMA stage 1: Canny


@njit(cache=True)
def _canny_core(dx, dy, t_high, mag, stack, edges):
    """Canny from Sobel derivatives: L2 magnitude, non-maximum suppression, hysteresis.

    Thresholds are fractions of the largest magnitude (T_low = 0.4·T_high), compared squared.
    The suppression computes all four directions and selects one without branching (LLVM
    vectorises it; a branch per pixel mispredicts on texture). ``mag`` (int32 H×W) and
    ``stack`` (int32 H·W) are workspaces; ``edges`` gets 255 on edges, 0 elsewhere.
    """
    height, width = dx.shape
    peak = np.int32(0)
    for y in range(height):
        for x in range(width):
            gx = np.int32(dx[y, x])
            gy = np.int32(dy[y, x])
            g = gx * gx + gy * gy
            mag[y, x] = g
            peak = max(peak, g)
    edges[:, :] = 0
    if peak < 1:
        return 0
    high = np.int32(min(t_high * t_high * peak, 2.0e9))
    low = np.int32(min(0.16 * t_high * t_high * peak, 2.0e9))  # (0.4·T_high)²
    tg22 = np.int32(13573)  # tan(22.5°)·2^15, as OpenCV
    top = 0
    for y in range(1, height - 1):
        above = mag[y - 1]
        here = mag[y]
        below = mag[y + 1]
        gxr = dx[y]
        gyr = dy[y]
        out = edges[y]
        for x in range(1, width - 1):
            m = here[x]
            gx = np.int32(gxr[x])
            gy = np.int32(gyr[x])
            ax = abs(gx)
            ay = abs(gy)
            horizontal = (m > here[x - 1]) & (m >= here[x + 1])
            vertical = (m > above[x]) & (m >= below[x])
            diagonal = (m > above[x - 1]) & (m > below[x + 1])
            anti = (m > above[x + 1]) & (m > below[x - 1])
            t = ax * tg22
            is_h = (ay << 15) < t
            is_v = (ay << 15) > t + (ax << 16)
            same = (gx ^ gy) >= 0
            slanted = (same & diagonal) | (~same & anti)
            keep = (is_h & horizontal) | (~is_h & is_v & vertical) | (~is_h & ~is_v & slanted)
            out[x] = np.uint8(keep) * (np.uint8(m > low) + np.uint8(m > high) * np.uint8(253))  # 0, 1 weak, 254 strong
    # hysteresis: weak pixels touching a strong one (a vectorisable 3×3 test into ``mag``, free
    # now), then a flood from those through weak pixels (few: most edge pixels are strong)
    for y in range(1, height - 1):
        above = edges[y - 1]
        here = edges[y]
        below = edges[y + 1]
        flag = mag[y]
        for x in range(1, width - 1):
            near = max(max(max(above[x - 1], above[x]), max(above[x + 1], here[x - 1])),
                       max(max(here[x + 1], below[x - 1]), max(below[x], below[x + 1])))
            flag[x] = np.int32((here[x] == 1) & (near == 254))
    top = 0
    for y in range(1, height - 1):
        for x in range(1, width - 1):
            if mag[y, x] == 1:
                edges[y, x] = 255
                stack[top] = y * width + x
                top += 1
    count = top
    while top > 0:
        top -= 1
        p = stack[top]
        y = p // width
        x = p - y * width
        for j in range(y - 1, y + 2):
            for i in range(x - 1, x + 2):
                if edges[j, i] == 1:
                    edges[j, i] = 255
                    stack[top] = j * width + i
                    top += 1
                    count += 1
    for y in range(height):
        for x in range(width):
            edges[y, x] = 255 if edges[y, x] >= 254 else 0
    return count


class _CannyWorkspace(threading.local):
    """Per-thread Canny buffers (arrays this size would be mmap'ed and page-faulted per call)."""

    def __init__(self) -> None:
        self.shape = None

    def get(self, shape):
        if shape != self.shape:
            self.blurred = np.empty(shape, np.uint8)
            self.dx = np.empty(shape, np.int16)
            self.dy = np.empty(shape, np.int16)
            self.mag = np.empty(shape, np.int32)
            self.stack = np.empty(shape[0] * shape[1], np.int32)
            self.edges = np.empty(shape, np.uint8)
            self.shape = shape
        return self


_CANNY_WS = _CannyWorkspace()


def canny_edges(grey: np.ndarray, *, sigma: float = 1.0, t_high: float = 0.05) -> np.ndarray:
    """Canny edge map as the paper specifies it.

    Parameters
    ----------
    grey : numpy.ndarray
        uint8 H×W image.
    sigma : float
        Standard deviation of the Gaussian smoothing, px (paper: 0.5-5).
    t_high : float
        High hysteresis threshold as a fraction of the largest gradient magnitude in the image
        (MATLAB's convention, paper: 0.01-0.2); the low threshold is 0.4·t_high.

    Returns
    -------
    numpy.ndarray
        uint8 H×W, 255 on edges, 0 elsewhere.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 px, got {sigma!r}")
    if not 0 < t_high < 1:
        raise ValueError(f"t_high must be a fraction in (0, 1), got {t_high!r}")
    return _canny_into(grey, float(sigma), float(t_high)).copy()


def _canny_into(grey: np.ndarray, sigma: float, t_high: float) -> np.ndarray:
    """`canny_edges` into this thread's workspace (valid until the next call of the thread)."""
    ws = _CANNY_WS.get(grey.shape)
    size = 2 * int(np.ceil(2.0 * sigma)) + 1  # ±2σ (OpenCV's default for 8-bit is ±3σ: 2x the work)
    cv2.GaussianBlur(grey, (size, size), sigma, dst=ws.blurred)
    cv2.Sobel(ws.blurred, cv2.CV_16S, 1, 0, dst=ws.dx)
    cv2.Sobel(ws.blurred, cv2.CV_16S, 0, 1, dst=ws.dy)
    _canny_core(ws.dx, ws.dy, t_high, ws.mag, ws.stack, ws.edges)
    return ws.edges


# --------------------------------------------------------------------------------------------
# CBMA stage 2: block SAD


@njit(cache=True)
def _block_costs(left, right_rev, cx, cy, half, ndisp, cost):
    """SAD of the (2·half+1)² window at (cx, cy) for d = 0..ndisp-1 into cost (d beyond cx-half: garbage).

    ``right_rev`` is the right view mirrored (column W-1-x) with ≥ ndisp + 3 spare columns, so
    the loop over d reads forward and vectorises; four pixels per pass halve the cost traffic.
    """
    width = left.shape[1]
    cost[:] = 0
    for y in range(cy - half, cy + half + 1):
        x = cx - half
        end = cx + half + 1
        while x + 4 <= end:
            l0 = left[y, x]
            l1 = left[y, x + 1]
            l2 = left[y, x + 2]
            l3 = left[y, x + 3]
            base = width - 4 - x  # mirrored column of x + 3
            row = right_rev[y, base:base + ndisp + 3]
            for d in range(ndisp):
                r3 = row[d]
                r2 = row[d + 1]
                r1 = row[d + 2]
                r0 = row[d + 3]
                cost[d] += ((max(l0, r0) - min(l0, r0)) + (max(l1, r1) - min(l1, r1))
                            + (max(l2, r2) - min(l2, r2)) + (max(l3, r3) - min(l3, r3)))
            x += 4
        while x < end:
            lv = left[y, x]
            base = width - 1 - x
            row = right_rev[y, base:base + ndisp]
            for d in range(ndisp):
                rv = row[d]
                cost[d] += max(lv, rv) - min(lv, rv)
            x += 1


@njit(cache=True)
def _pick(cost, nd, uniqueness, subpixel):
    """Best disparity of cost[:nd] or NaN when not unique.

    ``subpixel``: 0 integer, 1 equiangular fit (SAD costs are V-shaped near the minimum; a
    parabola pulls estimates towards integers), 2 parabola.
    """
    best = 0
    best_cost = cost[0]
    for d in range(1, nd):
        if cost[d] < best_cost:
            best_cost = cost[d]
            best = d
    second = np.inf
    for d in range(nd):
        if (d < best - 1 or d > best + 1) and cost[d] < second:
            second = cost[d]
    if second * 100.0 <= best_cost * (100.0 + uniqueness):
        return np.nan
    value = np.float64(best)
    if subpixel > 0 and 0 < best < nd - 1:
        cm = np.float64(cost[best - 1])
        cp = np.float64(cost[best + 1])
        c0 = np.float64(best_cost)
        if subpixel == 1:
            slope = max(cm, cp) - c0
            if slope > 0:
                value += 0.5 * (cm - cp) / slope  # equiangular (symmetric V) fit
        else:
            curve = cm + cp - 2.0 * c0
            if curve > 0:
                value += 0.5 * (cm - cp) / curve  # parabola
    return value


@njit(cache=True)
def _cbma_blocks(left, right_rev, right, edges, half_of, step, ndisp, min_edges,
                 uniqueness, subpixel, lr_check, lr_tolerance, cost, cost_r, out):
    """Block-by-block SAD: out[by, bx] = disparity of the block centred at (half0+bx·step, half0+by·step).

    half_of[by, bx] is the half window of each block (0: do not match). Blocks need
    ``min_edges`` edge pixels inside the step×step block around their centre.
    """
    height, width = left.shape
    nby, nbx = out.shape
    half0 = (step - 1) // 2
    for by in range(nby):
        cy = half0 + by * step
        for bx in range(nbx):
            out[by, bx] = np.nan
            half = half_of[by, bx]
            if half <= 0:
                continue
            cx = half0 + bx * step
            if cy - half < 0 or cy + half >= height or cx - half < 0 or cx + half >= width:
                continue
            if min_edges > 0:
                count = 0  # edges are 0/255: a branch-free sum (a branch per pixel mispredicts)
                for y in range(max(cy - half0, 0), min(cy + half0 + 1, height)):
                    for x in range(max(cx - half0, 0), min(cx + half0 + 1, width)):
                        count += edges[y, x]
                if count < 255 * min_edges:
                    continue
            nd = min(ndisp, cx - half + 1)  # right window stays inside the image
            if nd < 3:
                continue
            _block_costs(left, right_rev, cx, cy, half, ndisp, cost)
            value = _pick(cost, nd, uniqueness, subpixel)
            if np.isnan(value):
                continue
            if nd < ndisp and value > nd - 1.5:  # minimum at a truncated range end: unknown
                continue
            if lr_check:
                # match the right block at x_r back into the left view (d' = x_l - x_r)
                xr = cx - int(value + 0.5)
                nd_r = min(ndisp, width - half - xr)
                if nd_r < 3:
                    continue
                _lr_costs(right, left, xr, cy, half, ndisp, cost_r)
                back = _pick(cost_r, nd_r, 0.0, subpixel)
                if np.isnan(back) or abs(back - value) > lr_tolerance:
                    continue
            out[by, bx] = value


@njit(cache=True)
def _lr_costs(right, left, xr, cy, half, ndisp, cost):
    """SAD of the right window at (xr, cy) against left windows at xr + d."""
    width = right.shape[1]
    cost[:] = 0
    for y in range(cy - half, cy + half + 1):
        for x in range(xr - half, xr + half + 1):
            rv = right[y, x]
            n = min(ndisp, width - x)
            row = left[y, x:x + n]
            for d in range(n):
                lv = row[d]
                cost[d] += max(lv, rv) - min(lv, rv)
            for d in range(n, ndisp):
                cost[d] = 65535


# --------------------------------------------------------------------------------------------
# CBMA stage 3: interpolation


@njit(cache=True)
def _median_grid(grid, radius, threshold, out):
    """NaN-aware median over (2r+1)² blocks; a NaN block stays NaN.

    With ``threshold`` > 0 (px) a block keeps its own value unless it differs from the median
    by more than that (an outlier): the filter then removes isolated mismatches without
    rounding off the corners of objects a few blocks wide.
    """
    nby, nbx = grid.shape
    buf = np.empty((2 * radius + 1) ** 2, np.float32)
    for by in range(nby):
        for bx in range(nbx):
            if np.isnan(grid[by, bx]):
                out[by, bx] = np.nan
                continue
            n = 0
            for y in range(max(by - radius, 0), min(by + radius + 1, nby)):
                for x in range(max(bx - radius, 0), min(bx + radius + 1, nbx)):
                    v = grid[y, x]
                    if not np.isnan(v):
                        buf[n] = v
                        n += 1
            for a in range(1, n):  # insertion sort: at most (2r+1)² values
                v = buf[a]
                b = a - 1
                while b >= 0 and buf[b] > v:
                    buf[b + 1] = buf[b]
                    b -= 1
                buf[b + 1] = v
            if n % 2 == 1:
                med = buf[n // 2]
            else:
                med = 0.5 * (buf[n // 2 - 1] + buf[n // 2])
            if threshold > 0 and abs(grid[by, bx] - med) <= threshold:
                out[by, bx] = grid[by, bx]
            else:
                out[by, bx] = med


@njit(cache=True)
def _fill_grid(grid):
    """Fill NaN blocks in place from the mean of valid 8-neighbours, ring by ring; False if none valid."""
    nby, nbx = grid.shape
    any_valid = False
    for by in range(nby):
        for bx in range(nbx):
            if not np.isnan(grid[by, bx]):
                any_valid = True
    if not any_valid:
        return False
    work = grid.copy()
    while True:
        missing = 0
        for by in range(nby):
            for bx in range(nbx):
                if not np.isnan(grid[by, bx]):
                    continue
                total = 0.0
                n = 0
                for y in range(max(by - 1, 0), min(by + 2, nby)):
                    for x in range(max(bx - 1, 0), min(bx + 2, nbx)):
                        v = grid[y, x]
                        if not np.isnan(v):
                            total += v
                            n += 1
                if n > 0:
                    work[by, bx] = total / n
                else:
                    missing += 1
        grid[:, :] = work
        if missing == 0:
            return True


def _upsample_linear(grid: np.ndarray, *, step: int, half0: int, shape: tuple[int, int], ws=None) -> np.ndarray:
    """Bilinear interpolation from block centres (half0 + i·step) to every pixel, edges replicated.

    With a workspace ``ws`` the result is in its buffer (valid until the thread's next call).
    """
    height, width = shape
    nby, nbx = grid.shape
    if 2 * half0 + 1 == step:
        # cv2.resize by an integer factor puts source sample i exactly at i·step + half0
        if ws is None:
            up = cv2.resize(grid, (nbx * step, nby * step), interpolation=cv2.INTER_LINEAR)
            return cv2.copyMakeBorder(up, 0, height - nby * step, 0, width - nbx * step, cv2.BORDER_REPLICATE)
        up, full = ws.upsample_buffers(nby * step, nbx * step)
        cv2.resize(grid, (nbx * step, nby * step), dst=up, interpolation=cv2.INTER_LINEAR)
        cv2.copyMakeBorder(up, 0, height - nby * step, 0, width - nbx * step, cv2.BORDER_REPLICATE, dst=full)
        return full
    matrix = np.array([[1.0 / step, 0.0, -half0 / step], [0.0, 1.0 / step, -half0 / step]])
    return cv2.warpAffine(grid, matrix, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _upsample_poly(grid: np.ndarray, *, step: int, half0: int, shape: tuple[int, int], order: int, block: int) -> np.ndarray:
    """Per block, a least-squares polynomial (order 1: plane, 2: quadric) over block×block neighbours."""
    height, width = shape
    r = block // 2
    offsets = np.arange(-r, r + 1, dtype=np.float64)
    gv, gu = np.meshgrid(offsets, offsets, indexing="ij")
    gu, gv = gu.ravel(), gv.ravel()
    if order == 1:
        design = np.stack([np.ones_like(gu), gu, gv], axis=1)
    else:
        design = np.stack([np.ones_like(gu), gu, gv, gu * gu, gu * gv, gv * gv], axis=1)
    pinv = np.linalg.pinv(design)  # coefficients = pinv @ neighbourhood values (a fixed filter)
    coefs = [cv2.filter2D(grid, cv2.CV_32F, row.reshape(block, block).astype(np.float32), borderType=cv2.BORDER_REPLICATE)
             for row in pinv]
    ys = np.arange(height)
    xs = np.arange(width)
    by = np.clip((ys - half0 + step // 2) // step, 0, grid.shape[0] - 1)
    bx = np.clip((xs - half0 + step // 2) // step, 0, grid.shape[1] - 1)
    v = ((ys - (half0 + by * step)) / step).astype(np.float32)[:, None]
    u = ((xs - (half0 + bx * step)) / step).astype(np.float32)[None, :]
    pick = [c[by][:, bx] for c in coefs]
    out = pick[0] + pick[1] * u + pick[2] * v
    if order == 2:
        out = out + pick[3] * u * u + pick[4] * u * v + pick[5] * v * v
    return out.astype(np.float32)


@njit(cache=True)
def _refine_discontinuities(left, right, edges, grid, dense, step, half0, radius, threshold, absd, hsum, best, out):
    """Where the interpolation blends different depths, give each pixel the corner disparity that matches best.

    The bilinear cell between four block centres spans a depth discontinuity when its corner
    disparities differ by more than ``threshold`` px: interpolating there blends foreground and
    background. For each pixel of such a cell, each distinct (0.5 px apart) corner disparity is
    scored by the SAD of a (2·radius+1)² window (running box sums over the cell, so the cost
    per pixel barely depends on the radius; pixels outside the image count 0 for every
    candidate alike, outside the right view 255) and the best one is kept. Elsewhere ``dense``
    is copied. ``absd``, ``hsum``, ``best`` (int32) are workspaces of at least
    (2·step + 2·radius) rows and columns plus the grid's remainder.
    Returns the number of cells refined.
    """
    height, width = left.shape
    nby, nbx = grid.shape
    out[:, :] = dense
    cands = np.empty(4, np.float32)
    refined = 0
    side = 2 * radius + 1
    for j in range(-1, nby):
        ja = max(j, 0); jb = min(j + 1, nby - 1)
        y0 = 0 if j < 0 else half0 + j * step
        y1 = height - 1 if j + 1 >= nby else half0 + (j + 1) * step - 1
        if y1 < y0:
            continue
        ny = y1 - y0 + 1
        for i in range(-1, nbx):
            ia = max(i, 0); ib = min(i + 1, nbx - 1)
            x0 = 0 if i < 0 else half0 + i * step
            x1 = width - 1 if i + 1 >= nbx else half0 + (i + 1) * step - 1
            if x1 < x0:
                continue
            nx = x1 - x0 + 1
            v00 = grid[ja, ia]; v01 = grid[ja, ib]; v10 = grid[jb, ia]; v11 = grid[jb, ib]
            lo = min(min(v00, v01), min(v10, v11)); hi = max(max(v00, v01), max(v10, v11))
            if hi - lo <= threshold:
                continue
            found = False  # a depth edge shows as an intensity edge: without one, a smooth blend
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    if edges[y, x] != 0:
                        found = True
                        break
                if found:
                    break
            if not found:
                continue
            n = 0
            for v in (v00, v01, v10, v11):
                dup = False
                for k in range(n):
                    if abs(cands[k] - v) < 0.5:
                        dup = True
                if not dup:
                    cands[n] = v
                    n += 1
            refined += 1
            rows = ny + 2 * radius
            cols = nx + 2 * radius
            xa = x0 - radius
            ya = y0 - radius
            c_in0 = max(0, -xa)
            c_in1 = min(cols, width - xa)
            r_in0 = max(0, -ya)
            r_in1 = min(rows, height - ya)
            border = r_in0 > 0 or r_in1 < rows or c_in0 > 0 or c_in1 < cols  # window leaves the image
            for k in range(n):
                shift = int(cands[k] + 0.5)
                c_r0 = min(max(c_in0, shift - xa), c_in1)  # first column the right view sees
                if border or c_r0 > c_in0:
                    for r in range(rows):
                        for c in range(cols):
                            absd[r, c] = 0
                for r in range(r_in0, r_in1):
                    yy = ya + r
                    for c in range(c_in0, c_r0):
                        absd[r, c] = 255
                    lrow = left[yy]
                    rrow = right[yy]
                    off = np.uint64(xa + c_r0)  # unsigned: no negative-index wraparound test
                    offr = np.uint64(xa + c_r0 - shift)
                    for c in range(c_in1 - c_r0):
                        a = lrow[off + np.uint64(c)]
                        b = rrow[offr + np.uint64(c)]
                        absd[r, c_r0 + c] = max(a, b) - min(a, b)
                # |L - R(x - shift)| is in absd (0 outside the image, 255 outside the right view);
                # vertical sums over side rows, incrementally down the cell
                for c in range(cols):
                    t = 0
                    for q in range(side):
                        t += absd[q, c]
                    hsum[0, c] = t
                for y in range(1, ny):
                    for c in range(cols):
                        hsum[y, c] = hsum[y - 1, c] + absd[y + side - 1, c] - absd[y - 1, c]
                value = cands[k]
                first = k == 0
                for y in range(ny):  # horizontal running sums, best candidate so far
                    t = 0
                    for q in range(side - 1):
                        t += hsum[y, q]
                    for c in range(nx):
                        t += hsum[y, c + side - 1]
                        better = first or t < best[y, c]
                        if better:
                            best[y, c] = t
                            out[y0 + y, x0 + c] = value
                        t -= hsum[y, c]
    return refined


def measured_mask(grid: np.ndarray, *, step: int, half: int, shape: tuple[int, int]) -> np.ndarray:
    """Pixels whose disparity comes from a matched block, not from the interpolation's filling.

    Parameters
    ----------
    grid : numpy.ndarray
        The block grid (nby × nbx, px), NaN (or ≤ 0) where the block was not matched: the
        ``blocks`` or ``filtered`` stage of `cbma_stages` (the median keeps NaN blocks NaN).
    step : int
        Block pitch, px; block (by, bx) is centred at (half + by·step, half + bx·step).
    half : int
        Offset of the first block centre, px (``(step - 1) // 2`` in CBMA).
    shape : tuple of int
        (H, W) of the disparity map.

    Returns
    -------
    numpy.ndarray
        bool H×W: True inside the step×step cell (rows/columns k·step .. k·step + step - 1) of a
        matched block. Pixels past the last cell (the right and bottom remainder, fewer than
        ``step`` px, which the dense map extrapolates) are False.
    """
    grid = np.asarray(grid)
    if grid.ndim != 2:
        raise ValueError(f"grid must be a 2-D block grid, got shape {grid.shape}")
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"step must be a positive integer (px), got {step!r}")
    height, width = (int(n) for n in shape)
    nby, nbx = grid.shape
    if nby * step > height or nbx * step > width:
        raise ValueError(f"a {nbx}×{nby} block grid at step {step} px does not fit a {width}×{height} map")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(grid) & (grid > 0)
    mask = np.zeros((height, width), bool)
    mask[: nby * step, : nbx * step] = np.repeat(np.repeat(valid, step, axis=0), step, axis=1)
    return mask


# --------------------------------------------------------------------------------------------
# CBMA driver


class _Workspace(threading.local):
    """Per-thread buffers reused between calls of the same size (no per-frame allocation)."""

    def __init__(self) -> None:
        self.key = None

    def get(self, height: int, width: int, ndisp: int, nby: int, nbx: int, wide: bool):
        key = (height, width, ndisp, nby, nbx, wide)
        if key != self.key:
            self.right_rev = np.zeros((height, width + ndisp + 4), np.uint8)  # zero tail: d beyond x
            cost_dtype = np.uint32 if wide else np.uint16
            self.cost = np.empty(ndisp, cost_dtype)
            self.cost_r = np.empty(ndisp, cost_dtype)
            self.grid = np.empty((nby, nbx), np.float32)
            self.refine_key = None
            self.up_key = None
            self.key = key
        return self

    def upsample_buffers(self, up_height: int, up_width: int):
        """The block-grid upsampling's buffers: the resized grid and the full-size map."""
        height, width = self.key[:2]
        if getattr(self, "up_key", None) != (up_height, up_width):
            self.up = np.empty((up_height, up_width), np.float32)
            self.full = np.empty((height, width), np.float32)
            self.up_key = (up_height, up_width)
        return self.up, self.full

    def refine_buffers(self, step: int, radius: int):
        """Integral-image and best-cost buffers of the refinement (a cell plus margins)."""
        height, width, _, nby, nbx, _ = self.key
        key = (step, radius)
        if key != self.refine_key:
            # a cell spans step px, the last row/column of cells also takes the remainder
            side = 2 * step + 2 * radius + 2
            shape = (side + height - nby * step + 2 * radius + 2, side + width - nbx * step)
            self.absd = np.empty(shape, np.int32)
            self.hsum = np.empty(shape, np.int32)
            self.best = np.empty(shape, np.int32)
            self.refine_key = key
        return self.absd, self.hsum, self.best


_WORKSPACE = _Workspace()


def _check_options(method: str, options: dict) -> dict:
    known = dict(CBMA_DEFAULTS, step=None)
    if method == "cbma-adaptive":
        # edge_fraction: Canny edge pixels per block pixel that make an "edge region" block
        # (None: the frame's mean density)
        known.update(small_window=None, large_window=None, edge_fraction=0.08)
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"unknown option(s) for {method}: {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    merged = {**known, **options}
    if not isinstance(merged["subpixel"], (str, bool)) or merged["subpixel"] not in SUBPIXEL:
        raise ValueError(f"subpixel must be one of 'equiangular', 'parabola', 'none', got {merged['subpixel']!r}")
    if merged["interpolation"] not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, got {merged['interpolation']!r}")
    for name in ("min_edges", "median", "poly_block", "refine_radius"):
        value = merged[name]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    if merged["median"] > 1 and merged["median"] % 2 == 0:
        raise ValueError(f"median must be odd (blocks), got {merged['median']}")
    if not isinstance(merged["fill"], (bool, np.bool_)):
        raise ValueError(f"fill must be True or False, got {merged['fill']!r}")
    if merged["poly_block"] < 3 or merged["poly_block"] % 2 == 0:
        raise ValueError(f"poly_block must be an odd integer ≥ 3 (blocks), got {merged['poly_block']}")
    if not merged["uniqueness"] >= 0:
        raise ValueError(f"uniqueness must be ≥ 0 %, got {merged['uniqueness']!r}")
    return merged


def cbma_stages(left: np.ndarray, right: np.ndarray, *, max_disparity: int = 64, window: int = 13,
                adaptive: bool = False, keep: bool = True, timings: dict | None = None, **options) -> dict:
    """Run CBMA on validated grey views and return every stage (for tests and the benchmark).

    Returns a dict: ``edges`` (uint8 H×W), ``blocks`` (float32 block grid, NaN invalid, px),
    ``filtered`` (after the median), ``disparity`` (float32 H×W, px, NaN where nothing can be
    inferred; with ``fill=False`` NaN outside matched blocks' cells), ``measured`` (bool H×W,
    `measured_mask`: pixels in the cell of a matched block), ``step``, ``half`` (block centre
    offset, px). ``keep=False``: only ``disparity`` (the fast path of `disparity`). ``timings``: a dict that receives the CPU time
    (s, this thread) of the stages ``canny``, ``sad``, ``interpolation`` (median, fill,
    bilinear/polynomial) and ``refine``.
    """
    clock = time.thread_time if timings is not None else None
    if clock:
        t0 = clock()
    opts = _check_options("cbma-adaptive" if adaptive else "cbma", options)
    height, width = left.shape
    step = window if opts["step"] is None else opts["step"]
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or not 1 <= step <= window:
        raise ValueError(f"step must be an integer in 1..window ({window}), got {step!r}")
    half0 = (step - 1) // 2
    nby = (height - 2 * half0 - 1) // step + 1
    nbx = (width - 2 * half0 - 1) // step + 1

    if not opts["sigma"] > 0:
        raise ValueError(f"sigma must be > 0 px, got {opts['sigma']!r}")
    if not 0 < opts["t_high"] < 1:
        raise ValueError(f"t_high must be a fraction in (0, 1), got {opts['t_high']!r}")
    edges = _canny_into(left, float(opts["sigma"]), float(opts["t_high"]))
    if clock:
        t1 = clock()
        timings["canny"] = t1 - t0

    if adaptive:
        # defaults chosen on the 11 Middlebury scenes (mean bad > 1 px: (11, 19) 9.75 %,
        # (9, 17) 10.7 %, (7, 27) 11.9 % at window 13)
        small = opts["small_window"] or max(3, window - 2)
        large = opts["large_window"] or window + 6
        for name, value in (("small_window", small), ("large_window", large)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 3 or value % 2 == 0:
                raise ValueError(f"{name} must be an odd integer ≥ 3, got {value!r}")
        # edge density of each step×step block picks its window
        crop = edges[: nby * step, : nbx * step].reshape(nby, step, nbx, step)
        density = (crop != 0).mean(axis=(1, 3))
        threshold = density.mean() if opts["edge_fraction"] is None else opts["edge_fraction"]
        half_of = np.where(density >= threshold, small // 2, large // 2).astype(np.int32)
        widest = max(small, large)
        min_edges = 0
    else:
        half_of = np.full((nby, nbx), window // 2, np.int32)
        widest = window
        min_edges = int(opts["min_edges"])

    wide = widest * widest * 255 > 65535
    ws = _WORKSPACE.get(height, width, max_disparity, nby, nbx, wide)
    cv2.flip(right, 1, dst=ws.right_rev[:, :width])  # mirrored: the SAD loop over d reads forward
    _cbma_blocks(left, ws.right_rev, right, edges, half_of, step, max_disparity, min_edges,
                 float(opts["uniqueness"]), SUBPIXEL[opts["subpixel"]], bool(opts["lr_check"]),
                 float(opts["lr_tolerance"]), ws.cost, ws.cost_r, ws.grid)
    blocks = ws.grid
    if clock:
        t2 = clock()
        timings["sad"] = t2 - t1
    if opts["median"] > 1:
        filtered = np.empty_like(blocks)
        _median_grid(blocks, opts["median"] // 2, float(opts["median_threshold"]), filtered)
    else:
        filtered = blocks
    dense_grid = filtered.copy()
    if not _fill_grid(dense_grid):
        result = np.full((height, width), np.nan, np.float32)
    elif opts["interpolation"] == "linear":
        result = _upsample_linear(dense_grid, step=step, half0=half0, shape=(height, width), ws=ws)
    else:
        order = 1 if opts["interpolation"] == "poly1" else 2
        result = _upsample_poly(dense_grid, step=step, half0=half0, shape=(height, width), order=order,
                                block=opts["poly_block"])
    interpolated = result
    if clock:
        t3 = clock()
        timings["interpolation"] = t3 - t2
    if opts["refine"] and not np.isnan(result[0, 0]):
        radius = int(opts["refine_radius"])
        absd, hsum, best = ws.refine_buffers(step, radius)
        result = np.empty_like(interpolated)
        _refine_discontinuities(left, right, edges, dense_grid, interpolated, step, half0, radius,
                                float(opts["refine_threshold"]), absd, hsum, best, result)
    elif result is getattr(ws, "full", None):
        result = result.copy()  # the workspace buffer is reused by the next call
        interpolated = result
    if clock:
        timings["refine"] = clock() - t3
    measured = None
    if keep or not opts["fill"]:
        measured = measured_mask(filtered, step=step, half=half0, shape=(height, width))
    if not opts["fill"]:
        sparse = np.full((height, width), np.nan, np.float32)  # a new array: the buffers stay intact
        cv2.copyTo(result, measured.view(np.uint8), sparse)  # 3x faster than np.where here
        result = sparse
    if not keep:
        return dict(disparity=result)
    if interpolated is getattr(ws, "full", None):
        interpolated = interpolated.copy()
    return dict(edges=edges.copy(), blocks=blocks.copy(), filtered=filtered.copy(), grid=dense_grid,
                interpolated=interpolated, disparity=result, measured=measured, step=step, half=half0)


def warm_up() -> None:
    """Load (or, on a fresh install, compile: ~20 s) every CBMA kernel now, not on the first frame.

    numba's ``cache=True`` keeps the compiled code on disk, so after the first run on a
    machine this takes well under a second. Both SAD cost widths (uint16 for windows up to 15,
    uint32 above) and the adaptive path are exercised.
    """
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (64, 112), dtype=np.uint8), (3, 3), 0)
    left, right = base[:, :96], base[:, 4:100]
    for window in (13, 17):
        disparity(left, right, method="cbma", max_disparity=16, window=window, lr_check=True)
    disparity(left, right, method="cbma-adaptive", max_disparity=16, window=13)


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
        Method-specific options. cbma / cbma-adaptive: ``sigma`` (px, 1.0), ``t_high``
        (fraction of the largest gradient, 0.02), ``step`` (px, = window), ``min_edges`` (1),
        ``uniqueness`` (%, 10), ``lr_check`` (False), ``lr_tolerance`` (px, 1), ``subpixel``
        ("equiangular" | "parabola" | "none"), ``median`` (blocks, 3), ``interpolation`` ("linear" | "poly1" | "poly2"),
        ``poly_block`` (3), ``refine`` (True), ``refine_radius`` (px, 2),
        ``refine_threshold`` (px, 2), ``median_threshold`` (px, 4), ``fill`` (True: dense;
        False: NaN outside the cells of matched blocks, see `measured_mask`); cbma-adaptive also
        ``small_window`` (window - 2), ``large_window`` (window + 6), ``edge_fraction`` (0.08 of
        a block's pixels on Canny edges picks the small window; None: the frame's mean). bm / sgbm: OpenCV's own parameters.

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
    stages = cbma_stages(left_grey, right_grey, max_disparity=int(max_disparity), window=int(window),
                         adaptive=method == "cbma-adaptive", keep=False, **options)
    return stages["disparity"]
