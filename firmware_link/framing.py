"""Serial wire format: COBS frames around CRC-16/CCITT-FALSE-checked, msgpack-carrying packets.

Pure: bytes in, bytes out; no I/O.  The format is fixed (the controller's firmware is written
against it) and documented, with test vectors, in ``firmware_link/PROTOCOL.md``.

A *packet* is::

    version (u8, = 1) | type (u8) | seq (u16 LE) | t_ms (u32 LE) | msgpack payload | crc (u16 LE)

with ``crc`` = CRC-16/CCITT-FALSE of every byte before it and the packet at most 254 bytes.
A *frame* is ``COBS(packet) + b"\\x00"``.

Line noise never raises: :class:`FrameDecoder` counts what it drops.
"""

from __future__ import annotations

import binascii
import math
import numbers
import struct
import threading
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import msgpack

VERSION = 1

# Packet types.  From the service (0x0_):
TYPE_OBJECTS = 0x01
TYPE_HEARTBEAT = 0x02
TYPE_SECTORS = 0x03
TYPE_PONG = 0x82
# From the controller (0x8_ except the pong):
TYPE_PING = 0x81
TYPE_SELECT = 0x83

SERVICE_TYPES = frozenset({TYPE_OBJECTS, TYPE_HEARTBEAT, TYPE_SECTORS, TYPE_PONG})
CONTROLLER_TYPES = frozenset({TYPE_PING, TYPE_SELECT})
KNOWN_TYPES = SERVICE_TYPES | CONTROLLER_TYPES
TYPE_NAMES = {
    TYPE_OBJECTS: "objects",
    TYPE_HEARTBEAT: "heartbeat",
    TYPE_SECTORS: "sectors",
    TYPE_PING: "ping",
    TYPE_PONG: "pong",
    TYPE_SELECT: "select",
}

HEADER = struct.Struct("<BBHI")  # version, type, seq, t_ms
HEADER_LEN = HEADER.size  # 8
CRC_LEN = 2
MAX_PACKET = 254  # bytes, before COBS
MAX_PAYLOAD = MAX_PACKET - HEADER_LEN - CRC_LEN  # 244
MAX_ENCODED = 256  # longest COBS body a decoder accepts (our encoder never exceeds 255)
MAX_FRAME = MAX_PACKET + 2  # COBS adds 1 byte to a packet of <= 254 bytes, plus the 0x00

# Heartbeat state codes (payload[0]).
STATE_STARTING = 0  # cameras/calibration not up yet; no objects frames
STATE_OK = 1  # every part up, running at the configured rate
STATE_DEGRADED = 2  # running with a fault (see health_bits); distances may be missing or stale
STATE_FAILED = 3  # not producing distances; the controller should stop trusting the link's data
STATE_STOPPING = 4  # shutting down (last heartbeat before the port closes)
STATE_NAMES = {
    STATE_STARTING: "starting",
    STATE_OK: "ok",
    STATE_DEGRADED: "degraded",
    STATE_FAILED: "failed",
    STATE_STOPPING: "stopping",
}

# Heartbeat health bits (payload[2], u16); a set bit is a fault or a notable condition.
HEALTH_LEFT_CAMERA = 1 << 0  # left camera missing / not delivering
HEALTH_RIGHT_CAMERA = 1 << 1  # right camera missing / not delivering
HEALTH_SKEW = 1 << 2  # pairs dropped in the last second: exposure skew above the bound
HEALTH_NO_CALIBRATION = 1 << 3  # no usable stereo calibration (no stereo distances)
HEALTH_NO_TABLE = 1 << 4  # no floor table configured or loaded (stereo distances only)
HEALTH_OVERLOAD = 1 << 5  # pairs dropped in the last second: processing slower than capture
HEALTH_ZENOH = 1 << 6  # Zenoh session down (no router / no peer reachable)
HEALTH_SERIAL_DROPS = 1 << 7  # serial frames dropped in the last second (link slower than data)
HEALTH_SIMULATED = 1 << 8  # data come from the simulated rig or a recording, not live cameras
HEALTH_BIT_NAMES = {
    HEALTH_LEFT_CAMERA: "left_camera",
    HEALTH_RIGHT_CAMERA: "right_camera",
    HEALTH_SKEW: "skew",
    HEALTH_NO_CALIBRATION: "no_calibration",
    HEALTH_NO_TABLE: "no_table",
    HEALTH_OVERLOAD: "overload",
    HEALTH_ZENOH: "zenoh",
    HEALTH_SERIAL_DROPS: "serial_drops",
    HEALTH_SIMULATED: "simulated",
}

