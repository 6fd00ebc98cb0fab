"""The daemon's optional outputs (issue 12), each off by default and opened only when enabled.

- ``[ros2]``: `service.io.ros2.Ros2Output` on the daemon's Zenoh session (the scan as LaserScan,
  the objects as Detection3DArray, the matched blocks' points as PointCloud2; nothing built or
  encoded while no subscriber matches).
- ``[foxglove]``: `service.io.foxglove_view.FoxgloveView` (left rectified view, disparity, scan,
  objects, points, status); every message is passed as a callable, built only while a client subscribes.
- ``[record] mcap``: `service.io.mcap_files.McapRecorder` (both views as captured, then objects,
  scan and status; the calibration and the table attached).
- ``serial.protocol = "mavlink"``: `MavlinkOutput`, MAVLink 2 on the serial link instead of the
  COBS frames (`firmware_link.mavlink.MavlinkSender`: OBSTACLE_DISTANCE per scan, HEARTBEAT at
  1 Hz; the autopilot's own heartbeats are read back into the status by `InboundMavlink`).

`Outputs` is the one object the daemon's loop talks to: `Outputs.frame` per processed pair,
`Outputs.pair` per pair taken (the recording), `Outputs.status` per status, `Outputs.tick` per
loop turn; with every output off each is a few attribute reads.
"""

from __future__ import annotations

import logging
import math
import struct
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from calibration_tables.table import save_table
from firmware_link import mavlink
from service.calib.calibration import rectify_left, save_calibration
from service.core.errors import ConfigError
from service.core.fileio import check_writable
from service.daemon.assemble import sim_ball_radius
from service.fusion import depth
from service.fusion import points as points_mod

if TYPE_CHECKING:  # the outputs' libraries (foxglove-sdk ~14 MB resident) load only when switched on
    from service.io.foxglove_view import FoxgloveView
    from service.io.mcap_files import McapRecorder
    from service.io.ros2 import Ros2Output

log = logging.getLogger(__name__)

__all__ = ["FOXGLOVE_FRAME", "InboundMavlink", "MavlinkOutput", "Outputs"]

FOXGLOVE_FRAME = "base_link"  # the frame of the scan and objects in Foxglove (deploy/foxglove's layout follows it)
PEER_LOST_S = 3.0  # no autopilot heartbeat for this long: the MAVLink peer is "lost"


# -- MAVLink --------------------------------------------------------------------------------------


