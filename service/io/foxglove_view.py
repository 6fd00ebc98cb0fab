"""The Foxglove live view: a Foxglove WebSocket server (the official ``foxglove-sdk``) for one robot.

Channels (protobuf encoding of the foxglove schemas, as the SDK writes them; the status is JSON):

=========================  =========================  ==============================================
topic                      schema                     what
=========================  =========================  ==============================================
``/<robot_id>/left``       foxglove.CompressedImage   the left rectified view (JPEG)
``/<robot_id>/disparity``  foxglove.CompressedImage   the colour-mapped disparity (JPEG; PNG option)
``/<robot_id>/scan``       foxglove.LaserScan         the sector scan (REP 103 angles)
``/<robot_id>/objects``    foxglove.SceneUpdate       an entity per object: label, distance, sphere
``/<robot_id>/points``     foxglove.PointCloud        the matched blocks' points (floor frame when known)
``/<robot_id>/status``     JSON (``ranging.Status``)  the status message
=========================  =========================  ==============================================

Nothing is built or encoded for a channel no client subscribes to: every ``publish_*`` argument
may be a zero-argument callable, called only when the channel has a subscriber (the daemon passes
``lambda: service.wire.foxglove.laser_scan(...)``), and images are JPEG/PNG-encoded only then.
The messages themselves are built by `service.wire.foxglove` (pure); this module holds
the encoding helpers that the MCAP recorder shares (`compressed_image`, `json_payload`).
The server speaks the ``foxglove.sdk.v1`` WebSocket subprotocol.
"""

from __future__ import annotations

import threading
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import CompressedImageChannel, LaserScanChannel, PointCloudChannel, SceneUpdateChannel
from foxglove.messages import CompressedImage

from service.core.errors import ConfigError
from service.wire.foxglove import IMAGE_FORMATS, STATUS_SCHEMA, compressed_image, json_payload

CHANNELS = ("left", "disparity", "scan", "objects", "points", "status")


def parse_listen(listen: str) -> tuple[str, int]:
    """``"host:port"`` (``"[::1]:8765"`` for IPv6) → (host, port); `ConfigError` when malformed."""
    host, sep, port = str(listen).rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not sep or not host or not 0 <= number <= 65535:
        raise ConfigError(f"foxglove listen address must be HOST:PORT (port 0..65535), got {listen!r}")
    return host, number


def _value(value: Any) -> Any:
    return value() if callable(value) else value


