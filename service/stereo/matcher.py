"""Disparity of a rectified stereo pair: CBMA (Canny + block SAD) and the OpenCV baselines.

Pure functions on arrays: nothing here opens a device or a file. This module is the matcher's
interface (`disparity`, `cbma_stages`, `validate_pair`) and CBMA's driver; the stages live beside
it: `service.stereo.prefilters` (Canny, the cost views), `service.stereo.sad_kernels` (block SAD),
`service.stereo.interpolation` (block grid to pixels, `measured_mask`),
`service.stereo.refine_kernels` (the discontinuity refinement), `service.stereo.kernels` (the other
numba kernels), `service.stereo.baselines` (StereoBM / SGBM) and
`service.stereo.rows` (the rectification drift watch, `row_misalignment`).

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
field of `cbma_stages`' `CbmaResult`, or `measured_mask`) keeps only the step×step cells of
matched blocks, the rest NaN: a ROI with no matched block then measures nothing instead of its
neighbours' values (e.g. a board nearer than the rig can see, or an untextured wall).

``cbma-adaptive`` (Wang, Jia & Feng) lets the Canny map choose the window per block: a small one
where edges are dense, a large one in low texture; every block is matched.

Where the interpolation blends blocks of different depth (a cell whose four block centres
differ by more than 2 px and holds a Canny edge), each pixel takes the corner disparity whose
5×5 SAD is lowest (``refine``): block matching's resolution is a block, discontinuities need a
pixel.

The kernels are compiled by numba (``cache=True``), single-threaded (their measurements against
whole-image OpenCV operations and cv2.Canny: bench/README.md). The machine code is cached on disk:
a fresh install compiles once, later imports load it; `warm_up` does that before the first frame.
"""

from __future__ import annotations

import functools
import threading
import time
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from service.stereo import fused
from service.stereo.baselines import disparity_bm, disparity_sgbm
from service.stereo.fused_kernels import _one_grey_level
from service.stereo.interpolation import LazyMap, _upsample_linear, _upsample_poly, measured_mask
from service.stereo.kernels import _fill_grid, _median_grid
from service.stereo.prefilters import COSTS, _canny_into, _cost_views
from service.stereo.refine_kernels import _refine_discontinuities
from service.stereo.sad_kernels import D_CHUNK, _cbma_blocks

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
    near_check=True,  # look up to 2·max_disparity for blocks nearer than the range (too close)
    cost="xsobel",  # "xsobel" (StereoBM's prefilter) | "rank" (7×7 rank transform) | "sad" (the paper's)
)
# A block's best cost above this fraction of its curve's mean is not clearly a match: look past
# the range for a lower one (too close). True matches on the 14 shared scenes have a median ratio
# of 0.29, random minima of targets beyond the range 0.7, but some as low as 0.11 (boards at
# 20-28 cm before a 30 cm range, bench/README.md): the look is taken below the median too.
NEAR_CHECK_RATIO = 0.15
CLEAR_MATCH_RATIO = 0.5  # a cost this far below the curve's mean is a match (~90 % of true ones, ~1 % of random minima)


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


def validate_pair(
    left: np.ndarray, right: np.ndarray, *, max_disparity: int, window: int
) -> tuple[np.ndarray, np.ndarray]:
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
    if _one_grey_level(left_grey):  # cv2.minMaxLoc's low == high, stopping at the first other level
        warnings.warn("left image is blank (one grey level): no disparity can be found", RuntimeWarning, stacklevel=3)
    return np.ascontiguousarray(left_grey), np.ascontiguousarray(right_grey)


# --------------------------------------------------------------------------------------------
# CBMA driver


@dataclass(frozen=True, slots=True)
class CbmaResult:
    """What one CBMA run gives (`cbma_stages`): the map, its block layout and every stage.

    Disparities are float32 px (left x minus right x). Block (by, bx) of the nby × nbx grids is
    centred at pixel (``half`` + bx·``step``, ``half`` + by·``step``) and was matched on its
    ``step`` × ``step`` cell. With ``keep=False`` the stage fields but ``filtered`` are None.

    Attributes
    ----------
    disparity : numpy.ndarray
        H×W, the final map: NaN where nothing can be inferred (with ``fill=False`` also outside
        matched blocks' cells), +inf in the cells of too-close blocks.
    near : numpy.ndarray
        bool nby × nbx: blocks whose match lies past the search range (too close).
    step : int
        Block pitch, px.
    half : int
        Offset of the first block centre, px (``(step - 1) // 2``).
    edges : numpy.ndarray or None
        uint8 H×W Canny edge map of the left view, 255 on edges.
    blocks : numpy.ndarray or None
        nby × nbx block disparities, px, NaN where not matched (too-close blocks included).
    filtered : numpy.ndarray or None
        ``blocks`` after the median filter over the grid (a NaN block stays NaN): the measured
        values (`measured_mask`, `service.stereo.rows.row_misalignment`).
    grid : numpy.ndarray or None
        ``filtered`` with every NaN block filled from its neighbours: what the interpolation reads.
    interpolated : numpy.ndarray or None
        H×W map interpolated from ``grid``, before the discontinuity refinement.
    measured : numpy.ndarray or None
        bool H×W: pixels in the cell of a matched block (`measured_mask` of ``filtered``).
    """

    disparity: np.ndarray
    near: np.ndarray
    step: int
    half: int
    edges: np.ndarray | None = None
    blocks: np.ndarray | None = None
    filtered: np.ndarray | None = None
    grid: np.ndarray | None = None
    interpolated: np.ndarray | None = None
    measured: np.ndarray | None = None
    later: LazyMap | None = None  # ``lazy``: makes ``disparity`` (the same map) when called