# Select mask bits (payload of 0x83): which streams the service sends. Heartbeats always flow.
SELECT_OBJECTS = 0x01
SELECT_SECTORS = 0x02
SELECT_ALL = SELECT_OBJECTS | SELECT_SECTORS

# Value ranges (inclusive) both implementations enforce when decoding.
U16 = (0, 0xFFFF)
U32 = (0, 0xFFFFFFFF)
OBJECT_RANGES = (
    ("id", U16),
    ("class_id", (0, 0xFF)),
    ("distance_mm", U16),
    ("bearing_cdeg", (-18000, 18000)),
    ("confidence_pct", (0, 100)),
)
# A marker's row (class_id MARKER_CLASS_ID) carries two fields more: its id in its dictionary and
# the turn of its face, 0.01° (0: facing the camera squarely, positive clockwise seen from above)
MARKER_CLASS_ID = 254
MARKER_RANGES = (("marker_id", U16), ("yaw_cdeg", (-18000, 18000)))
BEARING_RANGE = (-18000, 18000)
STEP_RANGE = (1, 36000)
MAX_SECTORS = 240  # more cannot fit in 244 payload bytes anyway
MAX_OBJECTS = 40  # likewise (6 bytes the smallest object)

DECODER_COUNTERS = (
    "frames",  # good packets returned
    "bad_cobs",  # COBS code byte pointing past the frame's end
    "oversize",  # frame longer than MAX_ENCODED, or a packet longer than 254 bytes
    "runt",  # packet shorter than header + CRC (10 bytes)
    "bad_crc",
    "bad_version",  # CRC good, version != 1: mismatched firmware, not noise
    "unknown_type",  # CRC good, a type this end does not accept
    "bad_payload",  # CRC good, payload not the msgpack shape the type defines
)


@dataclass(frozen=True)
class Packet:
    """One decoded, CRC-checked, schema-checked packet.

    ``payload`` is a tuple: objects -> ``((id, class_id, distance_mm, bearing_cdeg,
    confidence_pct), ...)``; heartbeat -> ``(state, fps_x10, health_bits)``; sectors ->
    ``(first_bearing_cdeg, step_cdeg, (distance_mm, ...))``; ping/pong -> ``(token,)``;
    select -> ``(mask,)``.
    """

    type: int
    seq: int
    t_ms: int
    payload: tuple
    version: int = VERSION


class PacketError(ValueError):
    """A packet that does not decode; ``kind`` names the :class:`FrameDecoder` counter."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


# --------------------------------------------------------------------------- CRC and COBS


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no final XOR.

    The check value of ``b"123456789"`` is 0x29B1.  Pass a previous result as ``crc`` to
    continue over more data.  (``binascii.crc_hqx`` is this CRC with a caller-given init.)
    """
    return binascii.crc_hqx(bytes(data), crc)


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """Consistent Overhead Byte Stuffing: the result contains no 0x00 byte.

    Canonical form: a block of 254 non-zero bytes at the very end of the input is not
    followed by an empty block (so ``n`` <= 254 input bytes always become ``n + 1``).
    """
    parts = bytes(data).split(b"\x00")
    out = bytearray()
    for index, part in enumerate(parts):
        last = index == len(parts) - 1
        while len(part) >= 254:  # code 0xFF: 254 data bytes, no implied zero
            out.append(0xFF)
            out += part[:254]
            part = part[254:]
            if not part and last:
                return bytes(out)
        out.append(len(part) + 1)
        out += part
    return bytes(out)


def cobs_decode(data: bytes | bytearray | memoryview) -> bytes:
    """Invert :func:`cobs_encode` (any valid COBS, canonical or not).

    Raises
    ------
    ValueError
        On a 0x00 byte inside the data or a code byte pointing past its end.
    """
    data = bytes(data)
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise ValueError(f"COBS: zero byte at offset {i}")
        end = i + code
        if end > n:
            raise ValueError(f"COBS: code {code} at offset {i} runs past the end ({n} bytes)")
        block = data[i + 1 : end]
        if 0 in block:
            raise ValueError(f"COBS: zero byte inside the block at offset {i}")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --------------------------------------------------------------------------- payloads


