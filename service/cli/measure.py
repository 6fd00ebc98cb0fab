"""``ranging measure``: the distance of a region of a stereo pair, from a calibration file.

    ranging measure --calibration CALIB LEFT RIGHT --roi x0,y0,x1,y1 [--method M] [--json]

The pair is rectified with the calibration, the disparity computed with ``--method``, and the
ROI measured with `service.fusion.depth.measure_roi` (the calibration's distance regression is used when
it holds one). CBMA's map is taken with ``fill=False``: only pixels in the cells of blocks that
really matched count, so a ROI where nothing matched (an untextured surface, a target nearer
than the search range or than the common field of view allows) gets no measurement instead of
its neighbours' interpolated values, and the confidence falls with the matched share of the ROI.
``--dense`` measures the interpolated map instead (every pixel has a value; not recommended).

The search range follows from ``--min-range`` (default 0.3 m) and the calibration
(`service.fusion.depth.search_range_px`), unless ``--max-disparity`` fixes it. A ROI nearer than that
range is *too close*: the matcher flags blocks whose cost still falls at the last disparity, or
is lower past it, and such a ROI gets no distance — one line saying so, exit 1.

``--json`` prints exactly ``{"depth_cm", "range_cm", "disparity_px", "confidence", "too_close",
"nearest_cm"}`` (``null`` where nothing was measurable, then ``"confidence": 0.0``;
``nearest_cm``: the nearest depth the search measures). Exit 0 with a measurement (check its
confidence: below ~0.2 little of the ROI agrees), 1 when the ROI holds no matched disparity or
is too close (the JSON is still printed, with nulls), 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys

from service.cli.stereo import read_image
from service.fusion import depth as depth_mod
from service.fusion.regression import DistanceRegression
from service.stereo import matcher as stereo

log = logging.getLogger(__name__)

EXIT_NO_MEASUREMENT = 1


def register(subparsers) -> None:
    """Add this group's sub-commands to the ``ranging`` parser."""
    parser = subparsers.add_parser(
        "measure",
        help="distance of an image region from a calibrated stereo pair",
        description="Rectify a pair with a calibration, compute its disparity and measure a region "
        "of the left view (depth along the optical axis, 3-D range, disparity, confidence).",
    )
    parser.add_argument("--calibration", required=True, metavar="CALIB", help="stereo calibration (OpenCV YAML)")
    parser.add_argument("left", metavar="LEFT", help="left image (raw, as grabbed)")
    parser.add_argument("right", metavar="RIGHT", help="right image (raw, as grabbed)")
    parser.add_argument(
        "--roi",
        required=True,
        metavar="x0,y0,x1,y1",
        help="region of the left rectified view, pixels (x1, y1 exclusive)",
    )
    parser.add_argument("--method", default="cbma", choices=stereo.METHODS, help="matcher (default cbma)")
    parser.add_argument(
        "--min-range",
        type=float,
        default=0.3,
        metavar="M",
        help="nearest distance to measure, m (default 0.3): sets the search range",
    )
    parser.add_argument(
        "--max-disparity",
        type=int,
        default=None,
        metavar="N",
        help="disparities searched 0..N-1 px (default: from --min-range and the calibration)",
    )
    parser.add_argument(
        "--window", type=int, default=None, metavar="W", help="odd matcher window in px (default: the matcher's own)"
    )
    parser.add_argument(
        "--dense", action="store_true", help="cbma: measure the interpolated (filled) map, not only the matched blocks"
    )
    parser.add_argument(
        "--no-regression", action="store_true", help="use z = f·B/d even when the calibration holds a regression"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run_measure)


def run_measure(args: argparse.Namespace) -> int:
    """Run ``ranging measure``; returns the exit code (errors raised for the CLI to print)."""
    # Imported here: the calibration module is only needed by this command.
    from service.calib.calibration import load_calibration, rectify_pair

    calibration = load_calibration(args.calibration)
    roi = depth_mod.parse_roi(args.roi)
    left = read_image(args.left, "left")
    right = read_image(args.right, "right")
    if left.shape != right.shape:
        raise ValueError(
            f"left image {args.left} is {left.shape[1]}x{left.shape[0]} but right image {args.right} is "
            f"{right.shape[1]}x{right.shape[0]}"
        )
    calibration.check_image(left, name=f"left image {args.left}")
    width, height = calibration.image_size
    x0, y0, x1, y1 = roi
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(
            f"--roi {args.roi}: empty or outside the {width}x{height} image "
            f"(need 0 <= x0 < x1 <= {width}, 0 <= y0 < y1 <= {height}; x1, y1 exclusive)"
        )
    rect_left, rect_right = rectify_pair(calibration, left, right)
    rect = calibration.rectification()
    if args.max_disparity is None:
        if not (math.isfinite(args.min_range) and args.min_range > 0):
            raise ValueError(f"--min-range {args.min_range}: must be a positive distance in metres")
        args.max_disparity = depth_mod.search_range_px(
            focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, min_range_cm=100.0 * args.min_range, width=width
        )
    nearest_cm = (
        depth_mod.nearest_measurable_cm(args.max_disparity, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm)
        if args.max_disparity >= 3
        else math.nan
    )

    options = {} if args.window is None else {"window": args.window}
    if args.method in ("cbma", "cbma-adaptive") and not args.dense:
        options["fill"] = False  # NaN where no block matched: measure only what was measured
    disparity = stereo.disparity(rect_left, rect_right, method=args.method, max_disparity=args.max_disparity, **options)

    regression = None
    if calibration.regression and not args.no_regression:
        try:
            regression = DistanceRegression.from_dict(calibration.regression)
        except ValueError as exc:
            raise ValueError(f"{args.calibration}: bad distance regression ({exc})") from None
    result = depth_mod.measure_roi(
        disparity,
        roi,
        focal_px=rect.focal_px,
        baseline_cm=rect.baseline_cm,
        cx=rect.cx,
        cy=rect.cy,
        regression=regression,
    )
    if args.json:
        print(
            json.dumps(dict(result.to_dict(), nearest_cm=round(nearest_cm, 1) if math.isfinite(nearest_cm) else None))
        )
    elif result.too_close:
        print(
            f"too close: ROI {x0},{y0},{x1},{y1} is nearer than {nearest_cm:.0f} cm, the nearest this search measures "
            f"({args.max_disparity} disparities); lower --min-range to measure nearer"
        )
    else:
        if math.isfinite(result.depth_cm):
            print(
                f"depth {result.depth_cm:.1f} cm, range {result.range_cm:.1f} cm, disparity "
                f"{result.disparity_px:.2f} px, confidence {result.confidence:.2f} "
                f"({100 * result.valid_fraction:.0f}% of the ROI valid, spread {result.spread_px:.2f} px; "
                f"{'regression' if regression is not None else 'z = f·B/d'})"
            )
        else:
            print(
                f"no valid disparity in ROI {x0},{y0},{x1},{y1} ({args.method}, max disparity {args.max_disparity}): "
                f"no block matched there (untextured, or nearer than the search range or the common field allow)"
            )
    if result.too_close:
        print(f"ranging: too close: ROI {args.roi} is nearer than {nearest_cm:.0f} cm (no distance)", file=sys.stderr)
        return EXIT_NO_MEASUREMENT
    if not math.isfinite(result.depth_cm):
        print(f"ranging: no valid disparity in ROI {args.roi} (nothing in it was matched)", file=sys.stderr)
        return EXIT_NO_MEASUREMENT
    return 0
