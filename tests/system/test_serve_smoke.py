"""End to end: the real ``python -m service serve --demo`` process, read over Zenoh and its pty.

The serial frames are decoded here with a decoder written from the wire format alone (COBS,
CRC-16/CCITT-FALSE, the packet header), independent of firmware_link/framing.py.
"""

from __future__ import annotations

import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import serial
import zenoh

from tests.oracles.link_spec_decoder import crc_ccitt_false_bitwise as crc16_ccitt_false
from tests.oracles.link_spec_decoder import unstuff as cobs_decode
from tests.support.faultkit import free_port

ROOT = Path(__file__).resolve().parents[2]
OBJECT_KEYS = {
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
}


# -- an independent decoder of the wire format (tests/oracles/link_spec_decoder.py: written from the spec,
# it does not import firmware_link) ----------------------------------------------------------------


def decode_stream(data: bytes) -> tuple[list[tuple[int, int, int, object]], int]:
    """(type, seq, t_ms, payload) of every good packet after the first delimiter; bad count."""
    frames = data.split(b"\x00")
    frames = frames[1:-1]  # joined mid-stream: drop the partial first and the unfinished last frame
    packets, bad = [], 0
    for frame in frames:
        packet = cobs_decode(frame)
        if packet is None or len(packet) < 10 or len(packet) > 254:
            bad += 1
            continue
        body, crc = packet[:-2], struct.unpack("<H", packet[-2:])[0]
        if crc16_ccitt_false(body) != crc or body[0] != 1:
            bad += 1
            continue
        _, ptype, seq, t_ms = struct.unpack("<BBHI", body[:8])
        packets.append((ptype, seq, t_ms, msgpack.unpackb(body[8:])))
    return packets, bad


def test_independent_decoder_reads_a_hand_made_frame():
    body = struct.pack("<BBHI", 1, 0x02, 5, 1000) + msgpack.packb([1, 300, 0])
    packet = body + struct.pack("<H", crc16_ccitt_false(body))
    # COBS by hand: this packet has zero bytes (seq high byte, t_ms bytes, health 0)
    blocks, encoded = packet.split(b"\x00"), bytearray()
    for block in blocks:
        encoded += bytes([len(block) + 1]) + block
    assert crc16_ccitt_false(b"123456789") == 0x29B1  # the CRC's check value
    packets, bad = decode_stream(b"\x00" + bytes(encoded) + b"\x00")
    assert bad == 0 and packets == [(0x02, 5, 1000, [1, 300, 0])]


# -- the demo process --------------------------------------------------------------------------


def _read_line(proc: subprocess.Popen, prefix: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    buffer = b""
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.2)
        if ready:
            chunk = os.read(proc.stdout.fileno(), 4096)
            if not chunk:
                break
            buffer += chunk
            for line in buffer.decode(errors="replace").splitlines():
                if line.startswith(prefix):
                    return line
        if proc.poll() is not None:
            break
    raise AssertionError(f"no {prefix!r} line from the demo; got {buffer.decode(errors='replace')!r}")


@pytest.mark.system
@pytest.mark.slow
def test_serve_demo_end_to_end(tmp_path):
    port = free_port()
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"), PYTHONPATH=str(ROOT))
    log_path = tmp_path / "stderr.txt"
    log_file = open(log_path, "wb")  # a file, not a pipe nobody drains
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service",
            "serve",
            "--demo",
            "--set",
            f'zenoh.listen=["tcp/127.0.0.1:{port}"]',
            "--set",
            "robot_id=smoke",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=log_file,
    )
    got: dict[str, list] = {"objects": [], "status": [], "sim/truth": [], "sectors": []}
    session = None
    try:
        line = _read_line(proc, "serial: ", 60.0)
        pty_path = line.split()[1]
        port_handle = serial.Serial(pty_path, 115200, timeout=0.05)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        subs = [
            session.declare_subscriber(
                f"ranging/smoke/{k}", lambda s, k=k: got[k].append(msgpack.unpackb(s.payload.to_bytes()))
            )
            for k in got
        ]
        _read_line(proc, "ranging: serving", 30.0)
        port_handle.reset_input_buffer()
        raw = bytearray()
        t_end = time.monotonic() + 4.5
        while time.monotonic() < t_end:
            raw += port_handle.read(4096)
        status_before = len(got["status"])
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=5.0)
        stop_s = time.monotonic() - t0
        time.sleep(0.3)
        port_handle.close()
        for s in subs:
            s.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if session is not None:
            session.close()
        log_file.close()
    assert code == 0, log_path.read_text(errors="replace")
    assert stop_s < 2.0, f"took {stop_s:.2f} s to stop"
    # Zenoh: objects with exactly the documented keys, truth with matching seq
    assert len(got["objects"]) >= 60, f"{len(got['objects'])} objects messages"
    # (a pair whose motion is not known yet, the first, is flagged: `motion_flagged` only when set)
    msg = next(m for m in got["objects"] if m["objects"] and not any("motion_flagged" in o for o in m["objects"]))
    assert set(msg) == {"seq", "frame", "stamp_ns", "objects"}
    assert set(msg["objects"][0]) == OBJECT_KEYS
    truth_by_seq = {t["seq"]: t for t in got["sim/truth"]}
    assert msg["seq"] in truth_by_seq and {"id", "distance_m"} <= set(truth_by_seq[msg["seq"]]["objects"][0])
    errors = []
    for m in got["objects"]:
        t = truth_by_seq.get(m["seq"])
        balls = [o for o in m["objects"] if o["label"] == "ball"]
        if t is None or not balls:
            continue
        for true in t["objects"]:
            best = min(balls, key=lambda o: abs(o["distance_m"] - true["distance_m"]))
            errors.append(abs(best["distance_m"] - true["distance_m"]) / true["distance_m"])
    errors.sort()
    assert errors and errors[len(errors) // 2] <= 0.02, f"median error {100 * errors[len(errors) // 2]:.2f} %"
    assert len(got["status"]) > status_before  # the final status after SIGTERM
    final = got["status"][-1]
    assert final["state"] in ("ok", "degraded", "failed") and "stopping" in final["detail"]
    assert {"frames", "dropped", "bad_serial_frames"} <= set(final["counters"])
    # serial: every frame decodes, one seq counter increasing, a heartbeat every second
    packets, bad = decode_stream(bytes(raw))
    assert bad == 0
    assert len(packets) > 100
    seqs = [p[1] for p in packets]
    jumps = [(i, a, b) for i, (a, b) in enumerate(zip(seqs, seqs[1:])) if (b - a) % 65536 != 1]
    assert not jumps, f"seq must increase by one per frame: (index, seq, next) {jumps[:5]} of {len(seqs)} frames"
    beats = [p[2] for p in packets if p[0] == 0x02]
    assert len(beats) >= 3
    gaps = [(b - a) % 2**32 for a, b in zip(beats, beats[1:])]
    assert all(800 <= g <= 1200 for g in gaps), f"heartbeat gaps {gaps} ms"
    objects = [p[3] for p in packets if p[0] == 0x01 and p[3]]
    assert objects and all(row[2] == sorted(r[2] for r in rows)[i] for rows in objects for i, row in enumerate(rows))
    assert all(len(row) == 5 and 0 <= row[4] <= 100 and -18000 <= row[3] <= 18000 for rows in objects for row in rows)
