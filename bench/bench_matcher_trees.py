"""The daemon's matcher call in two checkouts of the project, on the same demo pairs.

    .venv/bin/python -m bench.bench_matcher_trees --tree OTHER_CHECKOUT [--runs 2] [--gap-ms 30]

Why: issue 20 asks for the matcher "≤ half of today's" (the code when the issue was filed), and the
code of then is not importable beside today's. Make a checkout of it (``git worktree add
/tmp/then 659afcb``: the main of 2026-12-24 17:55 UTC, before issue 20's work) and this compares
the two on equal terms: the demo's 300 pairs as the daemon reads them (YUYV: the grey views are
the camera's Y planes; its 160-disparity range, x-Sobel cost, no refinement, ``keep=False``),
saved once; then each checkout's ``cbma_stages`` in its own process (its own numba cache),
alternating, ``--runs`` times, by thread CPU per pair, back to back and paced (``--gap-ms`` of
sleep before each call, as the daemon runs), with OpenCV StereoBM(13) 320×240/64 timed the same
way in the same process for scale. Today's checkout runs the daemon's call both ways: single pair
(``lazy=True``, the default) and temporal CBMA (`service.stereo.temporal.TemporalState`,
``stereo.temporal = true``); a checkout without ``lazy``/``temporal`` runs its own single-pair call.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import inspect, os, sys, time
tree, mode, pairs_file, gap_s = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
sys.path.insert(0, tree)
import cv2
import numpy as np
cv2.setNumThreads(1)
from service.stereo.matcher import cbma_stages
z = np.load(pairs_file)
left, right = z["left"], z["right"]
options = dict(max_disparity=int(z["max_disparity"]), window=int(z["window"]), keep=False, refine=False, cost="xsobel")
accepts = inspect.signature(cbma_stages).parameters
if "lazy" in accepts:
    options["lazy"] = True
state = None
def fresh():
    global state
    if mode == "temporal":
        from service.stereo.temporal import TemporalState
        state = TemporalState()
fresh()
def call(i):
    if state is None:
        return cbma_stages(left[i], right[i], **options)
    return cbma_stages(left[i], right[i], temporal=state, **options)
for i in range(3):  # numba's cache loaded, buffers made
    call(i)
bm = cv2.StereoBM_create(numDisparities=64, blockSize=13)
for gap in (0.0, gap_s):
    fresh()
    matcher = stereobm = 0.0
    for i in range(len(left)):
        if gap:
            time.sleep(gap)
        t = time.thread_time()
        call(i)
        matcher += time.thread_time() - t
        if gap:
            time.sleep(gap)
        t = time.thread_time()
        bm.compute(left[i], right[i])
        stereobm += time.thread_time() - t
    n = len(left)
    print(f"{'paced' if gap else 'back to back'}|{1e3 * matcher / n:.3f}|{1e3 * stereobm / n:.3f}", flush=True)
os._exit(0)
"""


def save_pairs(path: Path, frames: int) -> None:
    """The demo's first ``frames`` pairs, grey as the daemon matches them, and its search range."""
    import numpy as np

    from bench.timing import demo_sim_pairs

    parts, pairs = demo_sim_pairs(frames)
    processor = parts.processor()
    np.savez(
        path,
        left=np.stack([p.grey[0] for p in pairs]),
        right=np.stack([p.grey[1] for p in pairs]),
        max_disparity=processor.max_disparity,
        window=processor.window,
    )


def run(tree: Path, mode: str, pairs_file: Path, gap_s: float) -> dict[str, tuple[float, float]]:
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(tree), mode, str(pairs_file), str(gap_s)],
        capture_output=True,
        text=True,
        cwd=tree,
        timeout=900,
    )
    if done.returncode != 0:
        raise SystemExit(f"bench_matcher_trees: {mode} in {tree} failed:\n{done.stderr.strip()[-2000:]}")
    out = {}
    for line in done.stdout.splitlines():
        if line.count("|") == 2:
            how, matcher, stereobm = line.split("|")
            out[how] = (float(matcher), float(stereobm))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", type=Path, required=True, help="the other checkout (e.g. a git worktree)")
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--gap-ms", type=float, default=30.0)
    args = parser.parse_args()
    other = args.tree.resolve()
    if not (other / "service" / "stereo" / "matcher.py").is_file():
        parser.error(f"--tree {args.tree}: no service/stereo/matcher.py there (a checkout of this project?)")
    if args.runs < 1 or args.frames < 10 or not args.gap_ms > 0:
        parser.error("--runs must be >= 1, --frames >= 10 and --gap-ms > 0")
    rows: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        pairs_file = Path(tmp) / "pairs.npz"
        save_pairs(pairs_file, args.frames)
        print(f"{args.frames} demo pairs; the matcher call, thread CPU per pair (ms) and as StereoBM(13) calls")
        for _ in range(args.runs):
            for name, tree, mode in (("other", other, "single"), ("this", ROOT, "single"), ("this", ROOT, "temporal")):
                for how, (matcher, stereobm) in run(tree, mode, pairs_file, args.gap_ms / 1e3).items():
                    scaled = matcher / stereobm
                    rows.setdefault((name, mode, how), []).append(scaled)
                    print(f"  {name:5s} {mode:8s} {how:12s} {matcher:.3f} ms, StereoBM {stereobm:.3f} ms: {scaled:.3f}")
    print("ratio to the other checkout's single-pair call (StereoBM-scaled, each run):")
    for (name, mode, how), values in rows.items():
        if name == "this":
            base = rows[("other", "single", how)]
            print(f"  {mode:8s} {how:12s} " + ", ".join(f"{v / b:.2f}" for v, b in zip(values, base)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