class InboundMavlink:
    """The autopilot's HEARTBEATs in the bytes read from the serial link (MAVLink 1 or 2).

    Only HEARTBEAT (id 0) is decoded, its CRC checked (CRC_EXTRA 50); anything else moves the scan
    on by one byte (other messages cannot be checked without their CRC_EXTRA, so their length is not
    trusted: a false start byte never swallows a heartbeat). Heartbeats of our own system and
    component (a loopback) are ignored.
    Thread-safe: `feed` runs on the link's reader thread, `summary` on the daemon's.
    """

    def __init__(self, own: tuple[int, int] = (0, 0)) -> None:
        self.own = own
        self._buf = bytearray()
        self._lock = threading.Lock()
        self.heartbeats = 0
        self.last: dict | None = None  # sysid, compid, type, autopilot, system_status of the last
        self.last_s: float | None = None

    def feed(self, data: bytes) -> None:
        """Bytes from the link (any chunking)."""
        buf = self._buf
        buf += data
        if len(buf) > 4096:  # never grows without bound (a frame is at most 280 bytes)
            del buf[:-512]
        while buf:
            starts = [i for i in (buf.find(0xFD), buf.find(0xFE)) if i >= 0]
            if not starts:
                buf.clear()
                return
            del buf[: min(starts)]
            parsed = self._frame(buf)
            if parsed is None:
                return  # incomplete: wait for more bytes
            del buf[: max(1, parsed)]

    def _frame(self, buf: bytearray) -> int | None:
        """Bytes to drop at the head of ``buf`` (a whole frame, or 1 to resync); None: incomplete."""
        v2 = buf[0] == 0xFD
        head = 10 if v2 else 6
        if len(buf) < head:
            return None
        msgid = (buf[7] | buf[8] << 8 | buf[9] << 16) if v2 else buf[5]
        if msgid != mavlink.MSG_ID_HEARTBEAT:
            return 1
        length = buf[1]
        signed = v2 and bool(buf[2] & 0x01)
        total = head + length + 2 + (13 if signed else 0)
        if len(buf) < total:
            return None
        crc = mavlink.crc16_mcrf4xx(bytes([mavlink.CRC_EXTRA[0]]), mavlink.crc16_mcrf4xx(bytes(buf[1 : head + length])))
        if struct.unpack_from("<H", buf, head + length)[0] != crc:
            return 1  # not a frame after all (or damaged): look further
        sysid, compid = (buf[5], buf[6]) if v2 else (buf[3], buf[4])
        if (sysid, compid) != self.own:
            payload = bytes(buf[head : head + length]).ljust(9, b"\x00")
            _, mav_type, autopilot, _, system_status, _ = mavlink.HEARTBEAT_STRUCT.unpack(payload[:9])
            with self._lock:
                self.heartbeats += 1
                self.last = {
                    "sysid": sysid,
                    "compid": compid,
                    "type": mav_type,
                    "autopilot": autopilot,
                    "system_status": system_status,
                }
                self.last_s = time.monotonic()
        return total

    def summary(self, now_s: float | None = None) -> dict:
        """``peer`` ("none" never heard, "seen", "lost" after 3 s of silence), counts, the last heartbeat."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            age = None if self.last_s is None else now_s - self.last_s
            peer = "none" if age is None else ("seen" if age <= PEER_LOST_S else "lost")
            out = {"peer": peer, "peer_heartbeats": self.heartbeats}
            if self.last is not None:
                out["peer_last"] = dict(self.last, age_s=round(age, 2))
        return out


# the daemon's state → HEARTBEAT.system_status
_MAV_STATE = {
    "ok": mavlink.MAV_STATE_ACTIVE,
    "degraded": mavlink.MAV_STATE_ACTIVE,
    "failed": mavlink.MAV_STATE_CRITICAL,
}


class MavlinkOutput:
    """MAVLink 2 on the serial link (`serial.protocol = "mavlink"`): one `MavlinkSender`, its bytes
    queued whole on the link (`SerialLink.send_raw`); main thread only."""

    def __init__(self, link, inbound: InboundMavlink, *, sysid: int, compid: int, min_cm: int, max_cm: int, grid_deg):
        options = {"increment_deg": float(grid_deg)} if grid_deg else {}
        self.link = link
        self.inbound = inbound
        self.sender = mavlink.MavlinkSender(sysid, compid, min_distance_cm=min_cm, max_distance_cm=max_cm, **options)
        self.errors = 0
        self._warned = False

    def check_layout(self, first_bearing_rad, step_rad, count: int) -> None:
        """ConfigError when the sectors cannot be sent in this layout (e.g. a grid finer than a sector)."""
        try:
            mavlink.obstacle_distance_fields(
                time_usec=0,
                first_bearing_rad=first_bearing_rad,
                step_rad=step_rad,
                distances_cm=[math.nan] * count,
                min_distance_cm=self.sender.min_distance_cm,
                max_distance_cm=self.sender.max_distance_cm,
                **self.sender.scan_options,
            )
        except ValueError as exc:
            raise ConfigError(f"serial.mavlink_grid_deg: the sectors do not fit OBSTACLE_DISTANCE: {exc}") from None

    def scan(self, scan, stamp_ns: int) -> None:
        """The due heartbeat and the scan's OBSTACLE_DISTANCE (``time_usec``: capture time, UNIX µs)."""
        try:
            data = self.sender.scan(
                time.monotonic(),
                int(stamp_ns) // 1000,
                first_bearing_rad=scan.first_bearing_rad,
                step_rad=scan.step_rad,
                distances_cm=scan.distances_cm.tolist(),
            )
        except ValueError as exc:  # a scan it cannot encode: counted, logged once
            self.errors += 1
            if not self._warned:
                self._warned = True
                log.warning("MAVLink: a sector scan not sent: %s", exc)
            return
        self.link.send_raw(data)

    def tick(self, now_s: float) -> None:
        data = self.sender.poll(now_s)
        if data:
            self.link.send_raw(data)

    def set_state(self, state: str, *, final: bool, frames: int) -> None:
        if final:
            status = mavlink.MAV_STATE_POWEROFF
        elif frames == 0 and state != "failed":
            status = mavlink.MAV_STATE_BOOT
        else:
            status = _MAV_STATE.get(state, mavlink.MAV_STATE_ACTIVE)
        self.sender.system_status = status

    def summary(self) -> dict:
        return {"protocol": "mavlink", **self.sender.counts, "encode_errors": self.errors, **self.inbound.summary()}


