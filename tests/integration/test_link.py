"""SerialLink over real pseudo-terminals (and loop://), its output decoded by a decoder
written from the spec (tests/oracles/link_spec_decoder.py), not by firmware_link.framing."""

from __future__ import annotations

import time

import pytest

from firmware_link import framing as fr
from firmware_link.link import SerialLink, line_load
from service.core.errors import LinkError
from tests.oracles.link_spec_decoder import spec_frame
from tests.support.link_pty import PtyPort

WIDEST_OBJECTS = [[65535 - k, 255, 65000 + k, -18000 + k, 100] for k in range(4)]


@pytest.fixture
def port(tmp_path):
    p = PtyPort(tmp_path)
    yield p
    p.close()


@pytest.fixture
def link_on(port):
    links = []

    def make(**options):
        states = []
        link = SerialLink(port.path, on_state_change=states.append, **options)
        link.states = states
        link.start()
        links.append(link)
        return link

    yield make
    for link in links:
        link.close()


def _seqs(packets):
    return [p.seq for p in packets]


def test_30_objects_frames_per_second_at_115200(tmp_path):
    """30 objects frames/s of 4 objects + 30 sector scans/s + 1 Hz heartbeat for 2.1 s, the
    pty drained at 115200 baud's 11520 bytes/s: everything arrives and nothing backs up."""
    port = PtyPort(tmp_path, drain_bytes_per_s=115200 / 10)
    link = SerialLink(port.path)
    link.start()
    try:
        _stream_at_30_fps(port, link)
    finally:
        link.close()
        port.close()


def test_rate_check_detects_an_overloaded_line(tmp_path):
    """Negative control for the test above: 60 frames/s of 250 bytes (15 kB/s) is more than
    115200 baud carries, and the paced pty shows the backlog growing."""
    port = PtyPort(tmp_path, drain_bytes_per_s=115200 / 10)
    link = SerialLink(port.path, queue_frames=64)
    link.start()
    try:
        big = [[65535 - k, 255, 60000 + k, -18000 + k, 100] for k in range(18)]  # 247-byte frames
        start = time.monotonic()
        for k in range(40):
            link.send_objects(big, k)
            time.sleep(max(0.0, start + (k + 1) / 60 - time.monotonic()))
        assert port.wait_for(lambda: len(port.packets()) == 40, 3.0)
        lags = [p.arrived_s - (start + p.t_ms / 60) for p in port.packets()]
        assert lags[-1] > 0.1 and lags[-1] > 3 * lags[0], lags
    finally:
        link.close()
        port.close()


def _stream_at_30_fps(port, link):
    period, duration = 1 / 30, 2.1
    start = time.monotonic()
    longest_call = 0.0
    n_objects = n_heartbeats = 0
    sectors = [812, 950, 4100, 65535] * 4  # every value 3 bytes: the widest 16-sector frame
    while (now := time.monotonic()) < start + duration:
        t_ms = int((now - start) * 1000) + 10_000
        t0 = time.perf_counter()
        if now >= start + n_heartbeats:  # the caller's 1 Hz heartbeat
            link.send_heartbeat(fr.STATE_OK, 300, fr.HEALTH_SIMULATED, 10_000 + 1000 * n_heartbeats)
            n_heartbeats += 1
        link.send_objects(WIDEST_OBJECTS, t_ms)
        link.send_sectors(-3000, 400, sectors, t_ms)
        longest_call = max(longest_call, time.perf_counter() - t0)
        n_objects += 1
        time.sleep(max(0.0, start + n_objects * period - time.monotonic()))
    total = n_objects * 2 + n_heartbeats
    assert port.wait_for(lambda: len(port.packets()) >= total, 2.0)
    elapsed = time.monotonic() - start

    packets = port.packets()
    assert port.decoder.bad == 0
    seqs = _seqs(packets)
    assert seqs == list(range(seqs[0], seqs[0] + total)), "seq increases by one: nothing lost"
    objects = port.packets(fr.TYPE_OBJECTS)
    assert len(objects) == n_objects >= 60
    assert all(o.payload == sorted(WIDEST_OBJECTS, key=lambda o: o[2]) for o in objects)
    # keeping up: the lag from send to arrival does not grow over the run
    lags = [o.arrived_s - (start + (o.t_ms - 10_000) / 1000) for o in objects]
    assert max(lags[-10:]) < 0.1 and max(lags) < 0.25, f"lag grew to {max(lags):.3f} s"
    beats = port.packets(fr.TYPE_HEARTBEAT)
    assert len(beats) == n_heartbeats == 3
    assert [b.t_ms - beats[0].t_ms for b in beats] == [0, 1000, 2000]
    arrivals = [b.arrived_s - beats[0].arrived_s for b in beats]
    assert arrivals[1] == pytest.approx(1.0, abs=0.25) and arrivals[2] == pytest.approx(2.0, abs=0.25)
    stats = link.stats()
    assert stats["frames_dropped"] == 0 and stats["frames_sent"] == total
    assert longest_call < 0.05, "send_* must not block the pipeline"

    # the line budget at 115200 baud 8N1: 11520 bytes/s
    objects_frame = len(fr.encode_frame(1, 0, 0, fr.pack_objects(WIDEST_OBJECTS)))
    sectors_frame = len(fr.encode_frame(3, 0, 0, fr.pack_sectors(-3000, 400, sectors)))
    assert objects_frame == 65 and sectors_frame == 70
    assert line_load(30, objects_frame, 115200) < 0.2
    measured = port.bytes_read / elapsed
    assert measured < 0.5 * 115200 / 10
    print(
        f"objects frame {objects_frame} B, sectors frame {sectors_frame} B; "
        f"measured {measured:.0f} B/s of 11520 B/s at 115200 baud ({measured / 11520:.0%}), "
        f"lag median {sorted(lags)[len(lags) // 2] * 1000:.1f} ms, max {max(lags) * 1000:.1f} ms"
    )


