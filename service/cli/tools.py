"""``ranging listen`` and ``ranging record``.

    ranging listen [--robot ID] [--connect ENDPOINT] [--mode peer|client] [--config FILE] [--set K=V]
                   [--seconds S] [--count N] [--wait S]
    ranging record --left URL [--right URL] --out DIR|FILE.mcap [--count N] [--seconds S] [--fps F]
                   [--config FILE] [--set K=V]

``listen`` shows a robot's objects and status live: one block refreshed in place on a terminal,
plain lines (one per message) when the output is not a TTY. Without ``--connect`` or ``--config``
it connects to ``ranging serve --demo`` on this machine (tcp/127.0.0.1:7448).

``record`` writes the ``file:`` format (``DIR/NNNNNN_L.png``, ``DIR/NNNNNN_R.png`` from 000000,
``DIR/stamps.csv`` with ``index,left_ns,right_ns``: each view's capture time, UNIX ns; from a ``sim:``
source also ``DIR/truth.csv``) from any
source: live cameras (``--left v4l2:/dev/ranging/left --right v4l2:/dev/ranging/right``), a
``sim:`` rig or another recording. It stops after ``--count`` pairs, ``--seconds``, at the end of
a recording, when the cameras have not opened for ``cameras.fail_after_s``, or on Ctrl-C (what
was written stays valid). It exits 1 when no pair was recorded, naming the source's problem.
With ``--out FILE.mcap`` (a name ending in ``.mcap``) it writes one MCAP file instead (`service.cli.record_mcap`;
`service.io.mcap_files.McapRecorder`: both views as foxglove.CompressedImage, each view's own
capture time as its log time; the calibration attached, and CameraCalibration channels, when there is one: the config's
``calibration``, the sim's own or an ``mcap:`` source's; the floor table likewise), which
``cameras.left = "mcap:FILE"`` replays with no other file and Foxglove opens as it is.

``listen`` exits 1 with one line ("nothing received from <robot> at <endpoint> in N s") when no
message at all arrives within ``--wait`` seconds (or within ``--seconds``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import cv2

from service.cli.limits import check_limits
from service.core.config import DEMO_ZENOH_ENDPOINT, ZenohConfig, load_config
from service.core.errors import CameraError, ConfigError
from service.core.fileio import atomic_write_bytes, atomic_write_text, check_writable

log = logging.getLogger(__name__)

STAMPS_EVERY = 30  # rewrite stamps.csv every N pairs (a killed recorder loses at most these)


def register(subparsers) -> None:
    """Add ``listen`` and ``record`` to the ``ranging`` parser."""
    listen = subparsers.add_parser(
        "listen",
        help="show a robot's objects and status live (Zenoh subscriber)",
        description="Subscribe to ranging/<robot>/objects, /status, /sectors and the liveliness token; "
        "one block refreshed in place on a terminal, plain lines otherwise.",
    )
    listen.add_argument("--robot", default="*", metavar="ID", help="robot id (default: every robot)")
    listen.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEMO_ZENOH_ENDPOINT} unless --config gives one)",
    )
    listen.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh mode (default peer)")
    listen.add_argument("--config", metavar="FILE", help="take the Zenoh settings (TLS, scouting) from a ranging.toml")
    listen.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    listen.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    listen.add_argument("--count", type=int, default=None, help="stop after N objects messages")
    listen.add_argument(
        "--wait",
        type=float,
        default=NOTHING_WAIT_S,
        metavar="S",
        help=f"exit 1 when nothing arrives within S seconds (default {NOTHING_WAIT_S:g}; 0 = wait forever)",
    )
    listen.set_defaults(func=run_listen)

    record = subparsers.add_parser(
        "record",
        help="record stereo pairs: a file: folder (NNNNNN_L.png, NNNNNN_R.png, stamps.csv) or FILE.mcap",
        description="Record pairs from any source (v4l2:, sim:, file:, mcap:) in the file: format, "
        "or as one MCAP file when --out ends in .mcap (with the calibration and table attached).",
    )
    record.add_argument("--left", required=True, metavar="URL", help="v4l2:/dev/..., sim:, file:DIR or mcap:FILE")
    record.add_argument("--right", default="", metavar="URL", help="the right camera (v4l2: only)")
    record.add_argument(
        "--out", required=True, metavar="DIR|FILE.mcap", help="output folder (new or empty), or a new .mcap file"
    )
    record.add_argument("--count", type=int, default=None, metavar="N", help="stop after N pairs")
    record.add_argument("--seconds", type=float, default=None, metavar="S", help="stop after S seconds")
    record.add_argument("--fps", type=float, default=None, help="source rate (cameras.fps; 0 = as fast as possible)")
    record.add_argument("--config", metavar="FILE", help="a ranging.toml for the other camera settings")
    record.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    record.set_defaults(func=run_record)


# --------------------------------------------------------------------------------------------
# record


def _stamps_text(rows: list[tuple[int, int, int]]) -> str:
    return "index,left_ns,right_ns\n" + "".join(f"{i},{left},{right}\n" for i, left, right in rows)


def _truth_text(rows: list[tuple[int, Any]]) -> str:
    lines = ["index,id,label,distance_m,x_cm,y_cm,radius_cm"]
    for index, truth in rows:
        for t in truth:
            lines.append(f"{index},{t.id},{t.label},{t.distance_m:.6f},{t.x_cm:.4f},{t.y_cm:.4f},{t.radius_cm:.4f}")
    return "\n".join(lines) + "\n"


def record(
    source,
    out: str | Path,
    *,
    count: int | None = None,
    seconds: float | None = None,
    stop: threading.Event | None = None,
    read_timeout_s: float = 0.5,
) -> dict:
    """Write pairs from ``source`` to ``out`` in the file: format; returns a summary dict.

    Stops after ``count`` pairs, ``seconds``, when the source says ``ended``, or when ``stop`` is
    set. Each PNG is written atomically; stamps.csv (and truth.csv) every STAMPS_EVERY pairs and
    at the end.
    """
    from service.io.cameras.base import capture_times

    check_limits(count, seconds)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CameraError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.glob("[0-9][0-9][0-9][0-9][0-9][0-9]_[LR].png")):
        raise CameraError(f"{out}: already holds a recording (choose a new or empty folder)")
    out.mkdir(parents=True, exist_ok=True)
    stop = stop or threading.Event()
    stamps: list[tuple[int, int, int]] = []
    truths: list[tuple[int, Any]] = []
    t_end = None if seconds is None else time.monotonic() + seconds
    waits = 0

    def flush() -> None:
        if stamps:
            atomic_write_text(out / "stamps.csv", _stamps_text(stamps))
        if truths:
            atomic_write_text(out / "truth.csv", _truth_text(truths))

    try:
        while not stop.is_set():
            if count is not None and len(stamps) >= count:
                break
            if t_end is not None and time.monotonic() >= t_end:
                break
            timeout = read_timeout_s if t_end is None else max(0.0, min(read_timeout_s, t_end - time.monotonic()))
            pair = source.read(timeout)
            if pair is None:
                state = source.status().get("state")
                if state in ("ended", "failed"):  # failed: cameras not open for cameras.fail_after_s
                    break
                waits += 1
                continue
            index = len(stamps)
            for side, image in (("L", pair.left), ("R", pair.right)):
                ok, png = cv2.imencode(".png", image)
                if not ok:
                    raise CameraError(f"cannot encode frame {index} as PNG")
                atomic_write_bytes(out / f"{index:06d}_{side}.png", png.tobytes())
            stamps.append((index, *capture_times(pair)))  # each view's own time
            if pair.truth is not None:
                truths.append((index, pair.truth))
            if len(stamps) % STAMPS_EVERY == 0:
                flush()
    finally:
        flush()
    return {"pairs": len(stamps), "out": str(out), "source": source.status()}


def _record_config(args: argparse.Namespace):
    overrides = list(args.set) + [f"cameras.left={json.dumps(args.left)}", f"cameras.right={json.dumps(args.right)}"]
    if args.fps is not None:
        overrides.append(f"cameras.fps={args.fps!r}")
    return load_config(args.config, overrides)


def run_record(args: argparse.Namespace) -> int:
    """``ranging record``."""
    from service.cli.record_mcap import run_record_mcap
    from service.io.cameras import open_pair_source

    check_limits(args.count, args.seconds)
    config = _record_config(args)
    stop = threading.Event()
    if str(args.out).endswith(".mcap"):
        previous = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        try:
            summary = run_record_mcap(args, config, stop)
        finally:
            signal.signal(signal.SIGTERM, previous)
        return _record_report(args, summary)
    check_writable(args.out, is_dir=True)  # before the cameras are opened
    source = open_pair_source(config.cameras, sim_config=config.sim)
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        summary = record(source, args.out, count=args.count, seconds=args.seconds, stop=stop)
    except KeyboardInterrupt:  # Ctrl-C: what was written is flushed by record()'s finally
        summary = {"pairs": "?", "out": args.out, "source": source.status()}
    finally:
        signal.signal(signal.SIGTERM, previous)
        source.close()
    return _record_report(args, summary)


def _record_report(args: argparse.Namespace, summary: dict) -> int:
    """The line ``record`` ends with; 1 when no pair was recorded."""
    state = summary["source"]
    extra = f" ({state.get('state')}: {state.get('detail')})" if state.get("state") not in ("ok", "ended") else ""
    if summary["pairs"] == 0:
        extra = extra.replace(", still retrying", "")
        print(
            f"ranging record: 0 pairs recorded to {summary['out']}{extra or ' (the source gave none)'}; "
            f"check the sources ({args.left}{' ' + args.right if args.right else ''}, e.g. ls -l /dev/v4l/by-path/)",
            file=sys.stderr,
            flush=True,
        )
        return 1
    print(f"recorded {summary['pairs']} pairs to {summary['out']}{extra}")
    return 0


# --------------------------------------------------------------------------------------------
# listen


WIDTH = 80  # the terminal block is laid out for this many columns (wider terminals: as is)
STALE_S = 3.0  # a status or objects message older than this is marked as old in the block
NOTHING_WAIT_S = 10.0  # --wait default: give up (exit 1) when nothing arrives within this


def _num(value: Any, digits: int = 1) -> str:
    if isinstance(value, (list, tuple)) and value:  # a vector (motion_px_s: [vx, vy]): its components
        return ",".join(_num(v, digits) for v in value)
    return f"{value:.{digits}f}" if isinstance(value, (int, float)) and not isinstance(value, bool) else "?"


def format_object(obj: dict) -> str:
    """One object as ``ball#1 1.23 m -5.2° fused conf 0.90`` (source, then the confidence)."""
    bearing = obj.get("bearing_rad")
    bearing_txt = f"{math.degrees(bearing):+.1f}°" if isinstance(bearing, (int, float)) else "?°"
    distance = obj.get("distance_m")
    distance_txt = f"{distance:.2f} m" if isinstance(distance, (int, float)) else "? m"
    return (
        f"{obj.get('label', '?')}#{obj.get('id', '?')} {distance_txt} {bearing_txt} "
        f"{obj.get('source', '?')} conf {_num(obj.get('confidence'), 2)}"
    )