class _Workspace(threading.local):
    """Per-thread buffers reused between calls of the same size (no per-frame allocation)."""

    def __init__(self) -> None:
        self.key = None

    def get(self, height: int, width: int, ndisp: int, nby: int, nbx: int, wide: bool, beyond: int = 0):
        key = (height, width, ndisp, nby, nbx, wide, beyond)
        if key != self.key:
            reach = max(ndisp, beyond)
            # zero tail: d beyond x; D_CHUNK spare columns and costs: the kernels' loops over d in whole chunks
            self.right_rev = np.zeros((height, width + reach + 4 + D_CHUNK), np.uint8)
            cost_dtype = np.uint32 if wide else np.uint16
            self.cost = np.empty(reach + D_CHUNK, cost_dtype)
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
        """The refinement's flat buffers over one cell plus margins (absd, vsum, cost, best, choice)."""
        height, width, _, nby, nbx = self.key[:5]
        key = (step, radius)
        if key != self.refine_key:
            # a cell spans step px, the last row/column of cells also takes the remainder
            side = 2 * step + 2 * radius + 2
            size = (side + height - nby * step) * (side + width - nbx * step)
            dtype = np.uint16 if (2 * radius + 1) ** 2 * 255 <= 65535 else np.uint32
            self.refine = tuple(np.empty(size, dtype) for _ in range(4)) + (np.empty(size, np.uint8),)
            self.refine_key = key
        return self.refine


_WORKSPACE = _Workspace()


@functools.lru_cache(maxsize=16)
def _uniform_halves(nby: int, nbx: int, half: int) -> np.ndarray:
    """The half window of every block when all are alike (read-only: shared between calls)."""
    halves = np.full((nby, nbx), half, np.int32)
    halves.flags.writeable = False
    return halves


_CHECKED: dict = {}  # (method, options) -> merged options: the checks cost ~20 µs a frame


def _check_options(method: str, options: dict) -> dict:
    """The options merged over the defaults, checked (a ValueError names a bad one); do not modify."""
    try:
        key = (method, tuple([(name, type(value), value) for name, value in options.items()]))  # a caller's order
        return _CHECKED[key]
    except TypeError:  # an unhashable value: checked, not remembered
        return _merge_options(method, options)
    except KeyError:
        merged = _merge_options(method, options)
        if len(_CHECKED) < 256:
            _CHECKED[key] = merged
        return merged


def _merge_options(method: str, options: dict) -> dict:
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
    if merged["cost"] not in COSTS:
        raise ValueError(f"cost must be one of {', '.join(COSTS)}, got {merged['cost']!r}")
    if merged["interpolation"] not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, got {merged['interpolation']!r}")
    for name in ("min_edges", "median", "poly_block", "refine_radius"):
        value = merged[name]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    if merged["median"] > 1 and merged["median"] % 2 == 0:
        raise ValueError(f"median must be odd (blocks), got {merged['median']}")
    if not isinstance(merged["near_check"], (bool, np.bool_)):
        raise ValueError(f"near_check must be True or False, got {merged['near_check']!r}")
    if not isinstance(merged["fill"], (bool, np.bool_)):
        raise ValueError(f"fill must be True or False, got {merged['fill']!r}")
    if merged["poly_block"] < 3 or merged["poly_block"] % 2 == 0:
        raise ValueError(f"poly_block must be an odd integer ≥ 3 (blocks), got {merged['poly_block']}")
    if not merged["uniqueness"] >= 0:
        raise ValueError(f"uniqueness must be ≥ 0 %, got {merged['uniqueness']!r}")
    return merged


