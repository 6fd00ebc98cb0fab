"""Write ``firmware_link/test_vectors.json``: the link's test vectors, one vector per line.

    python -m firmware_link.make_vectors [--check]

The vectors are a contract: the Python implementation (tests/unit/firmware_link/test_framing.py), the C
reference (firmware_link/c/test_host.c) and a decoder written from PROTOCOL.md alone
(tests/oracles/link_spec_decoder.py) must all agree with the file.  ``--check`` exits 1 when the file
differs from what this script would write (the format changed under the vectors).

Layout (the C host test relies on it): a JSON object whose ``"vectors"`` list holds one
object per line with the string fields ``kind``, ``name``, ``hex``, ``expect``:

- ``crc``: ``hex`` = data, ``expect`` = CRC-16/CCITT-FALSE as 4 hex digits;
- ``cobs``: ``hex`` = raw bytes, ``expect`` = their COBS encoding (no delimiter);
- ``frame``: ``hex`` = one frame with its 0x00, ``expect`` = :func:`framing.describe`;
- ``bad``: ``hex`` = one frame with its 0x00, ``expect`` = the decoder counter it bumps.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import tempfile
from pathlib import Path

import msgpack

from firmware_link import framing as f

PATH = Path(__file__).with_name("test_vectors.json")


def _frame_from_packet(packet: bytes) -> bytes:
    return f.cobs_encode(packet) + b"\x00"


def _packet(version: int, ptype: int, seq: int, t_ms: int, payload: bytes) -> bytes:
    """A packet with a good CRC and any version/type/payload (for the bad vectors)."""
    body = f.HEADER.pack(version, ptype, seq, t_ms) + payload
    return body + struct.pack("<H", f.crc16_ccitt_false(body))


def vectors() -> list[dict[str, str]]:
    out: list[dict[str, str]] = []

    def add(kind: str, name: str, data: bytes, expect: str) -> None:
        out.append({"kind": kind, "name": name, "hex": data.hex(), "expect": expect})

    # CRC: the catalogue check value, the empty string (= init), one byte, all byte values
    for name, data in [
        ("check_123456789", b"123456789"),
        ("empty", b""),
        ("A", b"A"),
        ("bytes_0_255", bytes(range(256))),
    ]:
        add("crc", name, data, f"{f.crc16_ccitt_false(data):04x}")

    # COBS: the examples of Cheshire & Baker's paper as listed on Wikipedia, plus edges
    for name, raw in [
        ("empty", b""),
        ("one_zero", b"\x00"),
        ("two_zeros", b"\x00\x00"),
        ("zero_inside", b"\x11\x22\x00\x33"),
        ("no_zero", b"\x11\x22\x33\x44"),
        ("trailing_zeros", b"\x11\x00\x00\x00"),
        ("run_254", bytes(range(1, 255))),
        ("zero_then_254", bytes(range(0, 255))),
        ("run_255", bytes(range(1, 256))),
        ("run_254_then_zero", bytes(range(2, 256)) + b"\x00"),
        ("run_253_zero_one", bytes(range(3, 256)) + b"\x00\x01"),
    ]:
        add("cobs", name, raw, f.cobs_encode(raw).hex())

    # Good frames (the service's and the controller's), each with the canonical description
    good = [
        (
            "objects_two_sorted",
            f.TYPE_OBJECTS,
            7,
            123456,
            f.pack_objects([[1, 2, 2400, 3000, 75], [3, 1, 850, -1250, 92]]),
        ),
        ("objects_none", f.TYPE_OBJECTS, 8, 123490, f.pack_objects([])),
        (
            "objects_four_widest",
            f.TYPE_OBJECTS,
            9,
            123523,
            f.pack_objects([[65535 - k, 255, 60000 + k, -18000 + k, 100] for k in range(4)]),
        ),
        (
            "objects_truncated_to_fit",
            f.TYPE_OBJECTS,
            10,
            123556,
            f.pack_objects([[k, 1, 1000 + 997 * k, -17000 + 1111 * k, 50 + k] for k in range(30)]),
        ),
        ("heartbeat_ok", f.TYPE_HEARTBEAT, 11, 124000, f.pack_heartbeat(f.STATE_OK, 300, 0)),
        (
            "heartbeat_degraded",
            f.TYPE_HEARTBEAT,
            12,
            125000,
            f.pack_heartbeat(f.STATE_DEGRADED, 152, f.HEALTH_LEFT_CAMERA | f.HEALTH_NO_TABLE | f.HEALTH_SIMULATED),
        ),
        (
            "sectors_16",
            f.TYPE_SECTORS,
            13,
            125033,
            f.pack_sectors(-3000, 400, [0, 0, 3999, 2500, 1200, 800, 812, 950, 0, 4100, 65535, 300, 299, 1, 0, 128]),
        ),
        ("sectors_none", f.TYPE_SECTORS, 14, 125066, f.pack_sectors(0, 1, [])),
        ("pong", f.TYPE_PONG, 15, 125100, f.pack_pong(0xDEADBEEF)),
        ("heartbeat_wraps", f.TYPE_HEARTBEAT, 0xFFFF, 0xFFFFFFFF, f.pack_heartbeat(f.STATE_STOPPING, 0, 0xFFFF)),
        ("ping", f.TYPE_PING, 1, 5000, f.pack_ping(42)),
        ("ping_token_max", f.TYPE_PING, 2, 6000, f.pack_ping(0xFFFFFFFF)),
        ("select_objects", f.TYPE_SELECT, 3, 7000, f.pack_select(f.SELECT_OBJECTS)),
        ("select_all", f.TYPE_SELECT, 4, 7001, f.pack_select(f.SELECT_ALL)),
        # a marker's row: two fields more (its marker id, its yaw)
        (
            "objects_with_marker",
            f.TYPE_OBJECTS,
            17,
            130100,
            f.pack_objects([[4, f.MARKER_CLASS_ID, 1520, -420, 97, 586, -3150], [2, 1, 900, 1000, 80]]),
        ),
        # a decoder must take any msgpack int width and array form, not only the shortest
        (
            "objects_wide_ints",
            f.TYPE_OBJECTS,
            16,
            130000,
            bytes(
                [0xDC, 0x00, 0x01, 0x95, 0xCE, 0, 0, 0, 5, 0xD3]
                + [0] * 7
                + [2]
                + [0xCF]
                + [0] * 6
                + [0x03, 0xE8]
                + [0xD1, 0xFB, 0x2E]
                + [0xD0, 0x32]
            ),
        ),
    ]
    for name, ptype, seq, t_ms, payload in good:
        frame = f.encode_frame(ptype, seq, t_ms, payload)
        add("frame", name, frame, f.describe(f.FrameDecoder().feed(frame)[0]))

    objects_two = f.encode_packet(f.TYPE_OBJECTS, 7, 123456, f.pack_objects([[3, 1, 850, -1250, 92]]))
    flipped = bytearray(objects_two)
    flipped[10] ^= 0x04
    swapped = objects_two[:-2] + objects_two[-2:][::-1]
    hb = f.pack_heartbeat(1, 300, 0)
    bad = [
        ("crc_bit_flipped", _frame_from_packet(bytes(flipped)), "bad_crc"),
        ("crc_big_endian", _frame_from_packet(swapped), "bad_crc"),
        ("truncated_frame", f.encode_frame(f.TYPE_HEARTBEAT, 1, 2, hb)[:-4] + b"\x00", "bad_crc"),
        ("cobs_code_past_end", bytes.fromhex("0511223300"), "bad_cobs"),
        ("runt_9_bytes", _frame_from_packet(_packet(1, 2, 0, 0, b"")[:9]), "runt"),
        ("body_over_256", bytes([0xFF] * 300) + b"\x00", "oversize"),
        ("packet_255_bytes", _frame_from_packet(_packet(1, 1, 0, 0, b"\xa1" * 245)), "oversize"),
        ("version_2", _frame_from_packet(_packet(2, f.TYPE_HEARTBEAT, 1, 2, hb)), "bad_version"),
        ("version_0", _frame_from_packet(_packet(0, f.TYPE_HEARTBEAT, 1, 2, hb)), "bad_version"),
        ("type_0x04", _frame_from_packet(_packet(1, 0x04, 1, 2, hb)), "unknown_type"),
        ("type_0x00", _frame_from_packet(_packet(1, 0x00, 1, 2, hb)), "unknown_type"),
        ("type_0xff", _frame_from_packet(_packet(1, 0xFF, 1, 2, b"")), "unknown_type"),
        ("heartbeat_two_fields", _frame_from_packet(_packet(1, 2, 1, 2, msgpack.packb([1, 300]))), "bad_payload"),
        ("heartbeat_bool", _frame_from_packet(_packet(1, 2, 1, 2, msgpack.packb([True, 300, 0]))), "bad_payload"),
        ("heartbeat_float", _frame_from_packet(_packet(1, 2, 1, 2, msgpack.packb([1, 30.0, 0]))), "bad_payload"),
        ("heartbeat_trailing_byte", _frame_from_packet(_packet(1, 2, 1, 2, hb + b"\x00")), "bad_payload"),
        ("heartbeat_map", _frame_from_packet(_packet(1, 2, 1, 2, msgpack.packb({"state": 1}))), "bad_payload"),
        ("empty_payload", _frame_from_packet(_packet(1, 2, 1, 2, b"")), "bad_payload"),
        (
            "object_confidence_101",
            _frame_from_packet(_packet(1, 1, 1, 2, msgpack.packb([[1, 1, 1000, 0, 101]]))),
            "bad_payload",
        ),
        (
            "object_bearing_18001",
            _frame_from_packet(_packet(1, 1, 1, 2, msgpack.packb([[1, 1, 1000, 18001, 50]]))),
            "bad_payload",
        ),
        (
            "object_distance_negative",
            _frame_from_packet(_packet(1, 1, 1, 2, msgpack.packb([[1, 1, -1, 0, 50]]))),
            "bad_payload",
        ),
        (
            "marker_five_fields",
            _frame_from_packet(_packet(1, 1, 1, 2, msgpack.packb([[1, 254, 1000, 0, 50]]))),
            "bad_payload",
        ),
        (
            "object_seven_fields",
            _frame_from_packet(_packet(1, 1, 1, 2, msgpack.packb([[1, 1, 1000, 0, 50, 3, 0]]))),
            "bad_payload",
        ),
        (
            "marker_yaw_18001",
            _frame_from_packet(_packet(1, 1, 1, 2, msgpack.packb([[1, 254, 1000, 0, 50, 3, 18001]]))),
            "bad_payload",
        ),
        (
            "object_four_fields",
            _frame_from_packet(_packet(1, 1, 1, 2, msgpack.packb([[1, 1, 1000, 0]]))),
            "bad_payload",
        ),
        (
            "objects_array32_huge",
            _frame_from_packet(_packet(1, 1, 1, 2, bytes([0xDD, 0xFF, 0xFF, 0xFF, 0xFF]))),
            "bad_payload",
        ),
        ("sectors_step_0", _frame_from_packet(_packet(1, 3, 1, 2, msgpack.packb([0, 0, [100]]))), "bad_payload"),
        ("sectors_string", _frame_from_packet(_packet(1, 3, 1, 2, msgpack.packb([0, 100, "far"]))), "bad_payload"),
        ("ping_negative_token", _frame_from_packet(_packet(1, 0x81, 1, 2, msgpack.packb([-1]))), "bad_payload"),
        ("ping_token_2_32", _frame_from_packet(_packet(1, 0x81, 1, 2, msgpack.packb([1 << 32]))), "bad_payload"),
        ("select_256", _frame_from_packet(_packet(1, 0x83, 1, 2, msgpack.packb([256]))), "bad_payload"),
        ("msgpack_truncated", _frame_from_packet(_packet(1, 2, 1, 2, hb[:-1])), "bad_payload"),
    ]
    for name, frame, expect in bad:
        add("bad", name, frame, expect)
    return out


def render() -> str:
    lines = ",\n".join("    " + json.dumps(v, separators=(", ", ": ")) for v in vectors())
    return (
        "{\n"
        '  "about": "Serial link test vectors (firmware_link/PROTOCOL.md); written by '
        'python -m firmware_link.make_vectors; one vector per line",\n'
        '  "vectors": [\n' + lines + "\n  ]\n}\n"
    )


def _write_atomically(path: Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` via a temporary file and a rename (the old file stays intact
    until then), with the mode the old file had (else 0666 less the umask). Kept here rather than
    using `service.core.fileio`: firmware_link imports nothing from service."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        try:
            mode = os.stat(path).st_mode & 0o7777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as handle:
            handle.write(text.encode("utf-8"))
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    if "--check" in argv:
        current = PATH.read_text(encoding="utf-8") if PATH.exists() else ""
        if current != text:
            print(f"{PATH} is out of date", file=sys.stderr)
            return 1
        return 0
    _write_atomically(PATH, text)
    print(f"wrote {PATH} ({len(vectors())} vectors)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
