"""Accuracy report of a floor table against ground truth: the paper's Table 8 and Figure 12.

Truth file formats (distances in cm, image coordinates in px, pixel centres at integers):

* CSV with a header row naming at least ``u,v,distance_cm``; optional columns ``forward_cm``,
  ``lateral_cm`` and ``image`` (the image file name the point was read from); ``#`` starts a
  comment line.
* JSON: ``{"points": [{"u": …, "v": …, "distance_cm": …}, …]}`` (the ``lookup --json`` shape,
  with the true distances).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration_tables.table import FloorTable
from service.core.fileio import atomic_write_bytes

# The paper's ranges (Table 8), cm, inclusive.
RANGES = (("short", 80.0, 190.0), ("middle", 200.0, 300.0), ("long", 310.0, 410.0))


@dataclass(frozen=True)
class Truth:
    """Ground-truth image points: ``u``, ``v`` px and ``distance_cm`` (arrays), optional image names."""

    u: np.ndarray
    v: np.ndarray
    distance_cm: np.ndarray
    image: tuple[str, ...] = ()


def load_truth(path: str | os.PathLike) -> Truth:
    """Read a truth CSV or JSON file; `ValueError` naming the file (and line) on any problem."""
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"truth {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"truth {path}: cannot read ({exc})") from None
    rows: list[dict] = []
    if file.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"truth {path}: not valid JSON ({exc})") from None
        if not isinstance(data, dict) or not isinstance(data.get("points"), list):
            raise ValueError(f'truth {path}: expected {{"points": [{{"u", "v", "distance_cm"}}, ...]}}')
        rows = data["points"]
        where = lambda i: f"point {i + 1}"  # noqa: E731
    else:
        lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        reader = csv.DictReader(io.StringIO("\n".join(lines)))
        if reader.fieldnames is None or not {"u", "v", "distance_cm"} <= {f.strip() for f in reader.fieldnames}:
            raise ValueError(f"truth {path}: the CSV header must name u, v, distance_cm (got {reader.fieldnames})")
        rows = [
            {k.strip(): (val.strip() if isinstance(val, str) else val) for k, val in r.items() if k} for r in reader
        ]
        where = lambda i: f"data row {i + 1}"  # noqa: E731
    u, v, d, names = [], [], [], []
    for i, row in enumerate(rows):
        try:
            uu, vv, dd = float(row["u"]), float(row["v"]), float(row["distance_cm"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"truth {path}: {where(i)} needs numeric u, v, distance_cm (got {row})") from None
        if not (math.isfinite(uu) and math.isfinite(vv) and math.isfinite(dd) and dd > 0):
            raise ValueError(f"truth {path}: {where(i)} has a non-finite value or distance_cm <= 0")
        u.append(uu)
        v.append(vv)
        d.append(dd)
        names.append(str(row.get("image") or ""))
    if not u:
        raise ValueError(f"truth {path}: no points")
    return Truth(np.array(u), np.array(v), np.array(d), tuple(names) if any(names) else ())


def evaluate(table: FloorTable, truth: Truth) -> dict:
    """Relative errors of the table's distances at the truth points, per range (the paper's Table 8).

    Returns
    -------
    dict
        ``points`` (per point: u, v, true and table distance, relative error or None outside),
        ``ranges`` (name, cm bounds, mean relative error %, points used, points outside the table),
        ``overall`` (mean relative error % over every point inside the table, points, outside).
    """
    _, _, est = table.lookup_many(truth.u, truth.v)
    rel = np.abs(est - truth.distance_cm) / truth.distance_cm
    inside = np.isfinite(est)
    ranges = []
    for name, lo, hi in RANGES:
        sel = (truth.distance_cm >= lo) & (truth.distance_cm <= hi)
        used = sel & inside
        ranges.append(
            {
                "range": name,
                "from_cm": lo,
                "to_cm": hi,
                "mean_rel_error_pct": float(100 * rel[used].mean()) if used.any() else None,
                "max_rel_error_pct": float(100 * rel[used].max()) if used.any() else None,
                "points": int(used.sum()),
                "outside": int((sel & ~inside).sum()),
            }
        )
    points = [
        {
            "u": float(a),
            "v": float(b),
            "true_cm": float(t),
            "distance_cm": float(e) if np.isfinite(e) else None,
            "rel_error_pct": float(100 * r) if np.isfinite(r) else None,
        }
        for a, b, t, e, r in zip(truth.u, truth.v, truth.distance_cm, est, rel)
    ]
    return {
        "ranges": ranges,
        "overall": {
            "mean_rel_error_pct": float(100 * rel[inside].mean()) if inside.any() else None,
            "points": int(inside.sum()),
            "outside": int((~inside).sum()),
        },
        "points": points,
    }


def format_table8(result: dict) -> str:
    """The per-range summary as text (like the paper's Table 8)."""
    lines = [f"{'range':<8} {'distance':<14} {'mean error':>10} {'max error':>10} {'points':>7} {'outside':>8}"]
    for r in result["ranges"]:
        mean = "-" if r["mean_rel_error_pct"] is None else f"{r['mean_rel_error_pct']:.2f}%"
        mx = "-" if r["max_rel_error_pct"] is None else f"{r['max_rel_error_pct']:.2f}%"
        span = f"{r['from_cm']:g}-{r['to_cm']:g} cm"
        lines.append(f"{r['range']:<8} {span:<14} {mean:>10} {mx:>10} {r['points']:>7} {r['outside']:>8}")
    o = result["overall"]
    mean = "-" if o["mean_rel_error_pct"] is None else f"{o['mean_rel_error_pct']:.2f}%"
    lines.append(f"{'all':<8} {'':<14} {mean:>10} {'':>10} {o['points']:>7} {o['outside']:>8}")
    return "\n".join(lines)


def plot_errors(result: dict, *, width: int = 720, height: int = 420) -> np.ndarray:
    """Relative error (%) against true distance (cm), like the paper's Figure 12, as a BGR image.

    Each point is a dot; each range's mean is a red bar across the range.
    """
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 30, 50
    pts = [(p["true_cm"], p["rel_error_pct"]) for p in result["points"] if p["rel_error_pct"] is not None]
    x_lo, x_hi = 60.0, 420.0
    y_hi = max([1.0] + [e for _, e in pts])
    y_hi = float(np.ceil(y_hi * 1.1 * 2) / 2)

    def px(d: float, e: float) -> tuple[int, int]:
        x = left + (d - x_lo) / (x_hi - x_lo) * (width - left - right)
        y = height - bottom - e / y_hi * (height - top - bottom)
        return int(round(x)), int(round(y))

    black, grey = (0, 0, 0), (200, 200, 200)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for d in range(80, 420, 20):
        x, _ = px(d, 0)
        cv2.line(img, (x, top), (x, height - bottom), grey, 1)
        cv2.putText(img, str(d), (x - 12, height - bottom + 18), font, 0.38, black, 1, cv2.LINE_AA)
    step = 0.5 if y_hi <= 4 else (1.0 if y_hi <= 10 else 5.0)
    for e in np.arange(0.0, y_hi + 1e-9, step):
        _, y = px(x_lo, e)
        cv2.line(img, (left, y), (width - right, y), grey, 1)
        cv2.putText(img, f"{e:g}", (left - 35, y + 4), font, 0.38, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (width - right, height - bottom), black, 1)
    for d, e in pts:
        if x_lo <= d <= x_hi:
            cv2.circle(img, px(d, min(e, y_hi)), 2, (160, 90, 20), -1, cv2.LINE_AA)
    for r in result["ranges"]:
        if r["mean_rel_error_pct"] is not None:
            a, b = px(r["from_cm"], r["mean_rel_error_pct"]), px(r["to_cm"], r["mean_rel_error_pct"])
            cv2.line(img, a, b, (0, 0, 220), 2, cv2.LINE_AA)
            cv2.putText(
                img, f"{r['mean_rel_error_pct']:.2f}%", (a[0] + 4, a[1] - 6), font, 0.45, (0, 0, 220), 1, cv2.LINE_AA
            )
    cv2.putText(img, "error % against distance (cm)", (left, top - 10), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, "DISTANCE [CM]", (width // 2 - 50, height - 12), font, 0.45, black, 1, cv2.LINE_AA)
    return img


def write_plot(result: dict, path: str | os.PathLike) -> Path:
    """Write `plot_errors` as a PNG, atomically."""
    ok, buffer = cv2.imencode(".png", plot_errors(result))
    if not ok:
        raise OSError(f"plot {path}: PNG encoding failed")
    return atomic_write_bytes(path, buffer.tobytes())
