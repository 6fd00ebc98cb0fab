"""Measure the floor table's accuracy on rendered floor scenes (the figures of README "Check it").

    python -m service.sim.table_accuracy [--poses N] [--seed S] [--images 1|3]

Random poses (camera 40-60 cm high, pitched 15-25°, yaw and roll ±2°, f 195-215 px, 320×240),
webcam degradation, the scale 2.0 ribbon from 65 cm on carpet and wood floors; truth: random floor
points within ±150 cm projected with the camera. Prints the paper's Table 8 over all poses
(mean relative error of the points inside the valid field), the worst pose's mean per range, and
how many poses' valid field reaches each range.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

from calibration_tables.report import RANGES
from calibration_tables.ribbon import load_ribbon
from calibration_tables.table import build_table
from service.core.errors import CalibrationError
from service.sim.degrade import degrade_webcam
from service.sim.render import Floor, Ribbon, render, stereo_rig

DARK_WOOD_BGR = (60.0, 90.0, 120.0)


def _scene(camera, spec, *, seed, style, offset_cm=0.0, start_cm=None):
    """The ribbon (near end at ``start_cm``, centre line ``offset_cm`` right) on a carpet or wood floor, as a
    webcam grabs it."""
    d = spec.to_dict()
    if start_cm is not None:
        d["start_cm"] = start_cm
    floor = Floor(
        style=style,
        seed=seed,
        ribbon=Ribbon.from_spec(d, offset_cm=offset_cm),
        colour_bgr=DARK_WOOD_BGR if style == "wood" else None,
    )
    return degrade_webcam(render(camera, [floor], supersample=2), rng=np.random.default_rng(seed))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--images",
        type=int,
        choices=(1, 3),
        default=1,
        help="1: the ribbon straight ahead; 3: also at ±50 cm from 100 cm",
    )
    parser.add_argument("--verbose", action="store_true", help="print every pose")
    parser.add_argument(
        "--intrinsics",
        action="store_true",
        help="give the builder the camera's f, cx, cy (as from a stereo calibration)",
    )
    return parser


def _random_pose(rng: np.random.Generator) -> dict:
    """A camera pose of the sweep: f, height, pitch, yaw, roll (drawn in that order)."""
    return dict(
        f_px=rng.uniform(195, 215),
        camera_height_cm=rng.uniform(40, 60),
        pitch_deg=rng.uniform(15, 25),
        yaw_deg=rng.uniform(-2, 2),
        roll_deg=rng.uniform(-2, 2),
    )


def _pose_table(cam, spec, i: int, style: str, *, images: int, intrinsics: bool):
    """The table built from pose ``i``'s photos: the ribbon straight ahead (and at ±50 cm from 100 cm)."""
    photos = [_scene(cam, spec, seed=1000 + i, style=style)]
    offsets, starts = [0.0], [None]
    if images == 3:
        photos += [
            _scene(cam, spec, seed=2000 + i, style=style, offset_cm=-50.0, start_cm=100.0),
            _scene(cam, spec, seed=3000 + i, style=style, offset_cm=50.0, start_cm=100.0),
        ]
        offsets, starts = [0.0, -50.0, 50.0], [None, 100.0, 100.0]
    known = {"f_px": cam.f_px, "cx": cam.cx, "cy": cam.cy} if intrinsics else None
    return build_table(photos, spec, offsets_cm=offsets, starts_cm=starts, intrinsics=known)


def _relative_errors(table, cam, rng: np.random.Generator, n: int = 3000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random floor points within ±150 cm, 70-420 cm ahead: the table's distance (NaN outside its
    field), the true distance and the relative error."""
    X = rng.uniform(-150, 150, n)
    Y = rng.uniform(70, 420, n)
    u, v, z = cam.project(np.column_stack([X, Y, np.zeros(n)]))
    _, _, d = table.lookup_many(u, v)
    true = np.hypot(X, Y)
    return d, true, np.abs(d - true) / true


@dataclass
class _Tally:
    """Per range: every relative error, the worst pose's mean, and the poses that reach the range."""

    rel_all: dict = field(default_factory=lambda: {name: [] for name, _, _ in RANGES})
    worst: dict = field(default_factory=lambda: {name: 0.0 for name, _, _ in RANGES})
    covered: dict = field(default_factory=lambda: {name: 0 for name, _, _ in RANGES})

    def add(self, d: np.ndarray, true: np.ndarray, rel: np.ndarray) -> None:
        """One pose's errors (a range counts when at least 10 points of it are inside the field)."""
        for name, lo, hi in RANGES:
            sel = np.isfinite(d) & (true >= lo) & (true <= hi)
            if sel.sum() >= 10:
                self.rel_all[name].extend(rel[sel].tolist())
                self.worst[name] = max(self.worst[name], float(rel[sel].mean()))
                self.covered[name] += 1


def _pose_line(i: int, pose: dict, style: str, table, d, true, rel) -> str:
    """``--verbose``: one pose's mean error per range, last edge and fit rms."""
    means = []
    for _, lo, hi in RANGES:
        sel = np.isfinite(d) & (true >= lo) & (true <= hi)
        means.append(f"{100 * rel[sel].mean():.2f}%" if sel.sum() >= 10 else "-")
    return (
        f"pose {i}: "
        + " ".join(f"{k}={v:.1f}" for k, v in pose.items())
        + f" {style}: "
        + " / ".join(means)
        + f" (last edge {max(x['last_edge_cm'] for x in table.header['images']):g} cm, "
        f"rms {table.header['fit']['rms_px']:.2f} px)"
    )


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    spec = load_ribbon("scale2")
    rng = np.random.default_rng(args.seed)
    tally = _Tally()
    refused = 0
    t0 = time.perf_counter()
    for i in range(args.poses):
        pose = _random_pose(rng)
        style = ("carpet", "wood")[i % 2]
        cam, _ = stereo_rig(baseline_cm=6.0, **pose)
        try:
            table = _pose_table(cam, spec, i, style, images=args.images, intrinsics=args.intrinsics)
        except CalibrationError as exc:
            refused += 1
            print(f"pose {i}: refused: {exc}")
            continue
        d, true, rel = _relative_errors(table, cam, rng)
        if args.verbose:
            print(_pose_line(i, pose, style, table, d, true, rel))
        tally.add(d, true, rel)
    print(f"{args.poses} poses ({args.images} image(s) each), {refused} refused, {time.perf_counter() - t0:.0f} s")
    print(f"{'range':<8} {'distance':<12} {'mean error':>10} {'worst pose':>11} {'poses covered':>14}")
    for name, lo, hi in RANGES:
        mean = 100 * np.mean(tally.rel_all[name]) if tally.rel_all[name] else float("nan")
        print(
            f"{name:<8} {f'{lo:g}-{hi:g} cm':<12} {mean:>9.2f}% {100 * tally.worst[name]:>10.2f}% "
            f"{tally.covered[name]:>8}/{args.poses - refused}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
