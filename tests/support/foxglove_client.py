"""A minimal Foxglove WebSocket client (RFC 6455 over a socket) and a protobuf decoder driven by the
schemas the server advertises: the tests read the live view with these, not with the project's encoder."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct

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