# -- the outputs ----------------------------------------------------------------------------------


def _session_of(zenoh_output):
    # None until the Zenoh output's session opens (then fixed)
    return zenoh_output.session if zenoh_output is not None else None


class Outputs:
    """The optional outputs of one daemon (see the module docstring); ``Outputs(config)`` opens nothing."""

    def __init__(self, config) -> None:
        self.config = config
        self.ros2: Ros2Output | None = None
        self.foxglove: FoxgloveView | None = None
        self.recorder: McapRecorder | None = None
        self.mavlink: MavlinkOutput | None = None
        self.inbound = InboundMavlink() if config.serial.protocol == "mavlink" else None
        self._zenoh = None
        self._ros2_kwargs: dict | None = None
        self._calibration = None
        self._max_disparity = 64
        self._size_m = 0.1
        self._processor = None
        self._closed = False

    @property
    def enabled(self) -> bool:
        """Whether any output is on."""
        c = self.config
        return bool(c.ros2.enabled or c.foxglove.enabled or c.record.mcap or self.inbound is not None)

    def serial_options(self) -> dict:
        """Keyword arguments of `SerialLink` for ``serial.protocol`` (MAVLink: no COBS preamble, raw reads)."""
        if self.inbound is None:
            return {}
        return {"preamble": b"", "on_receive": self.inbound.feed}

    # -- opening --------------------------------------------------------------------------------

    def open(self, parts, processor, *, zenoh=None, link=None, announce=lambda line: None) -> None:
        """Open what the configuration enables (ConfigError when one cannot start)."""
        cfg = self.config
        self._calibration = parts.calibration
        self._processor = processor
        self._max_disparity = max(1, int(processor.max_disparity))
        balls = [c for c in parts.classes if c.kind == "ball" and c.radius_cm]
        self._size_m = 0.02 * float(balls[0].radius_cm) if balls else 0.1
        nearest_cm = depth.nearest_measurable_cm(
            processor.max_disparity, focal_px=parts.rect.focal_px, baseline_cm=parts.rect.baseline_cm
        )
        if cfg.ros2.enabled:
            self._zenoh = zenoh
            self._ros2_kwargs = dict(
                domain_id=cfg.ros2.domain_id,
                frame_id=cfg.ros2.frame_id or None,
                range_min_m=nearest_cm / 100.0,
                range_max_m=cfg.sectors.max_distance_m,
                radius_m={c.label: float(c.radius_cm) / 100.0 for c in parts.classes if c.radius_cm},
                scan_time_s=1.0 / cfg.cameras.fps if cfg.cameras.fps else 0.0,
            )
            self._open_ros2()
            announce(
                f"ros2: rmw_zenoh node /{cfg.robot_id}/ranging (domain {cfg.ros2.domain_id}), topics "
                f"/{cfg.robot_id}/ranging/scan, /{cfg.robot_id}/ranging/objects, /{cfg.robot_id}/ranging/points"
                + ("" if self.ros2 is not None else " (once the Zenoh session is open)")
            )
        if cfg.foxglove.enabled:
            from service.io.foxglove_view import FoxgloveView

            self.foxglove = FoxgloveView(cfg.robot_id, cfg.foxglove.listen, frame_id="left_camera")
            host = cfg.foxglove.listen.rpartition(":")[0]
            announce(
                f"foxglove: ws://{host}:{self.foxglove.port} (Foxglove: Open connection → Foxglove WebSocket; "
                "layout deploy/foxglove/ranging-layout.json)"
            )
        if cfg.record.mcap:
            self.recorder = self._open_recorder(parts)
            announce(f"record: {cfg.record.mcap} (MCAP; written when the service stops)")
        if link is not None and self.inbound is not None:
            s = cfg.serial
            self.inbound.own = (s.mavlink_sysid, s.mavlink_compid)
            self.mavlink = MavlinkOutput(
                link,
                self.inbound,
                sysid=s.mavlink_sysid,
                compid=s.mavlink_compid,
                min_cm=max(1, math.ceil(nearest_cm)),
                max_cm=max(2, round(100.0 * cfg.sectors.max_distance_m)),
                grid_deg=s.mavlink_grid_deg,
            )
            first, step = getattr(processor, "sector_first", None), getattr(processor, "sector_step", None)
            if first is not None and step:
                self.mavlink.check_layout(first, step, processor.sector_count)

    def _open_ros2(self) -> None:
        session = _session_of(self._zenoh)
        if session is None or self._ros2_kwargs is None:
            return
        kwargs, self._ros2_kwargs = self._ros2_kwargs, None
        from service.io.ros2 import Ros2Output

        self.ros2 = Ros2Output(session, self.config.robot_id, **kwargs)

    def _open_recorder(self, parts) -> McapRecorder:
        from service.io.mcap_files import McapRecorder

        cfg = self.config
        path = Path(cfg.record.mcap)
        if path.exists():
            raise ConfigError(f"record.mcap: {path} already exists (choose a new file name)")
        check_writable(path)
        # the files a replay needs: the config's, else the sim's (or a replayed recording's) written out
        with tempfile.TemporaryDirectory(prefix="ranging-record-") as scratch:
            calibration = cfg.calibration or save_calibration(parts.calibration, Path(scratch) / "calibration.yaml")
            table = cfg.table or None
            if table is None and parts.table is not None:
                table = save_table(parts.table, Path(scratch) / "table.npz")
            return McapRecorder(
                path,
                cfg.robot_id,
                calibration=calibration,
                table=table,
                image_format=cfg.record.image_format,
                sim_ball_radius_cm=sim_ball_radius(cfg, parts.sim),
            )

    # -- per pair, per status -------------------------------------------------------------------

    def pair(self, pair) -> None:
        """A pair taken from the source (before processing): recorded as captured."""
        if self.recorder is not None:
            self.recorder.write_pair(pair)

    def frame(self, seq: int, pair, result) -> None:
        """A processed pair: its scan and objects to the outputs that are on."""
        stamp = int(pair.stamp_ns)
        scan = result.scan
        if self._ros2_kwargs is not None:  # the client session opened since
            self._open_ros2()
        if self.ros2 is not None:
            if scan is not None:
                self.ros2.publish_scan(scan, stamp)
            self.ros2.publish_objects(result.estimates, stamp)
            self.ros2.publish_points(lambda: self.points(result), stamp)
        if self.mavlink is not None and scan is not None:
            self.mavlink.scan(scan, stamp)
        view, recorder = self.foxglove, self.recorder
        if view is None and recorder is None:
            return
        from service.wire import foxglove as fm  # loaded once an output that needs it is on

        objects = result.estimates
        size_m = self._size_m
        if view is not None:  # each part built only when a client subscribes to it
            view.publish_frame(
                lambda: rectify_left(self._calibration, pair.left),
                lambda: fm.disparity_image(result.disparity, self._max_disparity),
                stamp,
            )
            if scan is not None:
                view.publish_scan(lambda: fm.laser_scan(scan, stamp_ns=stamp, frame_id=FOXGLOVE_FRAME), stamp)
            view.publish_objects(
                lambda: fm.scene_update(objects, stamp_ns=stamp, frame_id=FOXGLOVE_FRAME, size_m=size_m), stamp
            )
            view.publish_points(lambda: self._foxglove_points(result, stamp), stamp)
        if recorder is not None:
            update = fm.scene_update(objects, stamp_ns=stamp, frame_id=FOXGLOVE_FRAME, size_m=size_m)
            recorder.write_objects(update, stamp)
            if scan is not None:
                recorder.write_scan(fm.laser_scan(scan, stamp_ns=stamp, frame_id=FOXGLOVE_FRAME), stamp)

    def points(self, result):
        """The matched blocks' points of ``result`` ((N, 3) m, left optical frame; at most
        ``ros2.max_points``): CBMA's block grid, or an OpenCV matcher's map sampled on the same grid."""
        grid, step, half = result.block_grid, max(1, result.block_step), result.block_half
        if grid is None:
            grid = result.disparity[half::step, half::step]
        rect = self._calibration.rectification()
        return points_mod.measured_points(
            grid,
            step=step,
            half=half,
            focal_px=rect.focal_px,
            baseline_cm=rect.baseline_cm,
            cx=rect.cx,
            cy=rect.cy,
            max_points=self.config.ros2.max_points,
        )

    def _foxglove_points(self, result, stamp: int):
        """foxglove.PointCloud: in `FOXGLOVE_FRAME` (the floor's, REP 103) when the floor is known,
        else in the left camera's optical frame (``left_camera_optical``)."""
        from service.wire import foxglove as fm

        pts = self.points(result)
        geometry = getattr(self._processor, "geometry", None)
        if geometry is None:
            return fm.point_cloud(pts, stamp_ns=stamp, frame_id="left_camera_optical")
        return fm.point_cloud(points_mod.floor_frame(pts, geometry), stamp_ns=stamp, frame_id=FOXGLOVE_FRAME)

    def tick(self, now_s: float) -> None:
        """Each turn of the loop: a MAVLink heartbeat when one is due."""
        if self.mavlink is not None:
            self.mavlink.tick(now_s)

    def status(self, message: dict, *, state: str, final: bool, frames: int) -> None:
        """A status went out: to the live view and the recording; the MAVLink heartbeat's state."""
        if self.mavlink is not None:
            self.mavlink.set_state(state, final=final, frames=frames)
            self.mavlink.tick(time.monotonic())
        if self.foxglove is not None:
            self.foxglove.publish_status(message)
        if self.recorder is not None:
            self.recorder.write_status(message)

    def stats(self) -> dict:
        """The status message's ``outputs`` part: each enabled output's counters."""
        out: dict = {}
        if self.config.ros2.enabled:
            out["ros2"] = self.ros2.stats() if self.ros2 is not None else {"state": "waiting for the Zenoh session"}
        if self.foxglove is not None:
            s = self.foxglove.stats()
            out["foxglove"] = {
                "port": s["port"],
                "clients": sum(bool(v) for v in s["subscribed"].values()),
                "subscribed": [k for k, v in s["subscribed"].items() if v],
                "encoded": s["encoded"],
            }
        if self.recorder is not None:
            out["record"] = {"path": str(self.recorder.path), "pairs": self.recorder.pairs}
        return out

    def serial_summary(self) -> dict:
        """What the status's ``serial`` part gains with MAVLink (empty otherwise)."""
        return self.mavlink.summary() if self.mavlink is not None else {}

    def close(self) -> None:
        """Close every output (the recording is finished and renamed into place); idempotent."""
        if self._closed:
            return
        self._closed = True
        for name in ("ros2", "foxglove", "recorder"):
            part = getattr(self, name)
            if part is None:
                continue
            try:
                part.close()
            except Exception as exc:  # closing the others must still happen
                log.warning("closing the %s output: %s", name, exc)
            setattr(self, name, None)
        self.mavlink = None