def _check_int(name: str | tuple, value: Any, lo: int, hi: int) -> int:
    # numbers.Integral admits numpy integers from the pipeline; bool is refused. ``name`` may be
    # (template, index), formatted only for the error (the per-pair packets check ~30 values).
    if type(value) is not int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ValueError(f"{_name(name)} must be an int, got {type(value).__name__}")
        value = int(value)
    if not lo <= value <= hi:
        raise ValueError(f"{_name(name)} = {value} outside [{lo}, {hi}]")
    return value


def _name(name: str | tuple) -> str:
    return name if isinstance(name, str) else name[0].format(*name[1:])


_PACKER = msgpack.Packer(use_bin_type=True)  # packb's bytes without a new Packer (and buffer) a call
_PACKER_LOCK = threading.Lock()  # the link's reader thread packs pongs while the caller packs pairs


def _pack(obj: Any) -> bytes:
    with _PACKER_LOCK:
        return _PACKER.pack(obj)


def pack_objects(objects: Iterable[Sequence[int]], *, max_payload: int = MAX_PAYLOAD) -> bytes:
    """Payload of an objects packet (0x01): nearest first, truncated to fit.

    Parameters
    ----------
    objects
        ``[id, class_id, distance_mm, bearing_cdeg, confidence_pct]`` each: id 0..65535,
        class_id 0..255, distance in mm (saturated at 65535, i.e. >= 65.535 m),
        bearing in 0.01 degree in [-18000, 18000], confidence in percent 0..100; a marker's
        (class_id `MARKER_CLASS_ID`) adds ``marker_id`` (0..65535) and ``yaw_cdeg``
        ([-18000, 18000]).
    max_payload
        Payload budget in bytes (default: what a 254-byte packet leaves, 244).

    Returns
    -------
    bytes
        A msgpack array of the objects sorted by distance (stable), as many as fit.
    """
    rows = []
    for index, obj in enumerate(objects):
        if len(obj) == 5:  # the common row, plain ints in range: as checked below, in one test
            i, c, d, b, p = obj
            ok = type(i) is type(c) is type(d) is type(b) is type(p) is int and 0 <= i <= 0xFFFF and 0 <= c <= 0xFF
            if ok and c != MARKER_CLASS_ID and 0 <= d <= 1 << 62 and -18000 <= b <= 18000 and 0 <= p <= 100:
                rows.append([i, c, d if d <= 0xFFFF else 0xFFFF, b, p])
                continue
        marker = len(obj) >= 2 and obj[1] == MARKER_CLASS_ID
        if len(obj) != (7 if marker else 5):
            kind = "a marker's" if marker else "an object's"
            raise ValueError(f"objects[{index}] must have {7 if marker else 5} fields ({kind} row), got {len(obj)}")
        values = list(obj)
        # distances saturate rather than raise: a far object is still an object
        distance = _check_int(("objects[{}].distance_mm", index), values[2], 0, 1 << 62)
        values[2] = min(distance, 0xFFFF)
        row = [
            _check_int(("objects[{}].{}", index, name), values[k], lo, hi)
            for k, (name, (lo, hi)) in enumerate(OBJECT_RANGES + (MARKER_RANGES if marker else ()))
        ]
        rows.append(row)
    rows.sort(key=lambda row: row[2])
    payload = _pack(rows)
    while len(payload) > max_payload:
        # drop the farthest; recompute (array header may shrink from 3 bytes to 1)
        rows.pop()
        payload = _pack(rows)
    return payload


def pack_heartbeat(state: int, fps_x10: int, health_bits: int) -> bytes:
    """Payload of a heartbeat (0x02): ``[state, fps_x10, health_bits]`` (codes in PROTOCOL.md)."""
    return _pack(
        [
            _check_int("state", state, 0, 0xFF),
            _check_int("fps_x10", fps_x10, *U16),
            _check_int("health_bits", health_bits, *U16),
        ]
    )


