"""The codec's per-pair fast paths give the bytes of its general, checked paths.

`encode_frame` COBS-encodes a packet (at most 254 bytes) block by block, against `cobs_encode`;
`pack_objects` and `pack_sectors` take rows of plain in-range ints in one test each, against the
same values as numpy integers (which take the value-by-value checks); out-of-range values still
raise the checked path's errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_link import framing as fr


def test_encode_frame_is_cobs_of_the_packet_for_every_kind_of_payload():
    rng = np.random.default_rng(20)
    payloads = [b"", b"\x00", b"\x00" * fr.MAX_PAYLOAD, bytes(range(1, 245)), b"\x01" * fr.MAX_PAYLOAD]
    for _ in range(3000):
        n = int(rng.integers(0, fr.MAX_PAYLOAD + 1))
        zeros = rng.random() ** 3  # from none to mostly zeros
        data = rng.integers(1, 256, n, dtype=np.uint8)
        data[rng.random(n) < zeros] = 0
        payloads.append(data.tobytes())
    for k, payload in enumerate(payloads):
        ptype, seq, t_ms = k % 256, (k * 7919) & 0xFFFF, (k * 2654435761) & 0xFFFFFFFF
        # a header without zeros too (seq and t_ms all non-zero bytes): a 254-byte zero-free packet
        for s, t in ((seq, t_ms), (0x0101, 0x01010101)):
            packet = fr.encode_packet(max(1, ptype), s, t, payload)
            assert fr.encode_frame(max(1, ptype), s, t, payload) == fr.cobs_encode(packet) + b"\x00"


def test_plain_rows_pack_as_the_checked_rows_do():
    rng = np.random.default_rng(21)
    for _ in range(2000):
        rows = [
            [
                int(rng.integers(0, 0x10000)),
                int(rng.choice([0, 1, 2, 253, 255])),
                int(rng.choice([0, 1, 2, 65534, 65535, 65536, 1 << 40, int(rng.integers(2, 70000))])),
                int(rng.integers(-18000, 18001)),
                int(rng.integers(0, 101)),
            ]
            for _ in range(int(rng.integers(0, 45)))
        ]
        if rng.random() < 0.3:
            rows.append([5, fr.MARKER_CLASS_ID, 1500, -20, 90, 7, 17999])
        checked = [[np.int64(v) for v in row] for row in rows]
        assert fr.pack_objects(rows) == fr.pack_objects(checked)
        first, step = int(rng.integers(-18000, 18001)), int(rng.integers(1, 36001))
        distances = [int(rng.choice([0, 1, 65535, 65536, 1 << 50, int(rng.integers(2, 70000))])) for _ in range(16)]
        assert fr.pack_sectors(first, step, distances) == fr.pack_sectors(first, step, [np.int64(d) for d in distances])


@pytest.mark.parametrize(
    "row, message",
    [
        ([1, 1, -1, 0, 50], r"objects\[0\]\.distance_mm = -1 outside"),
        ([1, 1, 100, 18001, 50], r"objects\[0\]\.bearing_cdeg = 18001 outside"),
        ([1, 1, 100, 0, 101], r"objects\[0\]\.confidence_pct = 101 outside"),
        ([70000, 1, 100, 0, 50], r"objects\[0\]\.id = 70000 outside"),
        ([1, True, 100, 0, 50], r"objects\[0\]\.class_id must be an int, got bool"),
        ([1, fr.MARKER_CLASS_ID, 100, 0, 50], r"objects\[0\] must have 7 fields"),
    ],
)
def test_bad_rows_still_raise_the_checked_errors(row, message):
    with pytest.raises(ValueError, match=message):
        fr.pack_objects([row])


def test_bad_sector_distances_still_raise_the_checked_errors():
    with pytest.raises(ValueError, match=r"distances_mm\[2\] = -5 outside"):
        fr.pack_sectors(0, 100, [1, 2, -5, 4])
    with pytest.raises(ValueError, match=r"distances_mm\[1\] must be an int, got float"):
        fr.pack_sectors(0, 100, [1, 2.0])
