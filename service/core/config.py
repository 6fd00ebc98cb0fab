"""The service's one frozen configuration: TOML (``deploy/ranging.toml``) plus ``--set key=value``.

Everything is validated at load: an unknown key, a wrong type or an out-of-range value raises
:class:`service.core.errors.ConfigError` with one message naming the key and the file (or ``--set``).
The CLI turns that into exit code 2.

Layering (later wins): built-in defaults (identical to ``deploy/ranging.toml``) → the ``--demo``
defaults when asked for → the TOML file → the ``--set`` overrides, in order.

``--set`` values are parsed as TOML values, then JSON, else taken as a bare string::

    --set robot_id=r2  --set cameras.fps=0  --set 'zenoh.connect=["tcp/127.0.0.1:7447"]'
    --set detect.colours.0.min_area_px=40          # a list element by index
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from service.core.config_markers import MarkerProblem, MarkersConfig
from service.core.config_ros2 import Ros2Config
from service.core.config_sections import MotionConfig, SimConfig, _opt
from service.core.errors import ConfigError

__all__ = [
    "CamerasConfig",
    "ColourConfig",
    "Config",
    "DetectConfig",
    "FoxgloveConfig",
    "MotionConfig",
    "ObstaclesConfig",
    "RecordConfig",
    "Ros2Config",
    "SectorsConfig",
    "SerialConfig",
    "SimConfig",
    "StereoConfig",
    "ZenohConfig",
    "DEFAULT_CONFIG_PATH",
    "DEFAULT_ZENOH_LISTEN",
    "DEMO_ZENOH_ENDPOINT",
    "load_config",
    "parse_override",
    "to_dict",
]

# The documented default file (copied to /etc/ranging/ranging.toml by deploy/install.sh).
DEFAULT_CONFIG_PATH = Path(__file__).resolve().parents[2] / "deploy" / "ranging.toml"
# Where `ranging serve --demo` listens and `ranging listen` connects by default (loopback only).
DEMO_ZENOH_ENDPOINT = "tcp/127.0.0.1:7448"
# Where the daemon listens by default (peer and router mode): Zenoh's well-known port on every
# interface, so `ranging listen --connect tcp/<robot>:7447` reaches a robot on the default config
# (zenoh's own default would be a random port). A client does not listen (it goes through its router).
DEFAULT_ZENOH_LISTEN = "tcp/0.0.0.0:7447"

_ROBOT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # one Zenoh key chunk: no '/', '*', '$', '?', '#'
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|serial)/.+")


_PORTED = ("tcp", "udp", "tls", "quic", "ws")  # protocols whose address is host:port


def _endpoint_problem(value: str, *, min_port: int) -> str | None:
    if not _ENDPOINT.match(value):
        return "a Zenoh endpoint like tcp/127.0.0.1:7447"
    proto, address = value.split("/", 1)
    if proto not in _PORTED:
        return None
    address = re.split(r"[?#]", address, maxsplit=1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        return f"{proto}/HOST:PORT, like {proto}/127.0.0.1:7447"
    if not min_port <= int(port) <= 65535:
        return f"a port within {min_port}-65535 (got {int(port)}), like {proto}/{host}:7447"
    return None


def _check_endpoint(value: str) -> str | None:
    """A connect endpoint: ``proto/host:port`` with port 1-65535."""
    return _endpoint_problem(value, min_port=1)


def _check_listen_endpoint(value: str) -> str | None:
    """A listen endpoint: port 0 (any free port) allowed."""
    return _endpoint_problem(value, min_port=0)


def _check_robot_id(value: str) -> str | None:
    return None if _ROBOT_ID.match(value) else "1-64 characters of A-Z a-z 0-9 _ - (one Zenoh key chunk)"


def _check_camera_url(value: str) -> str | None:
    if value == "" or value.startswith(("v4l2:", "file:", "sim:", "mcap:")):
        return None
    return 'a source URL: "v4l2:/dev/...", "file:DIR", "mcap:FILE", "sim:" (or "" for the right view of the others)'


_ROS_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")  # one ROS 2 name token (rcl's rules)


def _check_host_port(value: str) -> str | None:
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        return 'HOST:PORT (port 0-65535), like "127.0.0.1:8765"'
    return None


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session: mode, endpoints, scouting; ``config_file`` (json5) for TLS / access control."""

    mode: str = _opt("peer", choices=("peer", "client", "router"))
    connect: tuple[str, ...] = _opt((), check=_check_endpoint)
    # peer and router mode only (a client is reached through its router); [] = zenoh's default
    listen: tuple[str, ...] = _opt((DEFAULT_ZENOH_LISTEN,), check=_check_listen_endpoint)
    multicast_scouting: bool = True
    # Base zenoh json5 config (TLS certificates, access control); the keys above are applied on top.
    config_file: str = ""
    # Reconnection: retry period bounds for connect endpoints (ms). Zenoh retries forever.
    retry_min_ms: int = _opt(200, min=10, max=60_000)
    retry_max_ms: int = _opt(1000, min=10, max=600_000)