def pack_sectors(first_bearing_cdeg: int, step_cdeg: int, distances_mm: Sequence[int]) -> bytes:
    """Payload of a sector scan (0x03): ``[first_bearing_cdeg, step_cdeg, [distance_mm, ...]]``.

    Sector ``i`` is centred on ``first_bearing_cdeg + i * step_cdeg`` (0.01 degree); a
    distance of 0 means unknown; distances saturate at 65535 mm.

    Raises
    ------
    ValueError
        If a value is out of range or the scan does not fit one packet.
    """
    first = _check_int("first_bearing_cdeg", first_bearing_cdeg, *BEARING_RANGE)
    step = _check_int("step_cdeg", step_cdeg, *STEP_RANGE)
    distances = list(distances_mm)
    for d in distances:
        if type(d) is not int or not 0 <= d <= 1 << 62:  # checked one by one (named in the error)
            name = "distances_mm[{}]"
            distances = [min(_check_int((name, i), d, 0, 1 << 62), 0xFFFF) for i, d in enumerate(distances)]
            break
    else:
        distances = [d if d <= 0xFFFF else 0xFFFF for d in distances]
    if len(distances) > MAX_SECTORS:
        raise ValueError(f"{len(distances)} sectors: at most {MAX_SECTORS}")
    payload = _pack([first, step, distances])
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"sector scan of {len(distances)} sectors is {len(payload)} bytes > {MAX_PAYLOAD}")
    return payload


def pack_ping(token: int) -> bytes:
    """Payload of a ping (0x81) and of its pong (0x82): ``[token]``, token a u32."""
    return _pack([_check_int("token", token, *U32)])


pack_pong = pack_ping


def pack_select(mask: int) -> bytes:
    """Payload of a select (0x83): ``[mask]``, bit 0 objects, bit 1 sectors (others reserved)."""
    return _pack([_check_int("mask", mask, 0, 0xFF)])


def distance_to_mm(distance_m: float) -> int:
    """Metres -> the wire's mm: rounded, saturated to 0..65535; NaN/inf/negative -> 0 (unknown)."""
    if not math.isfinite(distance_m) or distance_m <= 0:
        return 0
    return min(int(round(distance_m * 1000.0)), 0xFFFF)


def bearing_to_cdeg(bearing_rad: float) -> int:
    """Radians -> the wire's 0.01 degree, wrapped to [-18000, 18000]."""
    if not math.isfinite(bearing_rad):
        raise ValueError(f"bearing_rad must be finite, got {bearing_rad}")
    cdeg = int(round(math.degrees(bearing_rad) * 100.0))
    return (cdeg + 18000) % 36000 - 18000 if not -18000 <= cdeg <= 18000 else cdeg


def object_row(obj_id: int, class_id: int, distance_m: float, bearing_rad: float, confidence: float) -> list[int]:
    """One objects-frame row from the objects message's units.

    Parameters
    ----------
    obj_id, class_id
        Track id (taken modulo 65536) and class index (0..255).
    distance_m
        Ground distance, m (see ``distance_to_mm``).
    bearing_rad
        Bearing, rad, the objects message's convention.
    confidence
        0..1 (clipped), sent as a percentage.
    """
    pct = 0 if not math.isfinite(confidence) else int(round(min(max(confidence, 0.0), 1.0) * 100.0))
    return [
        int(obj_id) & 0xFFFF,
        _check_int("class_id", class_id, 0, 0xFF),
        distance_to_mm(distance_m),
        bearing_to_cdeg(bearing_rad),
        pct,
    ]


# --------------------------------------------------------------------------- packets and frames


def encode_packet(ptype: int, seq: int, t_ms: int, payload: bytes) -> bytes:
    """The packet (before COBS): header, ``payload`` (msgpack bytes), CRC.

    ``seq`` and ``t_ms`` wrap (taken modulo 2**16 and 2**32).
    """
    _check_int("type", ptype, 0, 0xFF)
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ValueError(f"payload must be bytes (use pack_*), got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes > {MAX_PAYLOAD}")
    body = HEADER.pack(VERSION, ptype, int(seq) & 0xFFFF, int(t_ms) & 0xFFFFFFFF) + bytes(payload)
    return body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))  # crc16_ccitt_false(body)


