"""CBMA's matching costs compared: accuracy as captured and with a second camera's exposure, and speed.

    .venv/bin/python -m bench.bench_costs [--seeds 3] [--speed-repeat 20]

Every scene of ../shared/data (11 Middlebury, ETH3D playground, KITTI 2012 and 2015; else the
vendored Tsukuba) is matched by StereoBM(13), StereoSGBM(5) and CBMA(13) with each cost
(``xsobel``, ``rank``, ``sad``): once as captured, then with the right view passed through
another camera (`service.sim.degrade.random_exposure`: gain 0.7–1.4, gamma 0.8–1.25, offset ±20,
vignetting 0–35 %, white balance 0.85–1.15 per channel; applied to the colour view, then grey),
``--seeds`` draws per scene, and through four fixed extremes (the gain × gamma corners, offset
∓20 with them). Bad pixels as in ``ranging evaluate``: > 1 px (KITTI > 3 px), invalid counts as
bad, on non-occluded pixels where a mask exists; CBMA searches two disparities past the scene's
bound (`evaluation.search_range`).

Speed: 320×240, 64 disparities, one thread, CPU time of the thread, best of 5 alternating
batches, each cost against StereoBM(13) in the same run, per scene and mean.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import zlib
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

from service.sim.degrade import Exposure, apply_exposure, random_exposure  # noqa: E402
from service.stereo import evaluation  # noqa: E402
from service.stereo import matcher as stereo  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
COSTS = ("xsobel", "rank", "sad")
EXTREMES = {  # (gain, gamma, offset): the corners of the ranges
    "dark": Exposure(gain=0.7, gamma=1.25, offset=-20.0, vignetting=0.3),
    "bright": Exposure(gain=1.4, gamma=0.8, offset=20.0, vignetting=0.3),
    "flat": Exposure(gain=0.7, gamma=0.8, offset=20.0, vignetting=0.3),
    "contrasty": Exposure(gain=1.4, gamma=1.25, offset=-20.0, vignetting=0.3),
}


def scene_dirs() -> list[Path]:
    """The shared scenes (Middlebury, then the camera-captured ones), else the vendored Tsukuba."""
    found = []
    for group in ("middlebury", "eth3d", "kitti"):
        root = SHARED / group
        if root.is_dir():
            found += sorted(p for p in root.iterdir() if evaluation.is_scene_dir(p))
    return found or evaluation.default_scene_dirs()


def right_colour(folder: Path) -> np.ndarray:
    image = cv2.imread(str(folder / "right.png"), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{folder / 'right.png'}: not a readable image")
    return image


def matchers() -> dict:
    out = {"StereoBM(13)": ("bm", 13, {}), "StereoSGBM(5)": ("sgbm", 5, {})}
    out.update({f"CBMA {cost}": ("cbma", 13, {"cost": cost}) for cost in COSTS})
    return out


def bad(scene, right: np.ndarray, method: str, window: int, options: dict) -> float:
    result = stereo.disparity(
        scene.left, right, method=method, max_disparity=evaluation.search_range(scene, method), window=window, **options
    )
    return evaluation.metrics(result, scene.truth, scene.mask, bad_px=scene.bad_px)["bad1"]


def accuracy(folders: list[Path], seeds: int) -> dict:
    """scene -> matcher -> {"captured", "exposure" (mean over seeds), each extreme}: bad %."""
    table = {}
    for folder in folders:
        print(f"  {folder.name} ...", file=sys.stderr, flush=True)
        scene = evaluation.load_scene(folder)
        colour = right_colour(folder)
        rng = np.random.default_rng(zlib.crc32(folder.name.encode()))
        draws = [random_exposure(rng) for _ in range(seeds)]
        views = {"captured": [scene.right]}
        views["exposure"] = [cv2.cvtColor(apply_exposure(colour, e), cv2.COLOR_BGR2GRAY) for e in draws]
        for name, exposure in EXTREMES.items():
            views[name] = [cv2.cvtColor(apply_exposure(colour, exposure), cv2.COLOR_BGR2GRAY)]
        table[folder.name] = {
            label: {cond: float(np.mean([bad(scene, r, *spec) for r in rights])) for cond, rights in views.items()}
            for label, spec in matchers().items()
        }
    return table


def speed(folders: list[Path], repeat: int, batches: int = 5) -> dict:
    """scene -> label -> ms per call (CPU time of the thread) at 320×240, 64 disparities."""
    out = {}
    for folder in folders:
        scene = evaluation.load_scene(folder)
        left = cv2.resize(scene.left, (320, 240), interpolation=cv2.INTER_AREA)
        right = cv2.resize(scene.right, (320, 240), interpolation=cv2.INTER_AREA)
        calls = {"StereoBM(13)": lambda: stereo.disparity(left, right, method="bm", max_disparity=64, window=13)}
        for cost in COSTS:
            calls[f"CBMA {cost}"] = lambda c=cost: stereo.disparity(left, right, max_disparity=64, window=13, cost=c)
        best = dict.fromkeys(calls, math.inf)
        for function in calls.values():
            function()
        for _ in range(batches):
            for name, function in calls.items():
                start = time.thread_time()
                for _ in range(repeat):
                    function()
                best[name] = min(best[name], (time.thread_time() - start) / repeat)
        out[folder.name] = {k: 1000.0 * v for k, v in best.items()}
    return out


def report(table: dict, times: dict) -> str:
    labels = list(matchers())
    conditions = ["captured", "exposure", *EXTREMES]
    lines = []
    names = list(table)
    middlebury = [n for n in names if (SHARED / "middlebury" / n).is_dir()] or names[:1]
    real = [n for n in names if n not in middlebury]
    width = max(len(n) for n in names) + 1
    for condition in conditions:
        lines.append(
            f"\nbad % ({condition}"
            f"{': right view through random_exposure, mean of the draws' if condition == 'exposure' else ''})"
        )
        lines.append(f"{'scene':<{width}}" + "".join(f"{label:>15}" for label in labels))
        for name in names:
            lines.append(f"{name:<{width}}" + "".join(f"{table[name][label][condition]:>15.2f}" for label in labels))
        lines.append(
            f"{'Middlebury mean':<{width}}"
            + "".join(f"{np.mean([table[n][label][condition] for n in middlebury]):>15.2f}" for label in labels)
        )
    lines.append("\nMiddlebury mean: rise from captured to another exposure (points)")
    for label in labels:
        captured = np.mean([table[n][label]["captured"] for n in middlebury])
        rises = {c: np.mean([table[n][label][c] for n in middlebury]) - captured for c in conditions[1:]}
        lines.append(f"  {label:<14}" + "  ".join(f"{c} {v:+.2f}" for c, v in rises.items()))
    if real:
        lines.append(
            "\ncamera-captured scenes, CBMA (default cost) vs StereoBM, as captured: "
            + ", ".join(
                f"{n} {table[n]['CBMA xsobel']['captured']:.1f} vs {table[n]['StereoBM(13)']['captured']:.1f}"
                for n in real
            )
        )
    lines.append("\nspeed, 320×240, 64 disparities, one thread: StereoBM(13) ms / CBMA ms per scene")
    lines.append(f"{'scene':<{width}}{'BM ms':>8}" + "".join(f"{'x ' + c:>12}" for c in COSTS))
    for name, row in times.items():
        lines.append(
            f"{name:<{width}}{row['StereoBM(13)']:>8.2f}"
            + "".join(f"{row['StereoBM(13)'] / row['CBMA ' + c]:>12.2f}" for c in COSTS)
        )
    mean_bm = np.mean([r["StereoBM(13)"] for r in times.values()])
    lines.append(
        f"{'mean':<{width}}{mean_bm:>8.2f}"
        + "".join(f"{mean_bm / np.mean([r['CBMA ' + c] for r in times.values()]):>12.2f}" for c in COSTS)
    )
    lines.append(
        f"{'worst scene':<{width}}{'':>8}"
        + "".join(f"{min(r['StereoBM(13)'] / r['CBMA ' + c] for r in times.values()):>12.2f}" for c in COSTS)
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="random exposures per scene (default 3)")
    parser.add_argument("--speed-repeat", type=int, default=20, help="calls per timing batch (default 20)")
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    folders = scene_dirs()
    if args.scenes:
        folders = [f for f in folders if f.name in set(args.scenes.split(","))]
        if not folders:
            parser.error(f"no scene among {args.scenes}")
    print(f"{len(folders)} scene(s); OpenCV {cv2.__version__}, numba {__import__('numba').__version__}, one thread")
    t0 = time.perf_counter()
    table = accuracy(folders, args.seeds)
    times = speed(folders, args.speed_repeat)
    print(report(table, times))
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