@dataclass(frozen=True)
class SerialConfig:
    """The microcontroller link: a path or pyserial URL ("" = none; with --demo a pty is created)."""

    url: str = ""
    baud: int = _opt(115200, min=1200, max=4_000_000)
    queue_frames: int = _opt(8, min=1, max=1024)
    # "ranging": the COBS frames of firmware_link/PROTOCOL.md; "mavlink": MAVLink 2 for a flight
    # controller (firmware_link/MAVLINK.md): HEARTBEAT 1 Hz, OBSTACLE_DISTANCE per sector scan
    protocol: str = _opt("ranging", choices=("ranging", "mavlink"))
    mavlink_sysid: int = _opt(1, min=1, max=255)  # the vehicle's SYSID_THISMAV
    mavlink_compid: int = _opt(196, min=1, max=255)  # MAV_COMP_ID_OBSTACLE_AVOIDANCE
    # OBSTACLE_DISTANCE layout: 0 = one element per sector (ArduPilot); 5 = a 5° grid (PX4)
    mavlink_grid_deg: float = _opt(0.0, min=0.0, max=120.0)


@dataclass(frozen=True)
class CamerasConfig:
    """Frame sources by URL (see service/io/cameras/). ``fps``: None = the source's own rate."""

    left: str = _opt("v4l2:/dev/ranging/left", check=_check_camera_url)
    right: str = _opt("v4l2:/dev/ranging/right", check=_check_camera_url)
    # Frames per second; 0 = as fast as the pipeline reads (file:/sim:); None ("auto" in TOML) =
    # the stamps of a file: recording, else 30.
    fps: float | None = _opt(None, min=0.0, max=240.0)
    loop: bool = False
    width: int = _opt(320, min=16, max=4096)
    height: int = _opt(240, min=16, max=4096)
    max_skew_ms: float = _opt(20.0, min=0.0, max=1000.0)
    # None ("auto" in TOML) = the camera's automatic mode; a number locks it.
    # Both cameras get the same values (locked where the driver allows: the status's
    # cameras.controls_left/right tell); the matcher does not depend on it (stereo.cost).
    exposure: float | None = _opt(None, min=1.0, max=100_000.0)  # V4L2 exposure_absolute, 100 µs units
    gain: float | None = _opt(None, min=0.0, max=10_000.0)  # V4L2 gain, the driver's units
    white_balance: float | None = _opt(None, min=1000.0, max=12_000.0)  # kelvin
    format: str = _opt("auto", choices=("auto", "yuyv", "mjpg"))  # auto: YUYV where offered, else MJPG
    fourcc: str = _opt("MJPG", choices=("MJPG", "YUYV"))  # older key: "YUYV" with format "auto" = "yuyv"
    # a v4l2 camera that has not opened for this long makes the source (and the status) "failed";
    # it is still retried. 0 = never fail, stay "degraded".
    fail_after_s: float = _opt(30.0, min=0.0, max=86_400.0)


