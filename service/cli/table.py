"""``ranging table …``: the adapted-scale floor table.

    ranging table ribbon RIBBON.toml --out DIR
    ranging table build IMAGE[@OFFSET[,START]] [...] --ribbon RIBBON.toml [--out TABLE] [--camera-id ID]
                        [--calibration CALIB.yaml [--rectified] | --intrinsics F,CX,CY]
    ranging table lookup TABLE --point u,v [--point u,v ...] [--json]
    ranging table report TABLE [IMAGE ...] --truth FILE [--calibration CALIB.yaml] [--plot PNG] [--json]

``IMAGE@OFFSET[,START]``: the ribbon in that image lay with its centre line ``OFFSET`` cm to the
right (negative: left) of the robot's heading, and (optionally) its near end ``START`` cm in
front of the camera's foot point instead of the ribbon file's ``start_cm``; e.g.
``left.png@-60,120``. Without ``@`` the offset is 0. Every image must come from the same camera
in the same pose. With ``--calibration`` the images are the left camera's frames as grabbed: they are
rectified through the calibration (``--rectified``: they already are), and the table is in the
rectified left camera's pixel frame, the one the daemon measures in.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration_tables.report import evaluate, format_table8, load_truth, write_plot
from calibration_tables.ribbon import load_ribbon, write_ribbon_svgs
from calibration_tables.table import (
    DEFAULT_LATERAL_MARGIN_CM,
    FloorTable,
    build_table,
    default_table_path,
    load_table,
    save_table,
)
from service.calib.calibration import load_calibration, rectify_left, rectify_left_points
from service.core.fileio import check_writable

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_LAYOUT = re.compile(rf"^(?P<path>.+)@(?P<offset>{_NUM})(?:,(?P<start>{_NUM}))?$")


def register(subparsers) -> None:
    """Add this group's sub-commands to the ``ranging`` parser."""
    parser = subparsers.add_parser(
        "table",
        help="adapted-scale floor table: ribbon, build, lookup, report",
        description="The adapted-scale floor lookup table (Zuckerman & Kolberg 2017).",
    )
    sub = parser.add_subparsers(dest="table_command", metavar="SUBCOMMAND", parser_class=type(parser))
    sub.required = True
    _add_ribbon(sub)
    _add_build(sub)
    _add_lookup(sub)
    _add_report(sub)


def _add_ribbon(sub) -> None:
    p = sub.add_parser("ribbon", help="write a printable ribbon (SVG pages at true scale, A4)")
    p.add_argument("ribbon", metavar="RIBBON.toml", help="ribbon file (or a shipped name: scale1, scale2)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the SVG pages")
    p.set_defaults(func=run_ribbon)