def encode_frame(ptype: int, seq: int, t_ms: int, payload: bytes) -> bytes:
    """A frame on the wire: ``COBS(packet) + b"\\x00"`` (at most 256 bytes)."""
    packet = encode_packet(ptype, seq, t_ms, payload)
    if len(packet) > MAX_PACKET:  # never (encode_packet refuses such payloads); the general encoder
        return cobs_encode(packet) + b"\x00"
    # <= 254 bytes: each zero-free run is one COBS block (`cobs_encode`'s form, a 254-byte end run too)
    out = bytearray()
    for part in packet.split(b"\x00"):
        out.append(len(part) + 1)
        out += part
    out.append(0)
    return bytes(out)


def _ints(value: Any, name: str, ranges: Sequence[tuple[str, tuple[int, int]]]) -> tuple[int, ...]:
    if not isinstance(value, tuple) or len(value) != len(ranges):
        raise PacketError("bad_payload", f"{name}: expected an array of {len(ranges)}")
    for item, (field, (lo, hi)) in zip(value, ranges):
        if isinstance(item, bool) or not isinstance(item, int) or not lo <= item <= hi:
            raise PacketError("bad_payload", f"{name}.{field}: {item!r} not an int in [{lo}, {hi}]")
    return value


def _object_ranges(obj: Any) -> tuple:
    """An object row's fields: a marker's (class_id `MARKER_CLASS_ID`) has `MARKER_RANGES` too."""
    if isinstance(obj, tuple) and len(obj) >= 2 and obj[1] == MARKER_CLASS_ID and not isinstance(obj[1], bool):
        return OBJECT_RANGES + MARKER_RANGES
    return OBJECT_RANGES


def _check_payload(ptype: int, value: Any) -> tuple:
    if ptype == TYPE_OBJECTS:
        if not isinstance(value, tuple) or len(value) > MAX_OBJECTS:
            raise PacketError("bad_payload", "objects: expected an array")
        return tuple(_ints(obj, f"objects[{i}]", _object_ranges(obj)) for i, obj in enumerate(value))
    if ptype == TYPE_HEARTBEAT:
        return _ints(value, "heartbeat", (("state", (0, 0xFF)), ("fps_x10", U16), ("health_bits", U16)))
    if ptype == TYPE_SECTORS:
        if not isinstance(value, tuple) or len(value) != 3:
            raise PacketError("bad_payload", "sectors: expected an array of 3")
        _ints(value[:2], "sectors", (("first_bearing_cdeg", BEARING_RANGE), ("step_cdeg", STEP_RANGE)))
        distances = value[2]
        if not isinstance(distances, tuple) or len(distances) > MAX_SECTORS:
            raise PacketError("bad_payload", "sectors.distances: expected an array")
        _ints(distances, "sectors.distances", [("distance_mm", U16)] * len(distances))
        return value
    if ptype in (TYPE_PING, TYPE_PONG):
        return _ints(value, TYPE_NAMES[ptype], (("token", U32),))
    if ptype == TYPE_SELECT:
        return _ints(value, "select", (("mask", (0, 0xFF)),))
    raise PacketError("unknown_type", f"type 0x{ptype:02x}")  # pragma: no cover (filtered before)


def decode_packet(packet: bytes, *, accept: Iterable[int] = KNOWN_TYPES) -> Packet:
    """Check and decode one packet (after COBS).

    Raises
    ------
    PacketError
        With ``kind`` one of ``oversize``, ``runt``, ``bad_crc``, ``bad_version``,
        ``unknown_type``, ``bad_payload`` (checked in that order).
    """
    packet = bytes(packet)
    if len(packet) > MAX_PACKET:
        raise PacketError("oversize", f"packet of {len(packet)} bytes > {MAX_PACKET}")
    if len(packet) < HEADER_LEN + CRC_LEN:
        raise PacketError("runt", f"packet of {len(packet)} bytes < {HEADER_LEN + CRC_LEN}")
    (crc,) = struct.unpack_from("<H", packet, len(packet) - CRC_LEN)
    if crc16_ccitt_false(packet[:-CRC_LEN]) != crc:
        raise PacketError("bad_crc", "CRC mismatch")
    version, ptype, seq, t_ms = HEADER.unpack_from(packet)
    if version != VERSION:
        raise PacketError("bad_version", f"version {version} != {VERSION}")
    if ptype not in accept or ptype not in KNOWN_TYPES:
        raise PacketError("unknown_type", f"type 0x{ptype:02x}")
    try:
        value = msgpack.unpackb(packet[HEADER_LEN:-CRC_LEN], use_list=False, raw=True, strict_map_key=False)
    except Exception as exc:  # untrusted bytes: msgpack raises several unrelated types
        raise PacketError("bad_payload", f"msgpack: {exc}") from None
    return Packet(ptype, seq, t_ms, _check_payload(ptype, value), version)


