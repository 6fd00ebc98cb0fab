"""`bench.bench_daemon` on two sides, alternating, with the runs' spread: this checkout against
another checkout (``--tree``), another interpreter (``--python``) or both.

    .venv/bin/python -m bench.bench_ab --tree OTHER_CHECKOUT [--python OTHER_PYTHON] [--runs 6]

Why: this 2-core machine is shared, and the same daemon spreads by ±6–15 % from run to run, more
than most single changes move it; a change is told only by alternating runs of both sides, which
share the machine's drift. Each run is ``python -m bench.bench_daemon --skip-first-pass`` in the
side's checkout with the side's interpreter (side A: this checkout and the interpreter running this;
side B: ``--tree`` and/or ``--python``), in the order A B, B A, A B, …; each run's "StereoBM calls
a pair", share of a core, RSS, latency median and ball error median are read from its output and
printed, then per side the mean, median and range, and B's means over A's. Extra ``--set`` options
go to both sides' demos. A side's bench must print those lines (checkouts from 2026-12-25 on).
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (name, pattern on bench_daemon's output, unit)
FIGURES = (
    ("StereoBM calls a pair", r"^StereoBM calls a pair\s+([0-9.]+)", ""),
    ("share of a core", r"^CPU\s+([0-9.]+) % of one core", " %"),
    ("RSS max", r"^RSS\s+([0-9.]+) MB max", " MB"),
    ("latency median", r"^latency ms\s+median ([0-9.]+)", " ms"),
    ("ball error median", r"^distance error %\s+median ([0-9.]+)", " %"),
)


def parse(output: str) -> dict[str, float]:
    """The figures of one `bench_daemon` output (ValueError naming those it lacks)."""
    found, missing = {}, []
    for name, pattern, _ in FIGURES:
        match = re.search(pattern, output, re.MULTILINE)
        if match:
            found[name] = float(match.group(1))
        else:
            missing.append(name)
    if missing:
        raise ValueError(f"bench_daemon's output lacks {', '.join(missing)}")
    return found


def run_side(python: str, tree: Path, args) -> dict[str, float]:
    cmd = [python, "-m", "bench.bench_daemon", "--seconds", str(args.seconds), "--warmup", str(args.warmup)]
    cmd += ["--skip-first-pass"] + [f"--set={o}" for o in args.overrides]
    done = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, timeout=args.seconds + args.warmup + 240)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} in {tree} failed ({done.returncode}): {done.stderr.strip()[-600:]}")
    return parse(done.stdout)


def summary(values: list[float]) -> str:
    return (
        f"mean {statistics.fmean(values):.3f}, median {statistics.median(values):.3f}, "
        f"{min(values):.3f}–{max(values):.3f}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", type=Path, help="side B's checkout (default: this one)")
    parser.add_argument("--python", help="side B's interpreter (default: the one running this)")
    parser.add_argument("--runs", type=int, default=6, help="runs of each side")
    parser.add_argument("--seconds", type=float, default=20.0, help="each run's measurement window (s)")
    parser.add_argument("--warmup", type=float, default=5.0, help="each run's warm-up (s)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="extra --set for both demos")
    args = parser.parse_args()
    if args.tree is None and args.python is None:
        parser.error("give --tree, --python or both: side B must differ from side A")
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    tree_b = (args.tree or ROOT).resolve()
    if not (tree_b / "bench" / "bench_daemon.py").is_file():
        parser.error(f"{tree_b} has no bench/bench_daemon.py")
    sides = {"A": (sys.executable, ROOT), "B": (args.python or sys.executable, tree_b)}
    for name, (python, tree) in sides.items():
        print(f"side {name}: {tree} with {python}", flush=True)
    results: dict[str, list[dict[str, float]]] = {"A": [], "B": []}
    try:
        for k in range(args.runs):
            for name in ("A", "B") if k % 2 == 0 else ("B", "A"):
                got = run_side(*sides[name], args)
                results[name].append(got)
                row = ", ".join(f"{n} {got[n]:g}{unit}" for n, _, unit in FIGURES)
                print(f"run {k + 1} {name}: {row}", flush=True)
    except (RuntimeError, ValueError, subprocess.TimeoutExpired) as exc:
        print(f"bench_ab: {exc}", file=sys.stderr)
        return 1
    for n, _, unit in FIGURES:
        a = [r[n] for r in results["A"]]
        b = [r[n] for r in results["B"]]
        ratio = statistics.fmean(b) / statistics.fmean(a) if statistics.fmean(a) else float("nan")
        print(f"{n}{unit and ' (' + unit.strip() + ')'}: A {summary(a)}; B {summary(b)}; B/A of the means {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
