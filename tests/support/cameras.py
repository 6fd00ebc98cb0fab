"""Shared by the frame-source tests (tests/integration/test_camera_*.py): real Middlebury views,
``file:`` recordings and MJPG videos made of them, reading and waiting on a source, ``python -m service``."""

from __future__ import annotations

import functools
import time
from pathlib import Path

import cv2
import numpy as np

from tests.conftest import VENDORED, shared_path

SCENES = ("tsukuba", "venus", "teddy", "cones", "sawtooth", "bull", "poster", "barn1")


def real_views(count: int, *, grey: bool = False, size=(320, 240)) -> list[tuple[np.ndarray, np.ndarray]]:
    """Distinct real stereo pairs: Middlebury scenes cropped to ``size`` (one scene per frame)."""
    out = []
    for k in range(count):
        name = SCENES[k % len(SCENES)]
        vendored = VENDORED / "middlebury" / name  # Tsukuba is in every clone
        folder = vendored if vendored.is_dir() else shared_path("middlebury", name)
        flag = cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR
        left = _read(str(folder / "left.png"), flag)
        right = _read(str(folder / "right.png"), flag)
        w, h = size
        y0 = (k // len(SCENES)) * 4  # later laps: shifted crops, still distinct
        out.append((left[y0 : y0 + h, :w].copy(), right[y0 : y0 + h, :w].copy()))  # the caller's own arrays
    return out


@functools.lru_cache(maxsize=64)
def _read(path: str, flag: int) -> np.ndarray:
    """A PNG decoded once per process (many tests read the same few scenes); read-only."""
    image = cv2.imread(path, flag)
    image.setflags(write=False)
    return image


def write_recording(directory: Path, views, *, stamps=None, start=0) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for k, (left, right) in enumerate(views, start):
        assert cv2.imwrite(str(directory / f"{k:06d}_L.png"), left)
        assert cv2.imwrite(str(directory / f"{k:06d}_R.png"), right)
    if stamps is not None:
        lines = ["index,stamp_ns"] + [f"{k},{s}" for k, s in enumerate(stamps, start)]
        (directory / "stamps.csv").write_text("\n".join(lines) + "\n")
    return directory


def read_n(source, n, timeout_s=2.0):
    pairs = []
    for _ in range(n):
        pair = source.read(timeout_s)
        assert pair is not None, source.status()
        pairs.append(pair)
    return pairs


def run_cli(*argv, timeout=60):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    return subprocess.run(
        [sys.executable, "-m", "service", *argv], cwd=root, capture_output=True, text=True, timeout=timeout
    )


def write_mjpg_video(path: Path, frames) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def wait_status(source, predicate, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate(source.status()):
            return True
        time.sleep(0.05)
    return predicate(source.status())
