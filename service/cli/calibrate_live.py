"""Live mode of ``ranging calibrate stereo --left URL --right URL``: two cameras opened, pairs of
frames grabbed together, and a pair taken whenever the chessboard has moved to a new pose and
stands still (`service.calib.chessboard.PairTaker`), with the coverage of the views so far."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from service.calib.chessboard import (
    PairCorners,
    PairTaker,
    coverage_grid,
    find_corners,
    format_coverage,
    match_orientation,
)
from service.cli.progress import Progress
from service.core.errors import CameraError
from service.core.fileio import atomic_write_bytes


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
            cl, cr = _board_corners(frame_l, frame_r, board)
            if taker.offer(cl, cr):
                taken.append(PairCorners(str(len(taken)), cl, cr))
                if on_take:
                    on_take(len(taken) - 1, frame_l, frame_r)
                if progress:
                    progress.line(f"pair {len(taken)}/{count} taken (frame {n})\n" + _coverage(taken, image_size))
                if len(taken) >= count:
                    break
            elif progress:
                state = (
                    "board in both views"
                    if cr is not None
                    else "board in the left view only"
                    if cl is not None
                    else "no board"
                )
                progress.update(f"frame {n}: {state}; {len(taken)}/{count} pairs taken", force=False)
            if max_frames is not None and n >= max_frames:
                break
    except KeyboardInterrupt:
        if progress:
            progress.line(f"stopped: {len(taken)} pairs taken")
    return taken, image_size


def _board_corners(frame_l: np.ndarray, frame_r: np.ndarray, board) -> tuple:
    """The board's corners in both frames (the right in the left's order); None where not found."""
    cl = find_corners(frame_l, board.pattern_size)
    cr = find_corners(frame_r, board.pattern_size) if cl is not None else None
    if cr is not None:
        cr = match_orientation(cl, cr)
    return cl, cr


def _coverage(taken: list[PairCorners], image_size: tuple[int, int]) -> str:
    """The left and right views' coverage grids of the pairs taken, side by side."""
    grid_l = coverage_grid([p.left for p in taken], image_size)
    grid_r = coverage_grid([p.right for p in taken], image_size)
    return side_by_side(format_coverage(grid_l, title="left"), format_coverage(grid_r, title="right"))


def run_live(args, board, progress: Progress):
    """Live mode: open both cameras, take pairs, return them for calibration."""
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
