"""Matcher benchmark: CBMA per stage against StereoBM(13) and StereoSGBM(5), same run, one thread.

    .venv/bin/python -m bench.bench_matcher [--scenes teddy,cones,...] [--repeat 30] [--batches 5]

Real Middlebury scenes (../shared/data/middlebury, else the vendored Tsukuba) resized to 320×240
(64 disparities) and 640×480 (128 disparities), and at 320×240 also ``--boards`` rendered textured
boards (issue 9's rig, f = 293 px, B = 16 cm, webcam-degraded; `bench.depth_boards`) at 1-2.5 m
and the camera-captured pairs of ../shared/data (ETH3D, KITTI) when present, each listed apart.
Times are CPU time of this thread (`time.thread_time`: the daemon's budget is CPU, and other
processes on a shared machine do not inflate it as much as wall time), the best of
``--batches`` batches of ``--repeat`` calls per scene, then the mean over the real scenes. Ratios
are against StereoBM(13) measured in the same run; the CBMA stages come from
`service.stereo.matcher.cbma_stages(timings=...)`, the totals from
`service.stereo.matcher.disparity` (validation included).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from service.stereo import evaluation  # noqa: E402
from service.stereo import matcher as stereo  # noqa: E402

SIZES = ((320, 240, 64), (640, 480, 128))
STAGES = ("canny", "cost", "sad", "interpolation", "refine")


def interleaved_times(functions: dict, repeat: int, batches: int) -> dict:
    """Best mean CPU time (s) of one call of each function; the batches alternate between them.

    Alternating (BM, SGBM, CBMA, BM, …) makes every matcher see the same machine load, which on
    a shared machine changes from second to second; the best batch is the least disturbed.
    """
    best = {name: np.inf for name in functions}
    for function in functions.values():
        function()  # warm-up: JIT cache load, OpenCV lazy init
    for _ in range(batches):
        for name, function in functions.items():
            calls = max(1, repeat // 4) if name.startswith("StereoSGBM") else repeat
            start = time.thread_time()
            for _ in range(calls):
                function()
            best[name] = min(best[name], (time.thread_time() - start) / calls)
    return best


def stage_times(left, right, ndisp: int, repeat: int) -> dict:
    """Mean CPU time (s) of each CBMA stage over ``repeat`` calls."""
    sums = dict.fromkeys(STAGES, 0.0)
    for _ in range(repeat):
        timings: dict = {}
        stereo.cbma_stages(left, right, max_disparity=ndisp, window=13, keep=False, timings=timings)
        for name in STAGES:
            sums[name] += timings.get(name, 0.0)
    return {name: total / repeat for name, total in sums.items()}


def sad_vectorised(left: np.ndarray, right: np.ndarray, ndisp: int, window: int = 13) -> np.ndarray:
    """The block SAD stage written with whole-image OpenCV/numpy operations, for comparison.

    Per disparity one ``cv2.absdiff`` of the shifted views and one ``cv2.resize(INTER_AREA)``
    that averages each window×window block: the same costs as the numba kernel (block grid,
    argmin over d), without gating, sub-pixel or uniqueness.
    """
    height, width = left.shape
    nby, nbx = height // window, width // window
    crop = (nbx * window, nby * window)
    costs = np.full((ndisp, nby, nbx), np.inf, np.float32)
    diff = np.empty_like(left)
    for d in range(ndisp):
        diff[:, :d] = 255
        cv2.absdiff(left[:, d:], right[:, : width - d], dst=diff[:, d:])
        costs[d] = cv2.resize(diff[: crop[1], : crop[0]], (nbx, nby), interpolation=cv2.INTER_AREA)
    return costs.argmin(axis=0)


def captured_pairs(width: int, height: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The camera-captured scenes of ../shared/data (two real cameras: ETH3D, KITTI), resized."""
    shared = evaluation.SHARED_MIDDLEBURY.parent
    pairs = []
    for folder in sorted(p for root in ("eth3d", "kitti") for p in (shared / root).glob("*") if p.is_dir()):
        scene = evaluation.load_scene(folder)
        views = [cv2.resize(v, (width, height), interpolation=cv2.INTER_AREA) for v in (scene.left, scene.right)]
        views = [cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) if v.ndim == 3 else v for v in views]
        pairs.append((f"captured {folder.parent.name}/{folder.name}", *views))
    return pairs