class FoxgloveView:
    """A Foxglove WebSocket server publishing one robot's view (see the module docstring).

    Parameters
    ----------
    robot_id : str
        The topics' prefix (``/<robot_id>/left`` …).
    listen : str
        ``HOST:PORT`` to listen on (port 0: any free port, see `port`).
    frame_id : str
        Frame of the images (the left rectified camera).
    jpeg_quality : int
        Quality of the left view's JPEG.
    disparity_format : str
        ``"jpeg"`` (~1 ms a frame at 320×240) or ``"png"`` (exact colours, ~8 ms a frame).

    Raises
    ------
    ConfigError
        When ``listen`` is malformed or the server cannot listen there.
    """

    def __init__(
        self,
        robot_id: str,
        listen: str = "127.0.0.1:8765",
        *,
        frame_id: str = "left_camera",
        jpeg_quality: int = 80,
        disparity_format: str = "jpeg",
    ):
        if not robot_id or "/" in robot_id:
            raise ConfigError(f"robot id must be a non-empty name without '/', got {robot_id!r}")
        if disparity_format not in IMAGE_FORMATS:
            raise ConfigError(f"disparity format must be one of {', '.join(IMAGE_FORMATS)}, got {disparity_format!r}")
        host, port = parse_listen(listen)
        self.robot_id = robot_id
        self.frame_id = frame_id
        self.jpeg_quality = int(jpeg_quality)
        self.disparity_format = disparity_format
        self.topics = {name: f"/{robot_id}/{name}" for name in CHANNELS}
        self._context = foxglove.Context()
        ctx = self._context
        self._channels = {
            "left": CompressedImageChannel(self.topics["left"], context=ctx),
            "disparity": CompressedImageChannel(self.topics["disparity"], context=ctx),
            "scan": LaserScanChannel(self.topics["scan"], context=ctx),
            "objects": SceneUpdateChannel(self.topics["objects"], context=ctx),
            "points": PointCloudChannel(self.topics["points"], context=ctx),
            "status": foxglove.Channel(self.topics["status"], schema=STATUS_SCHEMA, context=ctx),
        }
        self._lock = threading.Lock()
        self._published = dict.fromkeys(CHANNELS, 0)
        self._encoded = dict.fromkeys(("left", "disparity"), 0)
        self._closed = False
        try:
            self._server = foxglove.start_server(name=f"ranging {robot_id}", host=host, port=port, context=ctx)
        except RuntimeError as exc:
            for channel in self._channels.values():
                channel.close()
            detail = str(exc).removeprefix("FoxgloveError: ")
            raise ConfigError(f"foxglove view cannot listen on {listen} ({detail})") from None

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return self._server.port

    def subscribed(self, name: str) -> bool:
        """Whether a client subscribes to channel ``name`` (one of `CHANNELS`)."""
        return not self._closed and self._channels[name].has_sinks()

    def _log(self, name: str, message: Any, timestamp_ns: int | None) -> None:
        log_time = None if timestamp_ns is None else int(timestamp_ns)
        if name == "status":
            self._channels[name].log(json_payload(message), log_time=log_time)
        else:
            self._channels[name].log(message, log_time=log_time)
        with self._lock:
            self._published[name] += 1

    def publish_frame(self, pair_or_left_image: Any, disparity: Any = None, timestamp_ns: int | None = None) -> None:
        """Publish the left view and the colour-mapped disparity, each only when subscribed.

        Parameters
        ----------
        pair_or_left_image : numpy.ndarray or StereoPair
            The left rectified view (H×W or H×W×3 BGR uint8), or a pair (its ``left``; its
            ``stamp_ns`` when ``timestamp_ns`` is None). May be a zero-argument callable.
        disparity : numpy.ndarray or callable, optional
            The colour-mapped disparity image (`service.wire.foxglove.disparity_image`)
            or a zero-argument callable returning it.
        timestamp_ns : int, optional
            Capture time, UNIX ns.
        """
        if self._closed:
            return
        if timestamp_ns is None:
            timestamp_ns = getattr(pair_or_left_image, "stamp_ns", None)
        if timestamp_ns is None:
            raise ValueError("publish_frame needs timestamp_ns (or a pair with stamp_ns)")
        if self.subscribed("left"):
            left = _value(pair_or_left_image)
            left = getattr(left, "left", left)
            self._log("left", self._image(left, "jpeg", timestamp_ns, "left"), timestamp_ns)
        if disparity is not None and self.subscribed("disparity"):
            image = self._image(_value(disparity), self.disparity_format, timestamp_ns, "disparity")
            self._log("disparity", image, timestamp_ns)

    def _image(self, image: np.ndarray, image_format: str, stamp_ns: int, name: str) -> CompressedImage:
        message = compressed_image(
            image, stamp_ns=stamp_ns, frame_id=self.frame_id, image_format=image_format, quality=self.jpeg_quality
        )
        with self._lock:
            self._encoded[name] += 1
        return message

    def publish_scan(self, scan: Any, timestamp_ns: int | None = None) -> None:
        """Publish a foxglove.LaserScan (or a zero-argument callable returning one) when subscribed."""
        if self.subscribed("scan"):
            self._log("scan", _value(scan), timestamp_ns)

    def publish_objects(self, update: Any, timestamp_ns: int | None = None) -> None:
        """Publish a foxglove.SceneUpdate (or a zero-argument callable returning one) when subscribed."""
        if self.subscribed("objects"):
            self._log("objects", _value(update), timestamp_ns)

    def publish_points(self, cloud: Any, timestamp_ns: int | None = None) -> None:
        """Publish a foxglove.PointCloud (or a callable building one) when subscribed."""
        if self.subscribed("points"):
            self._log("points", _value(cloud), timestamp_ns)

    def publish_status(self, status: Any, timestamp_ns: int | None = None) -> None:
        """Publish a JSON-able status dict (or a callable returning one) when subscribed."""
        if self.subscribed("status"):
            status = _value(status)
            if timestamp_ns is None and isinstance(status, dict):
                timestamp_ns = status.get("stamp_ns")
            self._log("status", status, timestamp_ns)

    def stats(self) -> dict:
        """``{"port", "subscribed": {name: bool}, "published": {name: n}, "encoded": {"left", "disparity"}}``."""
        with self._lock:
            published, encoded = dict(self._published), dict(self._encoded)
        subscribed = {name: self.subscribed(name) for name in CHANNELS}
        return {
            "port": None if self._closed else self.port,
            "subscribed": subscribed,
            "published": published,
            "encoded": encoded,
        }

    def close(self) -> None:
        """Stop the server (clients are disconnected) and close the channels; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._server.stop()
        for channel in self._channels.values():
            channel.close()

    def __enter__(self) -> "FoxgloveView":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
