"""The published messages as plain dicts (msgpack maps on Zenoh) and the serial payload rows.

Pure functions. Keys are exactly those of the daemon issue (the objects message, the sector scan,
the status, the sim truth); units are in the names (``_m``, ``_rad``, ``_ns``, ``_ms``).

Serial payloads (firmware_link/PROTOCOL.md): objects ``[id, class_id, distance_mm, bearing_cdeg,
confidence_pct]`` nearest first; heartbeat ``[state, fps_x10, health_bits]``; sectors
``[first_bearing_cdeg, step_cdeg, [distance_mm (0 unknown, 1 too close, 65535 clear), …]]``.
Bearings: 0 straight ahead, positive to the right (clockwise seen from above), as the world X axis.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

from service.core.model import ObjectEstimate, TruthObject

OBJECT_KEYS = (
    "id",
    "label",
    "distance_m",
    "bearing_rad",
    "forward_m",
    "lateral_m",
    "u",
    "v",
    "confidence",
    "source",
    "range_m",
    "too_close",
)
STATES = ("ok", "degraded", "failed")

U16_MAX = 0xFFFF
# Serial distances (mm): 0 = unknown, 1 = too close (nearer than the search range), else ≥ 2;
# a sector's 65535 = clear (nothing up to the scan's range; a measured distance saturates there too:
# either way nothing nearer than 65.5 m)
SERIAL_UNKNOWN_MM = 0
SERIAL_TOO_CLOSE_MM = 1
SERIAL_CLEAR_MM = U16_MAX
# An obstacle's size (objects message, obstacles only): width across the line of sight and height
# above the floor, m
OBSTACLE_SIZE_KEYS = ("width_m", "height_m")
# A marker's own keys (objects message, markers only): its dictionary id, its face's turn, the two
# ranges (stereo, printed size; None: not measured) and whether they agree (None: only one)
MARKER_KEYS = ("marker_id", "yaw_rad", "stereo_m", "size_range_m", "agree")
MARKER_LABEL = "marker"


def _f(value: float | None, digits: int = 4) -> float | None:
    """A finite float rounded for the wire, or None."""
    if value is None:
        return None
    value = float(value)
    return round(value, digits) if math.isfinite(value) else None


def object_entry(estimate: ObjectEstimate) -> dict:
    """One object of the objects message (`OBJECT_KEYS`; an obstacle with its size also
    `OBSTACLE_SIZE_KEYS`)."""
    entry = {
        "id": int(estimate.id),
        "label": str(estimate.label),
        "distance_m": _f(estimate.distance_m),
        "bearing_rad": _f(estimate.bearing_rad, 5),
        "forward_m": _f(estimate.forward_m),
        "lateral_m": _f(estimate.lateral_m),
        "u": _f(estimate.u, 2),
        "v": _f(estimate.v, 2),
        "confidence": _f(min(1.0, max(0.0, estimate.confidence)), 3),
        "source": str(estimate.source),
        "range_m": _f(estimate.range_m),
        "too_close": bool(estimate.too_close),
    }
    for key in OBSTACLE_SIZE_KEYS:
        value = getattr(estimate, key, None)
        if value is not None:
            entry[key] = _f(value, 3)
    if getattr(estimate, "motion_flagged", False):  # only when set (issue 18): the motion over the skew not known
        entry["motion_flagged"] = True
    if estimate.label == MARKER_LABEL and hasattr(estimate, "marker_id"):
        entry["marker_id"] = int(estimate.marker_id)
        entry["yaw_rad"] = _f(estimate.yaw_rad, 5)
        entry["stereo_m"] = _f(estimate.stereo_m)
        entry["size_range_m"] = _f(estimate.size_range_m)
        entry["agree"] = None if estimate.agree is None else bool(estimate.agree)
    return entry


def objects_message(*, seq: int, frame: int, stamp_ns: int, objects: Iterable[ObjectEstimate]) -> dict:
    """``ranging/<robot_id>/objects``: one map per processed pair, objects nearest first."""
    entries = [object_entry(o) for o in sorted(objects, key=lambda o: o.distance_m)]
    return {"seq": int(seq), "frame": int(frame), "stamp_ns": int(stamp_ns), "objects": entries}


def sectors_message(
    *, seq: int, frame: int, stamp_ns: int, first_bearing_rad: float, step_rad: float, distances_cm: Sequence[float]
) -> dict:
    """``ranging/<robot_id>/sectors``: nearest obstacle per sector (m; +inf clear — nothing up to the
    scan's range —, None unknown — no texture —, -inf too close, REP 117's values); sector i at
    first + i·step."""
    return {
        "seq": int(seq),
        "frame": int(frame),
        "stamp_ns": int(stamp_ns),
        "first_bearing_rad": _f(first_bearing_rad, 5),
        "step_rad": _f(step_rad, 5),
        "distances_m": [_sector_m(d) for d in distances_cm],
    }


def _sector_m(distance_cm: float | None) -> float | None:
    if distance_cm is None or math.isnan(distance_cm):
        return None
    if math.isinf(distance_cm):
        return float(distance_cm)
    return _f(distance_cm / 100.0)


def status_message(
    *,
    stamp_ns: int,
    state: str,
    detail: str,
    fps: float,
    latency_ms: float | None,
    latency_p95_ms: float | None,
    skew_ms: float | None,
    serial: dict,
    cameras: dict,
    counters: dict,
    zenoh: dict | None = None,
    stereo: dict | None = None,
    floor: dict | None = None,
    colours: dict | None = None,
    motion: dict | None = None,
) -> dict:
    """``ranging/<robot_id>/status`` at 1 Hz.

    ``latency_ms``: median capture→publish latency over the last second (``latency_p95_ms`` its
    95th percentile); ``skew_ms``: median signed skew, the right view's capture time minus the
    left's (ms; each view's own time: the V4L2 driver's buffer timestamps, a recording's stamps;
    positive: the right view taken later); ``counters``: at least ``frames`` (pairs processed),
    ``dropped`` (pairs not processed: skew, overload, bad frames) and ``bad_serial_frames``
    (inbound frames dropped by the decoder). ``stereo``: the matcher's
    ``row_error_px`` (measured vertical misalignment of the rectified pair, px; None before the
    first check), ``row_compensation_px`` (the shift applied to the right view), ``max_disparity``
    and ``nearest_m`` (the nearest distance measured: nearer is too close); ``row_error_px`` is
    also at the top level. ``floor``: the floor in use and the pair's estimate of it
    (`service.daemon.floor_watch.FloorWatch.status`: source, state, height_cm, pitch_deg,
    roll_deg, residual_px, inlier_fraction, moved, fits, estimate); ``colours``: per colour class
    its counters since the start (blobs, implausible, no_stereo, published). ``motion``: the rig's
    motion over the skew (`service.daemon.motion.SkewCompensation.status`); its ``motion_px_s`` and
    ``skew_compensation_px`` are also at the top level.
    """
    if state not in STATES:
        raise ValueError(f"state must be one of {', '.join(STATES)}, got {state!r}")
    for key in ("frames", "dropped", "bad_serial_frames"):
        if key not in counters:
            raise ValueError(f"counters need {key!r}")
    message = {
        "stamp_ns": int(stamp_ns),
        "state": state,
        "detail": str(detail),
        "fps": _f(fps, 2),
        "latency_ms": _f(latency_ms, 3),
        "latency_p95_ms": _f(latency_p95_ms, 3),
        "skew_ms": _f(skew_ms, 3),
        "serial": dict(serial),
        "cameras": dict(cameras),
        "counters": {k: int(v) for k, v in counters.items()},
    }
    if zenoh is not None:
        message["zenoh"] = dict(zenoh)
    if stereo is not None:
        message["stereo"] = {k: (_f(v, 3) if isinstance(v, float) else v) for k, v in stereo.items()}
        message["row_error_px"] = message["stereo"].get("row_error_px")
    if floor is not None:
        message["floor"] = dict(floor)
    if colours is not None:
        message["colours"] = {str(k): {n: int(v) for n, v in c.items()} for k, c in colours.items()}
    if motion is not None:
        message["motion"] = dict(motion)
        message["motion_px_s"] = motion.get("motion_px_s")
        message["skew_compensation_px"] = motion.get("skew_compensation_px")
    return message


def truth_message(*, seq: int, truth: Iterable[TruthObject]) -> dict:
    """``ranging/<robot_id>/sim/truth``: the scene's true objects for the objects message ``seq``.

    ``bearing_rad`` and ``label`` are added so a consumer can pair detections with truth.
    """
    return {
        "seq": int(seq),
        "objects": [
            {
                "id": int(t.id),
                "label": str(t.label),
                "distance_m": _f(t.distance_m),
                "bearing_rad": _f(math.atan2(t.x_cm, t.y_cm), 5),
            }
            for t in truth
        ],
    }


def range_reply(
    *,
    frame: int,
    stamp_ns: int,
    query: str,
    u: float,
    v: float,
    distance: dict,
    reason: str | None = None,
    too_close: bool = False,
    measured_at: tuple[float, float] | None = None,
) -> dict:
    """Reply of the ``range`` queryable (``distance``: depth_cm, range_cm, disparity_px, confidence).

    ``reason``: why there is no distance (None when there is one); ``too_close``: nearer than the
    search range; ``measured_u``/``measured_v``: where the distance was measured (a pixel query
    without a match of its own takes the nearest matched block's), None without a distance.
    """

    def m(key):
        value = distance.get(key)
        return None if value is None or not math.isfinite(value) else round(value / 100.0, 4)

    return {
        "frame": int(frame),
        "stamp_ns": int(stamp_ns),
        "query": query,
        "u": _f(u, 2),
        "v": _f(v, 2),
        "depth_m": m("depth_cm"),
        "range_m": m("range_cm"),
        "distance_m": m("ground_cm"),
        "disparity_px": _f(distance.get("disparity_px"), 3),
        "confidence": _f(distance.get("confidence"), 3),
        "reason": reason,
        "too_close": bool(too_close),
        "measured_u": None if measured_at is None else _f(measured_at[0], 2),
        "measured_v": None if measured_at is None else _f(measured_at[1], 2),
    }


# -- serial rows ------------------------------------------------------------------------------


def _clamp(value: int, lo: int, hi: int) -> int:
    return lo if value < lo else hi if value > hi else value


def bearing_cdeg(bearing_rad: float) -> int:
    """Radians → 0.01 degree, wrapped into [-18000, 18000]."""
    cdeg = int(round(math.degrees(bearing_rad) * 100.0))
    cdeg = (cdeg + 18000) % 36000 - 18000
    return cdeg


def serial_objects(
    estimates: Iterable[ObjectEstimate], class_ids: dict[str, int], *, max_objects: int = 40
) -> list[list[int]]:
    """``[id, class_id, distance_mm, bearing_cdeg, confidence_pct]`` rows, nearest first; a
    marker's row adds ``marker_id, yaw_cdeg`` (7 fields, firmware_link/PROTOCOL.md).

    Distances saturate at 65535 mm; a too-close object is sent as 1 mm (`SERIAL_TOO_CLOSE_MM`),
    other distances are at least 2 mm; ids wrap at 16 bits; unknown labels get class 255.
    The link truncates further to fit one packet.
    """
    rows = []
    for e in sorted(estimates, key=lambda o: o.distance_m):
        if not math.isfinite(e.distance_m):
            continue
        rows.append(
            [
                int(e.id) & U16_MAX,
                _clamp(int(class_ids.get(e.label, 255)), 0, 255),
                SERIAL_TOO_CLOSE_MM if e.too_close else _clamp(int(round(e.distance_m * 1000.0)), 2, U16_MAX),
                bearing_cdeg(e.bearing_rad),
                _clamp(int(round(e.confidence * 100.0)), 0, 100),
            ]
        )
        if e.label == MARKER_LABEL and hasattr(e, "marker_id"):
            rows[-1] += [int(e.marker_id) & U16_MAX, bearing_cdeg(e.yaw_rad)]
    return rows[:max_objects]


def serial_heartbeat(state_code: int, fps: float, health_bits: int) -> tuple[int, int, int]:
    """``(state, fps_x10, health_bits)`` for the 0x02 heartbeat (fps ×10, saturated)."""
    fps_x10 = _clamp(int(round(fps * 10.0)) if math.isfinite(fps) else 0, 0, U16_MAX)
    return int(state_code) & 0xFF, fps_x10, int(health_bits) & U16_MAX


def serial_sectors(
    first_bearing_rad: float, step_rad: float, distances_cm: Sequence[float]
) -> tuple[int, int, list[int]]:
    """``(first_bearing_cdeg, step_cdeg, [distance_mm, …])`` for the 0x03 scan: 0 unknown, 1 too
    close, 65535 clear (+inf; measured distances saturate there too)."""
    step = _clamp(int(round(math.degrees(step_rad) * 100.0)), 1, 36000)
    out = []
    for d in distances_cm:
        if d is not None and d == -math.inf:
            out.append(SERIAL_TOO_CLOSE_MM)
        elif d is not None and d == math.inf:
            out.append(SERIAL_CLEAR_MM)
        elif d is None or not math.isfinite(d) or d <= 0:
            out.append(SERIAL_UNKNOWN_MM)
        else:
            out.append(_clamp(int(round(d * 10.0)), 2, U16_MAX))
    return bearing_cdeg(first_bearing_rad), step, out
