"""``ranging calibrate regression``: the distance–disparity regression fitted to samples and stored in
the calibration file.

Samples: a CSV ``disparity_px,distance_cm``, or a CSV ``left,right,distance_cm,x0,y0,x1,y1`` of image
pairs of a target at known distances (paths relative to the CSV; a folder means its samples.csv),
measured through the calibration with the matcher.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import re
from pathlib import Path

import cv2
import numpy as np

from service.calib.calibration import load_calibration, rectify_pair, save_calibration
from service.cli.progress import Progress

log = logging.getLogger(__name__)


def register(sub) -> None:
    """Add ``regression`` to the ``ranging calibrate`` sub-commands."""
    reg = sub.add_parser(
        "regression",
        help="fit the distance–disparity regression and store it in a calibration file",
        description="Fit distance = poly(1/disparity), order by cross-validated RMSE, from samples: a CSV "
        "disparity_px,distance_cm, or a CSV left,right,distance_cm,x0,y0,x1,y1 of image pairs of a target "
        "at known distances (paths relative to the CSV; a folder means its samples.csv).",
    )
    reg.add_argument("--calibration", required=True, metavar="CALIB")
    reg.add_argument("--samples", required=True, metavar="FILE")
    reg.add_argument("--out", metavar="CALIB.yaml", help="write here instead of updating --calibration")
    reg.add_argument("--orders", default="1-6", metavar="A-B", help="polynomial orders to compare (default 1-6)")
    reg.add_argument("--folds", type=int, default=5, help="cross-validation folds (default 5)")
    reg.add_argument("--method", default="cbma", help="matcher for image samples (default cbma)")
    reg.add_argument("--max-disparity", type=int, default=64, metavar="N", help="for image samples (default 64)")
    reg.add_argument("--json", action="store_true")
    reg.set_defaults(func=run_regression)


def _parse_orders(text: str) -> list[int]:
    match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text)
    if match:
        lo = int(match.group(1))
        hi = int(match.group(2) or lo)
        if 1 <= lo <= hi:
            return list(range(lo, hi + 1))
    try:
        values = sorted({int(v) for v in text.split(",")})
    except ValueError:
        values = []
    if not values or values[0] < 1:
        raise ValueError(f"--orders {text!r}: expected A-B or a comma list of orders ≥ 1")
    return values


def _float(value: str, where: str, column: str) -> float:
    """A finite number from a CSV cell; `ValueError` naming the line and column."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {column} {value!r} is not a number") from None
    if not math.isfinite(out):
        raise ValueError(f"{where}: {column} {value!r} is not finite")
    return out


IMAGE_COLUMNS = ["left", "right", "distance_cm", "x0", "y0", "x1", "y1"]


def read_samples(
    path: str | Path, calibration, *, method: str, max_disparity: int, progress: Progress | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Samples (disparity px, distance cm) from a CSV of numbers or of image pairs (see the help)."""
    path = Path(path)
    if path.is_dir():
        path = path / "samples.csv"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"--samples {path}: no such file") from None
    rows = [
        r for r in csv.reader(line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#"))
    ]
    if not rows:
        raise ValueError(f"{path}: no samples")
    header = [h.strip().lower() for h in rows[0]]
    body = rows[1:]
    if not body:
        raise ValueError(f"{path}: a header but no samples")
    if header[:2] == ["disparity_px", "distance_cm"]:
        return _numeric_samples(path, body)
    if header[: len(IMAGE_COLUMNS)] != IMAGE_COLUMNS:
        raise ValueError(
            f"{path}: header must be 'disparity_px,distance_cm' or '{','.join(IMAGE_COLUMNS)}', "
            f"got {','.join(header)!r}"
        )
    return _image_samples(path, body, calibration, method=method, max_disparity=max_disparity, progress=progress)


def _numeric_samples(path: Path, body: list[list[str]]) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``disparity_px,distance_cm`` (data from line 2)."""
    d, z = [], []
    for i, row in enumerate(body, start=2):
        if len(row) < 2:
            raise ValueError(f"{path} line {i}: expected disparity_px,distance_cm")
        d.append(_float(row[0], f"{path} line {i}", "disparity_px"))
        z.append(_float(row[1], f"{path} line {i}", "distance_cm"))
    return np.array(d), np.array(z)


def _image_samples(
    path: Path, body: list[list[str]], calibration, *, method: str, max_disparity: int, progress: Progress | None
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of `IMAGE_COLUMNS`: each pair rectified and matched, the ROI's disparity measured; a pair with
    no valid disparity there is skipped (with a warning)."""
    from service.fusion import depth
    from service.stereo import matcher as stereo

    rect = calibration.rectification()
    d, z = [], []
    for i, row in enumerate(body, start=2):
        where = f"{path} line {i}"
        if len(row) < len(IMAGE_COLUMNS):
            raise ValueError(f"{where}: expected {','.join(IMAGE_COLUMNS)}")
        images = [_read_colour(path.parent / row[column].strip(), where) for column in (0, 1)]
        calibration.check_image(images[0], name=f"{where}: image {row[0].strip()}")
        distance = _float(row[2], where, "distance_cm")
        roi = tuple(int(_float(v, where, "roi")) for v in row[3:7])
        left, right = rectify_pair(calibration, images[0], images[1])
        disparity = stereo.disparity(left, right, method=method, max_disparity=max_disparity)
        m = depth.measure_roi(
            disparity, roi, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, cx=rect.cx, cy=rect.cy
        )
        if progress:
            progress.update(
                f"regression: sample {i - 1}/{len(body)}: {distance:g} cm, disparity {m.disparity_px:.2f} px",
                force=i - 1 == len(body),
            )
        if not math.isfinite(m.disparity_px):
            log.warning("%s: no valid disparity in the ROI; sample skipped", where)
            continue
        d.append(m.disparity_px)
        z.append(distance)
    return np.array(d), np.array(z)


def _read_colour(image_path: Path, where: str) -> np.ndarray:
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{where}: cannot read image {image_path}")
    return image


def run_regression(args: argparse.Namespace) -> int:
    """``ranging calibrate regression``."""
    from service.fusion import regression

    calibration = load_calibration(args.calibration)
    orders = _parse_orders(args.orders)
    progress = Progress()
    d, z = read_samples(
        args.samples, calibration, method=args.method, max_disparity=args.max_disparity, progress=progress
    )
    progress.done()
    model = regression.fit_distance_regression(d, z, orders=orders, folds=args.folds)
    report = model.report(d, z)
    out = Path(args.out) if args.out else Path(args.calibration)
    save_calibration(calibration.replace(regression=model.to_dict()), out)
    if args.json:
        print(json.dumps({"out": str(out), "regression": model.to_dict(), "report": report.to_dict()}))
    else:
        cv = ", ".join(f"{k}: {'-' if v is None else f'{v:.3f}'}" for k, v in model.cv_rmse_cm.items())
        print(f"order {model.order} (cross-validated RMSE cm by order: {cv})")
        print(report.format_table())
        print(f"stored in {out}")
    return 0