class FrameDecoder:
    """A pure byte state machine: feed it any bytes, get the good packets back.

    Frames are split on 0x00; empty frames are ignored (a sender may send a lone 0x00 to
    resynchronise).  Everything else that is not a good packet is counted in
    :attr:`counters` and dropped; nothing here raises on line noise.

    Parameters
    ----------
    accept
        The packet types this end accepts; others count as ``unknown_type``.
    """

    def __init__(self, *, accept: Iterable[int] = KNOWN_TYPES):
        self.accept = frozenset(accept)
        self.counters = dict.fromkeys(DECODER_COUNTERS, 0)
        self.last_error: str | None = None
        self._buf = bytearray()
        self._overflow = False

    @property
    def bad_frames(self) -> int:
        """Frames dropped for any reason except an unknown type."""
        c = self.counters
        return c["bad_cobs"] + c["oversize"] + c["runt"] + c["bad_crc"] + c["bad_version"] + c["bad_payload"]

    def reset(self) -> None:
        """Forget a partial frame (e.g. after the port was reopened); counters are kept."""
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Packet]:
        """Consume ``data``; return the packets completed by it, in order."""
        packets: list[Packet] = []
        view = bytes(data)
        start = 0
        while True:
            zero = view.find(b"\x00", start)
            chunk = view[start:] if zero < 0 else view[start:zero]
            if not self._overflow:
                if len(self._buf) + len(chunk) > MAX_ENCODED:
                    self._overflow = True
                    self._buf.clear()
                else:
                    self._buf += chunk
            if zero < 0:
                return packets
            start = zero + 1
            packet = self._end_frame()
            if packet is not None:
                packets.append(packet)

    def _end_frame(self) -> Packet | None:
        if self._overflow:
            self._overflow = False
            self._count("oversize", f"frame longer than {MAX_ENCODED} bytes")
            return None
        if not self._buf:
            return None
        body = bytes(self._buf)
        self._buf.clear()
        try:
            packet = decode_packet(cobs_decode(body), accept=self.accept)
        except PacketError as exc:
            self._count(exc.kind, str(exc))
            return None
        except ValueError as exc:
            self._count("bad_cobs", str(exc))
            return None
        self.counters["frames"] += 1
        return packet

    def _count(self, kind: str, message: str) -> None:
        self.counters[kind] += 1
        self.last_error = f"{kind}: {message}"


# --------------------------------------------------------------------------- helpers


def describe(packet: Packet) -> str:
    """Canonical one-line text of a packet (the C host test prints the same)."""

    def arr(values: Iterable[Any]) -> str:
        return "[" + ",".join(arr(v) if isinstance(v, tuple) else str(v) for v in values) + "]"

    return f"type=0x{packet.type:02x} seq={packet.seq} t_ms={packet.t_ms} payload={arr(packet.payload)}"


class SeqWindow:
    """Classifies the controller's sequence numbers: fresh, replayed, or out of order.

    A frame is fresh when its seq is 1..32767 ahead of the last fresh one (mod 2**16), or
    the first one, or 0 (the controller restarted: its counter starts at 0 at boot).
    """

    def __init__(self) -> None:
        self.last: int | None = None

    def reset(self) -> None:
        """Forget the last seq (a new connection)."""
        self.last = None

    def check(self, seq: int) -> str:
        """Return ``"fresh"``, ``"replayed"`` (same seq again) or ``"out_of_order"`` (older)."""
        seq &= 0xFFFF
        if self.last is None or seq == 0:
            self.last = seq
            return "fresh"
        ahead = (seq - self.last) & 0xFFFF
        if ahead == 0:
            return "replayed"
        if ahead >= 0x8000:
            return "out_of_order"
        self.last = seq
        return "fresh"
