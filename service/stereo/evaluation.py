"""Stereo evaluation against ground truth: scene loading and the Middlebury metrics.

A scene folder holds ``left.png``, ``right.png``, ``disp.png`` (or ``disp.npy``, float px with
NaN unknown), ``scene.toml`` (``gt_scale``: disparity px = stored value / gt_scale, 0 unknown;
``max_disparity``) and optionally ``nonocc.png`` (255 = non-occluded, the pixels evaluated).

Metrics follow Scharstein & Szeliski (IJCV 2002) and the CBMA paper's Tables 1-2: bad > 1 px
(% of evaluated pixels more than 1 px off, an invalid pixel counting as bad), and over the
valid evaluated pixels MAE, MSE, MAD (median absolute deviation of the error), plus density.
"""

from __future__ import annotations

import math
import time
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from service.stereo import matcher as stereo

ROOT = Path(__file__).resolve().parents[2]
SHARED_MIDDLEBURY = ROOT.parent / "shared" / "data" / "middlebury"
VENDORED_MIDDLEBURY = ROOT / "tests" / "data" / "middlebury"

BASELINES = ("bm", "sgbm")
SGBM_WINDOW = 5  # OpenCV's usual SGBM block (the shared data README's baseline)


@dataclass(frozen=True)
class Scene:
    """A rectified pair with ground truth (disparity of the left view, px)."""

    name: str
    left: np.ndarray  # H×W grey uint8
    right: np.ndarray
    truth: np.ndarray = field(repr=False)  # float32 H×W, px, NaN unknown
    mask: np.ndarray = field(repr=False)  # bool H×W: pixels evaluated (known truth ∩ non-occluded)
    max_disparity: int
    masked: bool  # True when a non-occlusion mask restricted the evaluation
    cite: str = ""
    bad_px: float = 1.0  # error threshold of the "bad" share: 1 px (Middlebury, ETH3D), 3 px (KITTI)


