"""``ranging setup``: a robot's set-up chained into one folder, each step skipped when its file exists.

    ranging setup --pairs DIR --square SIZE --ribbon-photo PHOTO[@OFFSET[,START]] ... [--truth FILE] --out-dir DIR
    ranging setup --left URL --right URL --square SIZE [--check-distance-cm CM] --out-dir DIR

Steps: [0. the cameras (`service.cli.setup_live`)] 1. the stereo calibration (``rig.yaml``, through
``ranging calibrate stereo``) 2. the floor table (``<camera-id>_WxH.npz``, through ``ranging table
build``) 3. with ``--truth``, its report (``report.txt``, ``errors.png``) [4. a known-distance check].
Each step writes its file atomically, so an interrupted set-up resumes where it stopped.
"""

from __future__ import annotations

import argparse
import contextlib
import io
from pathlib import Path

from calibration_tables.table import DEFAULT_LATERAL_MARGIN_CM, load_table
from service.calib.calibration import StereoCalibration, load_calibration
from service.cli import setup_live
from service.cli import table as table_cli
from service.cli.calibrate import find_pair_files, run_stereo
from service.core.errors import CameraError
from service.core.fileio import atomic_write_text, check_writable

SQUARE_NEEDED = "--square is needed to calibrate (the side of one chessboard square, in --units)"


def register(subparsers) -> None:
    """Add ``setup`` to the ``ranging`` parser."""
    setup = subparsers.add_parser(
        "setup",
        help="a robot's set-up on the cameras or from files: calibrate stereo -> table build -> table report "
        "(resumable)",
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
    setup.add_argument(
        "--ribbon",
        default="scale2",
        metavar="RIBBON.toml",
        help="the ribbon laid: a file or a shipped name (default scale2)",
    )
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


def run_setup(args: argparse.Namespace) -> int:
    """``ranging setup``: [cameras ->] calibrate stereo -> table build -> report [-> check], each skipped when done."""
    out_dir = Path(args.out_dir)
    calib = out_dir / "rig.yaml"
    live = _check_args(args, out_dir, calib)
    steps = 3 if args.truth else 2

    def say(text: str) -> None:
        print(text, flush=True)

    if live:  # 0. the cameras: sizes, rates, which is left
        setup_live.check_cameras(args, out_dir, say)
    cal = _calibration_step(args, out_dir, calib, live=live, steps=steps, say=say)
    table_path = _table_step(args, out_dir, calib, cal, live=live, steps=steps, say=say)
    if args.truth:
        _report_step(args, out_dir, calib, table_path, steps=steps, say=say)
    say(f'set-up files in {out_dir}: calibration = "{calib}", table = "{table_path}" (for ranging.toml)')
    if live and args.check_distance_cm is not None:
        return setup_live.check_distance(args, cal, say)
    return 0


def _check_args(args: argparse.Namespace, out_dir: Path, calib: Path) -> bool:
    """`ValueError` for a set-up that cannot run; True for a live one (on the cameras)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out-dir {out_dir}: exists and is not a folder")
    check_writable(calib)
    live = args.left is not None
    if live and not args.right:
        raise ValueError("--left needs --right: the set-up runs on both cameras")
    if not live and args.pairs is None and not calib.exists():
        raise ValueError(
            f"give the chessboard pairs (--pairs DIR) or the cameras (--left URL --right URL), or put a "
            f"calibration in {calib}; no pairs at hand: `ranging sim chessboard --out DIR` renders some"
        )
    if args.pairs is not None and not calib.exists():
        if args.square is None:
            raise ValueError(SQUARE_NEEDED)
        find_pair_files(args.pairs)  # a missing or empty folder: one line before any step
    if not live and not args.ribbon_photo:
        raise ValueError("--ribbon-photo is needed without cameras (--left/--right grab it)")
    if not live and args.check_distance_cm is not None:
        raise ValueError("--check-distance-cm needs the cameras (--left URL --right URL)")
    return live


def _calibration_step(
    args: argparse.Namespace, out_dir: Path, calib: Path, *, live: bool, steps: int, say
) -> StereoCalibration:
    """1. The stereo calibration: ``rig.yaml`` as found, or calibrated from the pairs or the cameras."""
    if calib.exists():
        cal = load_calibration(calib)  # a broken file stops here, named
        unread = f"; --pairs {args.pairs} not read" if args.pairs is not None else ""
        say(f"1/{steps} calibration: {calib} exists, skipped (delete it to calibrate again{unread})")
        return cal
    if args.square is None:
        raise ValueError(SQUARE_NEEDED)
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
    if live and setup_live.swapped_by_calibration(cal.T):
        calib.unlink()
        raise CameraError(
            f"the calibration puts {args.right} to the left of {args.left}: the cameras are exchanged; "
            "swap --left and --right (or the udev names) and run again"
        )
    return cal


def _table_step(
    args: argparse.Namespace, out_dir: Path, calib: Path, cal: StereoCalibration, *, live: bool, steps: int, say
) -> Path:
    """2. The floor table from the ribbon photo(s) (grabbed first on the cameras), rectified through ``calib``."""
    width, height = cal.image_size
    table_path = out_dir / f"{args.camera_id or 'camera'}_{width}x{height}.npz"
    if live and not args.ribbon_photo and not table_path.exists():
        args.ribbon_photo = [str(setup_live.grab_ribbon(args, out_dir, say))]
    if table_path.exists():
        load_table(table_path, image_size=(width, height))
        say(f"2/{steps} table: {table_path} exists, skipped (delete it to build again)")
        return table_path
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
    return table_path


def _report_step(args: argparse.Namespace, out_dir: Path, calib: Path, table_path: Path, *, steps: int, say) -> None:
    """3. The table's report against ``--truth``, kept as ``report.txt`` (and ``errors.png``)."""
    report = out_dir / "report.txt"
    if report.exists():
        say(f"3/{steps} report: {report} exists, skipped")
        return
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
