"""The Foxglove live view through a plain WebSocket client speaking the Foxglove protocol.

The client (RFC 6455 over a socket, subprotocol ``foxglove.sdk.v1``) and the protobuf decoder
(driven by the FileDescriptorSet the server advertises) are written here from the specifications:
nothing of the project's encoder or of its MCAP reader is reused.
"""

from __future__ import annotations

import base64
import json
import math
import os
import socket
import struct
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.core.errors import ConfigError
from service.core.model import ObjectEstimate
from service.fusion.sectors import SectorScan
from service.io.foxglove_view import FoxgloveView, parse_listen
from service.wire import foxglove as fm

ROOT = Path(__file__).resolve().parents[2]
W, H = 320, 240

# -- protobuf from its descriptor (descriptor.proto's own field numbers) -------------------------


def _varint(buf, pos):
    value = shift = 0
    while True:
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _raw_fields(buf):
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos : pos + 8], pos + 8
        elif wire == 5:
            value, pos = buf[pos : pos + 4], pos + 4
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + size], pos + size
        else:
            raise AssertionError(f"wire type {wire}")
        yield number, wire, value


def message_types(descriptor_set: bytes) -> dict[str, list[dict]]:
    """Full message name → fields (name, number, type, type_name, repeated) of a FileDescriptorSet."""
    types = {}

    def message(buf, scope):
        name, fields, nested = "", [], []
        for number, _, value in _raw_fields(buf):
            if number == 1:
                name = value.decode()
            elif number == 2:  # FieldDescriptorProto: name 1, number 3, label 4, type 5, type_name 6
                f = {n: v for n, _, v in _raw_fields(value)}
                fields.append(
                    {
                        "name": f[1].decode(),
                        "number": f[3],
                        "repeated": f.get(4) == 3,
                        "type": f[5],
                        "type_name": f.get(6, b"").decode().lstrip("."),
                    }
                )
            elif number == 3:
                nested.append(value)
        full = f"{scope}.{name}" if scope else name
        types[full] = fields
        for n in nested:
            message(n, full)

    for number, _, file in _raw_fields(descriptor_set):
        assert number == 1
        package = next((v.decode() for n, _, v in _raw_fields(file) if n == 2), "")
        for n, _, value in _raw_fields(file):
            if n == 4:
                message(value, package)
    return types


_FIXED = {1: "<d", 2: "<f", 6: "<Q", 7: "<I", 15: "<i", 16: "<q"}


def _scalar(kind, value):
    if kind in _FIXED:
        return struct.unpack(_FIXED[kind], value)[0]
    if kind == 8:
        return bool(value)
    if kind in (3, 5):  # int64, int32: two's complement
        return value - (1 << 64) if value >= 1 << 63 else value
    if kind in (17, 18):
        return (value >> 1) ^ -(value & 1)
    return value


def decode(types, name, buf) -> dict:
    """A protobuf message as a dict (repeated fields as lists, messages as dicts)."""
    fields = {f["number"]: f for f in types[name]}
    out = {f["name"]: [] for f in types[name] if f["repeated"]}
    for number, wire, value in _raw_fields(buf):
        f = fields.get(number)
        if f is None:
            continue
        kind = f["type"]
        if kind == 11:
            item = decode(types, f["type_name"], value)
        elif kind == 9:
            item = value.decode()
        elif kind == 12:
            item = bytes(value)
        elif wire == 2:  # packed scalars
            size = struct.calcsize(_FIXED[kind]) if kind in _FIXED else None
            items = []
            if size:
                items = [_scalar(kind, value[i : i + size]) for i in range(0, len(value), size)]
            else:
                pos = 0
                while pos < len(value):
                    v, pos = _varint(value, pos)
                    items.append(_scalar(kind, v))
            out[f["name"]].extend(items)
            continue
        else:
            item = _scalar(kind, value)
        if f["repeated"]:
            out[f["name"]].append(item)
        else:
            out[f["name"]] = item
    return out


# -- a WebSocket client (RFC 6455) speaking the Foxglove protocol -------------------------------


