"""Serial faults against the real ``ranging serve`` process on a real pseudo-terminal.

The service is given a symlink to a pty's slave (like ``/dev/serial/by-id/…``); the test is the
controller on the master side (tests/support/link_pty.py) and reads the service's frames with the
decoder written from the spec (tests/oracles/link_spec_decoder.py). One service runs for the module; each
test measures its own deltas of the status counters on Zenoh and the publishing rate before and
during its fault.

Faults: megabytes of random bytes, truncated frames, wrong CRCs, unknown types, replayed and
out-of-order controller frames, the port vanishing and reappearing (reconnected within 2 s of
its return).
"""

from __future__ import annotations

import os
import random
import time

import msgpack
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from tests.oracles.link_spec_decoder import crc_ccitt_false_bitwise, spec_frame
from tests.support import faultkit as fk
from tests.support.link_pty import PtyPort

pytestmark = pytest.mark.system

ROBOT = "serialfaults"
PING, PONG, SELECT = 0x81, 0x82, 0x83
OBJECTS, HEARTBEAT, SECTORS = 0x01, 0x02, 0x03


class Rig:
    def __init__(self, directory):
        self.port = fk.free_port()
        self.router = fk.router(self.port)
        self.collector = fk.Collector(self.router, ROBOT)
        self.pty = PtyPort(directory)
        self.serve = fk.Serve(directory, fk.sim_settings(ROBOT, self.port, **{"serial.url": self.pty.path}))
        self.ctrl_seq = 100  # the controller's own seq counter (fresh frames count up)

    def frame(self, ptype: int, payload) -> bytes:
        self.ctrl_seq = (self.ctrl_seq + 1) & 0xFFFF
        return spec_frame(ptype, self.ctrl_seq, int(time.monotonic() * 1000) & 0xFFFFFFFF, payload)

    def status_after(self, t: float, timeout_s: float = 4.0) -> dict:
        """The first status that left the service after ``t`` (arrival > t + one period's slack)."""
        got = self.collector.wait_status(lambda m: True, timeout_s, since=t)
        assert got, self.serve.logs()
        return got[1]

    def settled_status(self) -> dict:
        """A status sent after everything written so far was read and decoded."""
        time.sleep(0.3)
        return self.status_after(time.monotonic())

    def pongs(self, token: int) -> list:
        return [p for p in self.pty.packets(PONG) if p.payload == [token]]

    def close(self):
        self.serve.stop()
        self.collector.close()
        self.pty.close()
        self.router.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("serial"))
    try:
        r.serve.wait_serving()
        ok = r.collector.wait_status(
            lambda m: m["serial"]["state"] == "connected" and m["counters"]["frames"] > 0, 20.0
        )
        assert ok, r.serve.logs()
        assert fk.wait_until(lambda: len(r.pty.packets(OBJECTS)) > 10, 5.0), r.serve.logs()
        yield r
    finally:
        r.close()
    assert r.serve.proc.returncode == 0, r.serve.logs()


def _rates(rig, t0: float, t1: float) -> tuple[float, float]:
    """(Zenoh objects/s, serial objects frames/s) that arrived in [t0, t1)."""
    serial = [p for p in rig.pty.packets(OBJECTS) if t0 <= p.arrived_s < t1]
    return rig.collector.rate("objects", t0, t1), len(serial) / (t1 - t0)


def _baseline(rig, seconds: float = 1.5) -> tuple[float, float]:
    t0 = time.monotonic()
    time.sleep(seconds)
    return _rates(rig, t0, time.monotonic())


def _assert_full_rate(rig, base, t0, t1, what):
    zen, ser = _rates(rig, t0, t1)
    assert zen >= 0.8 * base[0] and zen >= 15, f"{what}: Zenoh objects {zen:.1f}/s vs {base[0]:.1f}/s before"
    assert ser >= 0.8 * base[1] and ser >= 15, f"{what}: serial objects frames {ser:.1f}/s vs {base[1]:.1f}/s before"
    return zen, ser


def _ping_answered(rig, timeout_s: float = 2.0) -> bool:
    token = random.getrandbits(32)
    rig.pty.write(rig.frame(PING, [token]))
    return rig.pty.wait_for(lambda: rig.pongs(token), timeout_s)