@dataclass(frozen=True)
class StereoConfig:
    """Disparity method and its main parameters (service/stereo/matcher.py)."""

    method: str = _opt("cbma", choices=("cbma", "cbma-adaptive", "bm", "sgbm"))
    # The search range: disparities that reach min_range_m with this rig's calibration
    # (service.fusion.depth.search_range_px); nearer objects are reported "too close". max_disparity > 0
    # fixes the range instead.
    min_range_m: float = _opt(0.3, min=0.05, max=20.0)
    max_disparity: int = _opt(0, min=0, max=512)
    window: int = _opt(13, min=3, max=63)
    cost: str = _opt("xsobel", choices=("xsobel", "rank", "sad"))  # CBMA's matching cost (sad: the paper's)
    # Rectification drift watch: every row_check_frames pairs, the vertical misalignment is
    # measured on textured blocks; above row_error_max_px the status goes degraded.
    row_check_frames: int = _opt(30, min=0, max=100_000)  # 0: off
    row_error_max_px: float = _opt(1.0, min=0.1, max=10.0)
    row_compensation: bool = False  # shift the right view by the measured whole-row offset
    temporal: bool = False  # CBMA searches near the previous pair's disparities where nothing changed (README)


@dataclass(frozen=True)
class ColourConfig:
    """One ``[[detect.colours]]`` entry; HSV in OpenCV's ranges (H 0-179, S and V 0-255).

    The detector's class is built from it by `service.detect.classes.classes_from_config`.
    """

    label: str
    hsv_low: tuple[int, int, int]
    hsv_high: tuple[int, int, int]
    min_area_px: int = _opt(30, min=1, max=1_000_000)
    kind: str = _opt("ball", choices=("ball", "post", "blob"))
    radius_cm: float = _opt(0.0, min=0.0, max=1000.0)  # balls: their radius (0 = unknown)


def _default_colours() -> tuple[ColourConfig, ...]:
    # An orange ball (the RoboCup classic); radius of a size-1 / mini ball.
    return (ColourConfig("ball", (4, 140, 50), (24, 255, 255), 30, "ball", 6.0),)


@dataclass(frozen=True)
class ObstaclesConfig:
    """Obstacles: stereo points above the floor in a height band, clustered into objects (also the sectors' points)."""

    enabled: bool = True
    max_distance_m: float = _opt(2.0, min=0.05, max=100.0)
    min_area_px: int = _opt(150, min=1, max=1_000_000)
    min_height_m: float = _opt(0.05, min=0.0, max=5.0)  # the band above the floor that is an obstacle, m
    max_height_m: float = _opt(1.5, min=0.01, max=10.0)


@dataclass(frozen=True)
class DetectConfig:
    """Detectors: colour classes, the disparity obstacle detector and fiducial markers."""

    colours: tuple[ColourConfig, ...] = _opt(factory=_default_colours)
    obstacles: ObstaclesConfig = _opt(factory=ObstaclesConfig)
    markers: MarkersConfig = _opt(factory=MarkersConfig)
    # colour classes searched over the whole left view every N pairs, around the tracked objects
    # between (service/daemon/colour_inputs.py; a new object is found within N pairs; 1: every pair)
    colour_scan_every: int = _opt(8, min=1, max=100)
    # YUYV cameras: the colour converted again where it is read, each pixel's chroma interpolated
    colour_chroma: bool = False


@dataclass(frozen=True)
class SectorsConfig:
    """The sector scan over the field of view."""

    count: int = _opt(16, min=1, max=360)
    max_distance_m: float = _opt(5.0, min=0.05, max=100.0)


@dataclass(frozen=True)
class RigConfig:
    """A known mount of the left camera (height_m 0: not known); moved_*: the floor check's tolerances."""

    height_m: float = _opt(0.0, min=0.0, max=10.0)
    pitch_deg: float = _opt(0.0, min=-30.0, max=89.0)  # down-tilt
    roll_deg: float = _opt(0.0, min=-45.0, max=45.0)
    moved_height_m: float = _opt(0.04, min=0.001, max=1.0)
    moved_angle_deg: float = _opt(1.5, min=0.05, max=45.0)


@dataclass(frozen=True)
class FoxgloveConfig:
    """The Foxglove live view: a WebSocket server (service/io/foxglove_view.py)."""

    enabled: bool = False
    listen: str = _opt("127.0.0.1:8765", check=_check_host_port)