def cbma_stages(
    left: np.ndarray,
    right: np.ndarray,
    *,
    max_disparity: int = 64,
    window: int = 13,
    adaptive: bool = False,
    keep: bool = True,
    timings: dict | None = None,
    temporal=None,
    lazy: bool = False,
    **options,
) -> CbmaResult:
    """Run CBMA on validated grey views and return every stage (the daemon, tests, the benchmark).

    Parameters
    ----------
    left, right : numpy.ndarray
        Grey uint8 H×W views as `validate_pair` returns them.
    max_disparity, window : int
        As in `disparity`.
    adaptive : bool
        ``cbma-adaptive``: the Canny map picks each block's window.
    keep : bool
        False: only the map, the too-close blocks, the layout and ``filtered`` (the daemon's fast
        path); the other stages are None.
    temporal : service.stereo.temporal.TemporalState, optional
        A stream's previous pair: blocks are searched near their previous disparities where
        nothing changed (temporal CBMA; not with ``lr_check``). None: the single-pair matcher.
    lazy : bool
        With ``keep=False``: ``disparity`` is None and ``later()`` makes the map when something
        reads it (the daemon: most pairs' outputs read only the block grid).
    timings : dict, optional
        Receives the CPU time (s, this thread) of the stages ``canny``, ``cost`` (the views'
        transform), ``sad``, ``interpolation`` (median, fill, bilinear/polynomial) and ``refine``.
    **options
        The CBMA options of `disparity`.

    Returns
    -------
    CbmaResult
        The final map, the too-close blocks, the block layout and (``keep``) every stage.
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
    fast = not adaptive and temporal is None and fused.applies(opts, left.shape)  # one pass: service.stereo.fused
    edges = None if fast else _canny_into(left, float(opts["sigma"]), float(opts["t_high"]))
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
        half_of = _uniform_halves(nby, nbx, window // 2)
        widest = window
        min_edges = int(opts["min_edges"])

    wide = widest * widest * 255 > 65535
    # too-close look past the range: up to twice it (a target down to half the minimum range)
    beyond = min(2 * max_disparity, width - 1) if opts["near_check"] else 0
    ws = _WORKSPACE.get(height, width, max_disparity, nby, nbx, wide, beyond)
    grey = (left, right)
    if fast:  # Canny, the views, the SAD, the too-close blocks and the median in one compiled call
        args = (ws, half_of, step, max_disparity, min_edges, SUBPIXEL[opts["subpixel"]], beyond, NEAR_CHECK_RATIO)
        left, right, edges, near, filtered = fused.match(left, right, opts, *args, CLEAR_MATCH_RATIO, timings)
        blocks, t2 = ws.grid, clock() if clock else 0.0
    else:
        left, right = _cost_views(left, right, opts["cost"])
        if clock:
            t_cost = clock()
            timings["cost"] = t_cost - t1
            t1 = t_cost
        cv2.flip(right, 1, dst=ws.right_rev[:, :width])  # mirrored: the SAD loop over d reads forward

        def full_search(halves: np.ndarray, out: np.ndarray) -> None:
            _cbma_blocks(
                left,
                ws.right_rev,
                right,
                edges,
                halves,
                step,
                max_disparity,
                min_edges,
                float(opts["uniqueness"]),
                SUBPIXEL[opts["subpixel"]],
                bool(opts["lr_check"]),
                float(opts["lr_tolerance"]),
                opts["cost"] != "sad",
                beyond,
                NEAR_CHECK_RATIO,
                CLEAR_MATCH_RATIO,
                ws.cost,
                ws.cost_r,
                out,
            )

        if temporal is None or opts["lr_check"]:
            full_search(half_of, ws.grid)
        else:  # near the previous pair's disparities where nothing changed (service.stereo.temporal)
            temporal.match(
                grey,
                (left, right),
                ws.right_rev,
                half_of,
                step,
                max_disparity,
                full_search,
                edges=edges,
                min_edges=min_edges,
                uniqueness=float(opts["uniqueness"]),
                subpixel=SUBPIXEL[opts["subpixel"]],
                narrow=opts["cost"] != "sad",
                cost=ws.cost,
                out=ws.grid,
            )
        near = ws.grid == np.inf  # blocks whose cost still falls at the last disparity (np.isposinf: 4 us more)
        blocks = ws.grid
        if near.any():
            blocks[near] = np.nan
        if clock:
            t2 = clock()
            timings["sad"] = t2 - t1
        if opts["median"] > 1:
            filtered = np.empty_like(blocks)
            _median_grid(blocks, opts["median"] // 2, float(opts["median_threshold"]), filtered)
        else:
            filtered = blocks
    shape, views = (height, width), (left, right, edges)
    if lazy and not keep:  # the map only when read: own copies of what the refinement reads (buffers)
        views = tuple(v.copy() for v in views) if opts["refine"] else (None,) * 3
        own, key = filtered if filtered is not blocks else filtered.copy(), (height, width, *ws.key[2:])
        later = LazyMap(functools.partial(_dense_later, own, near, views, opts, step, half0, shape, key))
        return CbmaResult(disparity=None, near=near, step=step, half=half0, filtered=own, later=later)
    result, dense_grid, interpolated, measured = _dense_map(
        filtered, near, views, opts, step, half0, shape, ws, keep=keep, timings=timings, t2=t2 if clock else 0.0
    )
    if not keep:  # the measured block grid is small (and what the daemon reads besides the map)
        return CbmaResult(disparity=result, near=near, step=step, half=half0, filtered=filtered.copy())
    if interpolated is getattr(ws, "full", None):
        interpolated = interpolated.copy()
    return CbmaResult(
        disparity=result,
        near=near,
        step=step,
        half=half0,
        edges=edges.copy(),
        blocks=blocks.copy(),
        filtered=filtered.copy(),
        grid=dense_grid,
        interpolated=interpolated,
        measured=measured,
    )


def _dense_later(filtered, near, views, opts, step, half0, shape, key) -> np.ndarray:
    """`cbma_stages(lazy=True)`'s map, made when first read (in the reading thread's workspace)."""
    return _dense_map(filtered, near, views, opts, step, half0, shape, _WORKSPACE.get(*key))[0]


def _dense_map(filtered, near, views, opts, step, half0, shape, ws, *, keep=False, timings=None, t2=0.0):
    """The dense map from the median-filtered block grid: fill, interpolate, refine, too-close
    cells; returns (map, filled grid, the map before refinement, measured mask or None)."""
    height, width = shape
    left, right, edges = views
    clock = time.thread_time if timings is not None else None
    dense_grid = filtered.copy()
    if not _fill_grid(dense_grid):
        result = np.full((height, width), np.nan, np.float32)
    elif opts["interpolation"] == "linear":
        result = _upsample_linear(dense_grid, step=step, half0=half0, shape=(height, width), ws=ws)
    else:
        order = 1 if opts["interpolation"] == "poly1" else 2
        result = _upsample_poly(
            dense_grid, step=step, half0=half0, shape=(height, width), order=order, block=opts["poly_block"]
        )
    interpolated = result
    if clock:
        t3 = clock()
        timings["interpolation"] = t3 - t2
    if opts["refine"] and not np.isnan(result[0, 0]):
        radius = int(opts["refine_radius"])
        result = np.empty(interpolated.shape, np.float32)  # C order: the kernel reads it flat
        _refine_discontinuities(
            left,
            right,
            edges,
            dense_grid,
            interpolated,
            step,
            half0,
            radius,
            float(opts["refine_threshold"]),
            *ws.refine_buffers(step, radius),
            result,
        )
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
    for by, bx in zip(*np.nonzero(near)):  # too close: +inf in the blocks' cells, whatever the filling put there
        result[by * step : (by + 1) * step, bx * step : (bx + 1) * step] = np.inf
    return result, dense_grid, interpolated, measured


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
    disparity(left, right, method="cbma", max_disparity=16, window=13)  # the fused path (service.stereo.fused)
    disparity(left, right, method="cbma-adaptive", max_disparity=16, window=13)


def disparity(
    left: np.ndarray, right: np.ndarray, *, method: str = "cbma", max_disparity: int = 64, window: int = 13, **options
) -> np.ndarray:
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
        False: NaN outside the cells of matched blocks, see `measured_mask`), ``cost`` ("xsobel":
        StereoBM's x-Sobel prefilter, blind to an exposure offset; "rank"; "sad": the paper's plain
        SAD), ``near_check`` (True: blocks whose minimum is not clearly a match look up to
        2·max_disparity for a nearer one); cbma-adaptive also
        ``small_window`` (window - 2), ``large_window`` (window + 6), ``edge_fraction`` (0.08 of
        a block's pixels on Canny edges picks the small window; None: the frame's mean). bm / sgbm:
        OpenCV's own parameters.

    Returns
    -------
    numpy.ndarray
        float32, H×W, disparity in pixels (left x minus right x), NaN where invalid; for CBMA
        +inf where too close (the match lies past the search: nearer than ``max_disparity - 2``
        reaches, so the last disparity searched is never reported).
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    left_grey, right_grey = validate_pair(left, right, max_disparity=max_disparity, window=window)
    if method == "bm":
        return disparity_bm(left_grey, right_grey, max_disparity=max_disparity, window=window, **options)
    if method == "sgbm":
        return disparity_sgbm(left_grey, right_grey, max_disparity=max_disparity, window=window, **options)
    stages = cbma_stages(
        left_grey,
        right_grey,
        max_disparity=int(max_disparity),
        window=int(window),
        adaptive=method == "cbma-adaptive",
        keep=False,
        **options,
    )
    return stages.disparity
