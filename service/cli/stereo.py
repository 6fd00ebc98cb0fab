"""``ranging disparity`` and ``ranging evaluate``.

    ranging disparity LEFT RIGHT [--method M] [--max-disparity N] [--window W] [--range LO,HI] --out OUT
    ranging evaluate [SCENE_DIR ...] [--method M] [--windows 3,5,…,27] [--json]

``disparity`` writes OUT by its extension: ``.npy`` (float32 px, NaN invalid), ``.pfm``
(float32 px, little-endian, bottom row first, +inf invalid as Middlebury stores unknowns) or
``.png`` (a colour-mapped preview, invalid black, scaled to the map's own range of valid
disparities or to ``--range LO,HI``, with a colour bar and its LO/HI labels in the bottom-left
corner; the image keeps the input's size). ``evaluate`` runs the matcher at each window
and StereoBM/SGBM on the same scenes in the same run; with no SCENE_DIR it uses every scene of
../shared/data/middlebury when present, else the vendored tests/data/middlebury. Progress goes
to stderr, the report to stdout.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from service.cli.progress import Progress
from service.core.fileio import atomic_write_bytes, check_writable
from service.stereo import evaluation
from service.stereo import matcher as stereo

OUT_FORMATS = (".npy", ".pfm", ".png")
DEFAULT_WINDOWS = tuple(range(3, 28, 2))  # the paper's Table 1: 3×3 .. 27×27


def register(subparsers) -> None:
    """Add this group's sub-commands to the ``ranging`` parser."""
    p = subparsers.add_parser(
        "disparity",
        help="disparity map of a rectified stereo pair",
        description="Disparity of the left view of a rectified pair (px, left x minus right x).",
    )
    p.add_argument("left", metavar="LEFT", help="left rectified image")
    p.add_argument("right", metavar="RIGHT", help="right rectified image")
    p.add_argument("--method", default="cbma", choices=stereo.METHODS, help="matcher (default cbma)")
    p.add_argument(
        "--max-disparity", type=int, default=64, metavar="N", help="disparities searched 0..N-1 px (default 64)"
    )
    p.add_argument("--window", type=int, default=None, metavar="W", help="odd window side, px (default 13; sgbm 5)")
    p.add_argument(
        "--range",
        default=None,
        metavar="LO,HI",
        help="PNG colour scale in px (default: the map's own min..max of valid disparities)",
    )
    p.add_argument(
        "--out", required=True, metavar="OUT", help="output file: .npy, .pfm or .png (colour preview with a colour bar)"
    )
    p.set_defaults(func=run_disparity)

    e = subparsers.add_parser(
        "evaluate",
        help="bad>1px / MAE / MSE / MAD / density / time against ground truth",
        description="Evaluate a matcher per window against ground-truth scenes, with StereoBM and "
        "StereoSGBM on the same scenes in the same run (tables like the CBMA paper's 1 and 2).",
    )
    e.add_argument(
        "scenes",
        nargs="*",
        metavar="SCENE_DIR",
        help="scene folders (or folders of them); default: ../shared/data/middlebury, else the vendored scenes",
    )
    e.add_argument("--method", default="cbma", choices=stereo.METHODS, help="matcher under test (default cbma)")
    e.add_argument(
        "--windows", default=None, metavar="3,5,…,27", help="comma-separated odd window sizes (default 3,5,…,27)"
    )
    e.add_argument("--json", action="store_true", help="print the report as JSON")
    e.set_defaults(func=run_evaluate)


def parse_windows(text: str | None) -> tuple[int, ...]:
    """``"3,5,13"`` → (3, 5, 13); `ValueError` naming the bad item."""
    if text is None:
        return DEFAULT_WINDOWS
    windows = []
    for item in text.split(","):
        item = item.strip()
        try:
            value = int(item)
        except ValueError:
            raise ValueError(f"--windows: {item!r} is not an integer") from None
        if value < 3 or value % 2 == 0:
            raise ValueError(f"--windows: {value} is not an odd window ≥ 3")
        windows.append(value)
    if not windows:
        raise ValueError("--windows: no window given")
    return tuple(dict.fromkeys(windows))


