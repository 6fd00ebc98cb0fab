"""firmware_link.framing: the vectors, known answers, and property tests (hypothesis)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_link import framing as fr
from firmware_link import make_vectors
from tests.oracles import link_spec_decoder
from tests.oracles.link_spec_decoder import SpecDecoder, crc_ccitt_false_bitwise

VECTORS = json.loads((Path(__file__).resolve().parents[3] / "firmware_link" / "test_vectors.json").read_text())[
    "vectors"
]


def by_kind(kind):
    return [pytest.param(v, id=v["name"]) for v in VECTORS if v["kind"] == kind]


# ----------------------------------------------------------------------------- known answers


def test_crc_catalogue_check_value():
    # the CRC catalogue's check value for CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740)
    assert fr.crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc_ccitt_false_bitwise(b"123456789") == 0x29B1
    # continuing over a split gives the same CRC
    assert fr.crc16_ccitt_false(b"6789", fr.crc16_ccitt_false(b"12345")) == 0x29B1


@pytest.mark.parametrize(
    "raw, encoded",
    [  # Cheshire & Baker's examples as listed on Wikipedia's COBS page
        ("00", "0101"),
        ("0000", "010101"),
        ("11220033", "0311220233"),
        ("11223344", "0511223344"),
        ("11000000", "0211010101"),
    ],
)
def test_cobs_known_answers(raw, encoded):
    assert fr.cobs_encode(bytes.fromhex(raw)).hex() == encoded
    assert fr.cobs_decode(bytes.fromhex(encoded)).hex() == raw


def test_cobs_254_run_canonical():
    run = bytes(range(1, 255))
    assert fr.cobs_encode(run) == b"\xff" + run  # no empty trailing block
    assert fr.cobs_decode(b"\xff" + run + b"\x01") == run  # the other valid form decodes too


def test_vectors_file_is_current():
    assert make_vectors.main(["--check"]) == 0, "run python -m firmware_link.make_vectors"


@pytest.mark.parametrize("vector", by_kind("crc"))
def test_crc_vectors(vector):
    data = bytes.fromhex(vector["hex"])
    assert f"{fr.crc16_ccitt_false(data):04x}" == vector["expect"]
    assert f"{crc_ccitt_false_bitwise(data):04x}" == vector["expect"]


@pytest.mark.parametrize("vector", by_kind("cobs"))
def test_cobs_vectors(vector):
    raw, encoded = bytes.fromhex(vector["hex"]), bytes.fromhex(vector["expect"])
    assert fr.cobs_encode(raw) == encoded
    assert fr.cobs_decode(encoded) == raw
    assert 0 not in encoded


@pytest.mark.parametrize("vector", by_kind("frame"))
def test_frame_vectors(vector):
    frame = bytes.fromhex(vector["hex"])
    assert len(frame) <= fr.MAX_FRAME and frame[-1] == 0 and 0 not in frame[:-1]
    decoder = fr.FrameDecoder()
    (packet,) = decoder.feed(frame)
    assert fr.describe(packet) == vector["expect"]
    assert decoder.bad_frames == 0
    # the independent decoder sees the same fields
    (spec,) = SpecDecoder().feed(frame)
    assert (spec.type, spec.seq, spec.t_ms) == (packet.type, packet.seq, packet.t_ms)
    assert msgpack.packb(spec.payload) == msgpack.packb(packet.payload)
    if "wide_ints" not in vector["name"]:  # canonical: re-encoding gives the same bytes
        assert fr.encode_frame(packet.type, packet.seq, packet.t_ms, msgpack.packb(packet.payload)) == frame


@pytest.mark.parametrize("vector", by_kind("bad"))
def test_bad_vectors(vector):
    decoder = fr.FrameDecoder()
    assert decoder.feed(bytes.fromhex(vector["hex"])) == []
    bumped = {k for k, n in decoder.counters.items() if n}
    assert bumped == {vector["expect"]}
    assert decoder.last_error.startswith(vector["expect"])


def test_protocol_md_hex_matches_the_vectors():
    """Every frame quoted in PROTOCOL.md is one of the checked vectors (the doc cannot drift)."""
    import re

    text = (Path(__file__).resolve().parents[3] / "firmware_link" / "PROTOCOL.md").read_text()
    quoted = set(re.findall(r"`([0-9a-f]{20,})`", text))
    known = {v["hex"] for v in VECTORS}
    assert len(quoted) >= 10 and quoted <= known, quoted - known


def test_vectors_cover_every_counter_and_type():
    bad = {v["expect"] for v in VECTORS if v["kind"] == "bad"}
    assert bad == set(fr.DECODER_COUNTERS) - {"frames"}
    types = {int(v["expect"].split()[0][7:], 16) for v in VECTORS if v["kind"] == "frame"}
    assert types == set(fr.KNOWN_TYPES)


# ----------------------------------------------------------------------------- payload builders


def test_objects_sorted_nearest_first_and_truncated_to_fit():
    objects = [[k, 3, 40000 - 1000 * k, 100 * k - 9000, 90] for k in range(40)]
    payload = fr.pack_objects(objects)
    assert len(payload) <= fr.MAX_PAYLOAD
    decoded = msgpack.unpackb(payload)
    distances = [o[2] for o in decoded]
    assert distances == sorted(distances)
    assert 0 < len(decoded) < 40
    # the ones kept are the nearest ones
    assert distances == sorted(o[2] for o in objects)[: len(decoded)]
    # one more would not have fitted
    assert len(msgpack.packb(sorted(objects, key=lambda o: o[2])[: len(decoded) + 1])) > fr.MAX_PAYLOAD
    frame = fr.encode_frame(fr.TYPE_OBJECTS, 1, 2, payload)
    assert len(frame) <= fr.MAX_FRAME


def test_worst_case_four_objects_frame_size():
    widest = [[65535, 255, 65535, -18000, 100]] * 4
    frame = fr.encode_frame(fr.TYPE_OBJECTS, 0xFFFF, 0xFFFFFFFF, fr.pack_objects(widest))
    # 8 header + 1 + 4 * 13 payload + 2 CRC = 63; COBS +1; delimiter +1
    assert len(frame) == 65


def test_distance_saturates_and_values_validated():
    payload = msgpack.unpackb(fr.pack_objects([[1, 1, 123456, 0, 50]]))
    assert payload == [[1, 1, 65535, 0, 50]]
    with pytest.raises(ValueError, match="confidence_pct = 101"):
        fr.pack_objects([[1, 1, 1000, 0, 101]])
    with pytest.raises(ValueError, match="bearing_cdeg"):
        fr.pack_objects([[1, 1, 1000, 18001, 1]])
    with pytest.raises(ValueError, match="5 fields"):
        fr.pack_objects([[1, 1, 1000, 0]])
    with pytest.raises(ValueError, match="must be an int"):
        fr.pack_objects([[1, 1, 1000.5, 0, 1]])
    with pytest.raises(ValueError, match="must be an int"):
        fr.pack_heartbeat(True, 300, 0)
    with pytest.raises(ValueError, match="step_cdeg"):
        fr.pack_sectors(0, 0, [1])
    with pytest.raises(ValueError, match="at most"):
        fr.pack_sectors(0, 10, [1] * 241)
    with pytest.raises(ValueError, match="bytes > 244"):
        fr.pack_sectors(0, 10, [60000] * 100)
    with pytest.raises(ValueError, match="payload of 245"):
        fr.encode_frame(fr.TYPE_HEARTBEAT, 0, 0, b"\x00" * 245)


def test_unit_conversions():
    import math

    assert fr.object_row(70000, 2, 1.2345, math.radians(-12.5), 0.876) == [70000 - 65536, 2, 1234, -1250, 88]
    assert fr.distance_to_mm(float("nan")) == 0 and fr.distance_to_mm(-1.0) == 0
    assert fr.distance_to_mm(99.0) == 65535
    assert fr.bearing_to_cdeg(math.pi) == 18000 and fr.bearing_to_cdeg(math.radians(190)) == -17000
    assert fr.object_row(1, 0, 2.0, 0.0, 1.7)[4] == 100
    with pytest.raises(ValueError, match="class_id"):
        fr.object_row(1, 256, 2.0, 0.0, 0.5)
    # every row it makes is a valid one
    assert fr.pack_objects([fr.object_row(k, 1, 0.3 * k, 0.7 * k - 3, 0.1 * k) for k in range(12)])


def test_marker_rows_carry_their_id_and_yaw():
    payload = fr.pack_objects([[4, fr.MARKER_CLASS_ID, 1520, -420, 97, 586, -3150], [2, 1, 900, 1000, 80]])
    (packet,) = fr.FrameDecoder().feed(fr.encode_frame(fr.TYPE_OBJECTS, 1, 2, payload))
    assert packet.payload == ((2, 1, 900, 1000, 80), (4, 254, 1520, -420, 97, 586, -3150))
    with pytest.raises(ValueError, match="7 fields"):
        fr.pack_objects([[4, fr.MARKER_CLASS_ID, 1520, -420, 97]])
    with pytest.raises(ValueError, match="5 fields"):
        fr.pack_objects([[4, 1, 1520, -420, 97, 3, 0]])
    with pytest.raises(ValueError, match="yaw_cdeg"):
        fr.pack_objects([[4, fr.MARKER_CLASS_ID, 1520, -420, 97, 3, 18001]])
    # the spec's own decoder reads them alike
    assert link_spec_decoder.object_rows(msgpack.unpackb(payload))[1] == {
        "id": 4,
        "class_id": 254,
        "distance_mm": 1520,
        "bearing_cdeg": -420,
        "confidence_pct": 97,
        "marker_id": 586,
        "yaw_cdeg": -3150,
    }
    with pytest.raises(ValueError):
        link_spec_decoder.object_rows([[4, 254, 1520, -420, 97]])


def test_numpy_ints_accepted():
    np = pytest.importorskip("numpy")
    payload = fr.pack_objects([[np.int64(1), np.uint8(2), np.int32(900), np.int16(-5), np.int64(7)]])
    assert msgpack.unpackb(payload) == [[1, 2, 900, -5, 7]]


def test_seq_and_t_ms_wrap():
    frame = fr.encode_frame(fr.TYPE_HEARTBEAT, 65536 + 5, (1 << 32) + 7, fr.pack_heartbeat(1, 2, 3))
    (packet,) = fr.FrameDecoder().feed(frame)
    assert (packet.seq, packet.t_ms) == (5, 7)


def test_seq_window():
    window = fr.SeqWindow()
    assert [window.check(s) for s in (10, 11, 11, 9, 12, 65535 & 0, 1)] == [
        "fresh",
        "fresh",
        "replayed",
        "out_of_order",
        "fresh",
        "fresh",
        "fresh",
    ]
    window.reset()
    assert [window.check(s) for s in (65534, 65535, 1, 65535)] == ["fresh", "fresh", "fresh", "out_of_order"]


def test_decoder_accept_filter_counts_unknown():
    decoder = fr.FrameDecoder(accept=fr.CONTROLLER_TYPES)
    frame = fr.encode_frame(fr.TYPE_OBJECTS, 1, 2, fr.pack_objects([]))
    assert decoder.feed(frame) == [] and decoder.counters["unknown_type"] == 1
    ping = fr.encode_frame(fr.TYPE_PING, 1, 2, fr.pack_ping(5))
    assert [p.payload for p in decoder.feed(ping)] == [(5,)]


# ----------------------------------------------------------------------------- properties

u16 = st.integers(0, 0xFFFF)
_row_st = st.tuples(u16, st.integers(0, 255), u16, st.integers(-18000, 18000), st.integers(0, 100))
# a marker's row (class 254) has its marker id and yaw too (PROTOCOL.md)
_marker_st = st.tuples(
    u16,
    st.just(fr.MARKER_CLASS_ID),
    u16,
    st.integers(-18000, 18000),
    st.integers(0, 100),
    u16,
    st.integers(-18000, 18000),
)
objects_st = st.lists(
    st.one_of(_row_st.filter(lambda r: r[1] != fr.MARKER_CLASS_ID), _marker_st),
    max_size=50,
)


@st.composite
def packets(draw):
    """(type, seq, t_ms, payload bytes, the payload as decoded) for every type."""
    ptype = draw(st.sampled_from(sorted(fr.KNOWN_TYPES)))
    seq, t_ms = draw(u16), draw(st.integers(0, 0xFFFFFFFF))
    if ptype == fr.TYPE_OBJECTS:
        objs = draw(objects_st)
        payload = fr.pack_objects(objs)
        n = len(msgpack.unpackb(payload))
        expect = tuple(tuple(o) for o in sorted(objs, key=lambda o: o[2])[:n])
    elif ptype == fr.TYPE_HEARTBEAT:
        expect = (draw(st.integers(0, 255)), draw(u16), draw(u16))
        payload = fr.pack_heartbeat(*expect)
    elif ptype == fr.TYPE_SECTORS:
        first, step = draw(st.integers(-18000, 18000)), draw(st.integers(1, 36000))
        distances = draw(st.lists(u16, max_size=60))
        payload = fr.pack_sectors(first, step, distances)
        expect = (first, step, tuple(distances))
    elif ptype == fr.TYPE_SELECT:
        expect = (draw(st.integers(0, 255)),)
        payload = fr.pack_select(*expect)
    else:
        expect = (draw(st.integers(0, 0xFFFFFFFF)),)
        payload = fr.pack_ping(*expect)
    return ptype, seq, t_ms, payload, expect


@settings(max_examples=300, deadline=None)
@given(packets())
def test_roundtrip_every_type(item):
    ptype, seq, t_ms, payload, expect = item
    frame = fr.encode_frame(ptype, seq, t_ms, payload)
    assert len(frame) <= fr.MAX_FRAME and 0 not in frame[:-1] and frame[-1] == 0
    (packet,) = fr.FrameDecoder().feed(frame)
    assert (packet.type, packet.seq, packet.t_ms, packet.payload) == (ptype, seq, t_ms, expect)
    (spec,) = SpecDecoder().feed(frame)
    assert (spec.type, spec.seq, spec.t_ms) == (ptype, seq, t_ms)


@settings(max_examples=100, deadline=None)
@given(st.lists(packets(), min_size=1, max_size=6), st.data())
def test_split_at_every_boundary_decodes_the_same(items, data):
    stream = b"".join(fr.encode_frame(t, s, m, p) for t, s, m, p, _ in items)
    whole = fr.FrameDecoder().feed(stream)
    assert len(whole) == len(items)
    for cut in range(len(stream) + 1):
        decoder = fr.FrameDecoder()
        assert decoder.feed(stream[:cut]) + decoder.feed(stream[cut:]) == whole
    # and byte by byte, and in random chunks
    decoder = fr.FrameDecoder()
    assert [p for i in range(len(stream)) for p in decoder.feed(stream[i : i + 1])] == whole
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    decoder = fr.FrameDecoder()
    pieces = [stream[a:b] for a, b in zip([0] + cuts, cuts + [len(stream)])]
    assert [p for piece in pieces for p in decoder.feed(piece)] == whole


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=3000))
def test_random_bytes_never_raise(noise):
    decoder = fr.FrameDecoder()
    packets_out = decoder.feed(noise)
    frames = [f for f in noise.split(b"\x00")[:-1] if f]  # complete, non-empty frames
    assert sum(decoder.counters.values()) == len(frames)
    assert len(packets_out) == decoder.counters["frames"]


@settings(max_examples=200, deadline=None)
@given(packets(), st.binary(max_size=600), st.integers(0, 300), st.integers(0, 255))
def test_noise_then_frame_recovers(item, noise, position, value):
    """Garbage (and a corrupted copy of the frame) before a good frame never hides it."""
    ptype, seq, t_ms, payload, expect = item
    frame = fr.encode_frame(ptype, seq, t_ms, payload)
    corrupted = bytearray(frame[:-1])
    corrupted[position % len(corrupted)] ^= value or 1
    decoder = fr.FrameDecoder()
    out = decoder.feed(noise + b"\x00" + bytes(corrupted) + b"\x00" + frame)
    assert out and out[-1].payload == expect and out[-1].seq == seq


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=700))
def test_cobs_roundtrip(data):
    encoded = fr.cobs_encode(data)
    assert 0 not in encoded
    assert fr.cobs_decode(encoded) == data
    assert len(encoded) <= len(data) + 1 + len(data) // 254
    if len(data) <= 254:
        assert len(encoded) == len(data) + 1  # what keeps a 254-byte packet in a 256-byte frame


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=10, max_size=254))
def test_decode_packet_raises_only_packet_error(packet):
    try:
        fr.decode_packet(packet)
    except fr.PacketError as exc:
        assert exc.kind in fr.DECODER_COUNTERS
    # a good CRC on garbage: still only PacketError or a Packet
    body = packet[:-2]
    fixed = body + struct.pack("<H", fr.crc16_ccitt_false(body))
    try:
        fr.decode_packet(fixed)
    except fr.PacketError as exc:
        assert exc.kind in {"bad_version", "unknown_type", "bad_payload"}
