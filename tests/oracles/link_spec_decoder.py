"""A serial-link decoder written from firmware_link/PROTOCOL.md alone (it does not import
firmware_link): the tests decode the service's output with it, so a mistake shared by the
encoder and the decoder of framing.py cannot hide.

frame = COBS(packet) 0x00; packet = version u8 (=1) | type u8 | seq u16 LE | t_ms u32 LE |
msgpack payload | CRC-16/CCITT-FALSE u16 LE of everything before it; packet <= 254 bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgpack


def crc_ccitt_false_bitwise(data: bytes) -> int:
    """Bit by bit, straight from the parameters: poly 0x1021, init 0xFFFF, MSB first, xorout 0."""
    crc = 0xFFFF
    for byte in data:
        for bit in range(7, -1, -1):
            top = (crc >> 15) & 1
            crc = (crc << 1) & 0xFFFF
            if top ^ ((byte >> bit) & 1):
                crc ^= 0x1021
    return crc


def unstuff(body: bytes) -> bytes | None:
    """COBS-decode one frame body; None if malformed."""
    out = bytearray()
    pos = 0
    while pos < len(body):
        code = body[pos]
        if code == 0 or pos + code > len(body):
            return None
        out.extend(body[pos + 1 : pos + code])
        pos += code
        if code < 255 and pos < len(body):
            out.append(0)
    return bytes(out)


@dataclass
class SpecPacket:
    type: int
    seq: int
    t_ms: int
    payload: object
    arrived_s: float = 0.0


@dataclass
class SpecDecoder:
    packets: list = field(default_factory=list)
    bad: int = 0
    pending: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes, arrived_s: float = 0.0) -> list[SpecPacket]:
        new = []
        for byte in data:
            if byte != 0:
                self.pending.append(byte)
                continue
            body, self.pending = bytes(self.pending), bytearray()
            if not body:
                continue  # a lone delimiter (resynchronisation)
            packet = unstuff(body)
            if packet is None or not 10 <= len(packet) <= 254:
                self.bad += 1
                continue
            crc = packet[-2] | (packet[-1] << 8)
            if crc != crc_ccitt_false_bitwise(packet[:-2]) or packet[0] != 1:
                self.bad += 1
                continue
            seq = packet[2] | (packet[3] << 8)
            t_ms = int.from_bytes(packet[4:8], "little")
            try:
                payload = msgpack.unpackb(packet[8:-2])
            except Exception:
                self.bad += 1
                continue
            new.append(SpecPacket(packet[1], seq, t_ms, payload, arrived_s))
        self.packets.extend(new)
        return new


def spec_frame(ptype: int, seq: int, t_ms: int, payload: object, *, version: int = 1) -> bytes:
    """Build a frame from the spec (for the controller's side of the tests)."""
    body = bytes([version, ptype]) + seq.to_bytes(2, "little") + t_ms.to_bytes(4, "little")
    body += msgpack.packb(payload)
    packet = body + crc_ccitt_false_bitwise(body).to_bytes(2, "little")
    out = bytearray()
    block = bytearray()
    for byte in packet:  # COBS (packets here are < 254 bytes: no full blocks)
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
    out.append(len(block) + 1)
    out += block
    return bytes(out) + b"\x00"


MARKER_CLASS = 254  # PROTOCOL.md: a fiducial marker; its row has 7 fields


def object_rows(payload: object) -> list[dict]:
    """The rows of an objects payload (0x01) as PROTOCOL.md names them; ValueError when a row is
    not of its class's shape: 5 integers, or 7 for a marker (class 254: + marker_id, yaw_cdeg)."""
    names = ["id", "class_id", "distance_mm", "bearing_cdeg", "confidence_pct"]
    ranges = [(0, 65535), (0, 255), (0, 65535), (-18000, 18000), (0, 100)]
    out = []
    for row in payload:
        marker = len(row) >= 2 and row[1] == MARKER_CLASS
        keys = names + (["marker_id", "yaw_cdeg"] if marker else [])
        limits = ranges + ([(0, 65535), (-18000, 18000)] if marker else [])
        if len(row) != len(keys):
            raise ValueError(
                f"an objects row of class {row[1] if len(row) > 1 else '?'} has {len(keys)} fields, got {row}"
            )
        for value, (lo, hi) in zip(row, limits):
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise ValueError(f"objects row {row}: {value!r} outside [{lo}, {hi}]")
        out.append(dict(zip(keys, row)))
    return out
