"""``ranging calibrate …``: stereo chessboard calibration, rectified pairs, ROS import, distance regression.

    ranging calibrate stereo --pairs DIR --board COLSxROWS --square SIZE --out CALIB.yaml [--json]
    ranging calibrate stereo --left v4l2:/dev/video0 --right v4l2:/dev/video1 --board 7x6 --square 2.5 --out CALIB.yaml
    ranging calibrate ideal --size 320x240 --focal-px F --baseline-cm B [--cx CX --cy CY] --out CALIB.yaml
    ranging calibrate ideal --from calib.txt [--size WxH] --out CALIB.yaml   (Middlebury/ETH3D, KITTI)
    ranging calibrate ros LEFT.yaml RIGHT.yaml --out CALIB.yaml [--units cm]
    ranging calibrate regression --calibration CALIB --samples FILE [--out CALIB2.yaml]

Progress goes to stderr, results to stdout (``--json``: one JSON object). Files are written
atomically. Bad input: one message, exit 2 (raised as RangingError/ValueError/OSError for
``service.cli.main`` to print).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import logging
import math
import re
import sys
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from service.core.errors import CalibrationError, CameraError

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
        help="stereo calibration: chessboard pairs, ROS import, distance regression",
        description="Calibrate a stereo rig and store the result as an OpenCV YAML calibration file.",
    )
    sub = parser.add_subparsers(dest="calibrate_command", metavar="KIND", parser_class=type(parser))
    sub.required = True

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

    setup = subparsers.add_parser(
        "setup",
        help="a robot's set-up from files: calibrate stereo -> table build -> table report (resumable)",
        description="Chain the set-up steps from files into --out-dir: 1. the stereo calibration from --pairs "
        "(rig.yaml), 2. the floor table from the ribbon photo(s) as grabbed by the left camera, rectified through "
        "it (left_WxH.npz), 3. with --truth, the table's report (report.txt, errors.png). Each step writes its file "
        "atomically and is skipped when that file exists (delete it to redo), so an interrupted set-up resumes. "
        "With --left/--right instead of --pairs the steps run on the cameras: 0. a check of the pair (sizes, "
        "rates, which camera is left: cameras.txt), 1. the chessboard taken live (pairs/ kept), 2. without "
        "--ribbon-photo, the ribbon grabbed through the left camera (ribbon_left_raw.png).",
    )
    source = setup.add_mutually_exclusive_group()
    source.add_argument("--pairs", metavar="DIR", help="chessboard pairs N_L.png/N_R.png")
    source.add_argument("--left", metavar="URL", help="live: the left camera (v4l2:/dev/videoN, or file:PATTERN)")
    setup.add_argument("--right", metavar="URL", help="live: the right camera")
    setup.add_argument("--width", type=int, default=None, help="live: frame width to request (e.g. 320)")
    setup.add_argument("--height", type=int, default=None, help="live: frame height to request (e.g. 240)")
    setup.add_argument("--count", type=int, default=20, metavar="N", help="live: chessboard pairs to take (default 20)")
    setup.add_argument("--max-frames", type=int, default=None, metavar="N", help="live: give up after N frames")
    setup.add_argument("--board", default="7x6", metavar="COLSxROWS", help="inner corners (default 7x6)")
    setup.add_argument(
        "--square", type=float, metavar="SIZE", help="square side in --units (needed unless rig.yaml exists)"
    )
    setup.add_argument("--units", default="cm", choices=("mm", "cm", "m"))
    setup.add_argument("--force", action="store_true", help="accept an unusual --square")
    setup.add_argument(
        "--ribbon-photo",
        nargs="+",
        metavar="PHOTO[@OFFSET[,START]]",
        help="the ribbon as the left camera grabs it (see `ranging table build`); live: grabbed when not given",
    )
    setup.add_argument("--ribbon", default="scale2", metavar="RIBBON.toml", help="the ribbon laid (default scale2)")
    setup.add_argument("--truth", metavar="FILE", help="floor points u,v,distance_cm in the raw photos, for the report")
    setup.add_argument("--camera-id", default="left", metavar="ID")
    setup.add_argument("--out-dir", required=True, metavar="DIR")
    setup.add_argument(
        "--check-distance-cm",
        type=float,
        metavar="CM",
        help="live, last step: a textured target this far ahead (depth along the view) is measured through the "
        "new calibration; more than 5 %% off fails the set-up",
    )
    setup.add_argument(
        "--check-roi", default=None, metavar="x0,y0,x1,y1", help="where the target is (default: the central 40x40 px)"
    )
    setup.set_defaults(func=run_setup)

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


# -- progress ---------------------------------------------------------------------------------------
class Progress:
    """One status line on stderr: rewritten in place on a terminal, else a line every few updates."""

    def __init__(self, stream=None, *, every: int = 5) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = every
        self._n = 0
        self._open = False

    def update(self, text: str, *, force: bool = False) -> None:
        self._n += 1
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self._open = True
        elif force or self._n % self.every == 0:
            self.stream.write(text + "\n")
        self.stream.flush()

    def line(self, text: str) -> None:
        """A line of its own (ends the status line first)."""
        if self._open:
            self.stream.write("\n")
            self._open = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self._open:
            self.stream.write("\n")
            self._open = False
        self.stream.flush()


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
    from service.calib.chessboard import PairCorners, find_corners, match_orientation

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
    from service.calib.calibration import UNITS_CM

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
    from service.calib.chessboard import Board, parse_board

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
    from service.calib.calibration import save_calibration
    from service.calib.chessboard import calibrate_stereo

    board = _board_from_args(args)
    _check_writable(args.out)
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


# -- live mode ----------------------------------------------------------------------------------------
def open_capture(url: str, *, width: int | None = None, height: int | None = None) -> cv2.VideoCapture:
    """A cv2.VideoCapture for ``v4l2:/dev/videoN`` (or ``v4l2:N``), or ``file:PATH`` (a video or an
    image sequence pattern such as ``pairs/%d_L.png``); `CameraError` when it cannot be opened."""
    if url.startswith("v4l2:"):
        device = url[len("v4l2:") :]
        target: int | str = int(device) if device.isdigit() else device
        cap = cv2.VideoCapture(target, cv2.CAP_V4L2)
    elif url.startswith("file:"):
        target = url[len("file:") :]
        cap = cv2.VideoCapture(target)
    else:
        raise ValueError(f"camera {url!r}: expected v4l2:/dev/videoN or file:PATH")
    if not cap.isOpened():
        raise CameraError(f"camera {url}: cannot open")
    if url.startswith("v4l2:"):
        # MJPEG: two USB webcams on one bus do not both fit uncompressed; one frame buffered so a
        # slow detection does not fall behind the live view
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    if width:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
    if height:
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    return cap


def frames(left: cv2.VideoCapture, right: cv2.VideoCapture) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Pairs of frames: both grabbed first, then decoded (keeps the two exposures close)."""
    while True:
        if not (left.grab() and right.grab()):
            return
        ok_l, frame_l = left.retrieve()
        ok_r, frame_r = right.retrieve()
        if not (ok_l and ok_r):
            return
        yield frame_l, frame_r


