"""Depth on rendered fronto-parallel boards under webcam conditions: the depth target.

    .venv/bin/python -m bench.bench_depth [--poses N] [--methods cbma,bm] [--strip] [--fixed-bands] [--dense]
    .venv/bin/python -m bench.bench_depth --rig issue9 --min-range 0.3 [--contrast C] [--blur S] [--noise N]
        [--jpeg Q] [--right-exposure SEED] [--methods cbma,bm,cbma:sad] [--strip]

The CBMA paper's rig: 16 cm baseline, f = 586.491 px, 320×240. A textured board (40–70 cm wide,
random 1/f texture, 0.15–0.5 cm texels) faces the rig at a known depth in front of a textured
wall, at a random position inside the field both cameras see; both views are ray-cast
(`service.sim.render`) and degraded like an MJPEG webcam (`degrade_webcam`: blur 0.7 px, noise
2 grey levels, JPEG 75, and a ±0.3 px residual row error on the right view). The ROI (up to
40×40 px, inside the board) is measured with `service.fusion.depth.measure_roi` on the matcher's
disparity and compared with the true depth.

**What is physically measurable.** A point at depth z has disparity d = f·B/z; the left view's
columns u < d show what the right camera does not see, so only ``W − d`` columns (less the
matcher's half-window on each side) can be matched: at 30 cm d = 312.8 px and only 7 columns of a
320-px image are common to both views — less than one 13-px window, so 30 cm is *not* measurable
with this rig at 320×240 (the CBMA paper's "30 cm to 4 m" needs a narrower baseline or a wider
image). The first distance with a usable common field is about 34 cm (d ≈ 276 px, 44 columns).
The search range must also cover d: ``max_disparity`` here is what a robot configured for a
nearest working distance of 0.8·z would use — ``ceil16(f·B / (0.8 z))``, capped at W − 1 —
printed per distance. ``--fixed-bands`` uses four fixed settings instead (64 for z ≥ 160 cm,
128 for 80–160, 256 for 40–80, 319 below).

CBMA is measured on its matched blocks only (``stereo.disparity(..., fill=False)``, as ``ranging
measure`` does): the dense map's interpolation fills blocks that matched nothing with their
neighbours' values, which a ROI cannot tell from measurements. ``--dense`` measures the dense map.

Measured (this 2-core machine, ``--poses 6``, full frames, 78 boards at 34–400 cm, seed 1): CBMA
median |error| 0.021 %, worst 0.19 % (all 78 measured, confidence ≥ 0.97; the dense map gives the
same errors); StereoBM on the same pairs median 0.052 %, worst 0.24 % where it measures, nothing
at 40 cm (OpenCV's StereoBM leaves the first numDisparities columns invalid). BM's errors sit on
its 1/16-px output grid. At 30 cm (nothing can match): CBMA gives no measurement on 6 of 6
boards (``--dense``: 77 % median error, up to 527 %, *with* confidence 0.57); StereoBM 60 %
median error with confidence 0.04. Harder: ``--contrast 0.12 --noise 4 --jpeg 50`` CBMA worst
0.51 %, median 0.042 % (``--strip``; 0.44 % full-frame before fill=False); ``--loose 1.3``
(background in ~40 % of the ROI, 200–400 cm) CBMA
worst 0.14 %, confidence ≈ 0.6. (Measured before issue 9's matcher changes — cost, Canny floor,
too-close look; on stereo as of fff4730 the same ``--poses 6`` gives CBMA 0.023 % / 0.35 %,
StereoBM 0.052 % / 0.24 %.)

The tests (tests/unit/fusion/test_depth.py, tests/integration/test_measure.py) import `board_cases`,
`render_case` (from `bench.depth_boards`, re-exported here) and `measure_case` from here, so the
by-hand table and the asserted targets measure the same thing.

**Issue 9's rig and target** (``--rig issue9``: f = 293 px, B = 16 cm, 320×240; ``--focal-px`` /
``--baseline-cm`` set any rig). ``--min-range 0.3`` searches ONE range for every distance, as the
daemon does: ``service.fusion.depth.search_range_px(min_range_cm=30)`` = ceil(f·B/30 cm) + 2 = 159 px
for this rig (StereoBM: numDisparities 160), instead of the per-distance 0.8·z range. Distances
30–400 cm, plus boards nearer than the range (20, 25, 28 cm: d = 234, 188, 167 px > 157 px, the
largest the search measures). The ROI then also stays ``MARGIN_PX`` inside the board's rows
(``roi_inside``: at f = 293 a 30 cm board at 400 cm is 22 px tall, less than the 41-row ROI of
the old mode). Each board's outcome is one of *a distance* / *too close* (`RoiMeasurement.too_close`,
CBMA's +inf blocks) / *nothing*; below the range a distance is a failure (counted), at or beyond
the minimum range *too close* or nothing is a miss (counted). StereoBM cannot say too close:
what it gives below the range is printed as it is.

Conditions: ``--contrast`` (board texture, default 0.45), ``--blur`` (px, default 0.7),
``--noise`` (grey levels, default 2), ``--jpeg`` (quality, default 75), ``--right-exposure SEED``:
the right view of case *i* is seen by another camera, ``service.sim.degrade.random_exposure(
np.random.default_rng(SEED + i))`` (gain 0.7–1.4, gamma 0.8–1.25, offset ±20, vignetting, white
balance). It is applied where a camera applies it: after the optics and the sensor (blur, row
error, noise) and before the MJPEG encoder (JPEG) — the ISP's gain, gamma, black level and white
balance act on the sensor's values, and the encoder compresses what the ISP gives it (so the
JPEG error is that of the exposed image, and the noise is scaled with the gain). Vignetting is
optical (before the noise in a camera); applied here with the rest it also scales the σ = 2 noise down by
up to 35 % in the corners, a second-order difference.
``--methods`` takes ``cbma:COST`` (``cbma:sad``, ``cbma:rank``, ``cbma:xsobel``) for CBMA with
another matching cost. Per distance band and overall: each method's median / worst |error| over
the boards at or beyond the minimum range, and the outcome counts; all methods on the same pairs
in the same run. Figures: bench/README.md, "Depth on boards, issue 9 rig".
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from bench.depth_boards import (
    BANDS_CM,
    BASELINE_CM,
    BELOW_RANGE_CM,
    CX,
    CY,
    DISTANCES_CM,
    F_PX,
    HEIGHT,
    ISSUE9_RIG,
    MARGIN_PX,
    PAPER_RIG,
    RANGE_DISTANCES_CM,
    RIGS,
    WIDTH,
    WINDOW,
    BoardCase,
    Rig,
    board_cases,
    max_disparity_for,
    render_case,
)
from service.fusion.depth import measure_roi, nearest_measurable_cm
from service.sim.degrade import random_exposure
from service.stereo import matcher as stereo

# what the tests use: this module's measuring and the boards (`bench.depth_boards`) it measures
__all__ = [
    "BASELINE_CM",
    "CX",
    "CY",
    "F_PX",
    "HEIGHT",
    "ISSUE9_RIG",
    "MARGIN_PX",
    "WIDTH",
    "WINDOW",
    "BoardCase",
    "below_range_stats",
    "board_cases",
    "max_disparity_for",
    "measure_case",
    "paired_stats",
    "range_stats",
    "render_case",
    "run",
]


def parse_method(method: str) -> tuple[str, dict]:
    """``"cbma:sad"`` → ("cbma", {"cost": "sad"}); ``"bm"`` → ("bm", {})."""
    base, _, cost = method.partition(":")
    if cost and not base.startswith("cbma"):
        raise ValueError(f"{method!r}: only CBMA takes a cost (cbma:xsobel, cbma:rank, cbma:sad)")
    return base, ({"cost": cost} if cost else {})


def measure_case(case: BoardCase, pair, *, method: str, max_disparity: int, dense: bool = False) -> dict:
    """Disparity with ``method``, ROI measurement, error against the true depth.

    CBMA's map is taken with ``fill=False`` (only matched blocks, as ``ranging measure`` does)
    unless ``dense``: then the interpolated map, where unmatched blocks carry neighbours' values.
    ``method`` may carry a CBMA cost: ``cbma:sad``. ``outcome``: "distance", "too_close" or "nothing".
    """
    left, right, roi, top = pair
    rig = case.rig
    base, options = parse_method(method)
    if base.startswith("cbma") and not dense:
        options["fill"] = False
    t0 = time.perf_counter()
    try:
        disp = stereo.disparity(left, right, method=base, max_disparity=max_disparity, window=WINDOW, **options)
    except ValueError as exc:  # e.g. a search range the OpenCV matcher refuses
        return {
            "method": method,
            "error_pct": math.nan,
            "confidence": 0.0,
            "valid": 0.0,
            "note": str(exc),
            "time_ms": 0.0,
            "disparity_px": math.nan,
            "depth_cm": math.nan,
            "too_close": False,
            "too_close_fraction": 0.0,
            "outcome": "nothing",
        }
    elapsed = time.perf_counter() - t0
    m = measure_roi(disp, roi, focal_px=rig.focal_px, baseline_cm=rig.baseline_cm, cx=rig.cx, cy=rig.cy - top)
    outcome = "too_close" if m.too_close else ("distance" if math.isfinite(m.depth_cm) else "nothing")
    return {
        "method": method,
        "depth_cm": m.depth_cm,
        "disparity_px": m.disparity_px,
        "error_pct": 100.0 * (m.depth_cm / case.distance_cm - 1.0),
        "disparity_error_px": m.disparity_px - case.disparity_px,
        "confidence": m.confidence,
        "valid": m.valid_fraction,
        "spread_px": m.spread_px,
        "too_close": bool(m.too_close),
        "too_close_fraction": m.too_close_fraction,
        "outcome": outcome,
        "time_ms": 1000.0 * elapsed,
        "note": "",
    }


def run(
    distances=DISTANCES_CM,
    *,
    poses: int = 3,
    methods=("cbma", "bm"),
    strip: bool = False,
    fixed_bands: bool = False,
    seed: int = 0,
    loose: float = 0.0,
    contrast: float = 0.45,
    webcam: dict | None = None,
    dense: bool = False,
    rig: Rig = PAPER_RIG,
    min_range_cm: float | None = None,
    right_exposure_seed: int | None = None,
    roi_inside: bool | None = None,
) -> list[dict]:
    """Every case × method; one dict per measurement (with the case's distance and search range).

    ``min_range_cm``: one search range for all distances (`search_range_px`, the daemon's);
    ``right_exposure_seed``: case i's right view under ``random_exposure(default_rng(seed + i))``;
    ``roi_inside`` (default: on with ``min_range_cm``): ROI rows inside the board too.
    """
    if roi_inside is None:
        roi_inside = min_range_cm is not None
    rows = []
    cases = board_cases(distances, poses=poses, seed=seed, loose=loose, rig=rig, roi_inside=roi_inside)
    for i, case in enumerate(cases):
        exposure = None
        if right_exposure_seed is not None:
            exposure = random_exposure(np.random.default_rng(right_exposure_seed + i))
        pair = render_case(case, strip=strip, contrast=contrast, webcam=webcam, right_exposure=exposure)
        maxd = max_disparity_for(case.distance_cm, fixed_bands=fixed_bands, rig=rig, min_range_cm=min_range_cm)
        below = case.disparity_px > maxd - 2  # nearer than the search measures
        for method in methods:
            result = measure_case(case, pair, method=method, max_disparity=maxd, dense=dense)
            result.update(
                distance_cm=case.distance_cm,
                max_disparity=maxd,
                measurable=case.measurable,
                roi_width=pair[2][2] - pair[2][0],
                roi_height=pair[2][3] - pair[2][1],
                true_disparity_px=case.disparity_px,
                below_range=bool(below),
                case=i,
                exposure=exposure,
            )
            rows.append(result)
    return rows


def _fmt(value: float, spec: str) -> str:
    return "   —  " if not math.isfinite(value) else format(value, spec)


def summarise(rows: list[dict], methods) -> str:
    lines = []
    header = f"{'dist cm':>7} {'d px':>6} {'maxd':>4} {'roi':>4} " + " ".join(
        f"{m + ' med%':>10} {m + ' max%':>10} {m + ' conf':>9}" for m in methods
    )
    lines.append(header)
    for distance in sorted({r["distance_cm"] for r in rows}):
        sel = [r for r in rows if r["distance_cm"] == distance]
        line = (
            f"{distance:>7.0f} {sel[0]['true_disparity_px']:>6.1f} "
            f"{sel[0]['max_disparity']:>4d} {sel[0]['roi_width']:>4d} "
        )
        for m in methods:
            err = np.array([abs(r["error_pct"]) for r in sel if r["method"] == m])
            conf = np.array([r["confidence"] for r in sel if r["method"] == m])
            finite = err[np.isfinite(err)]
            med = float(np.median(finite)) if finite.size == err.size and err.size else math.nan
            worst = float(np.max(finite)) if finite.size == err.size and err.size else math.nan
            missing = err.size - finite.size
            too_close = sum(r.get("outcome") == "too_close" for r in sel if r["method"] == m)
            line += f"{_fmt(med, '10.3f')} {_fmt(worst, '10.3f')} {float(np.mean(conf)):>9.2f}"
            if too_close:
                line += f"({too_close} too close)"
            if missing - too_close:
                line += f"({missing - too_close} none)"
            line += " "
        lines.append(line.rstrip())
    for m in methods:
        meas = [r for r in rows if r["method"] == m and r["measurable"] and not r["below_range"]]
        err = np.array([abs(r["error_pct"]) for r in meas])
        ok = np.isfinite(err)
        t = np.median([r["time_ms"] for r in meas])
        lines.append(
            f"{m}: measurable distances: median |error| {np.median(err[ok]) if ok.any() else math.nan:.3f} %, "
            f"worst {np.max(err[ok]) if ok.any() else math.nan:.3f} %, no measurement in {np.count_nonzero(~ok)} "
            f"of {err.size}; median matcher time {t:.1f} ms"
        )
    return "\n".join(lines)


def range_stats(rows: list[dict], method: str, lo: float = 0.0, hi: float = math.inf) -> dict:
    """One method's boards at or beyond the minimum range with lo ≤ z < hi: errors and outcomes.

    ``median``/``worst`` are over every board (a board without a distance counts as an infinite
    error, so a miss fails a worst ≤ 2 % check instead of hiding); ``median_measured`` /
    ``worst_measured`` over the boards that gave a distance.
    """
    sel = [r for r in rows if r["method"] == method and not r["below_range"] and lo <= r["distance_cm"] < hi]
    err = np.array([abs(r["error_pct"]) if r["outcome"] == "distance" else math.inf for r in sel])
    got = err[np.isfinite(err)]
    return {
        "boards": len(sel),
        "distance": int(got.size),
        "too_close": sum(r["outcome"] == "too_close" for r in sel),
        "nothing": sum(r["outcome"] == "nothing" for r in sel),
        "median": float(np.median(err)) if err.size else math.nan,
        "worst": float(np.max(err)) if err.size else math.nan,
        "median_measured": float(np.median(got)) if got.size else math.nan,
        "worst_measured": float(np.max(got)) if got.size else math.nan,
    }


def paired_stats(rows: list[dict], method: str, other: str, lo: float = 0.0, hi: float = math.inf) -> dict:
    """``method`` and ``other`` on the boards (at or beyond the minimum range, lo ≤ z < hi) where
    both gave a distance: median / worst |error| of each."""
    key = lambda r: (r["case"],)  # noqa: E731
    a = {key(r): r for r in rows if r["method"] == method}
    b = {key(r): r for r in rows if r["method"] == other}
    both = [
        k
        for k, r in a.items()
        if k in b
        and not r["below_range"]
        and lo <= r["distance_cm"] < hi
        and r["outcome"] == "distance"
        and b[k]["outcome"] == "distance"
    ]
    ea = np.array([abs(a[k]["error_pct"]) for k in both])
    eb = np.array([abs(b[k]["error_pct"]) for k in both])
    nan = math.nan
    return {
        "boards": len(both),
        "median": float(np.median(ea)) if ea.size else nan,
        "worst": float(np.max(ea)) if ea.size else nan,
        "other_median": float(np.median(eb)) if eb.size else nan,
        "other_worst": float(np.max(eb)) if eb.size else nan,
    }


def below_range_stats(rows: list[dict], method: str) -> dict:
    """One method's boards nearer than the search range: too close / a distance / nothing."""
    sel = [r for r in rows if r["method"] == method and r["below_range"]]
    dist = [r for r in sel if r["outcome"] == "distance"]
    return {
        "boards": len(sel),
        "too_close": sum(r["outcome"] == "too_close" for r in sel),
        "distance": len(dist),
        "nothing": sum(r["outcome"] == "nothing" for r in sel),
        "distances_cm": [(r["distance_cm"], round(r["depth_cm"], 1), round(r["confidence"], 2)) for r in dist],
    }


def _err(value: float) -> str:
    return "  none" if math.isinf(value) else _fmt(value, "6.3f")


def summarise_range(rows: list[dict], methods) -> str:
    """Per band and overall median/worst |error| (at or beyond the minimum range) and outcomes."""
    lines = [
        f"{'band cm':>9} " + " ".join(f"{m:>24}" for m in methods),
        f"{'':>9} " + " ".join(f"{'med%':>6} {'worst%':>6} {'dist/tc/none':>10}" for m in methods),
    ]
    bands = list(BANDS_CM) + [(0.0, math.inf)]
    for lo, hi in bands:
        name = "overall" if hi == math.inf else f"{lo:.0f}-{hi:.0f}"
        line = f"{name:>9} "
        for m in methods:
            st = range_stats(rows, m, lo, hi)
            line += f"{_err(st['median'])} {_err(st['worst'])} {st['distance']:>4}/{st['too_close']}/{st['nothing']} "
        lines.append(line.rstrip())
    if "bm" in methods:
        lines.append("")
        lines.append("on the boards StereoBM also measured (med% / worst%):")
        for m in methods:
            if m == "bm":
                continue
            for lo, hi in bands:
                name = "overall" if hi == math.inf else f"{lo:.0f}-{hi:.0f}"
                st = paired_stats(rows, m, "bm", lo, hi)
                lines.append(
                    f"{name:>9} {st['boards']:>3} boards: {m} {_err(st['median'])} / {_err(st['worst'])}"
                    f"   bm {_err(st['other_median'])} / {_err(st['other_worst'])}"
                )
    lines.append("")
    for m in methods:
        st = below_range_stats(rows, m)
        if not st["boards"]:
            continue
        shown = ", ".join(f"{z:.0f} cm → {d} cm (conf {c})" for z, d, c in st["distances_cm"][:8])
        more = " …" if len(st["distances_cm"]) > 8 else ""
        lines.append(
            f"{m}: below the range ({st['boards']} boards): too close {st['too_close']}, "
            f"a distance {st['distance']}{' [FAIL]' if st['distance'] and m.startswith('cbma') else ''}, "
            f"nothing {st['nothing']}" + (f": {shown}{more}" if shown else "")
        )
    return "\n".join(lines)


def library_state() -> str:
    """The commit and whether service/ has uncommitted changes (figures depend on the matcher)."""
    import hashlib
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        diff = subprocess.run(
            ["git", "diff", "HEAD", "--", "service"], cwd=root, capture_output=True, timeout=10
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if not head:
        return "unknown"
    return head + (f" + uncommitted service/ diff {hashlib.sha1(diff).hexdigest()[:8]}" if diff else "")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=6, help="boards per distance (default 6)")
    parser.add_argument(
        "--methods",
        default="cbma,bm",
        help="comma-separated matchers, cbma:COST for another CBMA cost (default cbma,bm)",
    )
    parser.add_argument("--strip", action="store_true", help="render only 80 rows around the ROI (faster)")
    parser.add_argument("--fixed-bands", action="store_true", help="four fixed search ranges instead of 0.8·z")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--rig",
        choices=sorted(RIGS),
        default="paper",
        help="paper: f = 586.491 px (the old table); issue9: f = 293 px (issue 9's target)",
    )
    parser.add_argument("--focal-px", type=float, default=None, help="focal length, px (overrides --rig's)")
    parser.add_argument("--baseline-cm", type=float, default=None, help="baseline, cm (overrides --rig's, 16)")
    parser.add_argument(
        "--min-range",
        type=float,
        default=None,
        metavar="M",
        help="one search range for every distance, from this minimum range in metres (the "
        "daemon's search_range_px); distances 30-400 cm plus boards nearer than the range",
    )
    parser.add_argument("--distances", default=None, help="comma-separated distances, cm (default: the mode's)")
    parser.add_argument("--contrast", type=float, default=0.45, help="board texture contrast (default 0.45)")
    parser.add_argument("--blur", type=float, default=0.7, help="optical blur sigma, px (default 0.7)")
    parser.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, grey levels (default 2)")
    parser.add_argument("--jpeg", type=int, default=75, help="JPEG quality (default 75)")
    parser.add_argument(
        "--right-exposure",
        type=int,
        default=None,
        metavar="SEED",
        help="right view under random_exposure(default_rng(SEED + case)), before JPEG",
    )
    parser.add_argument(
        "--dense",
        action="store_true",
        help="measure CBMA's interpolated map (filled blocks included), not only matched blocks",
    )
    parser.add_argument(
        "--loose",
        type=float,
        default=0.0,
        help="ROI = board box grown by this factor (background bleeding; 200-400 cm only)",
    )
    parser.add_argument(
        "--near-check-ratio",
        type=float,
        default=None,
        metavar="R",
        help="diagnostic: override service.stereo.matcher.NEAR_CHECK_RATIO (CBMA looks past the range "
        "for blocks whose best cost is above R of the curve's mean; 0: every block)",
    )
    args = parser.parse_args(argv)
    if args.near_check_ratio is not None:
        stereo.NEAR_CHECK_RATIO = args.near_check_ratio
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    for m in methods:
        parse_method(m)
    rig = RIGS[args.rig]
    rig = Rig(
        focal_px=args.focal_px or rig.focal_px,
        baseline_cm=args.baseline_cm or rig.baseline_cm,
        width=rig.width,
        height=rig.height,
    )
    min_range_cm = None if args.min_range is None else 100.0 * args.min_range
    if args.distances:
        distances = tuple(float(z) for z in args.distances.split(","))
    elif args.loose:
        distances = tuple(z for z in DISTANCES_CM if z >= 200)
    elif min_range_cm is not None:
        distances = tuple(z for z in BELOW_RANGE_CM if z < min_range_cm) + RANGE_DISTANCES_CM
    else:
        distances = DISTANCES_CM
    t0 = time.perf_counter()
    rows = run(
        distances,
        poses=args.poses,
        methods=methods,
        strip=args.strip,
        fixed_bands=args.fixed_bands,
        seed=args.seed,
        loose=args.loose,
        contrast=args.contrast,
        webcam={"noise_sigma": args.noise, "blur_sigma": args.blur, "jpeg_quality": args.jpeg},
        dense=args.dense,
        rig=rig,
        min_range_cm=min_range_cm,
        right_exposure_seed=args.right_exposure,
    )
    search = ""
    if min_range_cm is not None:
        maxd = max_disparity_for(distances[0], rig=rig, min_range_cm=min_range_cm)
        search = (
            f"; ONE search range {maxd} px for all distances (min range {args.min_range} m, nearest "
            f"measurable {nearest_measurable_cm(maxd, focal_px=rig.focal_px, baseline_cm=rig.baseline_cm):.1f} cm)"
        )
    print(
        f"rig: f = {rig.focal_px} px, B = {rig.baseline_cm} cm, {rig.width}x{rig.height}, window {WINDOW}; "
        f"{args.poses} boards per distance, seed {args.seed}; texture contrast {args.contrast}; webcam degradation "
        f"(blur {args.blur}, noise {args.noise}, JPEG {args.jpeg}, ±0.3 px rows)"
        f"{'; right view exposure seed ' + str(args.right_exposure) if args.right_exposure is not None else ''}"
        f"{'; loose ROI ×' + str(args.loose) if args.loose else ''}{search}; "
        f"CBMA {'dense (interpolated) map' if args.dense else 'matched blocks only (fill=False)'}"
    )
    print(
        f"library: {library_state()}"
        + (f"; NEAR_CHECK_RATIO overridden: {args.near_check_ratio}" if args.near_check_ratio is not None else "")
    )
    print(summarise(rows, methods))
    if min_range_cm is not None:
        print()
        print(summarise_range(rows, methods))
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
