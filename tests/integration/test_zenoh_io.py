"""ZenohOutput against real Zenoh sessions: a router on 127.0.0.1 inside the test, scouting off."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time

import msgpack
import pytest

from service.core.config import ZenohConfig, load_config
from service.io.zenoh_io import (
    ZenohOutput,
    ZenohSubscriber,
    build_zenoh_config,
    keys,
    open_session,
    pack,
    query_range,
    wait_for,
)
from tests.support.faultkit import free_port
from tests.support.zenoh_sessions import zc


class Collector:
    """A plain subscriber session (not ours) recording raw samples by key."""

    def __init__(self, endpoint: str, key: str = "ranging/**"):
        self.samples: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.session = open_session(zc("client", connect=[endpoint]))
        self.sub = self.session.declare_subscriber(key, self._on)

    def _on(self, sample):
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def by_key(self, key):
        with self.lock:
            return [msgpack.unpackb(p, raw=False) for k, p in self.samples if k == key]

    def clear(self):
        with self.lock:
            self.samples.clear()

    def close(self):
        self.session.close()


def publish_until(out: ZenohOutput, collector: Collector, key: str, timeout_s: float) -> float | None:
    """Publish objects messages every 50 ms until one arrives; seconds it took, or None."""
    start = time.monotonic()
    seq = 0
    while time.monotonic() - start < timeout_s:
        out.publish_objects({"seq": seq, "frame": seq, "stamp_ns": time.time_ns(), "objects": []})
        seq += 1
        if collector.by_key(key):
            return time.monotonic() - start
        time.sleep(0.05)
    return None


def test_keys_are_exact():
    assert keys("r7") == {
        "objects": "ranging/r7/objects",
        "sectors": "ranging/r7/sectors",
        "status": "ranging/r7/status",
        "truth": "ranging/r7/sim/truth",
        "alive": "ranging/r7/alive",
        "range": "ranging/r7/range",
        "motion_in": "ranging/r7/motion/in",
    }


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_publish_reaches_a_subscriber_as_msgpack(router, endpoint, mode):
    collector = Collector(endpoint)
    out = ZenohOutput(zc(mode, connect=[endpoint]), "r1", lambda p: {})
    try:
        objects = {
            "seq": 3,
            "frame": 12,
            "stamp_ns": 1_700_000_000_123_456_789,
            "objects": [
                {
                    "id": 1,
                    "label": "ball",
                    "distance_m": 1.25,
                    "bearing_rad": -0.1,
                    "forward_m": 1.24,
                    "lateral_m": -0.12,
                    "u": 160.5,
                    "v": 200.0,
                    "confidence": 0.9,
                    "source": "fused",
                }
            ],
        }
        assert publish_until(out, collector, "ranging/r1/objects", 5.0) is not None
        collector.clear()
        # the real messages, once the route is there; each on its exact key
        out.publish_objects(objects)
        out.publish_sectors({"seq": 3, "first_bearing_rad": -0.5, "step_rad": 0.0625, "distances_m": [None, 1.5]})
        out.publish_status({"state": "ok", "fps": 30.0})
        out.publish_truth({"seq": 3, "objects": [{"id": 1, "distance_m": 1.26}]})
        assert wait_for(lambda: collector.by_key("ranging/r1/sim/truth"), 3.0)
        assert collector.by_key("ranging/r1/objects")[-1] == objects  # (a late probe may precede it)
        assert collector.by_key("ranging/r1/sectors")[0]["distances_m"] == [None, 1.5]
        assert collector.by_key("ranging/r1/status") == [{"state": "ok", "fps": 30.0}]
        assert collector.by_key("ranging/r1/sim/truth")[0]["objects"][0]["distance_m"] == 1.26
        # publishers are declared once: the counters show every put went through them
        assert out.stats()["published"] >= 5 and out.stats()["state"] == "connected"
        # use_bin_type: bytes stay bytes, str stays str
        out.publish_status({"blob": b"\x00\x01", "text": "é"})
        assert wait_for(lambda: any("blob" in m for m in collector.by_key("ranging/r1/status")), 3.0)
        raw = [p for k, p in collector.samples if k == "ranging/r1/status"][-1]
        assert msgpack.unpackb(raw, raw=False) == {"blob": b"\x00\x01", "text": "é"}
    finally:
        out.close()
        collector.close()


def test_numpy_values_are_sent_as_plain_numbers(router, endpoint):
    import numpy as np

    collector = Collector(endpoint)
    out = ZenohOutput(zc("peer", connect=[endpoint]), "r1")
    try:
        assert publish_until(out, collector, "ranging/r1/objects", 5.0) is not None
        out.publish_status({"fps": np.float32(29.5), "n": np.int64(4), "skew": np.array([1, 2])})
        assert wait_for(lambda: collector.by_key("ranging/r1/status"), 3.0)
        assert collector.by_key("ranging/r1/status")[0] == {"fps": 29.5, "n": 4, "skew": [1, 2]}
    finally:
        out.close()
        collector.close()


def _range_handler(parameters: str) -> dict:
    """A handler as the pipeline writes it: parses u=…;v=… or roi=…, ValueError on bad input."""
    fields = dict(item.split("=", 1) for item in parameters.split(";") if "=" in item)
    if "roi" in fields:
        x0, y0, x1, y1 = (int(v) for v in fields["roi"].split(","))
        if not (0 <= x0 < x1 <= 320 and 0 <= y0 < y1 <= 240):
            raise ValueError(f"roi {fields['roi']} outside the 320x240 image")
        return {"roi": [x0, y0, x1, y1], "distance_m": 1.5}
    if "u" in fields and "v" in fields:
        u, v = float(fields["u"]), float(fields["v"])
        if not (0 <= u < 320 and 0 <= v < 240):
            raise ValueError(f"pixel ({u}, {v}) outside the 320x240 image")
        return {"u": u, "v": v, "distance_m": 2.0}
    raise ValueError(f"expected u=…;v=… or roi=x0,y0,x1,y1, got {parameters!r}")


def test_queryable_replies_and_error_replies(router, endpoint):
    seen = []

    def handler(parameters):
        seen.append(parameters)
        return _range_handler(parameters)

    out = ZenohOutput(zc("peer", connect=[endpoint]), "r1", handler)
    asker = open_session(zc("client", connect=[endpoint]))
    try:
        # the queryable's declaration travels to the router: ask until it answers
        assert wait_for(lambda: query_range(asker, "r1", "u=10;v=20", timeout_s=0.5), 5.0)
        assert query_range(asker, "r1", "u=10;v=20") == [(True, {"u": 10.0, "v": 20.0, "distance_m": 2.0})]
        assert query_range(asker, "r1", "roi=1,2,30,40") == [(True, {"roi": [1, 2, 30, 40], "distance_m": 1.5})]
        assert "u=10;v=20" in seen and "roi=1,2,30,40" in seen
        for bad in ["u=999;v=1", "roi=5,5,1,1", "nonsense", "u=abc;v=1", "roi=1,2"]:
            replies = query_range(asker, "r1", bad)
            assert len(replies) == 1 and replies[0][0] is False, bad
            assert replies[0][1]["parameters"] == bad and replies[0][1]["error"]
        stats = out.stats()
        assert stats["queries"] >= 7 and stats["query_errors"] == 5
    finally:
        asker.close()
        out.close()


def test_a_handler_bug_is_an_error_reply_not_a_dead_queryable(router, endpoint):
    calls = []

    def handler(parameters):
        calls.append(parameters)
        if parameters == "boom=1":
            raise KeyError("bug")
        return {"ok": True}

    out = ZenohOutput(zc("peer", connect=[endpoint]), "r1", handler)
    asker = open_session(zc("client", connect=[endpoint]))
    try:
        assert wait_for(lambda: query_range(asker, "r1", "x=1", timeout_s=0.5), 5.0)
        replies = query_range(asker, "r1", "boom=1")
        assert len(replies) == 1, replies  # one reply, no timeout
        ok, payload = replies[0]
        assert not ok and "KeyError" in payload["error"]
        assert query_range(asker, "r1", "x=2") == [(True, {"ok": True})]
    finally:
        asker.close()
        out.close()


def test_liveliness_token_seen_and_withdrawn(router, endpoint):
    events = []
    watcher = ZenohSubscriber(
        zc("client", connect=[endpoint]), lambda kind, robot, msg: events.append((kind, robot, msg)), robot_id="r1"
    )
    out = ZenohOutput(zc("peer", connect=[endpoint]), "r1")
    try:
        assert wait_for(lambda: ("alive", "r1", {"alive": True}) in events, 5.0)

        # and a liveliness query sees it too
        def tokens():
            replies = watcher._session.liveliness().get("ranging/*/alive", timeout=1.0)
            return [str(r.ok.key_expr) for r in replies if r.ok is not None]

        assert wait_for(lambda: tokens() == ["ranging/r1/alive"], 5.0)
        out.close()
        assert wait_for(lambda: ("alive", "r1", {"alive": False}) in events, 5.0)
    finally:
        out.close()
        watcher.close()


def test_subscriber_decodes_kinds(router, endpoint):
    events = []
    watcher = ZenohSubscriber(
        zc("client", connect=[endpoint]), lambda kind, robot, msg: events.append((kind, robot, msg))
    )
    out = ZenohOutput(zc("client", connect=[endpoint]), "r9")
    try:

        def flowing():
            out.publish_status({"state": "ok"})
            return any(k == "status" for k, _, _ in events)

        assert wait_for(flowing, 5.0, step_s=0.05)
        out.publish_truth({"seq": 1, "objects": []})
        out.publish_sectors({"seq": 1})
        assert wait_for(lambda: {"truth", "sectors"} <= {k for k, _, _ in events}, 3.0)
        assert all(robot == "r9" for kind, robot, _ in events)
        # a foreign, non-msgpack payload is counted, not fatal
        raw = open_session(zc("client", connect=[endpoint]))
        raw.put("ranging/r9/status", b"\xc1\xc1 not msgpack")
        assert wait_for(lambda: watcher.errors == 1, 3.0)
        raw.close()
    finally:
        out.close()
        watcher.close()


ROUTER_SCRIPT = textwrap.dedent(
    """
    import signal, sys, time, zenoh, json
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/delay", "0")
    s = zenoh.open(c)
    print("up", flush=True)
    signal.sigwait({signal.SIGTERM})
    """
)


def start_router_process(endpoint: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", ROUTER_SCRIPT, endpoint], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "up"
    return proc


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_router_down_at_start_then_up_then_killed_and_restarted(endpoint, mode):
    """The service outlives its router: down at start, up later, SIGKILLed, restarted."""
    t0 = time.monotonic()
    out = ZenohOutput(zc(mode, connect=[endpoint]), "r1")
    opened_in = time.monotonic() - t0
    collector = None
    proc = None
    try:
        assert opened_in < 3.0  # never blocks the service's start for long
        if mode == "client":
            assert out.stats()["state"] == "connecting"
            assert out.publish_objects({"seq": 0}) is False  # dropped and counted, not raised
            assert out.stats()["dropped"] == 1
        time.sleep(0.5)
        proc = start_router_process(endpoint)
        collector = Collector(endpoint)
        took = publish_until(out, collector, "ranging/r1/objects", 5.0)
        assert took is not None, "no message within 5 s of the router's start"
        # the router dies hard; the service keeps publishing (puts dropped, no exception)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        collector.close()
        for i in range(10):
            out.publish_objects({"seq": i})
            time.sleep(0.02)
        proc = start_router_process(endpoint)
        collector = Collector(endpoint)
        took = publish_until(out, collector, "ranging/r1/objects", 5.0)
        assert took is not None, "no message within 5 s of the router's restart"
        assert out.stats()["state"] == "connected"
    finally:
        out.close()
        if collector:
            collector.close()
        if proc and proc.poll() is None:
            proc.terminate()
            proc.wait()


def test_build_config_applies_our_keys_on_a_base_file(tmp_path):
    base = tmp_path / "z.json5"
    base.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] }, metadata: { name: "x" } }')
    conf = build_zenoh_config(
        ZenohConfig(mode="peer", multicast_scouting=False, config_file=str(base), retry_max_ms=700)
    )
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("connect/endpoints") == '["tcp/10.0.0.1:7447"]'  # empty list: the file's kept
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert '"period_max_ms":700' in conf.get_json("connect/retry").replace(" ", "")
    from service.core.errors import ConfigError

    (tmp_path / "bad.json5").write_text("{ mode: ")
    with pytest.raises(ConfigError, match="bad.json5"):
        build_zenoh_config(ZenohConfig(config_file=str(tmp_path / "bad.json5")))


def test_demo_config_is_loopback_without_multicast():
    demo = load_config(demo=True).zenoh
    assert demo.mode == "peer" and not demo.multicast_scouting
    assert all(e.startswith("tcp/127.0.0.1:") for e in demo.listen)


def test_endpoint_ports_are_checked_in_the_config_too():
    from service.core.errors import ConfigError

    with pytest.raises(ConfigError, match=r"zenoh.connect.0: must be a port within 1-65535 \(got 99999\).*\(--set"):
        load_config(None, ['zenoh.connect=["tcp/127.0.0.1:99999"]'])
    # listening on port 0 (any free port) is allowed; connecting to it is not
    assert load_config(None, ['zenoh.listen=["tcp/127.0.0.1:0"]']).zenoh.listen == ("tcp/127.0.0.1:0",)
    assert load_config(None, ['zenoh.connect=["tcp/[::1]:7447", "udp/10.0.0.1:7447#iface=eth0"]']).zenoh.connect


def test_default_listen_endpoint_is_fixed_and_a_client_does_not_listen():
    from service.core.config import DEFAULT_ZENOH_LISTEN

    assert DEFAULT_ZENOH_LISTEN == "tcp/0.0.0.0:7447"
    assert load_config().zenoh.listen == (DEFAULT_ZENOH_LISTEN,)
    peer = build_zenoh_config(load_config().zenoh)
    assert peer.get_json("listen/endpoints").replace(" ", "") in (
        '["tcp/0.0.0.0:7447"]',
        '{"peer":["tcp/0.0.0.0:7447"]}',
    )
    # a client is reached through its router: our listen endpoints are not applied, so a client
    # starts even when the default port is taken (here: a port held by a plain socket)
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        router_ep = f"tcp/127.0.0.1:{free_port()}"
        router = open_session(zc("router", listen=[router_ep]))
        try:
            out = ZenohOutput(zc("client", connect=[router_ep], listen=[busy]), "r1")
            out.close()
        finally:
            router.close()


def test_a_port_in_use_is_one_line_naming_the_port_without_rust_paths(endpoint):
    from service.core.errors import RangingError

    holder = open_session(zc("peer", listen=[endpoint]))
    port = endpoint.rsplit(":", 1)[1]
    try:
        with pytest.raises(RangingError) as caught:
            ZenohOutput(zc("peer", listen=[endpoint]), "r1")
    finally:
        holder.close()
    text = str(caught.value)
    assert text.startswith(
        f"zenoh.listen: {endpoint}: port {port} is already in use, probably by another `ranging serve`"
    )
    assert ".rs" not in text and ".cargo" not in text and "\n" not in text


def test_close_while_another_thread_publishes(router, endpoint):
    """SIGTERM path: the pipeline thread may still publish while close() runs; nothing raises."""
    out = ZenohOutput(zc("peer", connect=[endpoint]), "r1")
    errors = []
    results = []

    done = threading.Event()

    def publisher():
        try:
            i = 0
            while not done.is_set():
                results.append(out.publish_objects({"seq": i, "objects": []}))
                i += 1
        except Exception as exc:  # noqa: BLE001 - the test reports any exception
            errors.append(exc)

    thread = threading.Thread(target=publisher)
    thread.start()
    time.sleep(0.02)
    t0 = time.monotonic()
    out.close()
    closed_in = time.monotonic() - t0
    time.sleep(0.05)
    done.set()
    thread.join(10)
    assert errors == [] and closed_in < 2.0
    assert results and results[-1] is False  # after close: dropped, not raised
    assert out.stats()["state"] == "closed"
    out.close()  # idempotent


def test_publish_pair_sends_what_the_three_publishes_send(router, endpoint):
    """`ZenohOutput.publish_pair` (the daemon's per-pair call): on each key the payload bytes of
    `pack` of its message, in the order objects, sectors, sim/truth, a None one left out; the same
    counters as three `publish_*` calls."""
    import numpy as np

    collector = Collector(endpoint)
    out = ZenohOutput(zc("peer", connect=[endpoint]), "r1", lambda p: {})
    try:
        assert publish_until(out, collector, "ranging/r1/objects", 5.0) is not None
        time.sleep(0.2)  # a late probe
        collector.clear()
        before = out.stats()["published"]
        pairs = []
        for seq in range(40):
            objects = {"seq": seq, "frame": seq, "stamp_ns": 17 + seq, "objects": [{"id": seq, "u": np.float32(seq)}]}
            sectors = None if seq % 3 == 0 else {"seq": seq, "distances_m": [None, float("inf"), -float("inf"), 1.5]}
            truth = None if seq % 4 == 1 else {"seq": seq, "objects": [{"id": 1, "distance_m": 1.26 + seq}]}
            pairs.append((objects, sectors, truth))
            assert out.publish_pair(objects, sectors, truth) == 1 + (sectors is not None) + (truth is not None)
        expected = [
            (f"ranging/r1/{key}", pack(message))
            for triple in pairs
            for key, message in zip(("objects", "sectors", "sim/truth"), triple)
            if message is not None
        ]
        assert wait_for(lambda: len(collector.samples) >= len(expected), 5.0)
        with collector.lock:
            got = list(collector.samples)
        assert got == expected  # bytes, keys and order
        assert out.stats()["published"] == before + len(expected)
    finally:
        out.close()
        collector.close()
