"""Regenerate the sample ribbon photo of ``calibration_tables/examples`` and its expected figures.

    python -m service.cli.raw_rig_example [--check]

Writes into that folder, from the rendered rig of two distorting webcams (`service.sim.raw_rig`):

* ``ribbon_left_raw.png`` — the scale-2 ribbon as the left camera grabs it (320×240, k1 = −0.27,
  webcam blur/noise/JPEG), near end ``start_cm`` ahead of the camera's foot point;
* ``rig.yaml`` — that rig's stereo calibration (exact: the renderer's own cameras);
* ``truth_raw.csv`` — floor points of the photo in its raw pixels with their true ground distance;
* ``expected.json`` — what ``ranging table build`` / ``table report`` give on them (the README's
  figures; ``tests/unit/calibration_tables/test_table_raw_photo.py`` checks the build still gives them).

``--check`` builds from the files present and compares with ``expected.json`` instead of writing.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from service.calib.calibration import save_calibration
from service.cli.main import main as ranging_main
from service.sim.raw_rig import RawRig, nearest_floor_cm, raw_rig, ribbon_photo

EXAMPLES = PACKAGE_DIR / "examples"
SEED = 2026
LOOKUPS = ((160.0, 150.0), (160.0, 100.0), (100.0, 80.0), (230.0, 70.0), (160.0, 60.0))


def _cli(argv: list[str]) -> dict:
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer), contextlib.redirect_stderr(io.StringIO()):
        code = ranging_main(argv)
    if code != 0:
        raise RuntimeError(f"ranging {' '.join(argv)}: exit {code}")
    return json.loads(buffer.getvalue())


def figures(folder: Path, out_dir: Path) -> dict:
    """Build the table from the folder's photo and report it against its truth."""
    table = out_dir / "left_320x240.npz"
    build = _cli(
        [
            "table",
            "build",
            str(folder / "ribbon_left_raw.png"),
            "--ribbon",
            "scale2",
            "--calibration",
            str(folder / "rig.yaml"),
            "--camera-id",
            "left",
            "--out",
            str(table),
            "--json",
        ]
    )
    report = _cli(
        [
            "table",
            "report",
            str(table),
            str(folder / "ribbon_left_raw.png"),
            "--truth",
            str(folder / "truth_raw.csv"),
            "--calibration",
            str(folder / "rig.yaml"),
            "--plot",
            str(out_dir / "errors.png"),
            "--json",
        ]
    )
    lookup = _cli(
        ["table", "lookup", str(table), *sum((["--point", f"{u:g},{v:g}"] for u, v in LOOKUPS), []), "--json"]
    )
    return {
        "build": {k: build[k] for k in ("model", "rms_px", "corners", "outliers", "field")}
        | {"edges_used": sum(i["edges_used"] for i in build["images"])},
        "report": {"ranges": report["ranges"], "overall": report["overall"]},
        "lookup_rectified_px": lookup["points"],
    }


def truth_points(rig: RawRig) -> list[tuple[float, float, float]]:
    """Floor points 80–410 cm ahead, ±60 cm beside, that the raw photo shows: raw (u, v), distance."""
    out = []
    for y in np.arange(80.0, 411.0, 10.0):
        for x in (-60.0, -30.0, 0.0, 30.0, 60.0):
            u, v, z = rig.left.project(np.array([[x, y, 0.0]]))
            if z[0] > 0 and 1 <= u[0] <= rig.left.width - 2 and 1 <= v[0] <= rig.left.height - 2:
                out.append((float(u[0]), float(v[0]), float(np.hypot(x, y))))
    return out


def write(folder: Path) -> dict:
    """Render the photo, write it with the rig's calibration and truth, then its expected figures."""
    rig = raw_rig()
    spec = load_ribbon(PACKAGE_DIR / "scale2.toml")
    start = max(spec.start_cm, nearest_floor_cm(rig.rectified_left) + 5.0)
    photo = ribbon_photo(rig.left, spec.to_dict(), start_cm=start, rng=np.random.default_rng(SEED))
    if not cv2.imwrite(str(folder / "ribbon_left_raw.png"), photo):
        raise OSError("cannot write the photo")
    save_calibration(rig.calibration, folder / "rig.yaml")
    with open(folder / "truth_raw.csv", "w", newline="") as f:
        f.write("# floor points of ribbon_left_raw.png in its raw pixels; distance_cm from the camera's foot point\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["u", "v", "distance_cm"])
        for u, v, d in truth_points(rig):
            w.writerow([f"{u:.3f}", f"{v:.3f}", f"{d:.3f}"])
    with tempfile.TemporaryDirectory() as tmp:
        result = figures(folder, Path(tmp))
    result["start_cm"] = start
    (folder / "expected.json").write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare a fresh build with expected.json")
    args = ap.parse_args(argv)
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            got = figures(EXAMPLES, Path(tmp))
        print(json.dumps(got, indent=1, sort_keys=True))
        return 0
    print(json.dumps(write(EXAMPLES), indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