def read_image(path: str, name: str) -> np.ndarray:
    """An 8-bit image file as grey or BGR; `ValueError` naming the file otherwise."""
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"{name} image {path}: no such file")
    image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{name} image {path}: not a readable image")
    if image.dtype != np.uint8:
        raise ValueError(f"{name} image {path}: must be 8-bit, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def encode_pfm(disparity: np.ndarray) -> bytes:
    """PFM bytes of a float32 map, by OpenCV: this machine's byte order (scale -1 little endian),
    bottom row first, invalid (NaN, -inf) = +inf."""
    data = np.ascontiguousarray(np.where(np.isfinite(disparity), disparity, np.inf), dtype=np.float32)
    ok, encoded = cv2.imencode(".pfm", data)
    if not ok:  # pragma: no cover - OpenCV writes any 2-D float32 array
        raise ValueError("OpenCV could not encode the PFM")
    return encoded.tobytes()


def decode_pfm(data: bytes) -> np.ndarray:
    """A one-channel PFM (either byte order) back to float32 by OpenCV (inf stays inf); for tests and tools."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data[:2] == b"Pf" else None
    if image is None or image.ndim != 2 or image.dtype != np.float32:
        raise ValueError("not a one-channel PFM")
    return image


def parse_range(text: str | None) -> tuple[float, float] | None:
    """``"0,15"`` → (0.0, 15.0); `ValueError` (one line, naming --range) otherwise."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        lo, hi = (float(v) for v in parts)
    except ValueError:
        raise ValueError(f"--range {text!r}: expected LO,HI in px, e.g. --range 0,16") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
        raise ValueError(f"--range {text!r}: LO must be below HI (both finite px), e.g. --range 0,16")
    return lo, hi


def map_range(disparity: np.ndarray, given: tuple[float, float] | None = None) -> tuple[float, float] | None:
    """The colour scale: ``given``, else the valid disparities' min..max (None: nothing valid)."""
    if given is not None:
        return given
    valid = np.isfinite(disparity)
    if not valid.any():
        return None
    lo, hi = float(disparity[valid].min()), float(disparity[valid].max())
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def _label(value: float) -> str:
    return f"{value:.0f}" if abs(value - round(value)) < 1e-6 else f"{value:.1f}"


def _draw_colour_bar(image: np.ndarray, lo: float | None, hi: float | None) -> None:
    """The legend in the bottom-left corner: the turbo bar from LO to HI with both labels (px)."""
    height, width = image.shape[:2]
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1
    if lo is None:
        texts = ["no valid disparity"]
    else:
        texts = [_label(lo), f"{_label(hi)} px"]
    sizes = [cv2.getTextSize(t, font, scale, thick)[0] for t in texts]
    text_h = max(h for _, h in sizes)
    bar_w = max(16, min(128, width // 3))
    bar_h = max(4, min(8, height // 30))
    pad = 3
    box_w = min(width, pad + sizes[0][0] + pad + (bar_w + pad + sizes[1][0] + pad if lo is not None else 0))
    box_h = min(height, max(text_h, bar_h) + 2 * pad + 2)
    y0 = height - box_h
    image[y0:, :box_w] = (image[y0:, :box_w] * 0.25).astype(np.uint8)  # darkened, map still faintly visible
    baseline = height - pad - 1
    cv2.putText(image, texts[0], (pad, baseline), font, scale, (255, 255, 255), thick, cv2.LINE_AA)
    if lo is None:
        return
    x = pad + sizes[0][0] + pad
    ramp = np.linspace(0, 255, bar_w).astype(np.uint8)[None, :].repeat(bar_h, axis=0)
    bar = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)
    y_bar = baseline - (text_h + bar_h) // 2 - (bar_h % 2)
    y_bar = max(y0 + 1, min(y_bar, height - bar_h - 1))
    x_end = min(width, x + bar_w)
    image[y_bar : y_bar + bar_h, x:x_end] = bar[:, : x_end - x]
    cv2.putText(image, texts[1], (x_end + pad, baseline), font, scale, (255, 255, 255), thick, cv2.LINE_AA)


def preview_png(disparity: np.ndarray, value_range: tuple[float, float] | None = None, *, legend: bool = True) -> bytes:
    """A colour-mapped preview (turbo over ``value_range``, default the map's own min..max),
    invalid pixels black, values outside the range clipped, a colour bar in a corner."""
    valid = np.isfinite(disparity)
    span = map_range(disparity, value_range)
    scaled = np.zeros(disparity.shape, np.uint8)
    if span is not None:
        lo, hi = span
        scaled[valid] = np.clip((disparity[valid] - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    colour[~valid] = 0
    if legend:
        _draw_colour_bar(colour, *(span if span is not None else (None, None)))
    ok, buffer = cv2.imencode(".png", colour)
    if not ok:
        raise ValueError("could not encode the PNG preview")
    return buffer.tobytes()


def run_disparity(args: argparse.Namespace) -> int:
    """Run ``ranging disparity``; errors are raised for the CLI to print."""
    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in OUT_FORMATS:
        raise ValueError(f"--out {args.out}: unknown format {suffix or '(none)'}; use one of {', '.join(OUT_FORMATS)}")
    value_range = parse_range(args.range)
    if value_range is not None and suffix != ".png":
        raise ValueError(f"--range applies to a .png preview only (--out {args.out} stores the values themselves)")
    check_writable(out)  # before the work
    left = read_image(args.left, "left")
    right = read_image(args.right, "right")
    if left.shape[:2] != right.shape[:2]:
        raise ValueError(
            f"left image {args.left} is {left.shape[1]}x{left.shape[0]} but right image "
            f"{args.right} is {right.shape[1]}x{right.shape[0]}"
        )
    if (left.ndim == 3) != (right.ndim == 3):  # one grey, one colour: match them
        if left.ndim == 3:
            left = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        else:
            right = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    window = args.window if args.window is not None else (evaluation.SGBM_WINDOW if args.method == "sgbm" else 13)
    start = time.perf_counter()
    result = stereo.disparity(left, right, method=args.method, max_disparity=args.max_disparity, window=window)
    elapsed_ms = 1000.0 * (time.perf_counter() - start)
    if suffix == ".npy":
        buffer = io.BytesIO()
        np.save(buffer, result.astype(np.float32), allow_pickle=False)
        atomic_write_bytes(out, buffer.getvalue())
    elif suffix == ".pfm":
        atomic_write_bytes(out, encode_pfm(result))
    else:
        atomic_write_bytes(out, preview_png(result, value_range))
    valid = np.isfinite(result)
    span = f"{result[valid].min():.2f}-{result[valid].max():.2f} px" if valid.any() else "no valid disparity"
    if suffix == ".png" and valid.any():
        lo, hi = map_range(result, value_range)
        span += f", colours {_label(lo)}-{_label(hi)} px"
    print(
        f"wrote {out} ({result.shape[1]}x{result.shape[0]}, {args.method} window {window}, "
        f"density {100.0 * valid.mean():.1f}%, {span}, {elapsed_ms:.1f} ms)"
    )
    return 0


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def run_evaluate(args: argparse.Namespace) -> int:
    """Run ``ranging evaluate``; errors are raised for the CLI to print."""
    windows = parse_windows(args.windows)
    folders = evaluation.find_scenes(args.scenes) if args.scenes else evaluation.default_scene_dirs()
    cv2.setNumThreads(1)  # one thread: the times compare like with like (and with the daemon's budget)

    line = Progress(every=0)  # on a terminal one self-overwriting line, in a log one line per job

    def progress(message: str, first: bool = True) -> None:
        line.update(f"evaluate: {message}", force=first)

    scenes = [evaluation.load_scene(folder) for folder in folders]
    progress(f"{len(scenes)} scene(s) loaded")
    report = evaluation.evaluate(scenes, method=args.method, windows=windows, progress=progress)
    line.done(clear=True)
    if args.json:
        print(json.dumps(_json_safe(report), indent=1))
    else:
        print(evaluation.format_report(report))
    return 0