@dataclass(frozen=True)
class RecordConfig:
    """``ranging serve --record FILE.mcap``: both views, objects, scan and status to an MCAP file."""

    mcap: str = ""  # "" = no recording; the file must not exist yet
    image_format: str = _opt("jpeg", choices=("jpeg", "png"))


@dataclass(frozen=True)
class Config:
    """The whole service configuration (frozen; build it with :func:`load_config`)."""

    robot_id: str = _opt("robot1", check=_check_robot_id)
    zenoh: ZenohConfig = _opt(factory=ZenohConfig)
    serial: SerialConfig = _opt(factory=SerialConfig)
    cameras: CamerasConfig = _opt(factory=CamerasConfig)
    calibration: str = ""  # a calibration file ("" = none; the sim brings its own)
    table: str = ""  # an adapted-scale table file ("" = none)
    stereo: StereoConfig = _opt(factory=StereoConfig)
    motion: MotionConfig = _opt(factory=MotionConfig)
    detect: DetectConfig = _opt(factory=DetectConfig)
    sectors: SectorsConfig = _opt(factory=SectorsConfig)
    rig: RigConfig = _opt(factory=RigConfig)
    status_hz: float = _opt(1.0, min=0.1, max=100.0)
    sim: SimConfig = _opt(factory=SimConfig)
    ros2: Ros2Config = _opt(factory=Ros2Config)
    foxglove: FoxgloveConfig = _opt(factory=FoxgloveConfig)
    record: RecordConfig = _opt(factory=RecordConfig)
    demo: bool = _opt(False, internal=True)  # set by --demo only: serial.url "" then means "create a pseudo-terminal"
    source: str = field(default="<defaults>", compare=False)  # where it came from (messages)


# The --demo layer: runs anywhere without hardware.
_DEMO_LAYER: dict[str, Any] = {
    "demo": True,
    "cameras": {"left": "sim:", "right": "", "fps": 30.0, "loop": True},
    "zenoh": {"mode": "peer", "listen": [DEMO_ZENOH_ENDPOINT], "connect": [], "multicast_scouting": False},
    "serial": {"url": ""},
    # the sim is the paper's rig (f = 586 px, B = 16 cm): at 320 px wide it measures from 0.59 m
    "stereo": {"min_range_m": 0.6},
    # the simulated robot turns now and then, its two free-running cameras 10 ms apart, so that the
    # live view shows the motion compensation at work (issue 18; 0 and 0 give a still, synchronised rig)
    "sim": {"turn_rate_rad_s": 1.5, "skew_ms": 10.0},
}

_AUTO_KEYS = {"fps", "exposure", "gain", "white_balance"}  # "auto" in TOML → None


# --------------------------------------------------------------------------------------------
# Building a dataclass from a plain dict, with precise errors.


class _Invalid(Exception):
    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key
        self.message = message


