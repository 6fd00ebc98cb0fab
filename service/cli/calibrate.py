"""``ranging calibrate …``: stereo chessboard calibration, rectified pairs, ROS import, distance regression.

    ranging calibrate stereo --pairs DIR --board COLSxROWS --square SIZE --out CALIB.yaml [--json]
    ranging calibrate stereo --left v4l2:/dev/video0 --right v4l2:/dev/video1 --board 7x6 --square 2.5 --out CALIB.yaml
    ranging calibrate ideal --size 320x240 --focal-px F --baseline-cm B [--cx CX --cy CY] --out CALIB.yaml
    ranging calibrate ideal --from calib.txt [--size WxH] --out CALIB.yaml   (Middlebury/ETH3D, KITTI)
    ranging calibrate ros LEFT.yaml RIGHT.yaml --out CALIB.yaml [--units cm]
    ranging calibrate regression --calibration CALIB --samples FILE [--out CALIB2.yaml]

Progress goes to stderr, results to stdout (``--json``: one JSON object). Files are written
atomically. Bad input: one message, exit 2 (raised as RangingError/ValueError/OSError for
``service.cli.main`` to print). The live mode of ``stereo`` is `service.cli.calibrate_live`, the
``regression`` command `service.cli.calibrate_regression`; ``ranging setup`` (`service.cli.setup`)
chains ``stereo`` with the table's commands.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.calib.calibration import UNITS_CM, rectified_calibration, save_calibration
from service.calib.chessboard import Board, PairCorners, calibrate_stereo, find_corners, match_orientation, parse_board
from service.calib.datasets import FORMAT_NAMES, parse_dataset_calibration
from service.calib.ros import calibration_from_ros, load_ros_camera_info
from service.cli import calibrate_regression
from service.cli.calibrate_live import run_live
from service.cli.progress import Progress
from service.core.errors import CalibrationError
from service.core.fileio import check_writable

log = logging.getLogger(__name__)

# A printed chessboard's square, cm: outside this range the number is almost surely in another unit
# (60.5 mm typed where cm are expected gives a 60 cm square and a baseline ten times too long).
SQUARE_MIN_CM = 0.5
SQUARE_MAX_CM = 20.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
_PAIR_PATTERNS = (
    (re.compile(r"^(\d+)_([LR])$", re.IGNORECASE), lambda m: (m.group(1), m.group(2).upper())),
    (re.compile(r"^(left|right)_?(\d+)$", re.IGNORECASE), lambda m: (m.group(2), m.group(1)[0].upper())),
)


def register(subparsers) -> None:
    """Add this group's sub-commands to the ``ranging`` parser."""
    parser = subparsers.add_parser(
        "calibrate",
        help="stereo calibration: chessboard pairs or cameras, ROS import, ideal (already rectified), "
        "distance regression",
        description="Calibrate a stereo rig and store the result as an OpenCV YAML calibration file.",
    )
    sub = parser.add_subparsers(dest="calibrate_command", metavar="KIND", parser_class=type(parser))
    sub.required = True

    _add_stereo(sub)
    _add_ideal(sub)
    _add_ros(sub)
    calibrate_regression.register(sub)


def _add_stereo(sub) -> None:
    st = sub.add_parser(
        "stereo",
        help="chessboard stereo calibration from image pairs or two cameras",
        description="Find a chessboard in pairs of images (N_L.png/N_R.png or left_N/right_N in --pairs DIR, "
        "or live from --left/--right cameras), calibrate each camera, then the pair, then rectify.",
    )
    src = st.add_mutually_exclusive_group(required=True)
    src.add_argument("--pairs", metavar="DIR", help="folder of image pairs N_L.png/N_R.png (or left_N/right_N)")
    src.add_argument(
        "--left", metavar="URL", help="live mode: left camera (v4l2:/dev/videoN, or file:PATTERN for a recording)"
    )
    st.add_argument("--right", metavar="URL", help="live mode: right camera")
    st.add_argument("--board", required=True, metavar="COLSxROWS", help="inner corners of the board, e.g. 7x6")
    st.add_argument(
        "--square", required=True, type=float, metavar="SIZE", help="square side, in --units (T is in this unit)"
    )
    st.add_argument("--units", default="cm", choices=("mm", "cm", "m"), help="unit of --square (default cm)")
    st.add_argument("--out", required=True, metavar="CALIB.yaml", help="calibration file to write")
    st.add_argument("--json", action="store_true", help="print the result as one JSON object")
    st.add_argument(
        "--force", action="store_true", help=f"accept a --square outside {SQUARE_MIN_CM:g}-{SQUARE_MAX_CM:g} cm"
    )
    live = st.add_argument_group("live mode")
    live.add_argument(
        "--count", type=int, default=20, metavar="N", help="pairs to take before calibrating (default 20)"
    )
    live.add_argument(
        "--min-move",
        type=float,
        default=0.05,
        metavar="F",
        help="take a pair only when the board moved by this fraction of the image diagonal (default 0.05)",
    )
    live.add_argument(
        "--still-px",
        type=float,
        default=2.0,
        metavar="PX",
        help="...and moved less than this between consecutive frames (default 2; 0: no check)",
    )
    live.add_argument("--width", type=int, default=None, help="camera frame width to request")
    live.add_argument("--height", type=int, default=None, help="camera frame height to request")
    live.add_argument("--save-pairs", metavar="DIR", help="also write the pairs taken as DIR/N_L.png, DIR/N_R.png")
    live.add_argument(
        "--max-frames", type=int, default=None, metavar="N", help="stop after N frames (default: no limit)"
    )
    st.set_defaults(func=run_stereo)