def test_a_pair_goes_out_from_the_callers_thread_in_one_write(port, link_on):
    """On a posix port the caller writes what the port takes at once: the frame is sent when
    ``send_*`` returns (no writer thread woken); in a `batch` the pair's frames wait for its end,
    then go out together, in order."""
    link = link_on()
    assert port.wait_for(lambda: link.state == "connected", 2.0)
    before = link.stats()["frames_sent"]
    link.send_heartbeat(fr.STATE_OK, 300, 0, 1)
    assert link.stats()["frames_sent"] == before + 1 and link.stats()["queue_depth"] == 0
    for k in range(20):
        with link.batch():
            link.send_objects(WIDEST_OBJECTS, 100 + k)
            link.send_sectors(-3000, 400, [1000 + k] * 16, 100 + k)
            inside = link.stats()
            assert inside["queue_depth"] == 2 and inside["frames_sent"] == before + 1 + 2 * k
        assert link.stats()["frames_sent"] == before + 3 + 2 * k and link.stats()["queue_depth"] == 0
    assert port.wait_for(lambda: len(port.packets()) == 41, 2.0)
    packets = port.packets()
    assert port.decoder.bad == 0
    assert [p.type for p in packets[1:]] == [fr.TYPE_OBJECTS, fr.TYPE_SECTORS] * 20
    assert _seqs(packets) == sorted(_seqs(packets)) and packets[-1].t_ms == 119
    assert packets[-1].payload[2] == [1019] * 16


def test_ping_gets_pong_with_the_token(port, link_on):
    link = link_on()
    link.send_heartbeat(fr.STATE_OK, 300, 0, 1)
    for seq, token in [(1, 7), (2, 0xDEADBEEF), (3, 0)]:
        sent = time.monotonic()
        port.write(spec_frame(fr.TYPE_PING, seq, 1000 * seq, [token]))
        assert port.wait_for(lambda: len(port.packets(fr.TYPE_PONG)) == seq, 2.0)
        pong = port.packets(fr.TYPE_PONG)[-1]
        assert pong.payload == [token]
        assert pong.arrived_s - sent < 0.5
    seqs = _seqs(port.packets())
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "pongs share the service's counter"
    assert link.stats()["pings"] == 3


def test_select_chooses_the_streams(port, link_on):
    link = link_on()
    assert link.selection == fr.SELECT_ALL

    def burst(t_ms):
        link.send_objects([[1, 1, 900, 0, 80]], t_ms)
        link.send_sectors(-3000, 400, [900] * 16, t_ms)
        link.send_heartbeat(fr.STATE_OK, 300, 0, t_ms)

    def types_after(t_ms):
        assert port.wait_for(lambda: any(p.t_ms == t_ms and p.type == fr.TYPE_HEARTBEAT for p in port.packets()), 2.0)
        return sorted(p.type for p in port.packets() if p.t_ms == t_ms)

    for seq, (mask, expect) in enumerate(
        [(fr.SELECT_SECTORS, [2, 3]), (0, [2]), (fr.SELECT_OBJECTS, [1, 2]), (0xFF, [1, 2, 3])], start=1
    ):
        port.write(spec_frame(fr.TYPE_SELECT, seq, 0, [mask]))
        assert port.wait_for(lambda: link.stats()["selects"] == seq, 2.0)
        assert link.selection == mask & fr.SELECT_ALL  # reserved bits ignored
        burst(100 * seq)
        assert types_after(100 * seq) == expect
    assert link.stats()["frames_suppressed"] == 4  # 1 + 2 + 1 + 0


