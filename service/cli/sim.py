"""``ranging sim chessboard``: chessboard pairs rendered through a rig of known calibration.

    ranging sim chessboard --out DIR [--count N] [--seed S]

Writes ``DIR/N_L.png``, ``DIR/N_R.png`` (a 7x6 board of 6.05 cm squares, `service.sim.chessboard`) and
``DIR/truth.yaml``, the rig's true calibration, so that ``ranging calibrate stereo --pairs DIR`` and
``ranging setup --pairs DIR`` can be tried on a clone with no photographed pairs and their result
compared with the truth. The rig is the one of ``calibration_tables/examples`` (its ribbon photo
completes a set-up).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2

from service.calib.calibration import save_calibration
from service.core.fileio import atomic_write_bytes, check_writable

DEFAULT_COUNT = 24


def register(subparsers) -> None:
    """Add ``sim`` to the ``ranging`` parser."""
    parser = subparsers.add_parser(
        "sim",
        help="rendered test material: chessboard pairs through a rig of known calibration",
        description="Rendered material to try the commands on without cameras.",
    )
    sub = parser.add_subparsers(dest="sim_command", metavar="KIND", parser_class=type(parser))
    sub.required = True
    board = sub.add_parser(
        "chessboard",
        help="chessboard pairs (7x6 inner corners, 6.05 cm squares) rendered through a known rig",
        description="Render chessboard pairs N_L.png/N_R.png through the rig of calibration_tables/examples "
        "(320x240, barrel distortion k1 -0.27, f 230 px, baseline 8 cm), with its true calibration as "
        "truth.yaml: for `ranging calibrate stereo --pairs DIR --board 7x6 --square 6.05` and "
        "`ranging setup --pairs DIR`.",
    )
    board.add_argument("--out", required=True, metavar="DIR", help="folder for the pairs (new or without pairs)")
    board.add_argument(
        "--count", type=int, default=DEFAULT_COUNT, metavar="N", help=f"pairs to render (default {DEFAULT_COUNT})"
    )
    board.add_argument("--seed", type=int, default=0, metavar="S", help="board poses and noise (default 0)")
    board.set_defaults(func=run_chessboard)


def run_chessboard(args: argparse.Namespace) -> int:
    """``ranging sim chessboard``."""
    from service.sim.chessboard import BOARD, SQUARE_CM, render_pairs

    if not 1 <= args.count <= 200:
        raise ValueError(f"--count {args.count}: must be 1 to 200")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(p.name.endswith(("_L.png", "_R.png")) for p in out.iterdir()):
        raise ValueError(f"--out {out}: already holds image pairs; give a new or empty folder")
    check_writable(out / "truth.yaml")
    out.mkdir(parents=True, exist_ok=True)
    pairs, truth = render_pairs(args.count, seed=args.seed)
    for k, views in enumerate(pairs):
        for side, image in zip("LR", views):
            ok, png = cv2.imencode(".png", image)
            if not ok:
                raise OSError(f"{out}: could not encode {k}_{side}.png")
            atomic_write_bytes(out / f"{k}_{side}.png", png.tobytes())
    save_calibration(truth, out / "truth.yaml")
    cols, rows = BOARD
    print(
        f"wrote {len(pairs)} pairs to {out} ({cols}x{rows} inner corners, {SQUARE_CM} cm squares) and the true "
        f"calibration {out / 'truth.yaml'}: fx {truth.M1[0, 0]:.2f} px (right {truth.M2[0, 0]:.2f}), "
        f"baseline {truth.baseline:.4g} cm, k1 {truth.D1.ravel()[0]:.3f}"
    )
    print(f"next: ranging calibrate stereo --pairs {out} --board {cols}x{rows} --square {SQUARE_CM} --out rig.yaml")
    return 0