def test_megabytes_of_random_bytes_are_counted_and_publishing_keeps_its_rate(rig):
    base = _baseline(rig)
    before = rig.settled_status()["counters"]["bad_serial_frames"]
    rng = random.Random(5)
    total = 0
    t0 = time.monotonic()
    while total < 3 * 2**20 or time.monotonic() - t0 < 2.0:  # 3 MiB, at least 2 s of it
        chunk = rng.randbytes(65536)
        rig.pty.write(chunk)
        total += len(chunk)
    t1 = time.monotonic()
    zen, ser = _assert_full_rate(rig, base, t0, t1, f"{total / 2**20:.0f} MiB of noise in {t1 - t0:.1f} s")
    rig.pty.write(b"\x00")  # end the last partial frame
    after = rig.settled_status()
    frames = total // 257  # zero bytes split noise into frames of ~256 bytes on average
    assert after["counters"]["bad_serial_frames"] - before >= 0.5 * frames, (before, after["counters"])
    assert after["serial"]["state"] == "connected"
    assert _ping_answered(rig), "no pong after the noise"
    print(
        f"noise {total / 2**20:.1f} MiB at {total / 2**20 / (t1 - t0):.2f} MiB/s: "
        f"{after['counters']['bad_serial_frames'] - before} bad frames counted; objects {zen:.1f}/s on Zenoh "
        f"({base[0]:.1f} before), {ser:.1f}/s on serial ({base[1]:.1f} before)"
    )


