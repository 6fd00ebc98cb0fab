"""The serial link's wire format: COBS frames with a header and CRC-16 (``framing``), MAVLink 2
(``mavlink``), the serial edge (``link``). The frame codecs below, imported on first use (importing
the package opens nothing and loads no pyserial)."""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from firmware_link.errors import LinkError
    from firmware_link.framing import (
        FrameDecoder,
        Packet,
        PacketError,
        cobs_decode,
        cobs_encode,
        crc16_ccitt_false,
        decode_packet,
        describe,
        encode_frame,
        encode_packet,
        object_row,
        pack_heartbeat,
        pack_objects,
        pack_ping,
        pack_sectors,
        pack_select,
    )

_PUBLIC = {
    "encode_frame": "framing",
    "encode_packet": "framing",
    "decode_packet": "framing",
    "FrameDecoder": "framing",
    "Packet": "framing",
    "PacketError": "framing",
    "cobs_encode": "framing",
    "cobs_decode": "framing",
    "crc16_ccitt_false": "framing",
    "pack_objects": "framing",
    "pack_heartbeat": "framing",
    "pack_sectors": "framing",
    "pack_ping": "framing",
    "pack_select": "framing",
    "object_row": "framing",
    "describe": "framing",
    "LinkError": "errors",
}
# the keys of _PUBLIC (a literal list, so that linters and IDEs read it)
__all__ = [
    "FrameDecoder",
    "LinkError",
    "Packet",
    "PacketError",
    "cobs_decode",
    "cobs_encode",
    "crc16_ccitt_false",
    "decode_packet",
    "describe",
    "encode_frame",
    "encode_packet",
    "object_row",
    "pack_heartbeat",
    "pack_objects",
    "pack_ping",
    "pack_sectors",
    "pack_select",
]


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