class FoxgloveClient:
    """Connects, reads serverInfo and advertise, subscribes, and returns messageData frames."""

    def __init__(self, port: int, subprotocol: str = "foxglove.sdk.v1"):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocol}\r\n\r\n"
        )
        self.sock.sendall(request.encode())
        self.buf = bytearray()
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(4096)
        end = self.buf.index(b"\r\n\r\n")
        head = bytes(self.buf[:end]).decode()
        del self.buf[: end + 4]
        assert head.startswith("HTTP/1.1 101"), head
        assert f"sec-websocket-protocol: {subprotocol}" in head.lower()
        self.channels: dict[str, dict] = {}
        self.server_info = None

    def _exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            data = self.sock.recv(1 << 16)
            if not data:
                raise EOFError("server closed")
            self.buf += data
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out

    def _send(self, opcode: int, data: bytes) -> None:
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x80 | opcode])
        head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self.sock.sendall(head + mask + masked)

    def frame(self) -> tuple[int, bytes]:
        """One whole message (opcode 1 text or 2 binary); pings answered, fragments joined."""
        parts, first_op = [], None
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            payload = self._exact(n)
            opcode = b0 & 0x0F
            if opcode == 9:
                self._send(10, payload)
                continue
            if opcode == 8:
                raise EOFError("close frame")
            if opcode:
                first_op = opcode
            parts.append(payload)
            if b0 & 0x80:
                return first_op, b"".join(parts)

    def handshake(self) -> None:
        """Read until serverInfo and the advertise of at least one channel arrived."""
        while self.server_info is None or not self.channels:
            opcode, data = self.frame()
            if opcode == 1:
                self._on_text(json.loads(data))

    def _on_text(self, message: dict) -> None:
        if message["op"] == "serverInfo":
            self.server_info = message
        elif message["op"] == "advertise":
            for channel in message["channels"]:
                self.channels[channel["topic"]] = channel

    def subscribe(self, topic: str, subscription_id: int) -> None:
        channel_id = self.channels[topic]["id"]
        text = json.dumps({"op": "subscribe", "subscriptions": [{"id": subscription_id, "channelId": channel_id}]})
        self._send(1, text.encode())

    def message(self) -> tuple[int, int, bytes]:
        """The next messageData: (subscription id, log time ns, payload)."""
        while True:
            opcode, data = self.frame()
            if opcode == 1:
                self._on_text(json.loads(data))
            elif data[0] == 0x01:
                sub, log_time = struct.unpack_from("<IQ", data, 1)
                return sub, log_time, data[13:]

    def types(self, topic: str) -> dict:
        channel = self.channels[topic]
        assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
        return message_types(base64.b64decode(channel["schema"]))

    def close(self) -> None:
        try:
            self._send(8, struct.pack(">H", 1000))  # a clean close (status 1000)
        except OSError:
            pass
        self.sock.close()