def _read_png(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    return image


def is_scene_dir(path: Path) -> bool:
    """True when ``path`` looks like a scene folder (has scene.toml and left.png)."""
    return (path / "scene.toml").is_file() and (path / "left.png").is_file()


def find_scenes(paths: Iterable[str | Path]) -> list[Path]:
    """Scene folders named by ``paths``; a folder of scene folders stands for all of them."""
    found: list[Path] = []
    for item in paths:
        path = Path(item)
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: no such scene folder")
        if is_scene_dir(path):
            found.append(path)
            continue
        children = sorted(child for child in path.iterdir() if child.is_dir() and is_scene_dir(child))
        if not children:
            raise ValueError(f"{path}: not a scene folder (needs scene.toml, left.png, right.png, disp.png|disp.npy)")
        found.extend(children)
    return found


def default_scene_dirs() -> list[Path]:
    """All scenes of ../shared/data/middlebury when present, else the vendored ones."""
    for root in (SHARED_MIDDLEBURY, VENDORED_MIDDLEBURY):
        if root.is_dir():
            scenes = sorted(child for child in root.iterdir() if child.is_dir() and is_scene_dir(child))
            if scenes:
                return scenes
    raise FileNotFoundError(f"no scenes in {SHARED_MIDDLEBURY} nor {VENDORED_MIDDLEBURY}")


def load_scene(path: str | Path) -> Scene:
    """Load one scene folder; `ValueError` / `FileNotFoundError` naming the file at fault."""
    folder = Path(path)
    toml_path = folder / "scene.toml"
    if not toml_path.is_file():
        raise FileNotFoundError(f"{toml_path}: no such file")
    try:
        meta = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{toml_path}: not valid TOML ({exc})") from None
    for key in ("gt_scale", "max_disparity"):
        if key not in meta:
            raise ValueError(f"{toml_path}: missing {key}")
    gt_scale = meta["gt_scale"]
    max_disparity = meta["max_disparity"]
    if isinstance(gt_scale, bool) or not isinstance(gt_scale, (int, float)) or not gt_scale > 0:
        raise ValueError(f"{toml_path}: gt_scale must be a positive number, got {gt_scale!r}")
    if isinstance(max_disparity, bool) or not isinstance(max_disparity, int) or max_disparity < 1:
        raise ValueError(f"{toml_path}: max_disparity must be a positive integer, got {max_disparity!r}")

    # grey as the reference figures were measured (libpng's conversion; the matchers are grey inside)
    left = _read_png(folder / "left.png", cv2.IMREAD_GRAYSCALE)
    right = _read_png(folder / "right.png", cv2.IMREAD_GRAYSCALE)
    if left.shape != right.shape:
        raise ValueError(
            f"{folder}: left.png is {left.shape[1]}x{left.shape[0]} but right.png is {right.shape[1]}x{right.shape[0]}"
        )

    npy = folder / "disp.npy"
    if npy.is_file():
        truth = np.load(npy, allow_pickle=False).astype(np.float32) / np.float32(gt_scale)
        truth_name = npy
    else:
        raw = _read_png(folder / "disp.png", cv2.IMREAD_UNCHANGED)
        if raw.ndim == 3:
            raw = raw[:, :, 0]
        truth = raw.astype(np.float32) / np.float32(gt_scale)
        truth[raw == 0] = np.nan
        truth_name = folder / "disp.png"
    if truth.shape != left.shape[:2]:
        raise ValueError(
            f"{truth_name}: ground truth is {truth.shape[1]}x{truth.shape[0]} "
            f"but the images are {left.shape[1]}x{left.shape[0]}"
        )

    mask = np.isfinite(truth)
    nonocc = folder / "nonocc.png"
    masked = nonocc.is_file()
    if masked:
        occ = _read_png(nonocc, cv2.IMREAD_GRAYSCALE)
        if occ.shape != truth.shape:
            raise ValueError(
                f"{nonocc}: mask is {occ.shape[1]}x{occ.shape[0]} but the images are {left.shape[1]}x{left.shape[0]}"
            )
        mask &= occ == 255
    if max_disparity >= left.shape[1]:
        raise ValueError(f"{toml_path}: max_disparity {max_disparity} is not below the width {left.shape[1]}")
    cite = str(meta.get("cite", ""))
    # KITTI's own metric counts errors over 3 px (its LiDAR truth is sparse and less exact)
    bad_px = meta.get("bad_px", 3.0 if "KITTI" in cite else 1.0)
    if isinstance(bad_px, bool) or not isinstance(bad_px, (int, float)) or not bad_px > 0:
        raise ValueError(f"{toml_path}: bad_px must be a positive number, got {bad_px!r}")
    return Scene(
        name=folder.name,
        left=left,
        right=right,
        truth=truth,
        mask=mask,
        max_disparity=int(max_disparity),
        masked=masked,
        cite=cite,
        bad_px=float(bad_px),
    )


def metrics(disparity: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None, *, bad_px: float = 1.0) -> dict:
    """Error of a disparity map against ground truth.

    Parameters
    ----------
    disparity : numpy.ndarray
        float H×W, px, NaN invalid.
    truth : numpy.ndarray
        float H×W, px, NaN unknown.
    mask : numpy.ndarray, optional
        bool H×W, the pixels to evaluate (default: every pixel with known truth).

    Returns
    -------
    dict
        ``bad1`` (% of evaluated pixels with error > ``bad_px`` (1 px) or invalid), ``mae`` (px), ``mse``
        (px²), ``mad`` (px, median absolute deviation of the signed error), ``density`` (% of
        evaluated pixels with a valid disparity), ``pixels`` (evaluated). MAE/MSE/MAD are over
        the valid evaluated pixels (NaN when there are none).
    """
    disparity = np.asarray(disparity)
    truth = np.asarray(truth)
    if disparity.shape != truth.shape:
        raise ValueError(f"disparity is {disparity.shape} but truth is {truth.shape}")
    evaluated = np.isfinite(truth)
    if mask is not None:
        if mask.shape != truth.shape:
            raise ValueError(f"mask is {mask.shape} but truth is {truth.shape}")
        evaluated &= mask.astype(bool)
    total = int(evaluated.sum())
    if total == 0:
        raise ValueError("no pixel to evaluate (ground truth unknown or masked everywhere)")
    d = disparity[evaluated].astype(np.float64)
    t = truth[evaluated].astype(np.float64)
    valid = np.isfinite(d)
    error = d[valid] - t[valid]
    bad = total - int(np.count_nonzero(np.abs(error) <= bad_px))
    if error.size:
        mae = float(np.mean(np.abs(error)))
        mse = float(np.mean(error * error))
        mad = float(np.median(np.abs(error - np.median(error))))
    else:
        mae = mse = mad = math.nan
    return dict(
        bad1=100.0 * bad / total, mae=mae, mse=mse, mad=mad, density=100.0 * int(valid.sum()) / total, pixels=total
    )


def search_range(scene: Scene, method: str) -> int:
    """Disparities a matcher searches on a scene: its stated bound, and for CBMA two more.

    CBMA reports a minimum at its last disparity as "too close" (the cost may still fall
    beyond), so it must search past the largest disparity it is to measure; OpenCV's matchers
    round their range up to a multiple of 16 anyway.
    """
    extra = 2 if method.startswith("cbma") else 0
    return min(scene.max_disparity + extra, scene.left.shape[1] - 1)


def run_matcher(scene: Scene, method: str, window: int, **options) -> tuple[np.ndarray, float]:
    """Disparity of a scene and the time it took (s)."""
    start = time.perf_counter()
    result = stereo.disparity(
        scene.left, scene.right, method=method, max_disparity=search_range(scene, method), window=window, **options
    )
    return result, time.perf_counter() - start


def effective_window(method: str, window: int) -> int:
    """The window a method really uses (StereoBM's smallest is 5)."""
    return max(5, window) if method == "bm" else window


def evaluate(
    scenes: Sequence[Scene],
    *,
    method: str = "cbma",
    windows: Sequence[int] = (13,),
    baselines: Sequence[str] = BASELINES,
    progress: Callable[[str, bool], None] | None = None,
) -> dict:
    """Evaluate ``method`` at each window, and the OpenCV baselines, on every scene in one run.

    StereoBM runs at each window like ``method``; SGBM at its usual 5 px block. Each matcher
    is called once untimed on the first scene (JIT warm-up, OpenCV's lazy init) before timing.
    ``progress(message, first)`` is called before each pair (``first``: first scene of a job).

    Returns
    -------
    dict
        ``rows``: one per (method, window): ``method``, ``window``, mean ``bad1``, ``mae``,
        ``mse``, ``mad``, ``density`` over the scenes, ``ms_per_pair`` (mean), and ``scenes``
        (per-scene metrics and ms); ``scenes``: the scene names with ``masked`` and ``cite``.
    """
    if not scenes:
        raise ValueError("no scene to evaluate")
    if method not in stereo.METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(stereo.METHODS)}")
    for window in windows:
        if isinstance(window, bool) or not isinstance(window, int) or window < 3 or window % 2 == 0:
            raise ValueError(f"windows must be odd integers ≥ 3, got {window!r}")
    jobs: list[tuple[str, int]] = [(method, w) for w in dict.fromkeys(effective_window(method, w) for w in windows)]
    if "bm" in baselines and method != "bm":
        jobs += [("bm", w) for w in dict.fromkeys(effective_window("bm", w) for w in windows)]
    if "sgbm" in baselines and method != "sgbm":
        jobs.append(("sgbm", SGBM_WINDOW))
    warmed: set[str] = set()
    rows = []
    for index, (name, window) in enumerate(jobs, start=1):
        if name not in warmed:
            run_matcher(scenes[0], name, window)
            warmed.add(name)
        per_scene = []
        for number, scene in enumerate(scenes):
            if progress is not None:
                progress(f"[{index}/{len(jobs)}] {name} window {window}: {scene.name}", number == 0)
            result, seconds = run_matcher(scene, name, window)
            entry = metrics(result, scene.truth, scene.mask, bad_px=scene.bad_px)
            entry.update(scene=scene.name, ms=1000.0 * seconds)
            per_scene.append(entry)
        row = dict(method=name, window=window)
        for key in ("bad1", "mae", "mse", "mad", "density"):
            row[key] = (
                float(np.nanmean([entry[key] for entry in per_scene]))
                if any(np.isfinite(entry[key]) for entry in per_scene)
                else math.nan
            )
        row["ms_per_pair"] = float(np.mean([entry["ms"] for entry in per_scene]))
        row["scenes"] = per_scene
        rows.append(row)
    return dict(
        rows=rows,
        scenes=[
            dict(
                name=s.name,
                masked=s.masked,
                cite=s.cite,
                size=[int(s.left.shape[1]), int(s.left.shape[0])],
                max_disparity=s.max_disparity,
            )
            for s in scenes
        ],
    )