def _add_ideal(sub) -> None:
    ideal = sub.add_parser(
        "ideal",
        help="calibration file for a pair that is already rectified (known f and baseline, or a dataset's calib file)",
        description="Write the calibration of a rectified, distortion-free pair: from --size, --focal-px and "
        "--baseline-cm (a known rig, a simulator), or --from a dataset's calibration file: Middlebury 2014 / ETH3D "
        "calib.txt (cam0=[f 0 cx; ...], cam1=..., baseline= in mm, width=, height=) or KITTI (P_rect_02 and "
        "P_rect_03, or P2 and P3). With --size other than the file's, the intrinsics are scaled (a resized pair).",
    )
    ideal.add_argument(
        "--size", metavar="WxH", help="image size, px (e.g. 320x240); with --from: optional unless the file lacks it"
    )
    ideal.add_argument("--focal-px", type=float, metavar="F", help="focal length, px")
    ideal.add_argument("--baseline-cm", type=float, metavar="B", help="distance between the optical centres, cm")
    ideal.add_argument("--cx", type=float, help="principal point column, px (default (W-1)/2)")
    ideal.add_argument("--cy", type=float, help="principal point row, px (default (H-1)/2)")
    ideal.add_argument(
        "--from", dest="from_file", metavar="FILE", help="Middlebury/ETH3D calib.txt or a KITTI calibration file"
    )
    ideal.add_argument("--out", required=True, metavar="CALIB.yaml")
    ideal.add_argument("--json", action="store_true")
    ideal.set_defaults(func=run_ideal)


def _add_ros(sub) -> None:
    ros = sub.add_parser(
        "ros",
        help="import a ROS camera_info YAML pair",
        description="Convert a left/right pair of ROS camera_info YAML files into a calibration file.",
    )
    ros.add_argument("left_info", metavar="LEFT.yaml")
    ros.add_argument("right_info", metavar="RIGHT.yaml")
    ros.add_argument("--out", required=True, metavar="CALIB.yaml")
    ros.add_argument("--units", default="cm", choices=("mm", "cm", "m"), help="unit of T in the output (default cm)")
    ros.add_argument("--json", action="store_true")
    ros.set_defaults(func=run_ros)


