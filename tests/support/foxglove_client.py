"""A minimal Foxglove WebSocket client (RFC 6455 over a socket) and Google's protobuf runtime on the
schemas the server advertises: the tests read the live view with these, not with the project's encoder."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

# -- protobuf: Google's runtime on the advertised descriptors ----------------------------------


def message_types(descriptor_set: bytes) -> descriptor_pool.DescriptorPool:
    """The message types of a FileDescriptorSet (a channel's advertised schema), in a pool of their own."""
    files = list(descriptor_pb2.FileDescriptorSet.FromString(descriptor_set).file)
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()
    while files:  # each file after the ones it imports
        ready = [f for f in files if set(f.dependency) <= added]
        assert ready, f"unresolved imports in {[f.name for f in files]}"
        for f in ready:
            pool.Add(f)
            added.add(f.name)
            files.remove(f)
    return pool


def _as_dict(message) -> dict:
    """Every field of ``message`` (repeated ones as lists, messages as dicts; a message field only when set)."""
    out = {}
    for field in message.DESCRIPTOR.fields:
        value = getattr(message, field.name)
        if field.is_repeated:
            out[field.name] = [_as_dict(v) if field.message_type else v for v in value]
        elif field.message_type is not None:
            if message.HasField(field.name):
                out[field.name] = _as_dict(value)
        else:
            out[field.name] = value
    return out


def decode(types: descriptor_pool.DescriptorPool, name: str, buf: bytes) -> dict:
    """A protobuf message of type ``name`` (google.protobuf's parser) as a dict (`_as_dict`)."""
    cls = message_factory.GetMessageClass(types.FindMessageTypeByName(name))
    message = cls()
    message.ParseFromString(bytes(buf))
    return _as_dict(message)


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
