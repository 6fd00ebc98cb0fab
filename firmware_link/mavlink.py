"""MAVLink 2 on the serial link: HEARTBEAT and OBSTACLE_DISTANCE from the sector scan.

Pure: numbers in, bytes out; no I/O and no pymavlink (pymavlink is the tests' oracle only).  A
flight controller reads the frames directly: ArduPilot's proximity backend ``PRX1_TYPE = 2``
(MAVLink), PX4's collision prevention.  ``firmware_link/MAVLINK.md`` has the choices and sources.

A frame (MAVLink 2, unsigned)::

    0xFD | len | incompat 0 | compat 0 | seq | sysid | compid | msgid (u24 LE) | payload | crc (u16 LE)

with the payload's trailing zero bytes cut (at least one byte kept) and ``crc`` the
CRC-16/MCRF4XX (X.25) of every byte after 0xFD and then the message's CRC_EXTRA byte.  Field order
on the wire, sizes and CRC_EXTRA are those of pymavlink's generated ``dialects/v20/common.py``
(fields sorted by size, extensions after, in their declared order); the tests compare them.

Sector values (the sector scan's, ``service.fusion.sectors.SectorScan.distances_cm``), cm:
finite = measured, ``+inf`` = clear (nothing up to the maximum range), ``-inf`` = too close
(nearer than the minimum range), NaN / None / negative = unknown.  On the wire (OBSTACLE_DISTANCE
``distances``): measured → cm in ``[min_distance, max_distance]``; clear → ``max_distance + 1``
(the spec's "no obstacle"); too close → ``min_distance`` (the nearest value a receiver accepts:
ArduPilot drops 0 and anything below ``min_distance``); unknown and out of view → ``UINT16_MAX``.
"""

from __future__ import annotations

import math
import numbers
import struct
from typing import Any, Sequence

MAGIC_V2 = 0xFD
HEADER_LEN = 10  # magic .. msgid
CHECKSUM_LEN = 2
UINT16_MAX = 0xFFFF

MSG_ID_HEARTBEAT = 0
MSG_ID_OBSTACLE_DISTANCE = 330
MSG_ID_DISTANCE_SENSOR = 132
# CRC_EXTRA: from the message definitions (pymavlink common.py: crc_extra = 50 and 23)
CRC_EXTRA = {MSG_ID_HEARTBEAT: 50, MSG_ID_OBSTACLE_DISTANCE: 23, MSG_ID_DISTANCE_SENSOR: 85}

# Enum values (common.xml / minimal.xml).
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_BOOT = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_STATE_POWEROFF = 7
MAV_COMP_ID_OBSTACLE_AVOIDANCE = 196
MAV_FRAME_BODY_FRD = 12
MAV_DISTANCE_SENSOR_LASER = 0
MAV_DISTANCE_SENSOR_UNKNOWN = 4
MAVLINK_VERSION = 3  # HEARTBEAT.mavlink_version (uint8_t_mavlink_version: the protocol's own value)

OBSTACLE_DISTANCE_LEN = 72  # distances[72]
# Wire layouts (little endian), the generated code's ``unpacker`` formats:
#   HEARTBEAT          custom_mode u32, type, autopilot, base_mode, system_status, mavlink_version
#   OBSTACLE_DISTANCE  time_usec u64, distances u16[72], min_distance u16, max_distance u16,
#                      sensor_type u8, increment u8 | extensions: increment_f f32, angle_offset f32, frame u8
HEARTBEAT_STRUCT = struct.Struct("<IBBBBB")
OBSTACLE_DISTANCE_STRUCT = struct.Struct(f"<Q{OBSTACLE_DISTANCE_LEN}HHHBBffB")
DISTANCE_SENSOR_STRUCT = struct.Struct("<IHHHBBBBff4fB")  # time_boot_ms .. covariance; extensions
MAV_SENSOR_ROTATION_NONE = 0  # DISTANCE_SENSOR.orientation: facing forward

MAX_RANGE_CM = UINT16_MAX - 2  # max_distance + 1 ("clear") must stay below UINT16_MAX ("unknown")