def _flood(rig, frames: list[bytes], seconds: float = 1.5) -> tuple[float, float]:
    """Write ``frames`` spread over ``seconds``; (start, end) monotonic."""
    t0 = time.monotonic()
    per = max(1, len(frames) // 30)
    for i in range(0, len(frames), per):
        rig.pty.write(b"".join(frames[i : i + per]))
        time.sleep(seconds / 30)
    return t0, time.monotonic()


def test_truncated_frames_are_each_counted_once(rig):
    base = _baseline(rig, 1.0)
    before = rig.settled_status()["counters"]["bad_serial_frames"]
    rng = random.Random(7)
    frames = []
    for i in range(600):
        full = rig.frame(PING, [rng.getrandbits(32)])
        body = full[:-1]
        frames.append(body[: rng.randrange(1, len(body))] + b"\x00")  # cut anywhere, delimiter kept
    t0, t1 = _flood(rig, frames)
    _assert_full_rate(rig, base, t0, t1, "truncated frames")
    after = rig.settled_status()
    assert after["counters"]["bad_serial_frames"] - before == len(frames), (before, after["counters"])
    assert after["serial"]["pings"] == rig.settled_status()["serial"]["pings"]
    assert _ping_answered(rig)


def test_wrong_crcs_are_counted_and_not_acted_on(rig):
    base = _baseline(rig, 1.0)
    status = rig.settled_status()
    before, pings_before = status["counters"]["bad_serial_frames"], status["serial"]["pings"]
    tokens = [random.getrandbits(32) for _ in range(500)]
    frames = []
    for token in tokens:
        body = bytes([1, PING]) + ((rig.ctrl_seq + 1) & 0xFFFF).to_bytes(2, "little") + bytes(4)
        body += msgpack.packb([token])
        crc = crc_ccitt_false_bitwise(body) ^ (1 << random.randrange(16))  # one bit off
        rig.ctrl_seq = (rig.ctrl_seq + 1) & 0xFFFF
        packet = body + crc.to_bytes(2, "little")
        frames.append(_cobs(packet) + b"\x00")
    # and a select with a bad CRC must not change the selection
    body = bytes([1, SELECT, 0, 0, 0, 0, 0, 0]) + bytes([0x91, 0x00])
    frames.append(_cobs(body + (crc_ccitt_false_bitwise(body) ^ 0x8000).to_bytes(2, "little")) + b"\x00")
    t0, t1 = _flood(rig, frames)
    _assert_full_rate(rig, base, t0, t1, "bad-CRC frames")
    after = rig.settled_status()
    assert after["counters"]["bad_serial_frames"] - before == len(frames)
    assert after["serial"]["pings"] == pings_before
    assert after["serial"]["selection"] == 3
    assert not any(rig.pongs(t) for t in tokens)


def _cobs(packet: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for byte in packet:
        if byte == 0:
            out += bytes([len(block) + 1]) + block
            block.clear()
        else:
            block.append(byte)
    return bytes(out + bytes([len(block) + 1]) + block)


def test_unknown_types_are_dropped_without_effect(rig):
    """Good CRC, wrong type (the service's own types echoed back, reserved ones): nothing answered,
    the selection unchanged, full rate. (Their count is not on the status yet: see
    tests/test_faults_pending.py.)"""
    base = _baseline(rig, 1.0)
    pings_before = rig.settled_status()["serial"]["pings"]
    frames = [rig.frame(ptype, [0]) for _ in range(40) for ptype in (0x00, 0x01, 0x02, 0x03, 0x42, 0x82, 0x84, 0xFF)]
    t0, t1 = _flood(rig, frames)
    _assert_full_rate(rig, base, t0, t1, "unknown-type frames")
    after = rig.settled_status()
    assert after["serial"]["pings"] == pings_before
    assert after["serial"]["selection"] == 3  # a [0] payload under an unknown type deselects nothing
    assert after["serial"]["state"] == "connected"
    assert _ping_answered(rig)


def test_replayed_and_out_of_order_controller_frames_are_not_acted_on(rig):
    status = rig.settled_status()
    pings_before = status["serial"]["pings"]
    token = random.getrandbits(32)
    seq = (rig.ctrl_seq + 50) & 0xFFFF
    good = spec_frame(PING, seq, 1, [token])
    rig.pty.write(good)
    assert rig.pty.wait_for(lambda: len(rig.pongs(token)) == 1, 2.0)
    replay_token = random.getrandbits(32)
    base = _baseline(rig, 1.0)
    t0 = time.monotonic()
    for k in range(100):
        rig.pty.write(good)  # the same frame again: replayed
        rig.pty.write(spec_frame(PING, (seq - 1 - k % 100) & 0xFFFF, 1, [replay_token]))  # older seq
        rig.pty.write(spec_frame(SELECT, (seq - 1 - k % 100) & 0xFFFF, 1, [0]))  # an old select: must not deselect
        time.sleep(0.005)
    t1 = time.monotonic()
    _assert_full_rate(rig, base, t0, t1, "replayed frames")
    after = rig.settled_status()
    assert len(rig.pongs(token)) == 1 and not rig.pongs(replay_token)
    assert after["serial"]["pings"] == pings_before + 1
    assert after["serial"]["selection"] == 3
    rig.ctrl_seq = (seq + 1) & 0xFFFF
    assert _ping_answered(rig)


def test_unplugged_port_reconnects_within_2s_of_its_return(rig):
    base = _baseline(rig, 1.0)
    rig.pty.unplug()
    t_unplug = time.monotonic()
    lost = rig.collector.wait_status(lambda m: m["serial"]["state"] != "connected", 4.0, since=t_unplug)
    assert lost, rig.serve.logs()
    time.sleep(1.0)
    t_gone_end = time.monotonic()
    zen = rig.collector.rate("objects", t_unplug + 0.2, t_gone_end)  # Zenoh keeps going
    assert zen >= 0.8 * base[0], f"Zenoh objects {zen:.1f}/s while unplugged vs {base[0]:.1f}/s before"
    n_before = len(rig.pty.packets())
    rig.pty.replug()
    t_back = time.monotonic()
    assert rig.pty.wait_for(lambda: len(rig.pty.packets()) > n_before, 5.0), rig.serve.logs()
    first = rig.pty.packets()[n_before]
    reconnect_s = first.arrived_s - t_back
    back = rig.collector.wait_status(lambda m: m["serial"]["state"] == "connected", 4.0, since=t_back)
    assert back and back[1]["state"] in ("ok", "degraded")
    assert _ping_answered(rig)
    print(
        f"serial reconnected {reconnect_s:.2f} s after the port returned "
        f"(status {lost[1]['serial']['state']} while gone)"
    )
    assert reconnect_s <= 2.0
    assert rig.serve.alive()
    assert os.path.islink(rig.pty.path)


def test_port_absent_at_start_then_plugged(tmp_path):
    """No device behind the configured path at start: the service serves anyway (Zenoh at its rate,
    serial ``reconnecting``) and takes the port within 2 s of its appearance."""
    port = fk.free_port()
    router = fk.router(port)
    collector = fk.Collector(router, "serialabsent")
    pty = PtyPort(tmp_path, plugged=False)
    serve = fk.Serve(tmp_path, fk.sim_settings("serialabsent", port, **{"serial.url": pty.path}))
    try:
        serve.wait_serving()
        waiting = collector.wait_status(
            lambda m: m["serial"]["state"] != "connected" and m["counters"]["frames"] > 10, 15.0
        )
        assert waiting, serve.logs()
        t0 = time.monotonic()
        time.sleep(1.0)
        zen = collector.rate("objects", t0, time.monotonic())
        pty.replug()
        t_back = time.monotonic()
        assert pty.wait_for(lambda: pty.packets(), 5.0), serve.logs()
        took = pty.packets()[0].arrived_s - t_back
        back = collector.wait_status(lambda m: m["serial"]["state"] == "connected", 4.0, since=t_back)
    finally:
        code = serve.stop()
        collector.close()
        pty.close()
        router.close()
    print(
        f"serial port absent at start ({waiting[1]['serial']['state']}): Zenoh {zen:.1f}/s meanwhile; "
        f"first frame {took:.2f} s after the device appeared"
    )
    assert zen >= 20
    assert back and took <= 2.0
    assert code == 0


# -- well-framed controller packets with fuzzed contents (hypothesis), against a model ---------------

PAYLOADS = st.recursive(
    st.one_of(
        st.integers(-(2**63), 2**64 - 1),
        st.booleans(),
        st.none(),
        st.floats(allow_nan=False),
        st.text(max_size=6),
        st.binary(max_size=6),
    ),
    lambda children: st.one_of(
        st.lists(children, max_size=3), st.dictionaries(st.text(max_size=3), children, max_size=2)
    ),
    max_leaves=4,
).filter(lambda p: len(msgpack.packb(p)) <= 200)
VALID = st.one_of(
    st.tuples(st.just(PING), st.integers(0, 2**32 - 1).map(lambda t: [t])),
    st.tuples(st.just(SELECT), st.integers(0, 255).map(lambda m: [m])),
)
PACKETS = st.tuples(
    st.sampled_from([1, 1, 1, 1, 0, 2]),  # version
    st.one_of(VALID, st.tuples(st.sampled_from([PING, SELECT, 0x80, 0x84, 0x01, 0x42]), PAYLOADS)),
    st.one_of(st.just("next"), st.just("next"), st.just("replay"), st.integers(0, 0xFFFF)),  # seq
)


def _valid_payload(ptype: int, payload) -> bool:
    top = 2**32 - 1 if ptype == PING else 255
    return (
        isinstance(payload, list)
        and len(payload) == 1
        and isinstance(payload[0], int)
        and not isinstance(payload[0], bool)
        and 0 <= payload[0] <= top
    )


@settings(
    max_examples=4,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    phases=(Phase.explicit, Phase.reuse, Phase.generate),
)  # no shrinking: an example costs seconds
@given(packets=st.lists(PACKETS, min_size=40, max_size=120))
def test_fuzzed_controller_packets_change_nothing_but_the_selection(rig, packets):
    """Good framing and CRC, fuzzed version / type / payload / seq. A model written from the spec says
    which ones count (version 1, a ping ``[u32]`` or a select ``[u8]``, a fresh seq); the service must
    answer exactly those pings, take exactly the last such select, and keep streaming."""
    status0 = rig.settled_status()
    frames, last, expected_pongs, selection = [spec_frame(PING, 0, 0, [1])], 0, [1], status0["serial"]["selection"]
    ignored_pongs = set()  # tokens of pings the model says must not be answered
    fresh_pings = 1  # the seq-0 ping that anchors the model's seq window (seq 0 is always fresh)
    seq = 0
    for version, (ptype, payload), seq_kind in packets:
        seq = (seq + 1) & 0xFFFF if seq_kind == "next" else seq if seq_kind == "replay" else seq_kind
        frames.append(spec_frame(ptype, seq, 0, payload, version=version))
        if version != 1 or ptype not in (PING, SELECT) or not _valid_payload(ptype, payload):
            continue
        ahead = (seq - last) & 0xFFFF
        if not (seq == 0 or 0 < ahead < 0x8000):  # replayed or out of order
            if ptype == PING:
                ignored_pongs.add(payload[0])
            continue
        last = seq
        if ptype == PING:
            fresh_pings += 1
            expected_pongs.append(payload[0])
        else:
            selection = payload[0] & 0x03
    n_before = len(rig.pty.packets(PONG))
    rig.pty.write(b"".join(frames))
    status = rig.settled_status()
    try:
        assert status["serial"]["state"] == "connected"
        assert status["serial"]["pings"] - status0["serial"]["pings"] == fresh_pings
        assert status["serial"]["selection"] == selection
        answered = [p.payload[0] for p in rig.pty.packets(PONG)[n_before:]]
        assert not (set(answered) & (ignored_pongs - set(expected_pongs))), (
            "a replayed or out-of-order ping was answered"
        )
        assert set(answered) <= set(expected_pongs)
        # a burst of pings overflows the bounded write queue: a missing pong must be a counted drop
        missing = len(expected_pongs) - len(answered)
        assert missing <= status["serial"]["frames_dropped"] - status0["serial"]["frames_dropped"], (
            answered,
            expected_pongs,
        )
        assert rig.serve.alive()
    finally:  # back to streaming everything, from a fresh seq window, for the next example and tests
        rig.ctrl_seq = 1
        rig.pty.write(spec_frame(SELECT, 0, 0, [3]))
        assert rig.collector.wait_status(lambda m: m["serial"]["selection"] == 3, 4.0, since=time.monotonic())