def format_report(report: dict) -> str:
    """The evaluation as text: a summary table (like the paper's Tables 1-2) and bad > 1 px per scene."""
    lines = []
    names = [s["name"] for s in report["scenes"]]
    masked = sum(1 for s in report["scenes"] if s["masked"])
    lines.append(
        f"{len(names)} scene(s); bad > 1 px (KITTI: > 3 px, its own metric) "
        f"on non-occluded pixels for {masked} with a mask, "
        f"on all pixels with ground truth for the others; invalid counts as bad; "
        f"MAE/MSE/MAD over valid pixels; means over the scenes."
    )
    lines.append("")
    header = (
        f"{'method':<14} {'window':>6} {'bad>1px %':>10} {'MAE px':>8} {'MSE px²':>9} "
        f"{'MAD px':>7} {'density %':>10} {'ms/pair':>8}"
    )
    lines.append(header)
    lines.append("-" * len(header))
    for row in report["rows"]:
        lines.append(
            f"{row['method']:<14} {row['window']:>6} {row['bad1']:>10.2f} {row['mae']:>8.3f} "
            f"{row['mse']:>9.3f} {row['mad']:>7.3f} {row['density']:>10.1f} {row['ms_per_pair']:>8.2f}"
        )
    if len(names) > 1:
        lines.append("")
        lines.append("bad % per scene (> 1 px; KITTI > 3 px)")
        width = max(len(n) for n in names)
        labels = [f"{row['method']}({row['window']})" for row in report["rows"]]
        col = max(9, *(len(label) for label in labels))
        lines.append(f"{'scene':<{width}} " + " ".join(f"{label:>{col}}" for label in labels))
        for i, name in enumerate(names):
            lines.append(
                f"{name:<{width}} " + " ".join(f"{row['scenes'][i]['bad1']:>{col}.2f}" for row in report["rows"])
            )
        lines.append(f"{'mean':<{width}} " + " ".join(f"{row['bad1']:>{col}.2f}" for row in report["rows"]))
    return "\n".join(lines)