def test_loop_url(tmp_path):
    """loop:// (no exclusive lock there): the link reads its own frames back; as service frames
    they are an unknown type for the service's decoder: counted, not bad, not crashing."""
    link = SerialLink("loop://")
    link.start()
    try:
        for k in range(5):
            link.send_heartbeat(fr.STATE_OK, 300, 0, k)
            link.send_objects([[1, 1, 1000, 0, 50]], k)
            time.sleep(1 / 30)  # the pipeline's pace (a burst beyond the queue would drop)
        assert PtyPort.wait_for(None, lambda: link.stats()["unknown_frames"] == 10, 2.0)
        stats = link.stats()
        assert stats["state"] == "connected" and stats["frames_sent"] == 10
        assert stats["bad_frames"] == 0 and stats["exclusive"] is False
    finally:
        link.close()
    assert link.stats()["state"] == "disconnected"


def test_write_queue_drops_oldest_when_the_port_is_slower(tmp_path):
    port = PtyPort(tmp_path, reading=False)  # nobody drains the pty: writes block
    link = SerialLink(port.path, queue_frames=8)
    link.start()
    try:
        big = [[k, 1, 1000 + k, 0, 50] for k in range(18)]  # ~250-byte frames
        n, longest = 3000, 0.0
        for k in range(n):
            t0 = time.perf_counter()
            link.send_objects(big, k)
            longest = max(longest, time.perf_counter() - t0)
        assert longest < 0.05, "a blocked port must not block the caller"
        stats = link.stats()
        assert stats["frames_dropped"] > 0 and stats["queue_depth"] == 8
        port.resume_reading()
        assert port.wait_for(lambda: link.stats()["queue_depth"] == 0, 3.0)
        assert port.wait_for(lambda: len(port.packets()) == link.stats()["frames_sent"], 3.0)
        stats = link.stats()
        assert stats["frames_sent"] + stats["frames_dropped"] == n
        packets = port.packets()
        assert port.decoder.bad == 0
        seqs = _seqs(packets)
        assert seqs == sorted(seqs)
        assert seqs[-1] == n - 1 and packets[-1].t_ms == n - 1, "the newest frame survives"
        assert len(packets) < n
    finally:
        link.close()
        port.close()


def test_reconnects_within_2_s_of_the_port_returning(port, link_on):
    link = link_on()
    link.send_heartbeat(fr.STATE_OK, 300, 0, 1)
    assert port.wait_for(lambda: len(port.packets()) == 1)
    port.unplug()
    assert port.wait_for(lambda: link.state == "reconnecting", 2.0)
    link.send_heartbeat(fr.STATE_OK, 300, 0, 2)  # nowhere to go: discarded, not queued
    time.sleep(1.2)  # long enough for the backoff to reach its cap
    port.replug()
    back = time.monotonic()
    assert port.wait_for(lambda: link.state == "connected", 2.0)
    took = time.monotonic() - back
    assert took < 2.0
    link.send_heartbeat(fr.STATE_OK, 300, 0, 3)
    assert port.wait_for(lambda: [p.t_ms for p in port.packets()] == [1, 3], 2.0)
    stats = link.stats()
    assert stats["reconnects"] == 1 and stats["frames_discarded"] >= 1
    assert link.states == ["connected", "reconnecting", "connected"]
    print(f"reconnected {took:.2f} s after the port returned")


def test_port_missing_at_start_then_appears(tmp_path):
    port = PtyPort(tmp_path, plugged=False)
    link = SerialLink(port.path)
    try:
        link.start()  # no error: an absent device is a state, not a crash
        assert link.state == "reconnecting"
        link.send_heartbeat(fr.STATE_STARTING, 0, 0, 1)
        time.sleep(0.3)
        port.replug()
        assert port.wait_for(lambda: link.state == "connected", 2.0)
        link.send_heartbeat(fr.STATE_OK, 300, 0, 2)
        assert port.wait_for(lambda: [p.t_ms for p in port.packets()] == [2], 2.0)
        assert link.stats()["reconnects"] == 0  # the first connection is not a reconnect
    finally:
        link.close()
        port.close()


