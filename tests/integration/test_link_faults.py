"""Serial faults against a running SerialLink on a real pty: line noise, truncated frames,
wrong CRCs, unknown types, replayed and out-of-order controller frames.  Each is counted,
and the link keeps streaming at full rate and keeps answering pings."""

from __future__ import annotations

import random
import threading
import time

import msgpack
import pytest

from firmware_link import framing as fr
from firmware_link.link import SerialLink
from tests.oracles.link_spec_decoder import crc_ccitt_false_bitwise, spec_frame
from tests.support.link_pty import PtyPort


@pytest.fixture
def port(tmp_path):
    p = PtyPort(tmp_path)
    yield p
    p.close()


@pytest.fixture
def link(port):
    link = SerialLink(port.path)
    link.start()
    yield link
    link.close()


def _stream_while(link, action) -> tuple[int, float]:
    """Send objects frames at 30/s while ``action()`` runs in another thread."""
    worker = threading.Thread(target=action)
    worker.start()
    sent, start = 0, time.monotonic()
    while worker.is_alive() or sent < 15:
        link.send_objects([[1, 1, 1000 + sent, 0, 90]], sent)
        sent += 1
        time.sleep(max(0.0, start + sent / 30 - time.monotonic()))
    worker.join()
    return sent, time.monotonic() - start


def _ping_answered(port, seq, token) -> bool:
    port.write(spec_frame(fr.TYPE_PING, seq, 0, [token]))
    return port.wait_for(lambda: any(p.payload == [token] for p in port.packets(fr.TYPE_PONG)), 2.0)


def test_megabytes_of_random_bytes(port, link):
    noise = random.Random(2024).randbytes(2_000_000)

    def flood():
        for k in range(0, len(noise), 4096):
            port.write(noise[k : k + 4096])

    sent, took = _stream_while(link, flood)
    assert port.wait_for(lambda: len(port.packets(fr.TYPE_OBJECTS)) == sent, 2.0)
    stats = link.stats()
    assert stats["state"] == "connected"
    assert stats["frames_dropped"] == 0, "noise on the input must not slow the output"
    assert port.decoder.bad == 0
    seqs = [p.seq for p in port.packets()]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert stats["bad_frames"] > 1000  # the noise was read and judged, frame by frame
    assert stats["pings"] == 0 and stats["selection"] == fr.SELECT_ALL
    # the noise ended inside a frame: a controller resynchronises with a lone 0x00
    port.write(b"\x00")
    assert _ping_answered(port, 1, 4242)
    print(f"2 MB of noise read in {took:.2f} s while streaming {sent} frames; {stats['bad_frames']} bad frames")


def _packet_frame(version: int, ptype: int, seq: int, payload: bytes, *, crc_ok: bool = True) -> bytes:
    body = bytes([version, ptype]) + seq.to_bytes(2, "little") + (0).to_bytes(4, "little") + payload
    crc = crc_ccitt_false_bitwise(body) ^ (0 if crc_ok else 0x0100)
    return fr.cobs_encode(body + crc.to_bytes(2, "little")) + b"\x00"


def test_each_fault_counted_link_alive(port, link):
    ping = spec_frame(fr.TYPE_PING, 5, 0, [1])
    faults = {
        "bad_crc": _packet_frame(1, fr.TYPE_PING, 1, msgpack.packb([1]), crc_ok=False),
        "runt": ping[:4] + b"\x00",  # a frame cut short (a byte lost, then the delimiter)
        "bad_cobs": bytes([0x20, 0x01, 0x81, 0x00]),
        "oversize": bytes([0x55]) * 1000 + b"\x00",
        "bad_version": _packet_frame(2, fr.TYPE_PING, 1, msgpack.packb([1])),
        "unknown_type": _packet_frame(1, 0x42, 1, msgpack.packb([1])),
        "bad_payload": _packet_frame(1, fr.TYPE_SELECT, 1, msgpack.packb(["all"])),
    }

    def inject():
        for _ in range(20):
            for frame in faults.values():
                port.write(frame)
            time.sleep(0.02)

    sent, _ = _stream_while(link, inject)
    assert port.wait_for(lambda: link.stats()["decoder"]["bad_payload"] == 20, 2.0)
    counters = link.stats()["decoder"]
    for kind in faults:
        assert counters[kind] == 20, kind
    assert counters["frames"] == 0
    stats = link.stats()
    assert stats["bad_frames"] == 120 and stats["unknown_frames"] == 20
    assert stats["state"] == "connected" and stats["selection"] == fr.SELECT_ALL and stats["pings"] == 0
    assert port.wait_for(lambda: len(port.packets(fr.TYPE_OBJECTS)) == sent, 2.0)
    assert port.decoder.bad == 0
    assert _ping_answered(port, 1, 99)


def test_truncated_frames_resync_on_the_next_delimiter(port, link):
    """A frame whose tail (and delimiter) were lost merges with the next one: that one is
    lost too (counted), the one after decodes."""
    good = [spec_frame(fr.TYPE_PING, seq, 0, [seq]) for seq in range(1, 7)]
    stream = good[0][:5] + good[1] + good[2] + good[3][:-1] + good[4][3:] + good[5]
    port.write(stream)
    assert port.wait_for(lambda: len(port.packets(fr.TYPE_PONG)) == 2, 2.0)
    tokens = sorted(p.payload[0] for p in port.packets(fr.TYPE_PONG))
    assert tokens == [3, 6]
    assert link.stats()["bad_frames"] == 2


def test_replayed_and_out_of_order_controller_frames(port, link):
    for seq, token in [(10, 1), (10, 2), (9, 3), (11, 4), (11, 5), (3, 6), (12, 7)]:
        port.write(spec_frame(fr.TYPE_PING, seq, 0, [token]))
    assert port.wait_for(lambda: len(port.packets(fr.TYPE_PONG)) == 3, 2.0)
    time.sleep(0.1)  # nothing more comes
    assert sorted(p.payload[0] for p in port.packets(fr.TYPE_PONG)) == [1, 4, 7]
    stats = link.stats()
    assert stats["replayed"] == 2 and stats["out_of_order"] == 2
    # a stale select changes nothing; a controller reboot (seq 0) is fresh again
    port.write(spec_frame(fr.TYPE_SELECT, 5, 0, [0]))
    port.write(spec_frame(fr.TYPE_SELECT, 0, 0, [fr.SELECT_SECTORS]))
    assert port.wait_for(lambda: link.selection == fr.SELECT_SECTORS, 2.0)
    assert link.stats()["out_of_order"] == 3


def test_inbound_frames_change_nothing_but_the_selection(port, link):
    """Every packet type with a good CRC: only ping (answered) and select (the mask) act."""
    before = link.stats()
    for ptype in range(256):
        if ptype not in (fr.TYPE_PING, fr.TYPE_SELECT):
            port.write(spec_frame(ptype, ptype + 1, 0, [0]))
    assert port.wait_for(lambda: link.stats()["unknown_frames"] == 254, 2.0)
    after = link.stats()
    for key in ("pings", "selects", "selection", "frames_sent", "reconnects", "state", "bad_frames"):
        assert after[key] == before[key], key
    assert port.packets() == []  # no reply to any of them
