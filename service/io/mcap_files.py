"""MCAP recordings: `McapRecorder` writes them (the foxglove-sdk's writer), `McapReplay` reads them back
(the ``mcap`` library's reader, CRCs checked). A recording opens in Foxglove as it is.

Topics (protobuf encoding of the foxglove schemas; the status is JSON), log time = capture time:

================================  ===========================  =====================================
topic                             schema                       what
================================  ===========================  =====================================
``/<robot_id>/left/image``        foxglove.CompressedImage     the left camera's view as captured
``/<robot_id>/right/image``       foxglove.CompressedImage     the right camera's view as captured
``/<robot_id>/left/calibration``  foxglove.CameraCalibration   K, D of the camera; R, P rectified
``/<robot_id>/right/calibration`` foxglove.CameraCalibration   (P in metres), at the first pair, 1 Hz
``/<robot_id>/objects``           foxglove.SceneUpdate         optional (`write_objects`)
``/<robot_id>/scan``              foxglove.LaserScan           optional (`write_scan`)
``/<robot_id>/status``            JSON ``ranging.Status``      optional (`write_status`)
================================  ===========================  =====================================

Each view's message carries its own capture time as log time and header stamp (the pair's
``left_ns`` and ``right_ns``: two free-running cameras expose apart; both the pair's ``stamp_ns``
when not known apart); the replay pairs the views again by those times
(`service.io.cameras.pairing.Pairer`: the pairs as recorded, and the older recordings whose two
views share one time). The calibration messages carry the left view's time. Attachments:
the calibration file and the floor table file, each under its own file name; the metadata record
``ranging`` names them (``calibration``, ``table``) with ``robot_id`` and the image topics, so a
replay needs no other file; a recording of the sim also has ``sim_ball_radius_cm`` (its balls' size,
which the replay's ball classes take as the live run's did). The file is written under a temporary
name and renamed at `close`.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import cv2
import foxglove
import numpy as np
from foxglove.channels import CameraCalibrationChannel, CompressedImageChannel, LaserScanChannel, SceneUpdateChannel
from foxglove.mcap import MCAPWriteOptions
from foxglove.messages import CameraCalibration, CompressedImage

from service.calib.calibration import load_calibration
from service.core.errors import CameraError
from service.io.cameras.base import DEFAULT_FPS, capture_times
from service.io.cameras.pairing import Pairer
from service.wire.foxglove import STATUS_SCHEMA, compressed_image, json_payload, timestamp

FORMAT = "ranging-mcap 1"
METADATA_NAME = "ranging"
SIM_BALL_RADIUS_KEY = "sim_ball_radius_cm"  # metadata of a recording of the sim (its balls, cm)
CALIBRATION_EVERY_NS = 1_000_000_000
_UNITS_TO_M = {"mm": 0.001, "cm": 0.01, "m": 1.0}


def camera_calibrations(calibration: Any, *, stamp_ns: int, frame_ids: tuple[str, str]) -> list[CameraCalibration]:
    """foxglove.CameraCalibration of both cameras (raw views: K, D; R, P of the rectification).

    ``P``'s translation is in metres (ROS camera_info); 5 distortion coefficients are
    ``plumb_bob``, more ``rational_polynomial``.
    """
    rect = calibration.rectification()
    width, height = calibration.image_size
    scale = _UNITS_TO_M.get(calibration.units, 0.01)
    out = []
    for frame_id, K, D, R, P in (
        (frame_ids[0], calibration.M1, calibration.D1, rect.R1, rect.P1),
        (frame_ids[1], calibration.M2, calibration.D2, rect.R2, rect.P2),
    ):
        P = np.array(P, np.float64).reshape(3, 4).copy()
        P[:, 3] *= scale
        d = [float(v) for v in np.ravel(D)]
        out.append(
            CameraCalibration(
                timestamp=timestamp(stamp_ns),
                frame_id=frame_id,
                width=int(width),
                height=int(height),
                distortion_model="plumb_bob" if len(d) <= 5 else "rational_polynomial",
                D=d,
                K=[float(v) for v in np.ravel(K)],
                R=[float(v) for v in np.ravel(R)],
                P=[float(v) for v in P.ravel()],
            )
        )
    return out


class McapRecorder:
    """Write stereo pairs (and optionally objects, scan, status) to an MCAP file.

    Parameters
    ----------
    path : str or os.PathLike
        The recording (must not exist yet); written as ``.<name>.*.tmp`` beside it until `close`.
    robot_id : str
        The topics' prefix.
    calibration, table : str or os.PathLike, optional
        The calibration file (attached, and its CameraCalibration messages) and floor table file
        (attached).
    image_format : str
        ``"jpeg"`` (``jpeg_quality``) or ``"png"`` (lossless).
    frame_ids : tuple of str
        Frames of the left and right views.

    Raises
    ------
    FileExistsError
        When ``path`` exists.
    CalibrationError
        When ``calibration`` cannot be read.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        robot_id: str,
        *,
        calibration: str | os.PathLike | None = None,
        table: str | os.PathLike | None = None,
        image_format: str = "jpeg",
        jpeg_quality: int = 90,
        frame_ids: tuple[str, str] = ("left_camera", "right_camera"),
        sim_ball_radius_cm: float | None = None,
    ):
        if not robot_id or "/" in robot_id:
            raise ValueError(f"robot id must be a non-empty name without '/', got {robot_id!r}")
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path}: already exists (choose a new file name)")
        if image_format not in ("jpeg", "png"):
            raise ValueError(f"image format must be jpeg or png, got {image_format!r}")
        self.robot_id = robot_id
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self.frame_ids = tuple(frame_ids)
        self.topics = {
            "left": f"/{robot_id}/left/image",
            "right": f"/{robot_id}/right/image",
            "left_calibration": f"/{robot_id}/left/calibration",
            "right_calibration": f"/{robot_id}/right/calibration",
            "objects": f"/{robot_id}/objects",
            "scan": f"/{robot_id}/scan",
            "status": f"/{robot_id}/status",
        }
        attachments = {}
        self._calibration = None
        if calibration is not None:
            self._calibration = load_calibration(calibration)
            attachments["calibration"] = (Path(calibration).name, "application/yaml", Path(calibration).read_bytes())
        if table is not None:
            attachments["table"] = (Path(table).name, "application/octet-stream", Path(table).read_bytes())
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        self._context = foxglove.Context()
        options = MCAPWriteOptions(compression=None, profile="")  # JPEG does not compress; no CPU spent
        self._writer = foxglove.open_mcap(
            self._tmp, allow_overwrite=True, context=self._context, writer_options=options
        )
        now = time.time_ns()
        metadata = {
            "format": FORMAT,
            "robot_id": robot_id,
            "left": self.topics["left"],
            "right": self.topics["right"],
            "image_format": image_format,
        }
        if sim_ball_radius_cm is not None:  # a recording of the sim: its balls' size, for the replay's ball classes
            metadata[SIM_BALL_RADIUS_KEY] = repr(float(sim_ball_radius_cm))
        for role, (name, media_type, data) in attachments.items():
            self._writer.attach(log_time=now, create_time=now, name=name, media_type=media_type, data=data)
            metadata[role] = name
        self._writer.write_metadata(METADATA_NAME, metadata)
        ctx = self._context
        self._channels: dict[str, Any] = {
            "left": CompressedImageChannel(self.topics["left"], context=ctx),
            "right": CompressedImageChannel(self.topics["right"], context=ctx),
        }
        if self._calibration is not None:
            for side in ("left", "right"):
                name = f"{side}_calibration"
                self._channels[name] = CameraCalibrationChannel(self.topics[name], context=ctx)
        self._next_calibration_ns: int | None = None
        self.pairs = 0
        self._closed = False

    def _channel(self, name: str) -> Any:
        channel = self._channels.get(name)
        if channel is None:  # the optional channels appear in the file when first written
            topic, ctx = self.topics[name], self._context
            if name == "status":
                channel = foxglove.Channel(topic, schema=STATUS_SCHEMA, context=ctx)
            else:
                channel = (SceneUpdateChannel if name == "objects" else LaserScanChannel)(topic, context=ctx)
            self._channels[name] = channel
        return channel

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the recorder is closed")

    def write_pair(
        self, left: Any, right: np.ndarray | None = None, stamp_ns: int | None = None, *, right_ns: int | None = None
    ) -> None:
        """Write both views of a pair (a `StereoPair`, or ``left, right, stamp_ns`` with the right
        view's ``right_ns``, default ``stamp_ns``), encoded here; each at its own capture time."""
        self._check_open()
        encoded = None
        if right is None:
            encoded = getattr(left, "encoded", None)  # the source's own JPEG: kept as it came
            stamp_ns, right_ns = capture_times(left)
            left, right = left.left, left.right
        if stamp_ns is None:
            raise ValueError("write_pair needs stamp_ns (or a StereoPair)")
        stamp_ns = int(stamp_ns)
        times = (stamp_ns, stamp_ns if right_ns is None else int(right_ns))
        if self._calibration is not None and (
            self._next_calibration_ns is None or stamp_ns >= self._next_calibration_ns
        ):
            messages = camera_calibrations(self._calibration, stamp_ns=stamp_ns, frame_ids=self.frame_ids)
            for side, message in zip(("left", "right"), messages):
                self._channels[f"{side}_calibration"].log(message, log_time=stamp_ns)
            self._next_calibration_ns = stamp_ns + CALIBRATION_EVERY_NS
        as_delivered = encoded if self.image_format == "jpeg" else None
        for k, (side, image, frame_id) in enumerate(
            (("left", left, self.frame_ids[0]), ("right", right, self.frame_ids[1]))
        ):
            if as_delivered is not None:
                message = CompressedImage(
                    timestamp=timestamp(times[k]), frame_id=frame_id, data=as_delivered[k], format="jpeg"
                )
            else:
                message = compressed_image(
                    image,
                    stamp_ns=times[k],
                    frame_id=frame_id,
                    image_format=self.image_format,
                    quality=self.jpeg_quality,
                )
            self._channels[side].log(message, log_time=times[k])
        self.pairs += 1

    def write_objects(self, update: Any, stamp_ns: int) -> None:
        """Write a foxglove.SceneUpdate (`service.wire.foxglove.scene_update`)."""
        self._check_open()
        self._channel("objects").log(update, log_time=int(stamp_ns))

    def write_scan(self, scan: Any, stamp_ns: int) -> None:
        """Write a foxglove.LaserScan (`service.wire.foxglove.laser_scan`)."""
        self._check_open()
        self._channel("scan").log(scan, log_time=int(stamp_ns))

    def write_status(self, status: dict, stamp_ns: int | None = None) -> None:
        """Write a status dict as JSON (at ``stamp_ns``, else its ``stamp_ns``)."""
        self._check_open()
        stamp_ns = status.get("stamp_ns") if stamp_ns is None else stamp_ns
        self._channel("status").log(json_payload(status), log_time=None if stamp_ns is None else int(stamp_ns))

    def close(self) -> Path:
        """Finish the file and rename it to `path` (durably); idempotent. Returns `path`."""
        if self._closed:
            return self.path
        self._closed = True
        self._writer.close()
        for channel in self._channels.values():
            channel.close()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self._tmp, 0o666 & ~umask)
        with open(self._tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(self._tmp, self.path)
        dir_fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return self.path

    def abort(self) -> None:
        """Discard the recording (the temporary file is removed, `path` never appears)."""
        if not self._closed:
            self._closed = True
            self._writer.close()
            for channel in self._channels.values():
                channel.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()  # what was written stays valid, also on an exception


# -- replay -------------------------------------------------------------------------------------


def _image_class(schema: Any) -> type:
    """The message class of an image channel's protobuf schema (its FileDescriptorSet), built by
    Google's protobuf runtime; ValueError when it is no protobuf message with a ``data`` field."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf.message import DecodeError

    if schema is None or schema.encoding != "protobuf":
        raise ValueError(f"not a protobuf schema ({getattr(schema, 'encoding', 'none')})")
    try:
        files = list(descriptor_pb2.FileDescriptorSet.FromString(schema.data).file)
        pool = descriptor_pool.DescriptorPool()
        added: set[str] = set()
        while files:  # each file after the ones it imports
            ready = [f for f in files if set(f.dependency) <= added]
            if not ready:
                raise ValueError(f"unresolved imports in {', '.join(f.name for f in files)}")
            for f in ready:
                pool.Add(f)
                added.add(f.name)
                files.remove(f)
        descriptor = pool.FindMessageTypeByName(schema.name)
    except (DecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"schema {schema.name!r} unusable ({exc})") from None
    if "data" not in descriptor.fields_by_name:
        raise ValueError(f"{schema.name} has no data field")
    return message_factory.GetMessageClass(descriptor)


class McapReplay:
    """Read a recording's pairs back as ``(left, right, stamp_ns)``, in capture order.

    Parameters
    ----------
    path : str or os.PathLike
        A recording of `McapRecorder` (a finished file: it has a summary).
    fps : float, optional
        Iteration pacing: None the recorded rate (capture times), > 0 that rate, 0 as fast as
        read (`pairs` never waits).

    Attributes
    ----------
    robot_id, topics, count (pairs), start_ns, end_ns, attachments (name → bytes), metadata.

    Raises
    ------
    CameraError
        When the file is missing, not MCAP, unfinished, corrupt (CRCs) or holds no image topics.
    """

    def __init__(self, path: str | os.PathLike, fps: float | None = None):
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        if fps is not None and not fps >= 0:
            raise ValueError(f"fps must be >= 0, got {fps}")
        self.path = Path(path)
        self.fps = fps
        self.counts = {"pairs": 0, "unpaired": 0, "unreadable": 0}
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise CameraError(f"{self.path}: cannot open the recording ({exc.strerror or exc})") from None
        self._McapError = McapError
        try:
            self._reader = make_reader(self._file, validate_crcs=True)
            summary = self._reader.get_summary()
            if summary is None:
                raise CameraError(f"{self.path}: an unfinished recording (no MCAP summary)")
            self.metadata = {}
            for record in self._reader.iter_metadata():
                if record.name == METADATA_NAME:
                    self.metadata = dict(record.metadata)
            self.attachments = {a.name: bytes(a.data) for a in self._reader.iter_attachments()}
        except (McapError, ValueError, EOFError, OSError) as exc:
            self._file.close()
            raise CameraError(f"{self.path}: not a readable MCAP recording ({exc})") from None
        except CameraError:
            self._file.close()
            raise
        channels = {c.topic: c for c in summary.channels.values()}
        left = self.metadata.get("left") or next((t for t in sorted(channels) if t.endswith("/left/image")), None)
        right = self.metadata.get("right") or (left[: -len("/left/image")] + "/right/image" if left else None)
        if left not in channels or right not in channels:
            self._file.close()
            if self.metadata.get("format") == FORMAT:  # a recorder closed before its first pair
                raise CameraError(f"{self.path}: holds no stereo pairs")
            raise CameraError(f"{self.path}: no left/right image topics (has {', '.join(sorted(channels)) or 'none'})")
        self.topics = {"left": left, "right": right}
        try:
            self._classes = {
                topic: _image_class(summary.schemas.get(channels[topic].schema_id)) for topic in (left, right)
            }
        except ValueError as exc:
            self._file.close()
            raise CameraError(f"{self.path}: the image topics are not foxglove.CompressedImage ({exc})") from None
        self.robot_id = self.metadata.get("robot_id") or left.split("/")[1]
        stats = summary.statistics
        self.count = int(stats.channel_message_counts.get(channels[left].id, 0)) if stats else 0
        self.start_ns = int(stats.message_start_time) if stats else 0
        self.end_ns = int(stats.message_end_time) if stats else 0

    @property
    def sim_ball_radius_cm(self) -> float | None:
        """The sim's ball radius (cm) of a recording of the sim, or None."""
        text = self.metadata.get(SIM_BALL_RADIUS_KEY)
        try:
            value = float(text) if text is not None else None
        except ValueError:
            return None
        return value if value is not None and math.isfinite(value) and value > 0 else None

    def _named(self, role: str) -> tuple[str | None, bytes | None]:
        name = self.metadata.get(role)
        return name, self.attachments.get(name) if name else None

    @property
    def calibration_name(self) -> str | None:
        """The calibration file's name (the attachment), or None."""
        return self._named("calibration")[0]

    @property
    def calibration(self) -> bytes | None:
        """The calibration file's bytes, or None when the recording has none."""
        return self._named("calibration")[1]

    @property
    def table_name(self) -> str | None:
        """The floor table file's name (the attachment), or None."""
        return self._named("table")[0]

    @property
    def table(self) -> bytes | None:
        """The floor table file's bytes (`calibration_tables.table.table_from_bytes`), or None."""
        return self._named("table")[1]

    def load_calibration(self):
        """The attached calibration parsed (`StereoCalibration`), or None; `CalibrationError` when bad."""
        from service.calib.calibration import parse_calibration

        name, data = self._named("calibration")
        if data is None:
            return None
        return parse_calibration(data.decode("utf-8", "replace"), source=f"{self.path}:{name}")

    def timed_pairs(self) -> Iterator[tuple[np.ndarray, np.ndarray, int, int]]:
        """Every pair in capture order, unpaced, as ``(left, right, left_ns, right_ns)``: the views
        paired by their log times (`Pairer`); views without a near partner, or unreadable, are skipped."""
        side_of = {self.topics["left"]: "left", self.topics["right"]: "right"}
        span = max(0, self.end_ns - self.start_ns)
        period = span // (self.count - 1) if self.count > 1 and span else round(1e9 / DEFAULT_FPS)
        pairer = Pairer(period_ns=max(1, period))

        def decoded(pairs):
            for pair in pairs:
                images = [
                    self._decode(self._classes[self.topics[side]], getattr(pair, side)) for side in ("left", "right")
                ]
                if images[0] is None or images[1] is None:
                    self.counts["unreadable"] += 1
                    continue
                self.counts["pairs"] += 1
                yield images[0], images[1], pair.left_ns, pair.right_ns

        try:
            for _, channel, message in self._reader.iter_messages(topics=list(side_of), log_time_order=True):
                yield from decoded(pairer.feed(side_of[channel.topic], int(message.log_time), message.data))
                self.counts["unpaired"] = sum(v for k, v in pairer.counts.items() if k != "paired")
        except (self._McapError, ValueError, EOFError) as exc:
            raise CameraError(f"{self.path}: corrupt recording ({exc})") from None
        yield from decoded(pairer.flush())
        self.counts["unpaired"] = sum(v for k, v in pairer.counts.items() if k != "paired")

    def pairs(self) -> Iterator[tuple[np.ndarray, np.ndarray, int]]:
        """Every pair in capture order, unpaced, as ``(left, right, stamp_ns)`` (the left view's time)."""
        for left, right, left_ns, _ in self.timed_pairs():
            yield left, right, left_ns

    @staticmethod
    def _decode(image_class: type, payload: bytes) -> np.ndarray | None:
        from google.protobuf.message import DecodeError

        try:
            data = image_class.FromString(bytes(payload)).data
        except DecodeError:
            return None
        if not data:
            return None
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray, int]]:
        """The pairs paced at the recorded rate or ``fps`` (sleeping between them)."""
        start = first = None
        for k, (left, right, stamp) in enumerate(self.pairs()):
            now = time.monotonic_ns()
            if start is None:
                start, first = now, stamp
            if self.fps is None:
                offset = max(0, stamp - first)
            else:
                offset = 0 if self.fps == 0 else round(k * 1e9 / self.fps)
            if offset and start + offset > now:
                time.sleep((start + offset - now) / 1e9)
            yield left, right, stamp

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def __enter__(self) -> "McapReplay":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