def side_by_side(*blocks: str, gap: str = "   ") -> str:
    """Text blocks next to each other (the left and right coverage grids)."""
    split = [b.splitlines() for b in blocks]
    height = max(len(s) for s in split)
    widths = [max((len(line) for line in s), default=0) for s in split]
    rows = []
    for i in range(height):
        rows.append(gap.join((s[i] if i < len(s) else "").ljust(w) for s, w in zip(split, widths)).rstrip())
    return "\n".join(rows)


def take_pairs(
    pair_iter,
    board,
    *,
    count: int,
    min_move: float,
    still_px: float,
    on_take: Callable | None = None,
    progress: Progress | None = None,
    max_frames: int | None = None,
):
    """Run the pair-taking loop over ``pair_iter`` (frames); stops at ``count`` pairs, the end of the
    frames, ``max_frames`` or Ctrl-C. Returns ``(taken: list[PairCorners], image_size)``."""
    from service.calib.chessboard import (
        PairCorners,
        PairTaker,
        coverage_grid,
        find_corners,
        format_coverage,
        match_orientation,
    )

    taker = None
    taken: list[PairCorners] = []
    image_size = None
    n = 0
    try:
        for frame_l, frame_r in pair_iter:
            n += 1
            if frame_l.shape[:2] != frame_r.shape[:2]:
                raise CameraError(
                    f"left frames are {frame_l.shape[1]}x{frame_l.shape[0]}, "
                    f"right {frame_r.shape[1]}x{frame_r.shape[0]}"
                )
            if image_size is None:
                image_size = (frame_l.shape[1], frame_l.shape[0])
                taker = PairTaker(image_size, min_move_fraction=min_move, still_px=still_px)
            cl = find_corners(frame_l, board.pattern_size)
            cr = find_corners(frame_r, board.pattern_size) if cl is not None else None
            if cr is not None:
                cr = match_orientation(cl, cr)
            if taker.offer(cl, cr):
                taken.append(PairCorners(str(len(taken)), cl, cr))
                if on_take:
                    on_take(len(taken) - 1, frame_l, frame_r)
                if progress:
                    grid_l = coverage_grid([p.left for p in taken], image_size)
                    grid_r = coverage_grid([p.right for p in taken], image_size)
                    progress.line(
                        f"pair {len(taken)}/{count} taken (frame {n})\n"
                        + side_by_side(format_coverage(grid_l, title="left"), format_coverage(grid_r, title="right"))
                    )
                if len(taken) >= count:
                    break
            elif progress:
                state = (
                    "board in both views"
                    if cr is not None
                    else ("board in the left view only" if cl is not None else "no board")
                )
                progress.update(f"frame {n}: {state}; {len(taken)}/{count} pairs taken", force=False)
            if max_frames is not None and n >= max_frames:
                break
    except KeyboardInterrupt:
        if progress:
            progress.line(f"stopped: {len(taken)} pairs taken")
    return taken, image_size