def _add_build(sub) -> None:
    p = sub.add_parser(
        "build",
        help="build a floor table from images of the ribbon",
        description="Build the floor table from photos of the ribbon (near end in view): as grabbed by "
        "the left camera with --calibration (rectified through it), else rectified photos. "
        "IMAGE@OFFSET[,START]: ribbon centre line OFFSET cm right of the heading, near end START cm "
        "from the camera's foot point (default: the ribbon file's start_cm).",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE[@OFFSET[,START]]")
    p.add_argument(
        "--ribbon", required=True, metavar="RIBBON.toml", help="ribbon file (or a shipped name: scale1, scale2)"
    )
    p.add_argument("--out", metavar="TABLE", help="table file (default calibration_tables/<camera-id>_<W>x<H>.npz)")
    p.add_argument("--camera-id", default="", metavar="ID", help="recorded in the table")
    p.add_argument(
        "--lateral-margin",
        type=float,
        default=DEFAULT_LATERAL_MARGIN_CM,
        metavar="CM",
        help=f"valid this far beside the ribbons, cm (default {DEFAULT_LATERAL_MARGIN_CM:g})",
    )
    p.add_argument(
        "--model",
        default="auto",
        choices=("auto", "pinhole", "homography"),
        help="floor model (default auto: pinhole unless it fits clearly worse)",
    )
    known = p.add_mutually_exclusive_group()
    known.add_argument(
        "--calibration",
        metavar="CALIB.yaml",
        help="the rig's stereo calibration: the photos are taken as grabbed by the left camera and "
        "rectified through it; the table is in the rectified left frame the daemon measures in, fitted "
        "with its f, cx, cy (better lateral and far field)",
    )
    known.add_argument(
        "--intrinsics", metavar="F,CX,CY", help="the rectified camera's focal length and principal point, px"
    )
    p.add_argument(
        "--rectified",
        action="store_true",
        help="the photos are already rectified (with --calibration: only its f, cx, cy are used); "
        "without --calibration the photos must be rectified anyway",
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run_build)


def _add_lookup(sub) -> None:
    p = sub.add_parser("lookup", help="floor distance of image points")
    p.add_argument("table", metavar="TABLE")
    p.add_argument("--point", action="append", required=True, metavar="u,v", help="image point, px (repeatable)")
    p.add_argument("--json", action="store_true", help='print {"points": [...]}')
    p.set_defaults(func=run_lookup)


def _add_report(sub) -> None:
    p = sub.add_parser(
        "report",
        help="accuracy against ground truth (Table 8, Figure 12)",
        description="Mean relative error per range (80-190, 200-300, 310-410 cm) of the table's "
        "distances at ground-truth image points, and a PNG plot of error against distance. "
        'TRUTH: CSV with header u,v,distance_cm[,image] or JSON {"points": [{u, v, distance_cm}]}.',
    )
    p.add_argument("table", metavar="TABLE")
    p.add_argument("images", nargs="*", metavar="IMAGE", help="images the truth points come from (size-checked)")
    p.add_argument("--truth", required=True, metavar="FILE")
    p.add_argument(
        "--calibration",
        metavar="CALIB.yaml",
        help="the truth points (and IMAGEs) are in the left camera's frames as grabbed: they are mapped "
        "into the table's rectified frame through this calibration",
    )
    p.add_argument("--plot", metavar="PNG", help="error plot (default: TABLE with _errors.png)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run_report)


def parse_image_arg(text: str) -> tuple[str, float, float | None]:
    """``IMAGE[@OFFSET[,START]]`` → (path, offset_cm, start_cm or None); `ValueError` naming the argument."""
    match = _LAYOUT.match(text)
    if match is None:
        if "@" in text and not Path(text).exists():
            raise ValueError(f"image argument {text!r}: expected IMAGE@OFFSET_CM[,START_CM] (numbers in cm)")
        return text, 0.0, None
    offset = float(match["offset"])
    start = float(match["start"]) if match["start"] is not None else None
    if not math.isfinite(offset) or (start is not None and not (math.isfinite(start) and start > 0)):
        raise ValueError(f"image argument {text!r}: offset must be finite and START > 0")
    return match["path"], offset, start


def read_image(path: str) -> "cv2.Mat":
    """Read an image as BGR; `ValueError` naming the file."""
    if not Path(path).is_file():
        raise ValueError(f"image {path}: no such file")
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"image {path}: not a readable image")
    return image


def parse_point(text: str) -> tuple[float, float]:
    """``u,v`` → floats; `ValueError` naming the value."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        u, v = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"--point {text!r}: expected u,v (two numbers, px)") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"--point {text!r}: u and v must be finite")
    return u, v


def run_ribbon(args: argparse.Namespace) -> int:
    spec = load_ribbon(args.ribbon)
    name = Path(args.ribbon).stem or "ribbon"
    paths = write_ribbon_svgs(spec, args.out, name=name)
    print(
        f"wrote {len(paths)} A4 pages to {args.out} ({spec.length_cm:g} cm of ribbon, {spec.width_cm:g} cm wide, "
        f"{spec.start_cm:g}-{spec.end_cm:g} cm); print at 100 % and check the 100 mm bar"
    )
    return 0


@dataclass
class BuildInputs:
    """What ``table build`` fits: the photos (rectified), where each ribbon lay, the known intrinsics.

    Attributes
    ----------
    layouts : list of (str, float, float or None)
        Per photo: path, offset_cm, start_cm (None: the ribbon file's).
    images : list of ndarray
        The photos in the rectified left frame (rectified here unless given so).
    intrinsics : dict or None
        ``{"f_px", "cx", "cy"}`` of the rectified left camera, px, when known.
    rectified_by : str or None
        The calibration the photos were rectified through (None: given rectified).
    """

    layouts: list[tuple[str, float, float | None]]
    images: list[np.ndarray]
    intrinsics: dict | None = None
    rectified_by: str | None = None


def read_build_inputs(args: argparse.Namespace) -> BuildInputs:
    """Read the photos of ``table build`` and, with ``--calibration``, rectify them through it."""
    layouts = [parse_image_arg(a) for a in args.images]
    inputs = BuildInputs(layouts, [read_image(path) for path, _, _ in layouts])
    if args.calibration:
        calibration = load_calibration(args.calibration)
        for (path, _, _), image in zip(layouts, inputs.images):
            size = (image.shape[1], image.shape[0])
            if tuple(calibration.image_size) != size:
                raise ValueError(
                    f"image {path} is {size[0]}x{size[1]} but calibration {args.calibration} is for "
                    f"{calibration.image_size[0]}x{calibration.image_size[1]} images"
                )
        rect = calibration.rectification()
        inputs.intrinsics = {"f_px": rect.focal_px, "cx": rect.cx, "cy": rect.cy}
        if not args.rectified:
            inputs.images = [rectify_left(calibration, image) for image in inputs.images]
            inputs.rectified_by = str(args.calibration)
    elif args.intrinsics:
        inputs.intrinsics = parse_intrinsics(args.intrinsics)
    return inputs


def parse_intrinsics(text: str) -> dict:
    """``F,CX,CY`` → ``{"f_px", "cx", "cy"}``; `ValueError` naming ``--intrinsics``."""
    parts = text.split(",")
    try:
        f_px, cx, cy = (float(x) for x in parts)
    except ValueError:
        raise ValueError(f"--intrinsics {text!r}: expected F,CX,CY (three numbers, px)") from None
    return {"f_px": f_px, "cx": cx, "cy": cy}


def run_build(args: argparse.Namespace) -> int:
    if args.out:
        check_writable(Path(args.out))
    spec = load_ribbon(args.ribbon)
    inputs = read_build_inputs(args)
    table = build_table(
        inputs.images,
        spec,
        offsets_cm=[o for _, o, _ in inputs.layouts],
        starts_cm=[s for _, _, s in inputs.layouts],
        camera_id=args.camera_id,
        sources=[f"image {path}" for path, _, _ in inputs.layouts],
        lateral_margin_cm=args.lateral_margin,
        model_name=args.model,
        intrinsics=inputs.intrinsics,
    )
    table.header["rectified_by"] = inputs.rectified_by  # None: the photos were given rectified
    out = Path(args.out) if args.out else default_table_path(args.camera_id, table.image_size)
    save_table(table, out)
    if args.json:
        print(json.dumps(build_summary(table, out)))
    else:
        print(build_line(table, out))
    return 0


def build_summary(table: FloorTable, out: Path) -> dict:
    """The ``table build --json`` object."""
    fit, field = table.header["fit"], table.header["field"]
    return {
        "table": str(out),
        "image_size": list(table.image_size),
        "camera_id": table.camera_id,
        "model": fit["model"],
        "rms_px": fit["rms_px"],
        "corners": fit["corners"],
        "outliers": fit["outliers"],
        "images": table.header["images"],
        "field": field,
        "rectified_by": table.header["rectified_by"],
    }


def build_line(table: FloorTable, out: Path) -> str:
    """The one line ``table build`` prints without ``--json``."""
    fit, field = table.header["fit"], table.header["field"]
    used = sum(i["edges_used"] for i in table.header["images"])
    return (
        f"wrote {out}: {table.width}x{table.height}, {used} stripe edges from {len(table.header['images'])} "
        f"image(s), {fit['model']} fit {fit['rms_px']:.2f} px rms; valid {field['forward_cm'][0]:g}-"
        f"{field['forward_cm'][1]:g} cm forward, {field['lateral_cm'][0]:g} to {field['lateral_cm'][1]:g} cm "
        f"lateral ({field['valid_pixels']} pixels)"
    )


def run_lookup(args: argparse.Namespace) -> int:
    points = [parse_point(p) for p in args.point]
    table = load_table(args.table)
    out = []
    for u, v in points:
        hit = table.lookup(u, v)
        if hit is None:
            out.append({"u": u, "v": v, "distance_cm": None, "forward_cm": None, "lateral_cm": None, "outside": True})
        else:
            forward, lateral, distance = hit
            out.append(
                {
                    "u": u,
                    "v": v,
                    "distance_cm": round(distance, 2),
                    "forward_cm": round(forward, 2),
                    "lateral_cm": round(lateral, 2),
                    "outside": False,
                }
            )
    if args.json:
        print(json.dumps({"points": out}))
    else:
        for p in out:
            if p["outside"]:
                print(f"({p['u']:g}, {p['v']:g}): outside the table's field")
            else:
                print(
                    f"({p['u']:g}, {p['v']:g}): {p['distance_cm']:.1f} cm (forward {p['forward_cm']:.1f}, "
                    f"lateral {p['lateral_cm']:+.1f})"
                )
    return 0


def run_report(args: argparse.Namespace) -> int:
    table = load_table(args.table)
    for path in args.images:
        image = read_image(path)
        table.check_image_size((image.shape[1], image.shape[0]), source=f"image {path} against table {args.table}")
    truth = load_truth(args.truth)
    if args.calibration:
        truth = _rectified_truth(truth, table, args)
    result = evaluate(table, truth)
    plot = Path(args.plot) if args.plot else Path(args.table).with_name(Path(args.table).stem + "_errors.png")
    write_plot(result, plot)
    if args.json:
        print(json.dumps({"ranges": result["ranges"], "overall": result["overall"], "plot": str(plot)}))
    else:
        print(format_table8(result))
        print(f"plot: {plot}", file=sys.stderr)
    return 0


def _rectified_truth(truth, table: FloorTable, args: argparse.Namespace):
    """Truth points given in the raw left frame, mapped into the table's rectified frame."""
    calibration = load_calibration(args.calibration)
    table.check_image_size(
        tuple(calibration.image_size), source=f"calibration {args.calibration} against table {args.table}"
    )
    uv = rectify_left_points(calibration, np.column_stack([truth.u, truth.v]))
    return dataclasses.replace(truth, u=uv[:, 0], v=uv[:, 1])