def format_objects(robot: str, message: Any) -> str:
    """An objects message on one line."""
    if not isinstance(message, dict):
        return f"{robot} objects: (not a map)"
    objects = message.get("objects") if isinstance(message.get("objects"), list) else []
    body = "; ".join(format_object(o) for o in objects if isinstance(o, dict)) or "none"
    return f"{robot} objects seq={message.get('seq')} frame={message.get('frame')} [{len(objects)}] {body}"


def _part_state(message: dict, key: str) -> str | None:
    part = message.get(key)
    if isinstance(part, dict):
        return str(part.get("state", "?"))
    return None


def format_status(robot: str, message: Any) -> str:
    """A status message on one line: state, rate, latency, the parts' states, counters, detail."""
    if not isinstance(message, dict):
        return f"{robot} status: (not a map)"
    fields = [f"fps={_num(message.get('fps'))}"] if "fps" in message else []
    for key in ("latency_ms", "skew_ms", "motion_px_s", "skew_compensation_px"):
        if message.get(key) is not None:
            fields.append(f"{key}={_num(message.get(key))}")
    for key in ("cameras", "serial", "zenoh"):
        state = _part_state(message, key)
        if state is not None:
            fields.append(f"{key}={state}")
    counters = message.get("counters")
    if isinstance(counters, dict):
        fields += [f"{k}={counters[k]}" for k in ("frames", "dropped", "errors") if k in counters]
    detail = message.get("detail")
    text = f"{robot} status {message.get('state', '?')} " + " ".join(fields)
    if detail and detail not in ("running", message.get("state")):
        text += f" ({detail})"
    return text.rstrip()