def run_live(args, board, progress: Progress):
    """Live mode: open both cameras, take pairs, return them for calibration."""
    from service.core.fileio import atomic_write_bytes

    if args.count < 5:
        raise ValueError(f"--count {args.count}: at least 5 pairs are needed")
    left = open_capture(args.left, width=args.width, height=args.height)
    try:
        right = open_capture(args.right, width=args.width, height=args.height)
    except BaseException:
        left.release()
        raise
    save_dir = Path(args.save_pairs) if args.save_pairs else None

    def save(index: int, frame_l: np.ndarray, frame_r: np.ndarray) -> None:
        if save_dir is None:
            return
        for side, frame in (("L", frame_l), ("R", frame_r)):
            ok, data = cv2.imencode(".png", frame)
            if not ok:
                raise OSError(f"cannot encode pair {index}")
            atomic_write_bytes(save_dir / f"{index}_{side}.png", data.tobytes())

    try:
        taken, image_size = take_pairs(
            frames(left, right),
            board,
            count=args.count,
            min_move=args.min_move,
            still_px=args.still_px,
            on_take=save,
            progress=progress,
            max_frames=args.max_frames,
        )
    finally:
        left.release()
        right.release()
    if image_size is None:
        raise CameraError(f"no frames from {args.left} and {args.right}")
    return taken, image_size


# -- already rectified pairs ---------------------------------------------------------------------------
def _check_writable(path) -> None:
    """``service.core.fileio.check_writable`` on the output's folder when that helper exists."""
    from service.core import fileio

    check = getattr(fileio, "check_writable", None)
    if check is not None:
        check(Path(path))


def parse_size(text: str, flag: str = "--size") -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text or "")
    if not match or int(match.group(1)) <= 0 or int(match.group(2)) <= 0:
        raise ValueError(f"{flag} {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 320x240")
    return int(match.group(1)), int(match.group(2))