def _until(predicate, timeout_s=3.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def _image(k: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return np.dstack([(xx + 3 * k) % 256, (yy * 2) % 256, ((xx + yy) // 2 + k) % 256]).astype(np.uint8)


@pytest.fixture
def view():
    v = FoxgloveView("robot1", "127.0.0.1:0")
    yield v
    v.close()


def test_five_channels_advertised_and_the_left_view_decodes_at_15_fps_or_more(view):
    client = FoxgloveClient(view.port)
    try:
        client.handshake()
        expected = {
            "/robot1/left": "foxglove.CompressedImage",
            "/robot1/disparity": "foxglove.CompressedImage",
            "/robot1/scan": "foxglove.LaserScan",
            "/robot1/objects": "foxglove.SceneUpdate",
            "/robot1/status": "ranging.Status",
        }
        assert {t: c["schemaName"] for t, c in client.channels.items()} == expected
        assert client.channels["/robot1/status"]["encoding"] == "json"
        types = client.types("/robot1/left")
        client.subscribe("/robot1/left", 7)
        assert _until(lambda: view.subscribed("left"))
        stop = threading.Event()
        stamps = []

        def publish():  # 30 fps, as the daemon
            k = 0
            next_t = time.monotonic()
            while not stop.is_set():
                stamp = 1_700_000_000_000_000_000 + k * 33_333_333
                stamps.append(stamp)
                view.publish_frame(_image(k), lambda: fm.disparity_image(np.zeros((H, W), np.float32)), stamp)
                k += 1
                next_t += 1 / 30
                time.sleep(max(0.0, next_t - time.monotonic()))

        thread = threading.Thread(target=publish, daemon=True)
        t0 = time.monotonic()
        thread.start()
        received = []
        while time.monotonic() - t0 < 2.0:
            received.append(client.message())
        elapsed = time.monotonic() - t0
        stop.set()
        thread.join()
        fps = len(received) / elapsed
        assert fps >= 15, f"{fps:.1f} fps"
        for sub, log_time, payload in received:
            assert sub == 7 and log_time in stamps
            msg = decode(types, "foxglove.CompressedImage", payload)
            assert msg["format"] == "jpeg" and msg["frame_id"] == "left_camera"
            ts = msg["timestamp"]
            assert ts.get("seconds", 0) * 1_000_000_000 + ts.get("nanos", 0) == log_time
            image = cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_UNCHANGED)
            assert image.shape == (H, W, 3)
        k = stamps.index(received[-1][1])
        assert np.abs(image.astype(int) - _image(k)).mean() < 3  # the published frame, up to JPEG
        assert view.stats()["encoded"]["disparity"] == 0  # no one subscribed to it
    finally:
        client.close()
    assert _until(lambda: not view.subscribed("left"))  # a client gone unsubscribes


@pytest.mark.parametrize("disparity_format", ["jpeg", "png"])
def test_a_subscribed_disparity_shows_unknown_black_and_too_close_magenta(disparity_format):
    d = np.full((H, W), 32.0, np.float32)
    d[:, : W // 2] = np.nan
    d[: H // 2, W // 2 :] = np.inf
    with FoxgloveView("robot1", "127.0.0.1:0", disparity_format=disparity_format) as view:
        client = FoxgloveClient(view.port)
        try:
            client.handshake()
            client.subscribe("/robot1/disparity", 3)
            assert _until(lambda: view.subscribed("disparity"))
            view.publish_frame(np.zeros((H, W, 3), np.uint8), lambda: fm.disparity_image(d, 64), 42)
            sub, log_time, payload = client.message()
        finally:
            client.close()
        assert view.stats()["encoded"] == {"left": 0, "disparity": 1}
    msg = decode(client.types("/robot1/disparity"), "foxglove.CompressedImage", payload)
    assert (sub, log_time, msg["format"]) == (3, 42, disparity_format)
    image = cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_COLOR).astype(int)
    tol = 0 if disparity_format == "png" else 12
    inner = (slice(8, H // 2 - 8), slice(8, W // 2 - 8))
    assert np.abs(image[inner] - fm.INVALID_BGR).max() <= tol
    inner = (slice(8, H // 2 - 8), slice(W // 2 + 8, W - 8))
    assert np.abs(image[inner] - fm.TOO_CLOSE_BGR).max() <= tol
    turbo = cv2.applyColorMap(np.array([[128]], np.uint8), cv2.COLORMAP_TURBO)[0, 0]
    assert np.abs(image[H // 2 + 8 : H - 8, W // 2 + 8 : W - 8] - turbo).max() <= tol


def test_without_a_client_nothing_is_built_or_encoded(view, monkeypatch):
    encodes = []
    real = cv2.imencode
    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: encodes.append(1) or real(*a, **k))
    built = []

    def lazy(value):
        return lambda: built.append(1) or value

    stamp = 1_700_000_000_000_000_000
    for k in range(50):
        view.publish_frame(_image(k), lazy(_image(k)), stamp + k)
        view.publish_scan(lazy(None), stamp + k)
        view.publish_objects(lazy(None), stamp + k)
        view.publish_status(lazy({"state": "ok"}), stamp + k)
    assert encodes == [] and built == []
    stats = view.stats()
    assert stats["encoded"] == {"left": 0, "disparity": 0}
    assert set(stats["published"].values()) == {0} and not any(stats["subscribed"].values())


def test_scan_objects_and_status_decode_with_the_advertised_schemas(view):
    client = FoxgloveClient(view.port)
    try:
        client.handshake()
        for i, name in enumerate(("scan", "objects", "status")):
            client.subscribe(f"/robot1/{name}", 10 + i)
        assert _until(lambda: all(view.subscribed(n) for n in ("scan", "objects", "status")))
        stamp = 1_700_000_001_250_000_000
        scan = SectorScan(-0.5, 0.25, np.array([100.0, np.nan, -np.inf, 250.0, 80.0]))
        obj = ObjectEstimate(3, "ball", 1.2345, 0.1, 1.2, 0.3, 160.0, 120.0, 0.9, "fused")
        view.publish_scan(lambda: fm.laser_scan(scan, stamp_ns=stamp, frame_id="base_link"), stamp)
        view.publish_objects(fm.scene_update([obj], stamp_ns=stamp, frame_id="base_link"), stamp)
        view.publish_status({"stamp_ns": stamp, "state": "ok", "fps": math.nan, "n": np.int64(4)})
        got = {}
        while len(got) < 3:
            sub, log_time, payload = client.message()
            got[sub] = (log_time, payload)
        assert {t for t, _ in got.values()} == {stamp}
        laser = decode(client.types("/robot1/scan"), "foxglove.LaserScan", got[10][1])
        # REP 103: counter-clockwise angles, sector bearings (positive right) negated, in increasing order
        assert laser["start_angle"] == pytest.approx(-0.5) and laser["end_angle"] == pytest.approx(0.5)
        r = laser["ranges"]
        assert r[0] == pytest.approx(0.8) and r[1] == pytest.approx(2.5) and r[2] == -math.inf
        assert math.isnan(r[3]) and r[4] == pytest.approx(1.0) and laser["frame_id"] == "base_link"
        update = decode(client.types("/robot1/objects"), "foxglove.SceneUpdate", got[11][1])
        assert update["deletions"][0].get("type") == 1  # ALL: objects no longer seen disappear
        (entity,) = update["entities"]
        assert entity["id"] == "3" and entity["frame_id"] == "base_link"
        assert entity["texts"][0]["text"] == "ball 1.23 m"
        position = entity["spheres"][0]["pose"]["position"]
        assert position["x"] == pytest.approx(1.2) and position["y"] == pytest.approx(-0.3)
        assert json.loads(got[12][1]) == {"stamp_ns": stamp, "state": "ok", "fps": None, "n": 4}
    finally:
        client.close()


def test_disparity_colours_mark_unknown_black_and_too_close_magenta():
    d = np.full((4, 5), np.nan, np.float32)
    d[0, 0], d[1, 1], d[2, 2], d[3, 3] = np.inf, 0.0, 32.0, 80.0
    before = d.copy()
    image = fm.disparity_image(d, max_disparity=64)
    assert image.shape == (4, 5, 3) and image.dtype == np.uint8
    assert tuple(image[0, 0]) == fm.TOO_CLOSE_BGR and tuple(image[0, 1]) == fm.INVALID_BGR
    turbo = cv2.applyColorMap(np.array([[0, 128, 255]], np.uint8), cv2.COLORMAP_TURBO)[0]
    assert (image[1, 1] == turbo[0]).all() and (image[2, 2] == turbo[1]).all() and (image[3, 3] == turbo[2]).all()
    assert np.array_equal(d, before, equal_nan=True)  # the input is left alone


def test_object_labels():
    obj = ObjectEstimate(1, "ball", 0.3049, 0.0, 0.3, 0.0, 1.0, 1.0, 0.5, "stereo", too_close=True)
    assert fm.object_label(obj) == "ball <0.30 m"
    assert fm.object_label({"label": "box", "distance_m": 2.0}) == "box 2.00 m"


def test_the_layout_file_is_the_layout_of_robot1():
    text = (ROOT / "deploy" / "foxglove" / "ranging-layout.json").read_text()
    data = json.loads(text)
    assert data == fm.layout("robot1")
    config = data["configById"]
    assert config["Image!left"]["imageMode"]["imageTopic"] == "/robot1/left"
    assert config["Image!disparity"]["imageMode"]["imageTopic"] == "/robot1/disparity"
    assert set(config["3D!scene"]["topics"]) == {"/robot1/scan", "/robot1/objects"}
    assert config["RawMessages!status"]["topicPath"] == "/robot1/status"

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(data["layout"])) == sorted(config)


def test_listen_addresses():
    assert parse_listen("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_listen("[::1]:9000") == ("::1", 9000)
    for bad in ("8765", "host:", ":80", "h:99999", "h:x"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            parse_listen(bad)


def test_a_port_in_use_is_a_config_error(view):
    with pytest.raises(ConfigError, match=f"cannot listen on 127.0.0.1:{view.port}"):
        FoxgloveView("robot1", f"127.0.0.1:{view.port}")