# -- pairs on disk ------------------------------------------------------------------------------------
def find_pair_files(folder: str | Path) -> tuple[list[tuple[str, Path, Path]], dict[str, str]]:
    """Image pairs in ``folder``: ``N_L``/``N_R`` or ``left_N``/``right_N`` (any image suffix).

    Returns ``([(name, left, right), ...] sorted by number, {name: reason})`` for unmatched files.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"--pairs {folder}: not a folder")
    sides: dict[str, dict[str, Path]] = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        for pattern, parts in _PAIR_PATTERNS:
            match = pattern.match(path.stem)
            if match:
                name, side = parts(match)
                slot = sides.setdefault(name, {})
                if side in slot:
                    raise ValueError(
                        f"--pairs {folder}: two {side} images for pair {name} ({slot[side].name}, {path.name})"
                    )
                slot[side] = path
                break
    pairs, unmatched = [], {}
    for name in sorted(sides, key=lambda n: (int(n), n)):
        slot = sides[name]
        if "L" in slot and "R" in slot:
            pairs.append((name, slot["L"], slot["R"]))
        else:
            unmatched[name] = f"no {'right' if 'L' in slot else 'left'} image"
    if not pairs:
        raise ValueError(f"--pairs {folder}: no image pairs (expected N_L.png/N_R.png or left_N.png/right_N.png)")
    return pairs, unmatched


def _read_grey(path: Path) -> np.ndarray | None:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return image


def detect_pairs(files, pattern_size, *, progress: Progress | None = None, unreadable: list | None = None):
    """Corners of each pair (both views) and the image size; pairs without the board are skipped.

    Returns ``(pairs: list[PairCorners], skipped: {name: reason}, image_size)``; the paths of files
    that are not readable images are appended to ``unreadable`` when given.
    """
    pairs, skipped = [], {}
    image_size = None
    for i, (name, left_path, right_path) in enumerate(files):
        left, right = _read_grey(left_path), _read_grey(right_path)
        if left is None or right is None:
            bad = [p for p, img in ((left_path, left), (right_path, right)) if img is None]
            if unreadable is not None:
                unreadable.extend(bad)
            skipped[name] = "unreadable image " + ", ".join(p.name for p in bad)
        elif left.shape != right.shape:
            skipped[name] = f"left is {left.shape[1]}x{left.shape[0]}, right {right.shape[1]}x{right.shape[0]}"
        elif image_size is not None and (left.shape[1], left.shape[0]) != image_size:
            skipped[name] = f"{left.shape[1]}x{left.shape[0]}, not {image_size[0]}x{image_size[1]} like the first pair"
        else:
            cl = find_corners(left, pattern_size)
            cr = find_corners(right, pattern_size) if cl is not None else None
            if cl is None or cr is None:
                skipped[name] = "board not found in " + ("the left view" if cl is None else "the right view")
            else:
                image_size = image_size or (left.shape[1], left.shape[0])
                pairs.append(PairCorners(name, cl, match_orientation(cl, cr)))
        if progress:
            progress.update(
                f"calibrate: {i + 1}/{len(files)} pairs read, board in both views in {len(pairs)}",
                force=i + 1 == len(files),
            )
    return pairs, skipped, image_size


def check_square(square: float, units: str, *, force: bool = False) -> None:
    """`ValueError` (one line naming --square and its unit) for a non-positive or implausible square."""
    if not (math.isfinite(square) and square > 0):
        raise ValueError(f"--square {square:g}: must be a positive length in {units}")
    square_cm = square * UNITS_CM[units]
    if force:
        return
    if square_cm > SQUARE_MAX_CM:
        hint = f"--square {square / 10:g} or --units mm" if units == "cm" else "--units mm"
        raise ValueError(
            f"--square {square:g} {units}: a chessboard square over {SQUARE_MAX_CM:g} cm is implausible "
            f"(mm typed as {units}? then {hint}); --force if the board really is that big"
        )
    if square_cm < SQUARE_MIN_CM:
        raise ValueError(
            f"--square {square:g} {units}: a chessboard square under {SQUARE_MIN_CM * 10:g} mm is implausible "
            f"(--square is in --units, here {units}); --force if it really is that small"
        )


def _board_from_args(args):
    check_square(float(args.square), args.units, force=getattr(args, "force", False))
    cols, rows = parse_board(args.board)
    return Board(cols, rows, float(args.square), args.units)


def _report(fit, skipped: dict[str, str], out: Path, args, progress: Progress) -> None:
    summary = fit.summary()
    summary["pairs_skipped"] = dict(skipped)
    summary["out"] = str(out)
    if fit.poorly_constrained:
        log.warning(
            "the focal length is poorly constrained (σ %.1f px > 1%%): take more views with the board "
            "tilted and at other distances",
            max(fit.focal_std_px),
        )
    if fit.rms_px > 0.5:
        log.warning(
            "stereo RMS %.3f px is above 0.5 px: check the board (flat? square size?) and the pairs", fit.rms_px
        )
    if args.json:
        print(json.dumps(summary))
        return
    cal = fit.calibration
    rect = cal.rectification()
    print(f"wrote {out}")
    print(
        f"stereo RMS {fit.rms_px:.3f} px (left {fit.rms_left_px:.3f}, right {fit.rms_right_px:.3f} px alone); "
        f"{len(fit.pairs_used)} pairs used" + (", intrinsics refined jointly" if fit.jointly_refined else "")
    )
    print(
        f"baseline {cal.baseline:.4g} {cal.units} (T = {', '.join(f'{v:.4g}' for v in cal.T.ravel())}); "
        f"fx {cal.M1[0, 0]:.2f}, fy {cal.M1[1, 1]:.2f} px (right {cal.M2[0, 0]:.2f}, {cal.M2[1, 1]:.2f}); "
        f"rectified f {rect.focal_px:.2f} px"
    )
    print(
        "per-pair RMS px (left, right): " + ", ".join(f"{k}: {v[0]:.2f}/{v[1]:.2f}" for k, v in fit.per_pair_px.items())
    )
    if fit.pairs_dropped:
        print("dropped as outliers: " + ", ".join(f"{k} ({v:.2f} px)" for k, v in fit.pairs_dropped.items()))
    if skipped:
        print("skipped: " + "; ".join(f"{k}: {v}" for k, v in skipped.items()))
    print(
        f"focal length σ (each camera alone) {fit.focal_std_px[0]:.1f} px; "
        f"{fit.coverage * 100:.0f}% of the left image covered"
    )


def run_stereo(args: argparse.Namespace) -> int:
    """``ranging calibrate stereo``."""
    board = _board_from_args(args)
    check_writable(Path(args.out))
    progress = Progress()
    unreadable: list[Path] = []
    if args.pairs is not None:
        files, skipped = find_pair_files(args.pairs)
        pairs, not_found, image_size = detect_pairs(files, board.pattern_size, progress=progress, unreadable=unreadable)
        skipped.update(not_found)
    else:
        if not args.right:
            raise ValueError("live mode needs both --left and --right")
        pairs, image_size = run_live(args, board, progress)
        skipped = {}
    progress.done()
    if image_size is None:
        if unreadable:
            readable = 2 * len(files) - len(unreadable)
            raise CalibrationError(
                f"{len(unreadable)} files in {args.pairs} could not be read as images (e.g. {unreadable[0].name})"
                + (
                    f"; in the {readable} others the board ({args.board} inner corners) was not found in both views"
                    if readable
                    else ""
                )
            )
        raise CalibrationError(f"the board ({args.board} inner corners) was not found in both views of any pair")
    if unreadable:
        log.warning(
            "%d files in %s could not be read as images (e.g. %s): their pairs are skipped",
            len(unreadable),
            args.pairs,
            unreadable[0].name,
        )
    fit = calibrate_stereo(
        pairs, board, image_size, progress=lambda text: progress.update("calibrate: " + text, force=True)
    )
    progress.done()
    out = save_calibration(fit.calibration, args.out)
    _report(fit, skipped, out, args, progress)
    return 0


# -- already rectified pairs ---------------------------------------------------------------------------
def parse_size(text: str, flag: str = "--size") -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text or "")
    if not match or int(match.group(1)) <= 0 or int(match.group(2)) <= 0:
        raise ValueError(f"{flag} {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 320x240")
    return int(match.group(1)), int(match.group(2))


def _finite_positive(value: float, flag: str, unit: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{flag} {value:g}: must be a positive number ({unit})")
    return float(value)


@dataclass
class RectifiedRig:
    """What ``calibrate ideal`` writes: the rectified rig's intrinsics, px, and baseline, cm.

    Attributes
    ----------
    size : (int, int)
        (width, height) px.
    f_px, cx, cy : float or None
        Focal length and the left camera's principal point, px (cx, cy None: the image centre).
    cx_right : float or None
        The right camera's principal point column, px (None: the left's).
    baseline_cm : float
    source : str
        Where the values came from (messages).
    """

    size: tuple[int, int]
    f_px: float
    cx: float | None
    cy: float | None
    cx_right: float | None
    baseline_cm: float
    source: str


def run_ideal(args: argparse.Namespace) -> int:
    """``ranging calibrate ideal``."""
    size = parse_size(args.size) if args.size else None
    rig = _rig_from_file(args, size) if args.from_file else _rig_from_values(args, size)
    width, height = rig.size
    for flag, value, limit in (("--cx", rig.cx, width), ("--cy", rig.cy, height)):
        if value is not None and not (math.isfinite(value) and 0 <= value <= limit - 1):
            raise ValueError(f"{flag} {value:g}: must lie inside the image (0 to {limit - 1} px)")
    check_writable(Path(args.out))
    cal = rectified_calibration(
        f_px=rig.f_px,
        baseline_cm=rig.baseline_cm,
        width=width,
        height=height,
        cx=rig.cx,
        cy=rig.cy,
        cx_right=rig.cx_right,
    )
    rect = cal.rectification()
    out = save_calibration(cal, args.out)
    doffs = float(cal.M2[0, 2] - cal.M1[0, 2])
    summary = {
        "out": str(out),
        "image_size": [width, height],
        "focal_px": rect.focal_px,
        "cx": rect.cx,
        "cy": rect.cy,
        "baseline_cm": rect.baseline_cm,
        "doffs_px": doffs,
        "identity": rect.identity,
        "from": rig.source,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"wrote {out}: {width}x{height}, f {rect.focal_px:.3f} px, principal point ({rect.cx:.3f}, {rect.cy:.3f}), "
            f"baseline {rect.baseline_cm:.4g} cm ({rig.source})"
        )
        if doffs:
            print(
                f"the right camera's principal point is {doffs:+.3f} px off the left's: rectifying shifts the right "
                "view by that many columns, so disparity = f·B/z"
            )
    return 0


def _rig_from_values(args: argparse.Namespace, size: tuple[int, int] | None) -> RectifiedRig:
    """``--size``, ``--focal-px``, ``--baseline-cm`` [``--cx``, ``--cy``]."""
    missing = [
        flag
        for flag, value in (("--size", size), ("--focal-px", args.focal_px), ("--baseline-cm", args.baseline_cm))
        if value is None
    ]
    if missing:
        raise ValueError(f"calibrate ideal needs {', '.join(missing)} (or --from a dataset's calibration file)")
    f_px = _finite_positive(args.focal_px, "--focal-px", "px")
    baseline_cm = _finite_positive(args.baseline_cm, "--baseline-cm", "cm")
    return RectifiedRig(size, f_px, args.cx, args.cy, None, baseline_cm, "given values")


def _rig_from_file(args: argparse.Namespace, size: tuple[int, int] | None) -> RectifiedRig:
    """``--from`` a dataset's calibration file; with a ``--size`` other than the file's, its intrinsics scaled."""
    given = [
        flag
        for flag, value in (
            ("--focal-px", args.focal_px),
            ("--baseline-cm", args.baseline_cm),
            ("--cx", args.cx),
            ("--cy", args.cy),
        )
        if value is not None
    ]
    if given:
        raise ValueError(
            f"--from {args.from_file} gives the focal length, principal point and baseline: drop {', '.join(given)}"
        )
    path = Path(args.from_file)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"--from {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--from {path}: not a readable text file ({getattr(exc, 'strerror', None) or exc})") from None
    info = parse_dataset_calibration(text, source=str(path))
    f_px, cx, cy, cx_right, baseline_cm = (info[k] for k in ("f_px", "cx", "cy", "cx_right", "baseline_cm"))
    file_size = (info["width"], info["height"]) if info["width"] and info["height"] else None
    if size is None and file_size is None:
        raise ValueError(
            f"--from {path}: the file does not state the image size: give --size WxH (that of the left image)"
        )
    if size is None:
        size = file_size
    elif file_size is not None and size != file_size:
        sx, sy = size[0] / file_size[0], size[1] / file_size[1]
        if abs(sx - sy) > 0.01 * sx:
            raise ValueError(
                f"--size {size[0]}x{size[1]} is not a uniform scaling of {path}'s "
                f"{file_size[0]}x{file_size[1]} (x {sx:.4g}, y {sy:.4g})"
            )
        # pixel centres at integers: x' = (x + 0.5)·s − 0.5
        f_px, cx, cy, cx_right = (
            f_px * sx,
            (cx + 0.5) * sx - 0.5,
            (cy + 0.5) * sx - 0.5,
            (cx_right + 0.5) * sx - 0.5,
        )
    return RectifiedRig(size, f_px, cx, cy, cx_right, baseline_cm, f"{FORMAT_NAMES[info['format']]} {path}")


# -- ROS import ---------------------------------------------------------------------------------------
def run_ros(args: argparse.Namespace) -> int:
    """``ranging calibrate ros``."""
    left = load_ros_camera_info(args.left_info)
    right = load_ros_camera_info(args.right_info)
    cal = calibration_from_ros(left, right, units=args.units, source=f"{args.left_info} + {args.right_info}")
    rect = cal.rectification()
    out = save_calibration(cal.replace(source=None), args.out)
    summary = {
        "out": str(out),
        "image_size": list(cal.image_size),
        "baseline": cal.baseline,
        "units": cal.units,
        "baseline_cm": rect.baseline_cm,
        "fx": float(cal.M1[0, 0]),
        "fy": float(cal.M1[1, 1]),
        "rectified_focal_px": rect.focal_px,
        "T": cal.T.ravel().tolist(),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"wrote {out}: {cal.image_size[0]}x{cal.image_size[1]}, baseline {cal.baseline:.4g} {cal.units}, "
            f"rectified f {rect.focal_px:.2f} px"
        )
    return 0