def rendered_boards(count: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``count`` full frames of a textured board in front of a wall (issue 9's rig, 1-2.5 m)."""
    if count <= 0:
        return []
    from bench import depth_boards

    distances = np.linspace(100, 250, count).round().astype(int).tolist()
    cases = depth_boards.board_cases(distances, poses=1, seed=3, rig=depth_boards.ISSUE9_RIG)
    boards = []
    for case in cases:
        left, right, _, _ = depth_boards.render_case(case)
        grey = [cv2.cvtColor(view, cv2.COLOR_BGR2GRAY) if view.ndim == 3 else view for view in (left, right)]
        boards.append((f"board-{case.distance_cm:.0f}cm", *grey))
    return boards


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    parser.add_argument("--repeat", type=int, default=20, help="calls per batch (default 20)")
    parser.add_argument("--batches", type=int, default=7, help="interleaved batches; the best counts (default 7)")
    parser.add_argument("--small", action="store_true", help="320×240 only")
    parser.add_argument("--boards", type=int, default=3, help="rendered textured boards at 320×240 (default 3)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    folders = evaluation.default_scene_dirs()
    if args.scenes:
        wanted = set(args.scenes.split(","))
        folders = [f for f in folders if f.name in wanted]
        if not folders:
            parser.error(f"no scene among {args.scenes}")
    print(
        f"{len(folders)} scene(s): {', '.join(f.name for f in folders)}; one thread; CPU time, best of "
        f"{args.batches} interleaved batches of {args.repeat} calls; "
        f"numba {__import__('numba').__version__}, OpenCV {cv2.__version__}"
    )
    scenes = [(folder.name, evaluation.load_scene(folder)) for folder in folders]
    for width, height, ndisp in SIZES[:1] if args.small else SIZES:
        rows: dict[str, list[float]] = {}
        per_scene = []
        pairs = [
            (
                name,
                cv2.resize(scene.left, (width, height), interpolation=cv2.INTER_AREA),
                cv2.resize(scene.right, (width, height), interpolation=cv2.INTER_AREA),
            )
            for name, scene in scenes
        ]
        extra = rendered_boards(args.boards) + captured_pairs(width, height) if width == 320 else []
        for name, left, right in pairs + extra:
            print(f"  {width}x{height} {name} ...", file=sys.stderr, flush=True)
            functions = {
                "StereoBM(13)": lambda: stereo.disparity(left, right, method="bm", max_disparity=ndisp, window=13),
                "StereoSGBM(5)": lambda: stereo.disparity(left, right, method="sgbm", max_disparity=ndisp, window=5),
                "CBMA(13) total": lambda: stereo.disparity(left, right, method="cbma", max_disparity=ndisp, window=13),
                "CBMA(13) cost=xsobel": lambda: stereo.disparity(
                    left, right, method="cbma", max_disparity=ndisp, window=13, cost="xsobel"
                ),
                "CBMA(13) cost=sad": lambda: stereo.disparity(
                    left, right, method="cbma", max_disparity=ndisp, window=13, cost="sad"
                ),
                "CBMA-adaptive total": lambda: stereo.disparity(
                    left, right, method="cbma-adaptive", max_disparity=ndisp, window=13
                ),
            }
            stages = {}

            def staged():
                for name, seconds in stage_times(left, right, ndisp, 1).items():
                    stages.setdefault(name, []).append(seconds)

            functions["stages"] = staged
            functions["SAD vectorised (OpenCV)"] = lambda: sad_vectorised(left, right, ndisp)
            measured = interleaved_times(functions, args.repeat, args.batches)
            del measured["stages"]
            # stage times: the mean of the least disturbed batch (first call: warm-up)
            raw = {
                name: float(
                    np.min(np.reshape(values[1:][: args.batches * args.repeat], (args.batches, -1)).mean(axis=1))
                )
                for name, values in stages.items()
            }
            for stage, seconds in raw.items():
                measured[f"  CBMA {stage}"] = seconds
            if not name.startswith(("board", "captured")):  # the means are over the Middlebury scenes
                for key, seconds in measured.items():
                    rows.setdefault(key, []).append(seconds)
            per_scene.append(
                (
                    name,
                    measured["StereoBM(13)"] / measured["CBMA(13) total"],
                    measured["StereoBM(13)"] / measured["CBMA(13) cost=sad"],
                )
            )
        print(f"\n{width}x{height}: StereoBM(13) / CBMA(13) per scene (x-Sobel cost, the default; plain SAD)")
        for name, ratio, ratio_sad in per_scene:
            print(f"  {name:<34} {ratio:5.2f}  {ratio_sad:5.2f}")
        reference = float(np.mean(rows["StereoBM(13)"]))
        print(f"\n{width}x{height}, {ndisp} disparities (mean over the {len(folders)} Middlebury scenes)")
        print(f"{'':<22} {'ms/pair':>8} {'× StereoBM':>11} {'BM / this':>10}")
        order = (
            ["StereoBM(13)", "StereoSGBM(5)", "CBMA(13) total"]
            + [f"  CBMA {s}" for s in STAGES]
            + ["CBMA(13) cost=xsobel", "CBMA(13) cost=sad"]
            + ["CBMA-adaptive total", "SAD vectorised (OpenCV)"]
        )
        for name in order:
            value = float(np.mean(rows[name]))
            print(f"{name:<22} {1000 * value:>8.3f} {value / reference:>11.3f} {reference / value:>10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
