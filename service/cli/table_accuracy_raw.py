"""The held-out raw-frame path against the fully rectified one (issue 13's target).

    python -m service.cli.table_accuracy_raw [--frames 24] [--seed 1] [--keep DIR] [--json]

One rendered rig of two distorting webcams (`service.sim.raw_rig`: k1 ≈ −0.27, the right
camera turned by < 1°) and an orange ball at known distances (60–400 cm) on a carpet:

* **raw**: the ribbon photo as the left camera grabs it → ``ranging table build PHOTO --calibration
  CALIB`` (rectified through the calibration) → the daemon's `FrameProcessor` on the raw recording
  (``file:`` source), which rectifies every pair through the same calibration;
* **rectified**: the same scene rendered directly by the rectified cameras, the ideal calibration
  of the rectified rig, the table built from the rectified photo — no resampling anywhere;
* **raw, photo not rectified** (what ``--calibration`` did before: only f, cx, cy borrowed) for
  comparison.

Prints the median and 90th percentile of the ball distance errors of each path. The table is
built by the real CLI (``service.cli.main.main``), the recording is read by the real `FileSource`
and measured by the daemon's `FrameProcessor` (hence a module of the command line, which may use
every part of the service; the rig itself is `service.sim.raw_rig`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from calibration_tables.table import load_table
from service.calib.calibration import load_calibration, save_calibration
from service.cli.main import main as ranging_main
from service.core.geometry import PinholeCamera
from service.daemon.processor import FrameProcessor
from service.detect.classes import ColourClass
from service.fusion import estimate as fusion
from service.io.cameras import FileSource
from service.sim import render
from service.sim.degrade import degrade_webcam
from service.sim.raw_rig import (
    BALL_BGR,
    BALL_RADIUS_CM,
    RawRig,
    ball_positions,
    ground_distance_cm,
    nearest_floor_cm,
    raw_rig,
    ribbon_photo,
    sphere_points,
)

BALL_CLASS = ColourClass(label="ball", hsv_ranges=(((4, 140, 50), (24, 255, 255)),), radius_cm=BALL_RADIUS_CM)


class _BallFrames:
    """Frames of one ball on a carpet: the background once per camera, the ball's region per frame."""

    def __init__(self, camera: PinholeCamera, *, floor_seed: int = 6, supersample: int = 2) -> None:
        self.camera = camera
        self.floor = render.Floor(style="carpet", seed=floor_seed)
        self.s = supersample
        self.background = render.render_float(camera, [self.floor], supersample=supersample)

    def render(self, centre: np.ndarray, radius_cm: float = BALL_RADIUS_CM) -> np.ndarray:
        cam = self.camera
        sphere = render.Sphere(np.asarray(centre, float), radius_cm, colour_bgr=BALL_BGR)
        # the ball and its contact shadow (≈ 2.6 radii on the floor at strength 0.5)
        a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
        ring = np.column_stack(
            [centre[0] + 2.8 * radius_cm * np.cos(a), centre[1] + 2.8 * radius_cm * np.sin(a), np.zeros_like(a)]
        )
        pts = np.vstack([ring, sphere_points(np.asarray(centre, float), radius_cm)])
        u, v, z = cam.project(pts)
        ok = z > 0
        u0 = int(max(0, math.floor(u[ok].min()) - 2))
        u1 = int(min(cam.width, math.ceil(u[ok].max()) + 3))
        v0 = int(max(0, math.floor(v[ok].min()) - 2))
        v1 = int(min(cam.height, math.ceil(v[ok].max()) + 3))
        out = self.background.copy()
        crop = cam.crop(u0, v0, u1 - u0, v1 - v0)
        out[v0:v1, u0:u1] = render.render_float(crop, [self.floor, sphere], supersample=self.s, contact_shadows=0.5)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def write_scene(directory: Path, *, frames: int = 24, seed: int = 1, rig: RawRig | None = None) -> dict:
    """Render everything both paths need into ``directory``; returns the paths and the truth."""
    rig = rig or raw_rig()
    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    spec = load_ribbon(PACKAGE_DIR / "scale2.toml")
    start = max(spec.start_cm, nearest_floor_cm(rig.rectified_left) + 5.0)
    paths = {
        "calibration_raw": directory / "calibration_raw.yaml",
        "calibration_rectified": directory / "calibration_rectified.yaml",
        "ribbon_raw": directory / "ribbon_raw.png",
        "ribbon_rectified": directory / "ribbon_rectified.png",
        "recording_raw": directory / "raw",
        "recording_rectified": directory / "rectified",
    }
    save_calibration(rig.calibration, paths["calibration_raw"])
    save_calibration(rig.rectified_calibration, paths["calibration_rectified"])
    for key, cam in (("ribbon_raw", rig.left), ("ribbon_rectified", rig.rectified_left)):
        photo = ribbon_photo(cam, spec.to_dict(), start_cm=start, rng=np.random.default_rng(seed + 1000))
        cv2.imwrite(str(paths[key]), photo)
    centres = ball_positions([rig.left, rig.right, rig.rectified_left, rig.rectified_right], rng, frames)
    for key, cams in (
        ("recording_raw", (rig.left, rig.right)),
        ("recording_rectified", (rig.rectified_left, rig.rectified_right)),
    ):
        out = paths[key]
        out.mkdir(exist_ok=True)
        renderers = [_BallFrames(c) for c in cams]
        noise = np.random.default_rng(seed + 7)
        for k, centre in enumerate(centres):
            for side, r in zip("LR", renderers):
                cv2.imwrite(str(out / f"{k:06d}_{side}.png"), degrade_webcam(r.render(centre), rng=noise))
    truth = [ground_distance_cm(c) for c in centres]
    with open(directory / "truth.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "distance_cm", "x_cm", "y_cm"])
        for k, c in enumerate(centres):
            w.writerow([k, f"{truth[k]:.3f}", f"{c[0]:.3f}", f"{c[1]:.3f}"])
    return {"paths": paths, "truth": truth, "start_cm": start}


def build_table_cli(photo: Path, calibration: Path, out: Path, *, extra: tuple[str, ...] = ()) -> dict:
    """``ranging table build PHOTO --ribbon scale2 --calibration CALIB --out OUT --json`` in this process."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = ranging_main(
            [
                "table",
                "build",
                str(photo),
                "--ribbon",
                "scale2",
                "--calibration",
                str(calibration),
                "--out",
                str(out),
                "--json",
                *extra,
            ]
        )
    if code != 0:
        raise RuntimeError(f"table build failed ({code})")
    return json.loads(buffer.getvalue())


def ball_errors(calibration_path: Path, table_path: Path, recording: Path, truth: list[float]) -> dict:
    """Run the daemon's per-pair processing over a ``file:`` recording; relative ball distance errors."""
    calibration = load_calibration(calibration_path)
    table = load_table(table_path, image_size=calibration.image_size)
    rect = calibration.rectification()
    geometry, rms = fusion.geometry_from_table(
        table,
        focal_px=rect.focal_px,
        cx=rect.cx,
        cy=rect.cy,
        baseline_cm=rect.baseline_cm,
        rect_rotation=None if rect.identity else rect.R1,
    )
    max_d = min(160, int(rect.focal_px * rect.baseline_cm / 50.0) + 2)
    proc = FrameProcessor(calibration, classes=(BALL_CLASS,), geometry=geometry, table=table, max_disparity=max_d)
    source = FileSource(recording, fps=0)
    errors, detected = [], 0
    try:
        while True:
            pair = source.read(0.5)
            if pair is None:
                break
            balls = [e for e in proc.process(pair).estimates if e.label == "ball"]
            if not balls:
                continue
            detected += 1
            d_true = truth[pair.frame]
            best = min(balls, key=lambda e: abs(100 * e.distance_m - d_true))
            errors.append(abs(100 * best.distance_m - d_true) / d_true)
    finally:
        source.close()
    e = np.array(errors)
    return {
        "frames": len(truth),
        "detected": detected,
        "median_pct": float(100 * np.median(e)) if len(e) else math.nan,
        "p90_pct": float(100 * np.percentile(e, 90)) if len(e) else math.nan,
        "max_pct": float(100 * e.max()) if len(e) else math.nan,
        "floor_fit_rms_pct": float(100 * rms),
    }


def measure(directory: Path, *, frames: int = 24, seed: int = 1, legacy: bool = True) -> dict:
    """Render the scene into ``directory``, build each path's table and measure its ball errors.

    ``legacy``: also the raw path with the photo not rectified (``--rectified`` on a raw photo).
    """
    scene = write_scene(directory, frames=frames, seed=seed)
    p = scene["paths"]
    out = {"frames": frames, "seed": seed, "start_cm": scene["start_cm"]}
    raw = build_table_cli(p["ribbon_raw"], p["calibration_raw"], directory / "table_raw.npz")
    out["raw"] = ball_errors(p["calibration_raw"], directory / "table_raw.npz", p["recording_raw"], scene["truth"])
    out["raw"]["table"] = {
        "model": raw["model"],
        "rms_px": raw["rms_px"],
        "edges": sum(i["edges_used"] for i in raw["images"]),
    }
    rect = build_table_cli(p["ribbon_rectified"], p["calibration_rectified"], directory / "table_rectified.npz")
    out["rectified"] = ball_errors(
        p["calibration_rectified"], directory / "table_rectified.npz", p["recording_rectified"], scene["truth"]
    )
    out["rectified"]["table"] = {
        "model": rect["model"],
        "rms_px": rect["rms_px"],
        "edges": sum(i["edges_used"] for i in rect["images"]),
    }
    if legacy:
        old = build_table_cli(
            p["ribbon_raw"], p["calibration_raw"], directory / "table_unrectified.npz", extra=("--rectified",)
        )
        out["raw_photo_not_rectified"] = ball_errors(
            p["calibration_raw"], directory / "table_unrectified.npz", p["recording_raw"], scene["truth"]
        )
        out["raw_photo_not_rectified"]["table"] = {"model": old["model"], "rms_px": old["rms_px"]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", metavar="DIR", help="render into DIR and keep it (default: a temporary folder)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        result = measure(Path(args.keep or tmp), frames=args.frames, seed=args.seed)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{args.frames} frames, seed {args.seed}: ball distance error, median / p90 / max (detected)")
    for key, label in (
        ("raw", "raw frames, photo rectified through the calibration"),
        ("rectified", "fully rectified"),
        ("raw_photo_not_rectified", "raw frames, photo not rectified (--rectified on a raw photo)"),
    ):
        r = result[key]
        print(
            f"  {label:62s} {r['median_pct']:5.2f} % / {r['p90_pct']:5.2f} % / {r['max_pct']:5.2f} % "
            f"({r['detected']}/{r['frames']}); table {r['table']['model']} {r['table']['rms_px']:.2f} px"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