def test_exclusive_second_open_refused_while_first_holds_the_port(port, link_on):
    first = link_on()
    assert first.stats()["exclusive"] is True
    second = SerialLink(port.path)
    try:
        second.start()
        assert second.state == "reconnecting"
        assert "lock" in (second.stats()["last_error"] or "").lower()
    finally:
        second.close()


def test_bad_arguments():
    with pytest.raises(LinkError, match="nosuchproto"):
        SerialLink("nosuchproto://x").start()
    with pytest.raises(ValueError, match="queue_frames"):
        SerialLink("loop://", queue_frames=0)
    with pytest.raises(ValueError, match="baud"):
        SerialLink("loop://", baud=0)
    link = SerialLink("loop://")
    link.start()
    with pytest.raises(ValueError, match="confidence_pct"):
        link.send_objects([[1, 1, 1000, 0, 150]], 0)
    link.close()
    link.close()  # idempotent
    link.send_heartbeat(fr.STATE_OK, 300, 0, 0)  # after close: discarded, no error
    assert link.stats()["frames_discarded"] == 1


def test_close_returns_while_a_write_is_blocked(tmp_path):
    port = PtyPort(tmp_path, reading=False)
    link = SerialLink(port.path)
    link.start()
    try:
        big = [[65535 - k, 255, 60000 + k, -18000 + k, 100] for k in range(18)]
        for k in range(2000):  # far more than the pty holds: the writer is stuck in write()
            link.send_objects(big, k)
        assert link.stats()["queue_depth"] == 8
        t0 = time.monotonic()
        link.close()
        assert time.monotonic() - t0 < 1.0
        assert link.state == "disconnected"
    finally:
        port.close()


def test_send_pair_sends_what_a_batch_of_send_objects_and_send_sectors_does(tmp_path):
    """`SerialLink.send_pair` (the daemon's per-pair call) against `batch` + `send_objects` +
    `send_sectors` on a second pty: the same packets (types, seqs, stamps, payloads) and counters,
    with both streams, with either deselected by the controller, without a scan, and with a scan
    that cannot be packed (the objects frame still sent, the ValueError raised)."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    ports = [PtyPort(tmp_path / "a"), PtyPort(tmp_path / "b")]
    links = [SerialLink(p.path) for p in ports]
    try:
        for link, port in zip(links, ports):
            link.start()
            assert port.wait_for(lambda: link.state == "connected", 2.0)

        def by_batch(link, objects, sectors, t_ms):
            with link.batch():
                link.send_objects(objects, t_ms)
                if sectors is not None:
                    link.send_sectors(*sectors, t_ms)

        sends = (by_batch, lambda link, *args: link.send_pair(*args))
        k = 0
        for seq, mask in enumerate((fr.SELECT_ALL, fr.SELECT_SECTORS, fr.SELECT_OBJECTS, 0, fr.SELECT_ALL), start=1):
            for port in ports:
                port.write(spec_frame(fr.TYPE_SELECT, seq, 0, [mask]))
            assert all(port.wait_for(lambda: link.stats()["selects"] == seq, 2.0) for link, port in zip(links, ports))
            for case in range(6):
                k += 1
                objects = [[k % 5, 1, 900 + 37 * k, -17000 + 911 * k, 80], [7, 254, 65535, 12, 100, 3, -5]][: case % 3]
                sectors = None if case == 4 else (-3000, 400, [k, 0, 1, 65535, 70000] * 3)
                if case == 5:
                    sectors = (-3000, 400, [1000] * (fr.MAX_SECTORS + 1))  # too many: ValueError
                for link, send in zip(links, sends):
                    if case == 5 and mask & fr.SELECT_SECTORS:
                        with pytest.raises(ValueError, match="sectors"):
                            send(link, objects, sectors, 1000 + k)
                    else:
                        send(link, objects, sectors, 1000 + k)
                time.sleep(0.005)
        for link, port in zip(links, ports):
            link.send_heartbeat(fr.STATE_OK, 300, 0, 99999)  # the last frame: everything before it is in
            assert port.wait_for(lambda: any(p.t_ms == 99999 for p in port.packets()), 2.0)
        packets = [[(p.type, p.seq, p.t_ms, p.payload) for p in port.packets()] for port in ports]
        assert packets[0] == packets[1] and len(packets[0]) == 31
        assert all(port.decoder.bad == 0 for port in ports)
        keys = ("frames_sent", "bytes_sent", "frames_suppressed", "frames_dropped", "frames_discarded")
        stats = [{key: link.stats()[key] for key in keys} for link in links]
        assert stats[0] == stats[1] and stats[0]["frames_suppressed"] > 0
    finally:
        for link, port in zip(links, ports):
            link.close()
            port.close()