# --------------------------------------------------------------------------- CRC and frames


def crc16_mcrf4xx(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX, MAVLink's "X.25" checksum: reflected poly 0x1021, init 0xFFFF, no final XOR.

    The check value of ``b"123456789"`` is 0x6F91.  Pass a previous result as ``crc`` to continue.
    """
    for byte in bytes(data):
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an int, got {type(value).__name__}")
    value = int(value)
    if not lo <= value <= hi:
        raise ValueError(f"{name} = {value} outside [{lo}, {hi}]")
    return value


def encode_frame(msgid: int, payload: bytes, *, seq: int, sysid: int, compid: int, crc_extra: int) -> bytes:
    """One MAVLink 2 frame (unsigned) around a full-length ``payload``.

    ``seq`` wraps (taken modulo 256); ``sysid`` and ``compid`` are 1..255 (0 is the broadcast
    address, not a valid source).  Trailing zero bytes of the payload are cut, as MAVLink 2 does;
    the receiver pads them back.
    """
    _check_int("msgid", msgid, 0, 0xFFFFFF)
    sysid = _check_int("sysid", sysid, 1, 255)
    compid = _check_int("compid", compid, 1, 255)
    _check_int("crc_extra", crc_extra, 0, 255)
    body = bytes(payload).rstrip(b"\x00") or b"\x00"  # the first byte is always sent
    if len(body) > 255:
        raise ValueError(f"payload of {len(body)} bytes > 255")
    header = struct.pack(
        "<BBBBBBBHB", MAGIC_V2, len(body), 0, 0, int(seq) & 0xFF, sysid, compid, msgid & 0xFFFF, msgid >> 16
    )
    crc = crc16_mcrf4xx(bytes([crc_extra]), crc16_mcrf4xx(body, crc16_mcrf4xx(header[1:])))
    return header + body + struct.pack("<H", crc)


# --------------------------------------------------------------------------- HEARTBEAT


def heartbeat_payload(
    *,
    mav_type: int = MAV_TYPE_ONBOARD_CONTROLLER,
    autopilot: int = MAV_AUTOPILOT_INVALID,
    base_mode: int = 0,
    custom_mode: int = 0,
    system_status: int = MAV_STATE_ACTIVE,
) -> bytes:
    """The 9-byte HEARTBEAT payload (before truncation)."""
    return HEARTBEAT_STRUCT.pack(
        _check_int("custom_mode", custom_mode, 0, 0xFFFFFFFF),
        _check_int("mav_type", mav_type, 0, 255),
        _check_int("autopilot", autopilot, 0, 255),
        _check_int("base_mode", base_mode, 0, 255),
        _check_int("system_status", system_status, 0, 255),
        MAVLINK_VERSION,
    )


def heartbeat(seq: int, sysid: int, compid: int, *, system_status: int = MAV_STATE_ACTIVE) -> bytes:
    """A HEARTBEAT frame: an onboard controller (18), no autopilot (8), modes 0, ``system_status``."""
    payload = heartbeat_payload(system_status=system_status)
    return encode_frame(
        MSG_ID_HEARTBEAT, payload, seq=seq, sysid=sysid, compid=compid, crc_extra=CRC_EXTRA[MSG_ID_HEARTBEAT]
    )


# --------------------------------------------------------------------------- OBSTACLE_DISTANCE


def check_range(min_distance_cm: int, max_distance_cm: int) -> tuple[int, int]:
    """Validate the sensor's range: 1 <= min < max <= 65533 cm (so that max + 1 < UINT16_MAX)."""
    lo = _check_int("min_distance_cm", min_distance_cm, 1, MAX_RANGE_CM - 1)
    hi = _check_int("max_distance_cm", max_distance_cm, lo + 1, MAX_RANGE_CM)
    return lo, hi


def sector_code(distance_cm: float | None, min_distance_cm: int, max_distance_cm: int) -> int:
    """One sector value (cm, the sector scan's convention) → an OBSTACLE_DISTANCE element.

    measured → ``round(d)`` within ``[min, max]`` (nearer than ``min`` → ``min``, farther than
    ``max`` → ``max + 1``); ``+inf`` → ``max + 1``; ``-inf`` → ``min``; NaN, None, negative →
    ``UINT16_MAX``.  The range is not re-validated here (see :func:`check_range`).
    """
    if distance_cm is None:
        return UINT16_MAX
    d = float(distance_cm)
    if math.isnan(d):
        return UINT16_MAX
    if d == -math.inf:
        return min_distance_cm  # too close: never "clear", never dropped (ArduPilot drops < min)
    if d < 0:
        return UINT16_MAX  # not a distance
    if d == math.inf:
        return max_distance_cm + 1
    cm = int(math.floor(d + 0.5))
    if cm > max_distance_cm:
        return max_distance_cm + 1  # beyond the range: nothing within it
    return max(cm, min_distance_cm)


def _f32(x: float) -> float:
    """``x`` as the wire's float32 carries it."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _combine(codes: list[int], clear: int) -> int:
    """One wide element over several sectors: the nearest obstacle; else clear only if all are."""
    obstacles = [c for c in codes if c < clear]
    if obstacles:
        return min(obstacles)
    return clear if codes and all(c == clear for c in codes) else UINT16_MAX


def obstacle_distance_fields(
    *,
    time_usec: int,
    first_bearing_rad: float,
    step_rad: float,
    distances_cm: Sequence[float | None],
    min_distance_cm: int,
    max_distance_cm: int,
    clockwise: bool = True,
    increment_deg: float | None = None,
    sensor_type: int = MAV_DISTANCE_SENSOR_UNKNOWN,
) -> dict:
    """The OBSTACLE_DISTANCE fields of a sector scan (names as in the message definition).

    Parameters
    ----------
    time_usec
        The scan's capture time, µs (the sender's clock; uint64).
    first_bearing_rad, step_rad, distances_cm
        Sector ``i`` is centred on ``first + i·step`` (rad), value ``distances_cm[i]`` (cm; +inf
        clear, -inf too close, NaN/None unknown).  The fields of ``SectorScan``.
    min_distance_cm, max_distance_cm
        The range the scan measures (stereo minimum range, sector maximum distance).
    clockwise
        True (the project's convention, ``service/fusion/sectors.py``): bearings grow to the right,
        as BODY_FRD's angles do.  False for REP 103 bearings (left positive): the order is reversed
        so that the increment stays positive.
    increment_deg
        None: one element per sector (``increment_f`` = the sector width, ``angle_offset`` = the
        first sector's centre, the elements after the last sector UINT16_MAX).  A width ≥ the
        sector width: elements of that width on a grid anchored at straight ahead (element
        centres at multiples of it), each the nearest obstacle of the sectors it overlaps; 5.0
        covers the whole circle with 72 elements, as PX4's collision prevention expects.
    sensor_type
        MAV_DISTANCE_SENSOR; default UNKNOWN (4): the enum has no camera (MAVLINK.md).

    Returns
    -------
    dict
        ``time_usec, sensor_type, distances (72 ints), increment, min_distance, max_distance,
        increment_f, angle_offset, frame``.
    """
    _check_int("time_usec", time_usec, 0, (1 << 64) - 1)
    _check_int("sensor_type", sensor_type, 0, 255)
    lo_cm, hi_cm = check_range(min_distance_cm, max_distance_cm)
    first, step = float(first_bearing_rad), float(step_rad)
    if not (math.isfinite(first) and math.isfinite(step) and step > 0):
        raise ValueError(f"first_bearing_rad and step_rad must be finite, step > 0: {first!r}, {step!r}")
    codes = [sector_code(d, lo_cm, hi_cm) for d in distances_cm]
    count = len(codes)
    if count < 1:
        raise ValueError("no sectors")
    step_deg = math.degrees(step)
    if count * step_deg > 360.0 + 1e-6:
        raise ValueError(f"{count} sectors of {step_deg:.4g}° span more than 360°")
    first_deg = math.degrees(first)
    if not clockwise:  # mirror: sector i at -first - i·step; the last one comes first
        first_deg = -(first_deg + (count - 1) * step_deg)
        codes.reverse()
    if increment_deg is None:
        if count > OBSTACLE_DISTANCE_LEN:
            raise ValueError(f"{count} sectors > {OBSTACLE_DISTANCE_LEN}: pass increment_deg (e.g. 5.0)")
        increment = step_deg
        offset = first_deg
        distances = codes + [UINT16_MAX] * (OBSTACLE_DISTANCE_LEN - count)
    else:
        increment = float(increment_deg)
        if not (math.isfinite(increment) and step_deg - 1e-9 <= increment <= 120.0):
            raise ValueError(f"increment_deg = {increment_deg!r}: from the sector width ({step_deg:.4g}°) to 120°")
        distances, offset = _regrid(codes, first_deg, step_deg, increment, hi_cm + 1)
    offset = (offset + 180.0) % 360.0 - 180.0  # [-180, 180)
    whole = round(increment)
    return {
        "time_usec": int(time_usec),
        "sensor_type": int(sensor_type),
        "distances": distances,
        # the u8 increment only when exact: receivers ignore it when increment_f is non-zero
        "increment": whole if abs(increment - whole) < 1e-9 and 1 <= whole <= 255 else 0,
        "min_distance": lo_cm,
        "max_distance": hi_cm,
        "increment_f": _f32(increment),
        "angle_offset": _f32(offset),
        "frame": MAV_FRAME_BODY_FRD,
    }


def _regrid(codes: list[int], first_deg: float, step_deg: float, width: float, clear: int) -> tuple[list[int], float]:
    """Sectors (clockwise, centre ``first_deg + i·step_deg``) onto elements of ``width`` centred
    at multiples of it → (72 elements, angle_offset of element 0)."""
    eps = 1e-6 * step_deg
    lo = first_deg - 0.5 * step_deg
    hi = lo + len(codes) * step_deg
    k0 = math.floor((lo + eps) / width + 0.5)  # the element holding the view's left edge
    k1 = math.floor((hi - eps) / width + 0.5)  # ... and its right edge
    n = k1 - k0 + 1
    if n > OBSTACLE_DISTANCE_LEN:
        raise ValueError(f"the view needs {n} elements of {width:.4g}° > {OBSTACLE_DISTANCE_LEN}")
    out = []
    for k in range(k0, k1 + 1):
        a, b = (k - 0.5) * width, (k + 0.5) * width
        i0 = max(0, math.floor((a - lo) / step_deg + 1e-9))
        i1 = min(len(codes), math.ceil((b - lo) / step_deg - 1e-9))
        # an element reaching past the view's edge has an unseen part: never clear (obstacles count)
        edge = [UINT16_MAX] if a < lo - eps or b > hi + eps else []
        out.append(_combine(codes[i0:i1] + edge, clear))
    return out + [UINT16_MAX] * (OBSTACLE_DISTANCE_LEN - n), k0 * width


def obstacle_distance_payload(fields: dict) -> bytes:
    """The 167-byte OBSTACLE_DISTANCE payload of :func:`obstacle_distance_fields`' dict."""
    distances = [_check_int(f"distances[{i}]", d, 0, UINT16_MAX) for i, d in enumerate(fields["distances"])]
    if len(distances) != OBSTACLE_DISTANCE_LEN:
        raise ValueError(f"{len(distances)} distances, not {OBSTACLE_DISTANCE_LEN}")
    return OBSTACLE_DISTANCE_STRUCT.pack(
        _check_int("time_usec", fields["time_usec"], 0, (1 << 64) - 1),
        *distances,
        _check_int("min_distance", fields["min_distance"], 0, UINT16_MAX),
        _check_int("max_distance", fields["max_distance"], 0, UINT16_MAX),
        _check_int("sensor_type", fields["sensor_type"], 0, 255),
        _check_int("increment", fields["increment"], 0, 255),
        float(fields["increment_f"]),
        float(fields["angle_offset"]),
        _check_int("frame", fields["frame"], 0, 255),
    )


def obstacle_distance(seq: int, sysid: int, compid: int, time_usec: int, **scan) -> bytes:
    """An OBSTACLE_DISTANCE frame; ``scan`` as :func:`obstacle_distance_fields` takes it, e.g.
    ``obstacle_distance(seq, 1, 196, t_us, first_bearing_rad=s.first_bearing_rad,
    step_rad=s.step_rad, distances_cm=s.distances_cm, min_distance_cm=20, max_distance_cm=500)``."""
    payload = obstacle_distance_payload(obstacle_distance_fields(time_usec=time_usec, **scan))
    return _obstacle_frame(payload, seq, sysid, compid)


def _obstacle_frame(payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    crc_extra = CRC_EXTRA[MSG_ID_OBSTACLE_DISTANCE]
    return encode_frame(MSG_ID_OBSTACLE_DISTANCE, payload, seq=seq, sysid=sysid, compid=compid, crc_extra=crc_extra)


# --------------------------------------------------------------------------- DISTANCE_SENSOR


def ahead_cm(first_bearing_rad: float, step_rad: float, distances_cm) -> float:
    """The nearest sector value straight ahead (bearing 0): the sector whose span holds 0, both
    when 0 is their shared edge; NaN when no sector covers it.  Same value convention as the
    scan: measured cm, ``+inf`` clear, ``-inf`` too close, NaN unknown."""
    values = [float("nan") if d is None else float(d) for d in distances_cm]
    half = abs(step_rad) / 2.0
    covering = [d for k, d in enumerate(values) if abs(first_bearing_rad + k * step_rad) <= half + 1e-9]
    if not covering:
        return math.nan
    if any(d == -math.inf for d in covering):
        return -math.inf  # anything too close ahead is what the autopilot must hear
    measured = [d for d in covering if math.isfinite(d) and d >= 0]
    if measured:
        return min(measured)
    return math.inf if all(d == math.inf for d in covering) else math.nan


def distance_sensor_payload(
    *,
    time_boot_ms: int,
    min_distance_cm: int,
    max_distance_cm: int,
    current_cm: int,
    sensor_type: int = MAV_DISTANCE_SENSOR_UNKNOWN,
    sensor_id: int = 0,
    orientation: int = MAV_SENSOR_ROTATION_NONE,
    horizontal_fov_rad: float = 0.0,
) -> bytes:
    """The DISTANCE_SENSOR payload (before truncation): covariance 255 (unknown), no quaternion."""
    return DISTANCE_SENSOR_STRUCT.pack(
        _check_int("time_boot_ms", time_boot_ms, 0, 0xFFFFFFFF),
        _check_int("min_distance_cm", min_distance_cm, 0, UINT16_MAX),
        _check_int("max_distance_cm", max_distance_cm, 0, UINT16_MAX),
        _check_int("current_cm", current_cm, 0, UINT16_MAX),
        _check_int("sensor_type", sensor_type, 0, 255),
        _check_int("sensor_id", sensor_id, 0, 255),
        _check_int("orientation", orientation, 0, 255),
        255,
        _f32(horizontal_fov_rad),
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0,
    )


def distance_sensor(seq: int, sysid: int, compid: int, *, time_boot_ms: int, **fields) -> bytes:
    """A DISTANCE_SENSOR frame (fields as :func:`distance_sensor_payload` takes them)."""
    payload = distance_sensor_payload(time_boot_ms=time_boot_ms, **fields)
    crc_extra = CRC_EXTRA[MSG_ID_DISTANCE_SENSOR]
    return encode_frame(MSG_ID_DISTANCE_SENSOR, payload, seq=seq, sysid=sysid, compid=compid, crc_extra=crc_extra)


# --------------------------------------------------------------------------- scheduling


class MavlinkSender:
    """The byte stream of one MAVLink component: rolling sequence numbers, HEARTBEAT at 1 Hz.

    Pure: the caller passes the time (monotonic seconds) and writes the bytes; not thread-safe
    (one caller, or the caller's lock).  :meth:`scan` returns a heartbeat first when one is due,
    so a caller that only sends scans still heartbeats; :meth:`poll` heartbeats between scans.
    """

    def __init__(
        self,
        sysid: int = 1,
        compid: int = MAV_COMP_ID_OBSTACLE_AVOIDANCE,
        *,
        min_distance_cm: int,
        max_distance_cm: int,
        heartbeat_period_s: float = 1.0,
        **scan_options,
    ):
        self.sysid = _check_int("sysid", sysid, 1, 255)
        self.compid = _check_int("compid", compid, 1, 255)
        self.min_distance_cm, self.max_distance_cm = check_range(min_distance_cm, max_distance_cm)
        if not (math.isfinite(heartbeat_period_s) and heartbeat_period_s > 0):
            raise ValueError(f"heartbeat_period_s must be > 0, got {heartbeat_period_s!r}")
        self.heartbeat_period_s = float(heartbeat_period_s)
        unknown = set(scan_options) - {"clockwise", "increment_deg", "sensor_type"}
        if unknown:
            raise TypeError(f"MavlinkSender: unexpected options {sorted(unknown)}")
        self.scan_options = scan_options  # clockwise, increment_deg, sensor_type
        self.system_status = MAV_STATE_ACTIVE
        self.seq = 0  # the next frame's
        self._next_heartbeat: float | None = None  # None: due at once
        self.counts = {"heartbeats": 0, "obstacle_distance": 0, "distance_sensor": 0}

    def _take_seq(self) -> int:
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        return seq

    def heartbeat_due(self, now_s: float) -> bool:
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        return self._next_heartbeat is None or now_s >= self._next_heartbeat

    def heartbeat(self, now_s: float) -> bytes:
        """A heartbeat now; the next one is due a period later (on the 1 Hz grid unless late)."""
        self.heartbeat_due(now_s)  # checks the time
        due = self._next_heartbeat
        nxt = (now_s if due is None else due) + self.heartbeat_period_s
        self._next_heartbeat = nxt if nxt > now_s else now_s + self.heartbeat_period_s  # no burst after a stall
        self.counts["heartbeats"] += 1
        return heartbeat(self._take_seq(), self.sysid, self.compid, system_status=self.system_status)

    def poll(self, now_s: float) -> bytes:
        """A heartbeat if one is due, else ``b""``."""
        return self.heartbeat(now_s) if self.heartbeat_due(now_s) else b""

    def scan(self, now_s: float, time_usec: int, *, first_bearing_rad: float, step_rad: float, distances_cm) -> bytes:
        """The due heartbeat (if any), the OBSTACLE_DISTANCE of one sector scan and the
        DISTANCE_SENSOR of what lies straight ahead (:func:`ahead_cm`).

        Raises ValueError (and sends nothing, the sequence unchanged) on a scan it cannot encode.
        """
        fields = obstacle_distance_fields(
            time_usec=time_usec,
            first_bearing_rad=first_bearing_rad,
            step_rad=step_rad,
            distances_cm=distances_cm,
            min_distance_cm=self.min_distance_cm,
            max_distance_cm=self.max_distance_cm,
            **self.scan_options,
        )
        payload = obstacle_distance_payload(fields)
        ahead = sector_code(
            ahead_cm(first_bearing_rad, step_rad, distances_cm), self.min_distance_cm, self.max_distance_cm
        )
        out = self.poll(now_s)
        frame = _obstacle_frame(payload, self._take_seq(), self.sysid, self.compid)
        self.counts["obstacle_distance"] += 1
        # DISTANCE_SENSOR: the nearest thing straight ahead, as a forward rangefinder (ArduPilot's
        # RNGFND_TYPE = 10); UINT16_MAX when the sector ahead is unknown, max + 1 when clear.
        frame += distance_sensor(
            self._take_seq(),
            self.sysid,
            self.compid,
            time_boot_ms=int(now_s * 1000) & 0xFFFFFFFF,
            min_distance_cm=self.min_distance_cm,
            max_distance_cm=self.max_distance_cm,
            current_cm=ahead,
            sensor_type=self.scan_options.get("sensor_type", MAV_DISTANCE_SENSOR_UNKNOWN),
            horizontal_fov_rad=abs(step_rad),
        )
        self.counts["distance_sensor"] += 1
        return out + frame