def _finite_positive(value: float, flag: str, unit: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{flag} {value:g}: must be a positive number ({unit})")
    return float(value)


def run_ideal(args: argparse.Namespace) -> int:
    """``ranging calibrate ideal``."""
    from service.calib.calibration import parse_dataset_calibration, rectified_calibration, save_calibration

    size = parse_size(args.size) if args.size else None
    cx_right = None
    if args.from_file:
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
            raise ValueError(
                f"--from {path}: not a readable text file ({getattr(exc, 'strerror', None) or exc})"
            ) from None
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
        source = f"{info['format']} {path}"
    else:
        missing = [
            flag
            for flag, value in (("--size", size), ("--focal-px", args.focal_px), ("--baseline-cm", args.baseline_cm))
            if value is None
        ]
        if missing:
            raise ValueError(f"calibrate ideal needs {', '.join(missing)} (or --from a dataset's calibration file)")
        f_px = _finite_positive(args.focal_px, "--focal-px", "px")
        baseline_cm = _finite_positive(args.baseline_cm, "--baseline-cm", "cm")
        cx, cy = args.cx, args.cy
        source = "given values"
    width, height = size
    for flag, value, limit in (("--cx", cx, width), ("--cy", cy, height)):
        if value is not None and not (math.isfinite(value) and 0 <= value <= limit - 1):
            raise ValueError(f"{flag} {value:g}: must lie inside the image (0 to {limit - 1} px)")
    _check_writable(args.out)
    cal = rectified_calibration(
        f_px=f_px, baseline_cm=baseline_cm, width=width, height=height, cx=cx, cy=cy, cx_right=cx_right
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
        "from": source,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"wrote {out}: {width}x{height}, f {rect.focal_px:.3f} px, principal point ({rect.cx:.3f}, {rect.cy:.3f}), "
            f"baseline {rect.baseline_cm:.4g} cm ({source})"
        )
        if doffs:
            print(
                f"the right camera's principal point is {doffs:+.3f} px off the left's: rectifying shifts the right "
                "view by that many columns, so disparity = f·B/z"
            )
    return 0


# -- set-up: from files or on the cameras -------------------------------------------------------------
def run_setup(args: argparse.Namespace) -> int:
    """``ranging setup``: [cameras ->] calibrate stereo -> table build -> report [-> check], each skipped when done."""
    import io

    from service.cli import table as table_cli
    from calibration_tables.table import DEFAULT_LATERAL_MARGIN_CM, load_table
    from service.calib.calibration import load_calibration
    from service.core.fileio import atomic_write_text

    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out-dir {out_dir}: exists and is not a folder")
    calib = out_dir / "rig.yaml"
    _check_writable(calib)
    live = args.left is not None
    if live and not args.right:
        raise ValueError("--left needs --right: the set-up runs on both cameras")
    if not live and args.pairs is None and not calib.exists():
        raise ValueError("give the chessboard pairs (--pairs DIR) or the cameras (--left URL --right URL)")
    if not live and not args.ribbon_photo:
        raise ValueError("--ribbon-photo is needed without cameras (--left/--right grab it)")
    if not live and args.check_distance_cm is not None:
        raise ValueError("--check-distance-cm needs the cameras (--left URL --right URL)")
    steps = 3 if args.truth else 2

    def say(text: str) -> None:
        print(text, flush=True)

    # 0. the cameras: sizes, rates, which is left (live only)
    if live:
        _setup_check_cameras(args, out_dir, say)
    # 1. stereo calibration
    if calib.exists():
        cal = load_calibration(calib)  # a broken file stops here, named
        say(f"1/{steps} calibration: {calib} exists, skipped (delete it to calibrate again)")
    else:
        if args.square is None:
            raise ValueError("--square is needed to calibrate (the side of one chessboard square, in --units)")
        where = f"chessboard pairs in {args.pairs}"
        if live:
            where = f"the chessboard live from {args.left} and {args.right} (20-30 poses over the whole view)"
        say(f"1/{steps} calibration: {where}")
        ns = argparse.Namespace(
            pairs=None if live else args.pairs,
            left=args.left,
            right=args.right,
            board=args.board,
            square=args.square,
            units=args.units,
            out=str(calib),
            json=False,
            force=args.force,
            count=args.count,
            min_move=0.05,
            still_px=0.0 if args.left and args.left.startswith("file:") else 2.0,  # a recording: poses, not a stream
            width=args.width,
            height=args.height,
            save_pairs=str(out_dir / "pairs") if live else None,
            max_frames=args.max_frames,
        )
        run_stereo(ns)
        cal = load_calibration(calib)
        if live:
            from service.cli.setup_live import swapped_by_calibration

            if swapped_by_calibration(cal.T):
                calib.unlink()
                raise CameraError(
                    f"the calibration puts {args.right} to the left of {args.left}: the cameras are exchanged; "
                    "swap --left and --right (or the udev names) and run again"
                )
    width, height = cal.image_size
    # 2. floor table
    table_path = out_dir / f"{args.camera_id or 'camera'}_{width}x{height}.npz"
    if live and not args.ribbon_photo and not table_path.exists():
        args.ribbon_photo = [str(_setup_grab_ribbon(args, out_dir, say))]
    if table_path.exists():
        load_table(table_path, image_size=(width, height))
        say(f"2/{steps} table: {table_path} exists, skipped (delete it to build again)")
    else:
        say(f"2/{steps} table: ribbon photo(s) {', '.join(args.ribbon_photo)} rectified through {calib}")
        ns = argparse.Namespace(
            images=args.ribbon_photo,
            ribbon=args.ribbon,
            out=str(table_path),
            camera_id=args.camera_id,
            lateral_margin=DEFAULT_LATERAL_MARGIN_CM,
            model="auto",
            calibration=str(calib),
            intrinsics=None,
            rectified=False,
            json=False,
        )
        table_cli.run_build(ns)
    # 3. report
    if args.truth:
        report = out_dir / "report.txt"
        if report.exists():
            say(f"3/{steps} report: {report} exists, skipped")
        else:
            photos = [table_cli.parse_image_arg(a)[0] for a in args.ribbon_photo]
            ns = argparse.Namespace(
                table=str(table_path),
                images=photos,
                truth=args.truth,
                calibration=str(calib),
                plot=str(out_dir / "errors.png"),
                json=False,
            )
            buffer = io.StringIO()
            with contextlib.redirect_stdout(buffer):
                table_cli.run_report(ns)
            atomic_write_text(report, buffer.getvalue())
            say(f"3/{steps} report: {report}\n{buffer.getvalue().rstrip()}")
    say(f'set-up files in {out_dir}: calibration = "{calib}", table = "{table_path}" (for ranging.toml)')
    if live and args.check_distance_cm is not None:
        return _setup_check_distance(args, cal, say)
    return 0


CHECK_TOLERANCE_PCT = 5.0  # a set-up whose known-distance check is further off than this fails


def _setup_check_distance(args: argparse.Namespace, cal, say) -> int:
    """Last step of a live set-up: a target at a known distance measured through the new calibration."""
    from service.calib.calibration import rectify_pair
    from service.cli.setup_live import known_distance_error, read_pair
    from service.fusion import depth
    from service.stereo import matcher as stereo

    if not args.check_distance_cm > 0:
        raise ValueError(f"--check-distance-cm {args.check_distance_cm}: must be a positive distance")
    if sys.stdin.isatty():
        input(f"Put a textured target {args.check_distance_cm:g} cm ahead of the cameras, then press Enter ")
    with _opened_pair(args) as (left_cap, right_cap):
        left, right = read_pair(left_cap, right_cap, skip=_settle_frames(args))
    width, height = cal.image_size
    roi = (
        depth.parse_roi(args.check_roi)
        if args.check_roi
        else (width // 2 - 20, height // 2 - 20, width // 2 + 20, height // 2 + 20)
    )
    rect = cal.rectification()
    rect_left, rect_right = rectify_pair(cal, left, right)
    max_disparity = depth.search_range_px(
        focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, min_range_cm=0.8 * args.check_distance_cm, width=width
    )
    disparity = stereo.disparity(rect_left, rect_right, max_disparity=max_disparity, fill=False)
    result = depth.measure_roi(
        disparity, roi, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, cx=rect.cx, cy=rect.cy, clip=True
    )
    error = known_distance_error(result.depth_cm, args.check_distance_cm)
    if not math.isfinite(error):
        raise CalibrationError(f"check: nothing measured in ROI {roi} (a textured target there, in both views?)")
    say(
        f"check: the target measures {result.depth_cm:.1f} cm, {error:+.2f} % from {args.check_distance_cm:g} cm "
        f"(confidence {result.confidence:.2f})"
    )
    if abs(error) > CHECK_TOLERANCE_PCT:
        print(
            f"ranging: check failed: {error:+.1f} % off (more than {CHECK_TOLERANCE_PCT:g} %): calibrate again "
            "(more poses, the board flat and sharp) or check the distance",
            file=sys.stderr,
        )
        return 1
    return 0


@contextlib.contextmanager
def _opened_pair(args: argparse.Namespace):
    """Both cameras of a live set-up, opened for one step and released after it."""
    left = open_capture(args.left, width=args.width, height=args.height)
    try:
        right = open_capture(args.right, width=args.width, height=args.height)
        try:
            yield left, right
        finally:
            right.release()
    finally:
        left.release()


def _settle_frames(args: argparse.Namespace) -> int:
    """Frames to skip after opening: a webcam's first ones are still setting their exposure."""
    return 5 if args.left.startswith("v4l2:") else 0


def _setup_check_cameras(args: argparse.Namespace, out_dir: Path, say) -> None:
    """Step 0 of a live set-up: both cameras open, give one size, and are the right way round."""
    from service.calib.chessboard import parse_board
    from service.cli.setup_live import camera_report
    from service.core.fileio import atomic_write_text

    with _opened_pair(args) as (left, right):
        lines = camera_report(left, right, args.left, args.right, parse_board(args.board))
    atomic_write_text(out_dir / "cameras.txt", "\n".join(lines) + "\n")
    say("0 cameras: " + "; ".join(lines))


def _setup_grab_ribbon(args: argparse.Namespace, out_dir: Path, say) -> Path:
    """Step 2 of a live set-up without --ribbon-photo: the ribbon as the left camera sees it."""
    from service.cli.setup_live import read_pair
    from service.core.fileio import atomic_write_bytes

    photo = out_dir / "ribbon_left_raw.png"
    if photo.exists():
        say(f"   ribbon photo: {photo} exists, used (delete it to grab again)")
        return photo
    if sys.stdin.isatty():
        input(
            "Lay the ribbon straight ahead from the camera's foot point (README: Set up a robot, 2b), "
            "clear the view, then press Enter "
        )
    with _opened_pair(args) as (left, right):
        frame, _ = read_pair(left, right, skip=_settle_frames(args))
    ok, data = cv2.imencode(".png", frame)
    if not ok:
        raise OSError(f"{photo}: cannot encode the grabbed frame")
    atomic_write_bytes(photo, data.tobytes())
    say(f"   ribbon photo: grabbed from {args.left} into {photo}")
    return photo


# -- ROS import ---------------------------------------------------------------------------------------
def run_ros(args: argparse.Namespace) -> int:
    """``ranging calibrate ros``."""
    from service.calib.calibration import calibration_from_ros, load_ros_camera_info, save_calibration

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


# -- regression ---------------------------------------------------------------------------------------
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
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {column} {value!r} is not a number") from None
    if not math.isfinite(out):
        raise ValueError(f"{where}: {column} {value!r} is not finite")
    return out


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
        d, z = [], []
        for i, row in enumerate(body, start=2):
            if len(row) < 2:
                raise ValueError(f"{path} line {i}: expected disparity_px,distance_cm")
            d.append(_float(row[0], f"{path} line {i}", "disparity_px"))
            z.append(_float(row[1], f"{path} line {i}", "distance_cm"))
        return np.array(d), np.array(z)
    needed = ["left", "right", "distance_cm", "x0", "y0", "x1", "y1"]
    if header[: len(needed)] != needed:
        raise ValueError(
            f"{path}: header must be 'disparity_px,distance_cm' or '{','.join(needed)}', got {','.join(header)!r}"
        )
    from service.calib.calibration import rectify_pair
    from service.fusion import depth
    from service.stereo import matcher as stereo

    rect = calibration.rectification()
    d, z = [], []
    for i, row in enumerate(body, start=2):
        where = f"{path} line {i}"
        if len(row) < len(needed):
            raise ValueError(f"{where}: expected {','.join(needed)}")
        images = []
        for column in (0, 1):
            image_path = path.parent / row[column].strip()
            image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{where}: cannot read image {image_path}")
            images.append(image)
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


def run_regression(args: argparse.Namespace) -> int:
    """``ranging calibrate regression``."""
    from service.calib.calibration import load_calibration, save_calibration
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