def _describe(value: Any) -> str:
    text = json.dumps(value, default=str) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Convert a TOML/JSON value to the annotated type ``tp`` or raise _Invalid."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if value is None or (
            isinstance(value, str) and value.lower() == "auto" and key.rsplit(".", 1)[-1] in _AUTO_KEYS
        ):
            if type(None) in args:
                return None
        return _convert(value, non_none[0], key)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise _Invalid(key, f"expected a table, got {_describe(value)}")
        return _build(tp, value, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _Invalid(key, f"expected a list, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}.{i}") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _Invalid(key, f"expected a list of {len(args)} values, got {_describe(value)}")
        return tuple(_convert(v, a, f"{key}.{i}") for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise _Invalid(key, f"expected true or false, got {_describe(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _Invalid(key, f"expected an integer, got {_describe(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _Invalid(key, f"expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise _Invalid(key, f"expected a finite number, got {value}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _Invalid(key, f"expected a string, got {_describe(value)}")
        return value
    raise TypeError(f"config type {tp!r} not supported")  # programming error


def _check(value: Any, meta: typing.Mapping[str, Any], key: str) -> None:
    many = isinstance(value, tuple)
    for index, item in enumerate(value if many else (value,)):
        key_i = f"{key}.{index}" if many else key
        if item is None:
            continue
        if "choices" in meta and item not in meta["choices"]:
            raise _Invalid(key_i, f"must be one of {', '.join(map(repr, meta['choices']))}, got {_describe(item)}")
        if "min" in meta and isinstance(item, (int, float)) and item < meta["min"]:
            raise _Invalid(key_i, f"must be >= {meta['min']}, got {item}")
        if "max" in meta and isinstance(item, (int, float)) and item > meta["max"]:
            raise _Invalid(key_i, f"must be <= {meta['max']}, got {item}")
        if "check" in meta:
            problem = meta["check"](item)
            if problem:
                raise _Invalid(key_i, f"must be {problem}, got {_describe(item)}")


def _build(cls: type, data: dict, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name: f for f in dataclasses.fields(cls) if not (cls is Config and f.name == "source")}
    for name in data:
        if name not in names:
            full = f"{prefix}.{name}" if prefix else name
            known = ", ".join(sorted(n for n in names if not names[n].metadata.get("internal")))
            raise _Invalid(full, f"unknown key (known here: {known})")
    kwargs = {}
    for name, f in names.items():
        full = f"{prefix}.{name}" if prefix else name
        if name in data:
            value = _convert(data[name], hints[name], full)
            _check(value, f.metadata, full)
            kwargs[name] = value
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise _Invalid(full, "missing (required)")
    return cls(**kwargs)


def _cross_checks(config: Config) -> None:
    z = config.zenoh
    if z.retry_min_ms > z.retry_max_ms:
        raise _Invalid("zenoh.retry_min_ms", f"must be <= zenoh.retry_max_ms ({z.retry_max_ms}), got {z.retry_min_ms}")
    if z.mode == "client" and not z.connect and not z.multicast_scouting:
        raise _Invalid("zenoh.connect", "client mode needs a connect endpoint when multicast scouting is off")
    if config.stereo.window % 2 == 0:
        raise _Invalid("stereo.window", f"must be odd (3, 5, ... 63; 13 is the default), got {config.stereo.window}")
    c = config.cameras
    if c.left == "":
        raise _Invalid("cameras.left", "must name a source")
    if c.left.startswith("v4l2:") and not c.right.startswith("v4l2:"):
        raise _Invalid("cameras.right", f"must be a v4l2: device when cameras.left is one, got {_describe(c.right)}")
    # file: and sim: give both views from cameras.left; a v4l2 right (the default) is then ignored.
    if c.right and not c.left.startswith("v4l2:") and not c.right.startswith("v4l2:") and c.right != c.left:
        raise _Invalid("cameras.right", f'must be "" when cameras.left is {c.left!r}: one URL gives both views')
    if c.left.startswith("v4l2:") and c.left == c.right:
        raise _Invalid("cameras.right", "must be a different device from cameras.left")
    if config.ros2.enabled and not _ROS_TOKEN.match(config.robot_id):
        raise _Invalid(
            "robot_id",
            f"must be a ROS name token with ros2.enabled (letters, digits and _, not starting with a digit; "
            f"it names /<robot_id>/ranging/scan), got {_describe(config.robot_id)}",
        )
    if config.motion.twist_topic and (config.motion.source != "zenoh" or not config.ros2.enabled):
        raise _Invalid("motion.twist_topic", 'needs motion.source = "zenoh" and ros2.enabled = true')
    labels = [k.label for k in config.detect.colours]
    for i, klass in enumerate(config.detect.colours):
        key = f"detect.colours.{i}"
        if not klass.label or len(set(labels)) != len(labels) and labels.count(klass.label) > 1:
            raise _Invalid(f"{key}.label", f"must be a unique, non-empty label, got {klass.label!r}")
        for j, name in enumerate("hsv"):
            top = 179 if name == "h" else 255
            lo, hi = klass.hsv_low[j], klass.hsv_high[j]
            if not 0 <= lo <= top or not 0 <= hi <= top:
                raise _Invalid(f"{key}.hsv_low", f"{name.upper()} must be within 0..{top} (OpenCV HSV), got {lo}..{hi}")
            # hue may wrap (red: low > high); saturation and value may not
            if name != "h" and lo > hi:
                raise _Invalid(f"{key}.hsv_low", f"{name.upper()} low {lo} above high {hi}")
        if klass.kind == "ball" and klass.radius_cm <= 0:
            raise _Invalid(f"{key}.radius_cm", "a ball needs its radius (> 0 cm)")


# --------------------------------------------------------------------------------------------
# Overrides and layering.


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``key=value`` into the key path and the parsed value (TOML, then JSON, else a string)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: empty key")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw  # a bare string: --set robot_id=r2, --set cameras.left=file:/data/run
    return key.split("."), value


def _set_path(data: dict, path: list[str], value: Any, origin: str) -> None:
    node: Any = data
    for depth, part in enumerate(path[:-1]):
        if isinstance(node, list):
            node = node[_index(node, part, path[: depth + 1], origin)]
            continue
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        elif not isinstance(child, (dict, list)):
            raise ConfigError(f"{'.'.join(path[: depth + 1])}: is a value, not a table ({origin})")
        node = child
    last = path[-1]
    if isinstance(node, list):
        node[_index(node, last, path, origin)] = value
    else:
        node[last] = value


def _index(node: list, part: str, path: list[str], origin: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ConfigError(f"{'.'.join(path)}: no element {part} (the list has {len(node)}) ({origin})")
    return int(part)


def _merge(base: dict, layer: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in layer.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def to_dict(config: Any) -> Any:
    """The config as plain TOML-like data (tuples → lists, None kept); inverse of the loader."""
    if dataclasses.is_dataclass(config):
        skip = "source" if isinstance(config, Config) else None  # where it came from, not a key
        return {f.name: to_dict(getattr(config, f.name)) for f in dataclasses.fields(config) if f.name != skip}
    if isinstance(config, tuple):
        return [to_dict(v) for v in config]
    return config


def _strip_none(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _strip_none(v) for k, v in data.items() if v is not None}
    if isinstance(data, list):
        return [_strip_none(v) for v in data]
    return data


def load_config(path: str | Path | None = None, overrides: Iterable[str] = (), *, demo: bool = False) -> Config:
    """Build the frozen :class:`Config`.

    Parameters
    ----------
    path : a TOML file, or None for the built-in defaults (same values as deploy/ranging.toml).
    overrides : ``key=value`` strings (``--set``), applied in order after the file.
    demo : start from the ``--demo`` defaults (sim cameras, Zenoh peer on loopback, pty serial).

    Raises
    ------
    ConfigError : one message naming the key and the file (or ``--set``).
    """
    data: dict = _strip_none(to_dict(Config()))
    if demo:
        data = _merge(data, _DEMO_LAYER)
    source = "<defaults>"
    if path is not None:
        source = str(path)
        try:
            with open(path, "rb") as handle:
                layer = tomllib.load(handle)
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: is a directory, not a config file") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
        if "demo" in layer:
            raise ConfigError(f"demo: not a config key, use `ranging serve --demo` ({path})")
        # A table replaces the whole default list of colour classes (not merged element-wise).
        data = _merge(data, layer)
    origin_of: dict[str, str] = {}
    for text in overrides:
        keys, value = parse_override(text)
        shown = text if text.isprintable() else repr(text)
        if keys == ["demo"]:
            raise ConfigError(f"demo: not a config key, use `ranging serve --demo` (--set {shown})")
        _set_path(data, keys, value, f"--set {shown}")
        origin_of[".".join(keys)] = f"--set {shown}"
    try:
        config = _build(Config, data, "")
        _cross_checks(config)
    except (_Invalid, MarkerProblem) as exc:
        where = next(
            (
                o
                for k, o in reversed(origin_of.items())
                if exc.key == k or exc.key.startswith(k + ".") or k.startswith(exc.key + ".")
            ),
            None,
        )
        where = where or ("the --demo defaults" if path is None and demo else source)
        message = f"{exc.key}: {exc.message} ({where})"
        raise ConfigError(message.replace("\n", "\\n").replace("\r", "\\r")) from None
    return dataclasses.replace(config, source=source)
