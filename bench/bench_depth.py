"""Depth on rendered fronto-parallel boards under webcam conditions: the depth target.

    .venv/bin/python bench/bench_depth.py [--poses N] [--methods cbma,bm] [--strip] [--fixed-bands] [--dense]

The CBMA paper's rig: 16 cm baseline, f = 586.491 px, 320×240. A textured board (40–70 cm wide,
random 1/f texture, 0.15–0.5 cm texels) faces the rig at a known depth in front of a textured
wall, at a random position inside the field both cameras see; both views are ray-cast
(`service.render`) and degraded like an MJPEG webcam (`degrade_webcam`: blur 0.7 px, noise
2 grey levels, JPEG 75, and a ±0.3 px residual row error on the right view). The ROI (up to
40×40 px, inside the board) is measured with `service.depth.measure_roi` on the matcher's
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
0.51 %, median 0.042 % (``--strip``; 0.44 % full-frame before fill=False); ``--loose 1.3`` (background in ~40 % of the ROI, 200–400 cm) CBMA
worst 0.14 %, confidence ≈ 0.6.

The test (tests/test_depth.py) imports `board_cases`, `render_case` and `measure_case` from here,
so the by-hand table and the asserted targets measure the same thing.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service import render as rd  # noqa: E402
from service import stereo  # noqa: E402
from service.depth import measure_roi  # noqa: E402

F_PX = 586.491
BASELINE_CM = 16.0
WIDTH, HEIGHT = 320, 240
CX, CY = (WIDTH - 1) / 2.0, (HEIGHT - 1) / 2.0
WINDOW = 13
MARGIN_PX = WINDOW // 2 + 2  # keep the ROI this far inside the common field
ROI_HALF_PX = 20
DISTANCES_CM = (30, 34, 40, 50, 60, 80, 100, 125, 150, 200, 250, 300, 350, 400)
STRIP_ROWS = 80  # --strip / the test: render only rows around the ROI (the matchers are local)


def max_disparity_for(distance_cm: float, *, fixed_bands: bool = False) -> int:
    """Search range for a target at ``distance_cm`` (see the module docstring)."""
    if fixed_bands:
        if distance_cm >= 160:
            return 64
        if distance_cm >= 80:
            return 128
        if distance_cm >= 40:
            return 256
        return WIDTH - 1
    d_near = F_PX * BASELINE_CM / (0.8 * distance_cm)
    return int(min(WIDTH - 1, 16 * math.ceil(d_near / 16)))


@dataclass(frozen=True)
class BoardCase:
    """One rendered board: true depth, where it is in the left image, what it looks like."""

    distance_cm: float
    seed: int
    u_c: float  # ROI centre, left image, px
    v_c: float
    roi_half_px: int  # ROI half-width (half-height is ROI_HALF_PX)
    board_cm: tuple[float, float]
    texel_cm: float
    row_shift_px: float  # residual row error of the right view
    measurable: bool  # a common field wide enough for a window and a ROI
    loose: float = 0.0  # > 0: the ROI is the board's image box grown by this factor (a loose
    #                     detector box: the wall behind bleeds into it) instead of a box inside

    @property
    def disparity_px(self) -> float:
        return F_PX * BASELINE_CM / self.distance_cm


def board_cases(distances=DISTANCES_CM, *, poses: int = 3, seed: int = 0, loose: float = 0.0) -> list[BoardCase]:
    """``poses`` random boards per distance, each inside the field both cameras see.

    With ``loose`` > 0 the whole board is in that field and the ROI is its image box grown by
    ``loose`` (e.g. 1.3: about 40 % of the ROI shows the wall behind); boards must then be
    smaller than the image (distances ≳ 200 cm).
    """
    rng = np.random.default_rng(seed)
    cases = []
    for distance in distances:
        d = F_PX * BASELINE_CM / distance
        lo, hi = d + MARGIN_PX, WIDTH - 1 - MARGIN_PX  # usable columns of the left view
        for k in range(poses):
            board = (float(rng.uniform(40, 70)), float(rng.uniform(30, 50)))
            if loose:
                hw, hh = 0.5 * F_PX * board[0] / distance, 0.5 * F_PX * board[1] / distance
                if hi - lo < 2 * hw or HEIGHT < 2 * hh * loose + 2 * MARGIN_PX:
                    raise ValueError(f"a {board[0]:.0f} cm board at {distance} cm does not fit a loose ROI")
                cases.append(
                    BoardCase(
                        distance_cm=float(distance), seed=int(rng.integers(1 << 30)),
                        u_c=float(rng.uniform(lo + hw, hi - hw)),
                        v_c=float(rng.uniform(hh * loose + MARGIN_PX, HEIGHT - 1 - hh * loose - MARGIN_PX)),
                        roi_half_px=int(hw * loose), board_cm=board, texel_cm=float(rng.uniform(0.15, 0.5)),
                        row_shift_px=0.3 if k % 2 == 0 else -0.3, measurable=True, loose=float(loose),
                    )
                )
                continue
            board_half_px = 0.5 * F_PX * board[0] / distance
            half = int(min(ROI_HALF_PX, (hi - lo) / 2, board_half_px - MARGIN_PX))
            measurable = half >= 4
            if measurable:
                u_c = float(rng.uniform(lo + half, hi - half))
            else:  # everything both views see: a strip narrower than one window
                half = max(1, int((WIDTH - d) / 2))
                u_c = WIDTH - 1 - (WIDTH - d) / 2
            v_c = float(rng.uniform(ROI_HALF_PX + STRIP_ROWS // 2 - 8, HEIGHT - ROI_HALF_PX - STRIP_ROWS // 2 + 8))
            v_c = float(np.clip(v_c, ROI_HALF_PX + MARGIN_PX, HEIGHT - 1 - ROI_HALF_PX - MARGIN_PX))
            cases.append(
                BoardCase(
                    distance_cm=float(distance), seed=int(rng.integers(1 << 30)), u_c=u_c, v_c=v_c,
                    roi_half_px=half, board_cm=board, texel_cm=float(rng.uniform(0.15, 0.5)),
                    row_shift_px=0.3 if k % 2 == 0 else -0.3, measurable=measurable,
                )
            )
    return cases


@functools.lru_cache(maxsize=8)
def _wall_texture(variant: int) -> np.ndarray:
    """A tiled background texture (built once per variant: the FFT is the slow part)."""
    return rd.procedural_texture((512, 512), seed=101 + variant, colour_bgr=(110, 120, 135), contrast=0.3)


def _strip_camera(camera: rd.PinholeCamera, top: int, rows: int) -> rd.PinholeCamera:
    """The same camera cropped to image rows top .. top + rows - 1 (same pixels, fewer rays)."""
    return rd.PinholeCamera(camera.f_px, camera.cx, camera.cy - top, camera.width, rows,
                            camera.position_cm, camera.world_to_camera)


WEBCAM = {"noise_sigma": 2.0, "blur_sigma": 0.7, "jpeg_quality": 75}  # degrade_webcam's defaults


def render_case(case: BoardCase, *, strip: bool = False, contrast: float = 0.45, webcam: dict | None = None):
    """Render and degrade one case; returns (left, right, roi, row_offset).

    With ``strip`` only ``STRIP_ROWS`` rows around the ROI are rendered (top on a JPEG block
    boundary); ``roi`` is in the rendered image's coordinates and ``row_offset`` is the first
    rendered row of the full 320×240 image (add it to ``cy`` handling: cy_strip = CY - offset).
    """
    left_cam, right_cam = rd.stereo_rig(f_px=F_PX, baseline_cm=BASELINE_CM, width=WIDTH, height=HEIGHT,
                                        camera_height_cm=50.0, pitch_deg=0.0)
    z = case.distance_cm
    offset = ((case.u_c - CX) * z / F_PX, (case.v_c - CY) * z / F_PX)
    shape = (max(4, math.ceil(case.board_cm[1] / case.texel_cm)), max(4, math.ceil(case.board_cm[0] / case.texel_cm)))
    texture = rd.procedural_texture(shape, seed=case.seed, colour_bgr=(128, 128, 128), contrast=contrast)
    board = rd.board_facing(left_cam, z, case.board_cm, offset_cm=offset, texture=texture)
    c2w = left_cam.camera_to_world
    wall_depth = z + max(60.0, 0.5 * z)
    wall = rd.TexturedPlane(centre_cm=left_cam.position_cm + wall_depth * c2w[:, 2], normal=-c2w[:, 2],
                            axis_u=c2w[:, 0], size_cm=None, texture=_wall_texture(case.seed % 4), texel_cm=0.8)
    top = 0
    if strip and not case.loose:
        top = int(np.clip(8 * round((case.v_c - STRIP_ROWS / 2) / 8), 0, HEIGHT - STRIP_ROWS))
        left_cam, right_cam = _strip_camera(left_cam, top, STRIP_ROWS), _strip_camera(right_cam, top, STRIP_ROWS)
    rng = np.random.default_rng(case.seed)
    webcam = {**WEBCAM, **(webcam or {})}
    left = rd.degrade_webcam(rd.render(left_cam, [board, wall], supersample=2), rng=rng, **webcam)
    right = rd.degrade_webcam(rd.render(right_cam, [board, wall], supersample=2), rng=rng,
                              row_shift_px=case.row_shift_px, **webcam)
    half_v = 0.5 * F_PX * case.board_cm[1] / z * case.loose if case.loose else ROI_HALF_PX
    u0 = int(round(case.u_c - case.roi_half_px))
    u1 = int(round(case.u_c + case.roi_half_px)) + 1
    v0 = int(round(case.v_c - half_v)) - top
    v1 = int(round(case.v_c + half_v)) + 1 - top
    roi = (max(0, u0), max(0, v0), min(WIDTH, u1), min(left.shape[0], v1))
    return left, right, roi, top


def measure_case(case: BoardCase, pair, *, method: str, max_disparity: int, dense: bool = False) -> dict:
    """Disparity with ``method``, ROI measurement, error against the true depth.

    CBMA's map is taken with ``fill=False`` (only matched blocks, as ``ranging measure`` does)
    unless ``dense``: then the interpolated map, where unmatched blocks carry neighbours' values.
    """
    left, right, roi, top = pair
    options = {"fill": False} if method.startswith("cbma") and not dense else {}
    t0 = time.perf_counter()
    try:
        disp = stereo.disparity(left, right, method=method, max_disparity=max_disparity, window=WINDOW, **options)
    except ValueError as exc:  # e.g. a search range the OpenCV matcher refuses
        return {"method": method, "error_pct": math.nan, "confidence": 0.0, "valid": 0.0, "note": str(exc),
                "time_ms": 0.0, "disparity_px": math.nan}
    elapsed = time.perf_counter() - t0
    m = measure_roi(disp, roi, focal_px=F_PX, baseline_cm=BASELINE_CM, cx=CX, cy=CY - top)
    return {
        "method": method,
        "depth_cm": m.depth_cm,
        "disparity_px": m.disparity_px,
        "error_pct": 100.0 * (m.depth_cm / case.distance_cm - 1.0),
        "disparity_error_px": m.disparity_px - case.disparity_px,
        "confidence": m.confidence,
        "valid": m.valid_fraction,
        "spread_px": m.spread_px,
        "time_ms": 1000.0 * elapsed,
        "note": "",
    }


def run(distances=DISTANCES_CM, *, poses: int = 3, methods=("cbma", "bm"), strip: bool = False,
        fixed_bands: bool = False, seed: int = 0, loose: float = 0.0, contrast: float = 0.45,
        webcam: dict | None = None, dense: bool = False) -> list[dict]:
    """Every case × method; one dict per measurement (with the case's distance and search range)."""
    rows = []
    for case in board_cases(distances, poses=poses, seed=seed, loose=loose):
        pair = render_case(case, strip=strip, contrast=contrast, webcam=webcam)
        maxd = max_disparity_for(case.distance_cm, fixed_bands=fixed_bands)
        for method in methods:
            result = measure_case(case, pair, method=method, max_disparity=maxd, dense=dense)
            result.update(distance_cm=case.distance_cm, max_disparity=maxd, measurable=case.measurable,
                          roi_width=pair[2][2] - pair[2][0])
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
        line = f"{distance:>7.0f} {F_PX * BASELINE_CM / distance:>6.1f} {sel[0]['max_disparity']:>4d} {sel[0]['roi_width']:>4d} "
        for m in methods:
            err = np.array([abs(r["error_pct"]) for r in sel if r["method"] == m])
            conf = np.array([r["confidence"] for r in sel if r["method"] == m])
            finite = err[np.isfinite(err)]
            med = float(np.median(finite)) if finite.size == err.size and err.size else math.nan
            worst = float(np.max(finite)) if finite.size == err.size and err.size else math.nan
            missing = err.size - finite.size
            line += f"{_fmt(med, '10.3f')} {_fmt(worst, '10.3f')} {float(np.mean(conf)):>9.2f}"
            if missing:
                line += f"({missing} none)"
            line += " "
        lines.append(line.rstrip())
    for m in methods:
        meas = [r for r in rows if r["method"] == m and r["measurable"]]
        err = np.array([abs(r["error_pct"]) for r in meas])
        ok = np.isfinite(err)
        t = np.median([r["time_ms"] for r in meas])
        lines.append(
            f"{m}: measurable distances: median |error| {np.median(err[ok]) if ok.any() else math.nan:.3f} %, "
            f"worst {np.max(err[ok]) if ok.any() else math.nan:.3f} %, no measurement in {np.count_nonzero(~ok)} "
            f"of {err.size}; median matcher time {t:.1f} ms"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=6, help="boards per distance (default 6)")
    parser.add_argument("--methods", default="cbma,bm", help="comma-separated matchers (default cbma,bm)")
    parser.add_argument("--strip", action="store_true", help="render only 80 rows around the ROI (faster)")
    parser.add_argument("--fixed-bands", action="store_true", help="four fixed search ranges instead of 0.8·z")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--contrast", type=float, default=0.45, help="board texture contrast (default 0.45)")
    parser.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, grey levels (default 2)")
    parser.add_argument("--jpeg", type=int, default=75, help="JPEG quality (default 75)")
    parser.add_argument("--dense", action="store_true",
                        help="measure CBMA's interpolated map (filled blocks included), not only matched blocks")
    parser.add_argument("--loose", type=float, default=0.0,
                        help="ROI = board box grown by this factor (background bleeding; 200-400 cm only)")
    args = parser.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    t0 = time.perf_counter()
    distances = tuple(z for z in DISTANCES_CM if z >= 200) if args.loose else DISTANCES_CM
    rows = run(distances, poses=args.poses, methods=methods, strip=args.strip, fixed_bands=args.fixed_bands,
               seed=args.seed, loose=args.loose, contrast=args.contrast,
               webcam={"noise_sigma": args.noise, "jpeg_quality": args.jpeg}, dense=args.dense)
    print(f"rig: f = {F_PX} px, B = {BASELINE_CM} cm, {WIDTH}x{HEIGHT}, window {WINDOW}; "
          f"{args.poses} boards per distance; texture contrast {args.contrast}; webcam degradation (blur 0.7, "
          f"noise {args.noise}, JPEG {args.jpeg}, ±0.3 px rows){'; loose ROI ×' + str(args.loose) if args.loose else ''}; "
          f"CBMA {'dense (interpolated) map' if args.dense else 'matched blocks only (fill=False)'}")
    print(summarise(rows, methods))
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