def _fit(line: str, width: int) -> str:
    return line if len(line) <= width else line[: width - 1] + "…"


def _wrap(prefix: str, items: list[str], width: int) -> list[str]:
    """``prefix`` then the items, continued on indented lines within ``width``."""
    lines, current = [], prefix
    for item in items:
        if len(current) + 1 + len(item) > width and current.strip():
            lines.append(current)
            current = " " * len(prefix)
        current += " " + item
    lines.append(current)
    return lines


class ListenView:
    """What ``listen`` shows: the latest objects, sectors and status per robot."""

    def __init__(self, stream: TextIO, *, tty: bool, width: int = WIDTH):
        self.stream = stream
        self.tty = tty
        self.width = max(40, width)
        self.lock = threading.Lock()
        self.latest: dict[str, dict[str, Any]] = {}
        self.arrived: dict[str, dict[str, float]] = {}  # robot -> kind -> monotonic s
        self.objects_seen = 0
        self.received = 0  # every message, of any kind
        self.dirty = False
        self.broken = False  # the output went away (a closed pipe)

    def on_message(self, kind: str, robot: str, message: Any) -> None:
        with self.lock:
            entry = self.latest.setdefault(robot, {})
            if kind == "alive" and entry.get("alive") == message:
                return  # the same token seen twice (subscriber history and query)
            entry[kind] = message
            self.arrived.setdefault(robot, {})[kind] = time.monotonic()
            self.received += 1
            if kind == "objects":
                self.objects_seen += 1
            self.dirty = True
            if not self.tty:
                line = None
                if kind == "objects":
                    line = format_objects(robot, message)
                elif kind == "status":
                    line = format_status(robot, message)
                elif kind == "alive":
                    line = f"{robot} {'alive' if message.get('alive') else 'gone'}"
                if line and not self.broken:
                    try:
                        self.stream.write(line + "\n")
                        self.stream.flush()
                    except (BrokenPipeError, ValueError, OSError):  # `ranging listen | head`: stop quietly
                        self.broken = True

    def _age(self, robot: str, kind: str, now: float) -> float | None:
        t = self.arrived.get(robot, {}).get(kind)
        return None if t is None else now - t

    def _robot_lines(self, robot: str, entry: dict, now: float) -> list[str]:
        alive = entry.get("alive", {}).get("alive") if isinstance(entry.get("alive"), dict) else None
        head = f"robot {robot}" + {True: " (alive)", False: " (gone)", None: ""}[alive]
        lines = []
        status = entry.get("status")
        if isinstance(status, dict):
            head += f"  {status.get('state', '?')}: {status.get('detail', '')}".rstrip(": ")
            age = self._age(robot, "status", now)
            if age is not None and age > STALE_S:
                head += f"  [status {age:.0f} s old]"
            latency = f"latency {_num(status.get('latency_ms'))} ms"
            if status.get("latency_p95_ms") is not None:
                latency += f" (p95 {_num(status.get('latency_p95_ms'))})"
            counters = status.get("counters") if isinstance(status.get("counters"), dict) else {}
            rate = [
                f"{_num(status.get('fps'))} fps",
                latency,
                f"skew {_num(status.get('skew_ms'))} ms",
                *(
                    [f"turn {_num(status.get('motion_px_s'))} px/s → {_num(status.get('skew_compensation_px'))} px"]
                    if status.get("motion_px_s") is not None
                    else []
                ),
                f"pairs {counters.get('frames', '?')}",
                f"dropped {counters.get('dropped', '?')}",
            ]
            lines.append("  " + "  ".join(rate))
            parts = [
                f"{key} {_part_state(status, key)}"
                for key in ("cameras", "serial", "zenoh")
                if _part_state(status, key) is not None
            ]
            if parts:
                lines.append("  " + "  ".join(parts))
        elif status is not None:
            lines.append("  status: (not a map)")
        objects = entry.get("objects")
        if isinstance(objects, dict):
            items = [o for o in objects.get("objects") or [] if isinstance(o, dict)]
            title = f"  objects seq {objects.get('seq')}: {len(items) or 'none'}"
            age = self._age(robot, "objects", now)
            if age is not None and age > STALE_S:
                title += f"  [{age:.0f} s old]"
            lines.append(title)
            for obj in items:
                lines.append("    " + format_object(obj))
        elif objects is not None:
            lines.append("  objects: (not a map)")
        sectors = entry.get("sectors")
        if isinstance(sectors, dict):
            values = sectors.get("distances_m") or sectors.get("sectors") or []
            cells = ["--" if v is None else f"{v:.2f}" for v in values if v is None or isinstance(v, (int, float))]
            lines += _wrap("  sectors m", cells, self.width)
        return [head] + lines

    def render(self, header: str, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        with self.lock:
            lines = [header]
            if not self.latest:
                lines.append("  waiting for ranging/<robot>/… messages")
            for robot in sorted(self.latest):
                lines += self._robot_lines(robot, self.latest[robot], now)
            self.dirty = False
            return "\n".join(_fit(line, self.width) for line in lines)


def _listen_zenoh(args: argparse.Namespace) -> ZenohConfig:
    if args.config or args.set:
        zc = load_config(args.config, args.set).zenoh
    else:
        zc = ZenohConfig(mode="peer", connect=(DEMO_ZENOH_ENDPOINT,), multicast_scouting=False)
    import dataclasses

    connect = tuple(args.connect) if args.connect else zc.connect
    mode = args.mode or ("peer" if zc.mode == "router" else zc.mode)
    try:
        return dataclasses.replace(zc, mode=mode, connect=connect, listen=())
    except TypeError as exc:  # pragma: no cover - dataclass misuse
        raise ConfigError(str(exc)) from None


def nothing_received(robot: str, endpoints: tuple[str, ...], seconds: float) -> str:
    """The one line ``listen`` prints when nothing arrived (exit 1)."""
    who = "any robot" if robot == "*" else robot
    where = ", ".join(endpoints) or "multicast scouting"
    return (
        f"ranging listen: nothing received from {who} at {where} in {seconds:.0f} s "
        f"(is `ranging serve` running there, listening on that port? see zenoh.listen in ranging.toml)"
    )


def run_listen(args: argparse.Namespace) -> int:
    """``ranging listen``: 0 after a normal end, 1 when nothing arrived."""
    from service.core.config import _check_endpoint, _check_robot_id
    from service.io.zenoh_io import ZenohSubscriber

    if args.robot != "*" and _check_robot_id(args.robot):
        raise ConfigError(f"--robot {args.robot!r}: {_check_robot_id(args.robot)}")
    for endpoint in args.connect or ():
        if _check_endpoint(endpoint):
            raise ConfigError(f"--connect {endpoint!r}: must be {_check_endpoint(endpoint)}")
    check_limits(args.count, args.seconds)
    if not (args.wait >= 0 and math.isfinite(args.wait)):
        raise ValueError(f"--wait must be >= 0 seconds, got {args.wait}")
    zc = _listen_zenoh(args)
    tty = sys.stdout.isatty()
    import shutil

    view = ListenView(sys.stdout, tty=tty, width=shutil.get_terminal_size((WIDTH, 24)).columns if tty else WIDTH)
    header = (
        f"ranging listen: ranging/{args.robot}/… via {', '.join(zc.connect) or 'scouting'} ({zc.mode}); Ctrl-C quits"
    )
    if not tty:
        print(header, flush=True)
    started = time.monotonic()
    subscriber = ZenohSubscriber(zc, view.on_message, robot_id=args.robot)
    t_end = None if args.seconds is None else started + args.seconds
    gave_up = False
    try:
        while (t_end is None or time.monotonic() < t_end) and not view.broken:
            if args.count is not None and view.objects_seen >= args.count:
                break
            if args.wait and view.received == 0 and time.monotonic() - started >= args.wait:
                gave_up = True
                break
            if tty and (view.dirty or view.latest):  # redraw for the ages too
                try:
                    sys.stdout.write("\x1b[H\x1b[J" + view.render(header) + "\n")  # home, clear, block
                    sys.stdout.flush()
                except (BrokenPipeError, OSError):
                    break
            time.sleep(0.1 if view.dirty or not tty else 0.5)
    except KeyboardInterrupt:
        pass
    finally:
        subscriber.close()
    if view.broken:
        try:  # keep Python from complaining about the closed pipe at exit
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
    if view.received == 0 and (gave_up or t_end is not None):
        print(nothing_received(args.robot, zc.connect, time.monotonic() - started), file=sys.stderr, flush=True)
        return 1
    return 0
