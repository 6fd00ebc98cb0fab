"""The one module holding a Zenoh session: publishers, liveliness token, the range queryable.

Keys (``<id>`` = ``Config.robot_id``)::

    ranging/<id>/objects     msgpack map per processed pair
    ranging/<id>/sectors     the sector scan
    ranging/<id>/status      service status (1 Hz)
    ranging/<id>/sim/truth   the sim's truth (sim sources only)
    ranging/<id>/alive       liveliness token
    ranging/<id>/range       queryable: ``?u=…;v=…`` or ``?roi=x0,y0,x1,y1``
    ranging/<id>/motion/in   subscribed with ``[motion] source = "zenoh"``: the robot's yaw rate,
                             a msgpack (or JSON) map ``{"yaw_rate_rad_s": float}`` (REP 103:
                             positive counter-clockwise seen from above)

Payloads are msgpack maps (``use_bin_type=True``). Publishers are declared once and reused.

Reconnection: in peer and router mode zenoh itself retries the ``connect`` endpoints (a router
down at start or restarted later is picked up within ``retry_max_ms``). A zenoh *client* cannot
open a session without a router, so in client mode the session is (re)opened by a background
thread with backoff; publications before that are dropped and counted, never raised.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from typing import Any, Callable

import msgpack
import numpy as np
import zenoh

from service.core.config import ZenohConfig
from service.core.errors import ConfigError, RangingError

log = logging.getLogger(__name__)

__all__ = [
    "ZenohOutput",
    "ZenohSubscriber",
    "build_zenoh_config",
    "keys",
    "motion_input",
    "open_session",
    "pack",
    "unpack",
]


def keys(robot_id: str) -> dict[str, str]:
    """The service's key expressions for ``robot_id`` (``*`` allowed for subscribers)."""
    base = f"ranging/{robot_id}"
    return {
        "objects": f"{base}/objects",
        "sectors": f"{base}/sectors",
        "status": f"{base}/status",
        "truth": f"{base}/sim/truth",
        "alive": f"{base}/alive",
        "range": f"{base}/range",
        "motion_in": f"{base}/motion/in",
    }


def _default(value: Any) -> Any:
    # numpy scalars and arrays reach messages easily; send them as plain msgpack values
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"cannot encode {type(value).__name__} in a message")


def pack(message: dict) -> bytes:
    """Encode a message map as msgpack (binary type on, numpy values converted)."""
    return msgpack.packb(message, use_bin_type=True, default=_default)


def unpack(data: bytes) -> Any:
    """Decode a msgpack payload (strings as str, bytes as bytes)."""
    return msgpack.unpackb(data, raw=False)


def motion_input(payload: bytes) -> float:
    """The yaw rate (rad/s) of a ``ranging/<id>/motion/in`` payload: a msgpack or JSON map with a
    finite number ``yaw_rate_rad_s``; ValueError naming what is wrong."""
    try:
        message = unpack(payload)
    except Exception:  # msgpack's errors are many; a JSON text is tried next
        try:
            message = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise ValueError("not a msgpack or JSON map") from None
    if not isinstance(message, dict):
        raise ValueError(f"expected a map with yaw_rate_rad_s, got {type(message).__name__}")
    rate = message.get("yaw_rate_rad_s")
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not np.isfinite(rate):
        raise ValueError(f"yaw_rate_rad_s must be a finite number, got {rate!r}")
    return float(rate)


def build_zenoh_config(zc: ZenohConfig, *, mode: str | None = None, connect=None, listen=None) -> zenoh.Config:
    """A ``zenoh.Config`` from :class:`ZenohConfig` (its ``config_file`` first, our keys on top).

    ``mode``/``connect``/``listen`` override the config's (used by ``ranging listen`` and tests).
    Empty ``connect``/``listen`` lists leave the file's (or zenoh's default) endpoints alone.
    A client does not listen (it is reached through its router): ``listen`` applies to peer and
    router mode only, so the default ``tcp/0.0.0.0:7447`` does not get in a client's way.
    """
    if zc.config_file:
        try:
            conf = zenoh.Config.from_file(zc.config_file)
        except Exception as exc:  # zenoh raises ZError for unreadable or invalid files
            raise ConfigError(f"zenoh.config_file: {zc.config_file}: {exc}") from None
    else:
        conf = zenoh.Config()
    mode = mode or zc.mode
    connect = list(zc.connect if connect is None else connect)
    listen = list(zc.listen if listen is None else listen)
    retry = {"period_init_ms": zc.retry_min_ms, "period_max_ms": zc.retry_max_ms, "period_increase_factor": 2}
    settings: list[tuple[str, Any]] = [
        ("mode", mode),
        ("scouting/multicast/enabled", zc.multicast_scouting),
        # a failed endpoint never ends the session; zenoh keeps retrying it in the background
        ("connect/exit_on_failure", False),
        ("connect/retry", retry),
        ("listen/retry", retry),
    ]
    if mode == "router" and not zc.multicast_scouting:
        # nothing to scout for: open at once (zenoh waits scouting/delay, 500 ms, otherwise)
        settings.append(("scouting/delay", 0))
    if mode != "client":
        # bounded wait at open (0 would mean "try once and never retry"; -1 "block forever")
        settings.append(("connect/timeout_ms", max(zc.retry_min_ms, 100)))
    else:
        settings.append(("connect/timeout_ms", max(zc.retry_max_ms, 100)))
    if connect:
        settings.append(("connect/endpoints", connect))
    if listen and mode != "client":
        settings.append(("listen/endpoints", listen))
    for key, value in settings:
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ConfigError(f"zenoh: cannot set {key} = {value!r}: {exc}") from None
    return conf


_RUST_SOURCE = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")  # " at /root/.cargo/.../tcp.rs:61."
_IN_USE = re.compile(r"bound to (\w+/\S+?):?\s*\[.*(?:Address already in use|os error 98)", re.S)


def explain_open_error(text: str, mode: str) -> str:
    """Zenoh's reason for a failed open as one line for a person: no Rust source paths, and a
    port in use named with what to do about it."""
    text = " ".join(_RUST_SOURCE.sub("", str(text)).split())
    busy = _IN_USE.search(text)
    if busy:
        endpoint = busy.group(1)
        port = endpoint.rpartition(":")[2]
        return (
            f"zenoh.listen: {endpoint}: port {port} is already in use, probably by another `ranging serve` "
            f"(stop it, or give this one another port: --set 'zenoh.listen=[\"tcp/0.0.0.0:7450\"]')"
        )
    return f"zenoh: cannot open a {mode} session: {text}"


def open_session(zc: ZenohConfig, **overrides: Any) -> zenoh.Session:
    """Open a session (raises RangingError with zenoh's reason, made readable, when it cannot)."""
    conf = build_zenoh_config(zc, **overrides)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise RangingError(explain_open_error(str(exc), overrides.get("mode") or zc.mode)) from None


def _parameters_text(query: zenoh.Query) -> str:
    return str(query.parameters)


class ZenohOutput:
    """The service's Zenoh side: four publishers, a liveliness token, the range queryable.

    ``range_handler(parameters)`` gets the query's parameter string (``u=…;v=…`` or ``roi=…``)
    and returns a dict (the msgpack reply); a ``ValueError`` becomes an error reply with its text.
    """

    def __init__(
        self,
        zenoh_config: ZenohConfig,
        robot_id: str,
        range_handler: Callable[[str], dict] | None = None,
        motion_handler: Callable[[float], None] | None = None,
    ):
        self._zc = zenoh_config
        self._keys = keys(robot_id)
        self._handler = range_handler
        self._motion_handler = motion_handler  # yaw rates from ranging/<id>/motion/in (None: not subscribed)
        self._lock = threading.Lock()
        self._packer = msgpack.Packer(use_bin_type=True, default=_default)  # `pack`'s, under the lock
        self._closed = threading.Event()
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []
        self._counts = {"published": 0, "dropped": 0, "queries": 0, "query_errors": 0, "opens": 0}
        if motion_handler is not None:
            self._counts.update(motion_inputs=0, bad_motion_inputs=0)
        self._last_error = ""
        self._thread: threading.Thread | None = None
        try:
            self._open()
        except RangingError as exc:
            if zenoh_config.mode != "client":
                raise  # peer/router: a bad endpoint (port in use, bad address) is a start error
            self._last_error = str(exc)
            log.warning("%s; retrying in the background", exc)
            self._thread = threading.Thread(target=self._reopen_loop, name="zenoh-open", daemon=True)
            self._thread.start()

    # -- session ------------------------------------------------------------------------------

    @property
    def session(self) -> zenoh.Session | None:
        """The open session, None until it opens (a client's is retried in the background) and
        after `close`; others may declare on it (ROS 2's topics), only `close` closes it."""
        return self._session

    def _open(self) -> None:
        session = open_session(self._zc)
        try:
            publishers = {
                name: session.declare_publisher(self._keys[name], congestion_control=zenoh.CongestionControl.DROP)
                for name in ("objects", "sectors", "status", "truth")
            }
            token = session.liveliness().declare_token(self._keys["alive"])
            queryable = session.declare_queryable(self._keys["range"], self._on_query)
            inputs = []
            if self._motion_handler is not None:
                inputs.append(session.declare_subscriber(self._keys["motion_in"], self._on_motion))
        except Exception:
            session.close()
            raise
        with self._lock:
            if self._closed.is_set():
                session.close()
                return
            self._session = session
            self._publishers = publishers
            self._declared = [token, queryable, *inputs]
            self._counts["opens"] += 1
            self._last_error = ""
        log.info(
            "zenoh %s session %s open (keys %s/…)",
            self._zc.mode,
            session.zid(),
            self._keys["objects"].rsplit("/", 1)[0],
        )

    def _reopen_loop(self) -> None:
        delay = self._zc.retry_min_ms / 1000.0
        while not self._closed.wait(delay):
            try:
                self._open()
                return
            except RangingError as exc:
                self._last_error = str(exc)
                log.debug("zenoh open failed: %s", exc)
                delay = min(delay * 2, self._zc.retry_max_ms / 1000.0)

    # -- publishing -----------------------------------------------------------------------------

    def _publish(self, name: str, message: dict) -> bool:
        # under the lock: a put must not race close()'s undeclare (zenoh objects are not
        # re-entrant: "Already borrowed"); puts drop rather than block (CongestionControl.DROP).
        # The packer is this output's own (`pack`'s bytes; msgpack.packb would make a new Packer,
        # its buffer allocated, each call) and is used under the lock only.
        with self._lock:
            payload = self._packer.pack(message)  # encoding errors are programming errors: raise
            publisher = self._publishers.get(name)
            if publisher is None:
                self._counts["dropped"] += 1
                return False
            try:
                publisher.put(payload)
            except (zenoh.ZError, RuntimeError) as exc:
                self._counts["dropped"] += 1
                self._last_error = str(exc)
                return False
            self._counts["published"] += 1
            return True

    def publish_pair(self, objects: dict, sectors: dict | None = None, truth: dict | None = None) -> int:
        """A pair's messages on ``objects``, ``sectors`` and ``sim/truth`` (None: not sent), in that
        order, as `publish_objects`, `publish_sectors` and `publish_truth` would (the same payloads
        and counters): all packed first, then put back to back, so that Zenoh's transmit thread
        takes them in one wake-up rather than one each. Returns how many were published."""
        with self._lock:
            packer = self._packer
            puts = [("objects", packer.pack(objects))]
            if sectors is not None:
                puts.append(("sectors", packer.pack(sectors)))
            if truth is not None:
                puts.append(("truth", packer.pack(truth)))
            sent = 0
            for name, payload in puts:
                publisher = self._publishers.get(name)
                if publisher is None:
                    self._counts["dropped"] += 1
                    continue
                try:
                    publisher.put(payload)
                except (zenoh.ZError, RuntimeError) as exc:
                    self._counts["dropped"] += 1
                    self._last_error = str(exc)
                    continue
                self._counts["published"] += 1
                sent += 1
            return sent

    def publish_objects(self, message: dict) -> bool:
        """Publish on ``ranging/<id>/objects``; False when dropped (no session yet)."""
        return self._publish("objects", message)

    def publish_sectors(self, message: dict) -> bool:
        """Publish on ``ranging/<id>/sectors``."""
        return self._publish("sectors", message)

    def publish_status(self, message: dict) -> bool:
        """Publish on ``ranging/<id>/status``."""
        return self._publish("status", message)

    def publish_truth(self, message: dict) -> bool:
        """Publish on ``ranging/<id>/sim/truth``."""
        return self._publish("truth", message)

    # -- queryable ------------------------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._answer(query)
        finally:
            # finalise now: a traceback holding the query would delay the end of replies
            # until the asker's timeout
            query.drop()

    def _answer(self, query: zenoh.Query) -> None:
        self._counts["queries"] += 1
        parameters = _parameters_text(query)
        try:
            if self._handler is None:
                raise ValueError("no range data yet")
            answer = self._handler(parameters)
            payload = pack(answer)
        except ValueError as exc:
            self._counts["query_errors"] += 1
            self._reply_err(query, {"error": str(exc), "parameters": parameters})
            return
        except Exception as exc:  # a handler bug must not kill zenoh's callback thread
            self._counts["query_errors"] += 1
            log.exception("range query %r failed", parameters)
            self._reply_err(query, {"error": f"internal error: {type(exc).__name__}", "parameters": parameters})
            return
        try:
            query.reply(self._keys["range"], payload)
        except zenoh.ZError as exc:
            log.warning("range reply failed: %s", exc)

    @staticmethod
    def _reply_err(query: zenoh.Query, message: dict) -> None:
        try:
            query.reply_err(pack(message))
        except zenoh.ZError as exc:
            log.warning("range error reply failed: %s", exc)

    # -- inputs ---------------------------------------------------------------------------------

    def _on_motion(self, sample: zenoh.Sample) -> None:
        """A yaw rate from the robot: decoded, checked, handed on; a bad one counted and logged (rate-limited)."""
        try:
            rate = motion_input(sample.payload.to_bytes())
            self._motion_handler(rate)
        except ValueError as exc:
            self._counts["bad_motion_inputs"] += 1
            if self._counts["bad_motion_inputs"] in (1, 10, 100) or self._counts["bad_motion_inputs"] % 1000 == 0:
                log.warning(
                    "bad input on %s (%d so far): %s", self._keys["motion_in"], self._counts["bad_motion_inputs"], exc
                )
            return
        self._counts["motion_inputs"] += 1

    # -- state ----------------------------------------------------------------------------------

    def stats(self) -> dict:
        """Counters and connection state: ``state`` "connected", "connecting" or "closed"."""
        with self._lock:  # session calls under the lock: close() must not run meanwhile
            session = self._session
            out: dict[str, Any] = dict(self._counts)
            if self._closed.is_set():
                out["state"] = "closed"
            elif session is None:
                out["state"] = "connecting"
            else:
                try:
                    out["routers"] = len(list(session.info.routers_zid()))
                    out["peers"] = len(list(session.info.peers_zid()))
                except (zenoh.ZError, RuntimeError):
                    out["routers"] = out["peers"] = 0
                out["state"] = "connected" if out["routers"] or out["peers"] or self._zc.mode == "router" else "alone"
        if self._last_error:
            out["error"] = self._last_error
        return out

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        self._closed.set()
        with self._lock:
            session, self._session = self._session, None
            declared, self._declared = self._declared, []
            publishers, self._publishers = self._publishers, {}
        if session is None:
            return
        for entity in [*declared, *publishers.values()]:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        try:
            session.close()
        except zenoh.ZError:
            pass

    def __enter__(self) -> "ZenohOutput":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class ZenohSubscriber:
    """Subscribes to a robot's (or ``*``: every robot's) messages; used by ``ranging listen``.

    ``on_message(kind, robot_id, message)`` with kind "objects", "sectors", "status", "truth",
    "alive" (message ``{"alive": bool}``); called from zenoh's threads.
    """

    def __init__(
        self,
        zenoh_config: ZenohConfig,
        on_message: Callable[[str, str, Any], None],
        *,
        robot_id: str = "*",
        **overrides: Any,
    ):
        self._on_message = on_message
        self._warned = False
        self._session = open_session(zenoh_config, **overrides)
        base = f"ranging/{robot_id}"
        self._entities = [
            self._session.declare_subscriber(f"{base}/**", self._on_sample),
            self._session.liveliness().declare_subscriber(f"{base}/alive", self._on_alive, history=True),
        ]
        self.errors = 0
        # the history above can miss a token declared just before (seen through a router): ask too
        try:
            self._session.liveliness().get(f"{base}/alive", self._on_alive_reply, timeout=5.0)
        except zenoh.ZError as exc:
            log.debug("liveliness query failed: %s", exc)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) < 3:
            return
        kind = "/".join(parts[2:])
        kind = {"sim/truth": "truth"}.get(kind, kind)
        try:
            message = unpack(sample.payload.to_bytes())
        except Exception:  # a foreign or corrupt payload is counted, not fatal
            self.errors += 1
            return
        self._deliver(kind, parts[1], message)

    def _deliver(self, kind: str, robot: str, message: Any) -> None:
        try:
            self._on_message(kind, robot, message)
        except Exception:  # the consumer's bug: log once, keep receiving
            if not self._warned:
                log.exception("on_message failed for %s from %s", kind, robot)
                self._warned = True

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        self._deliver("alive", parts[1] if len(parts) > 1 else "?", {"alive": sample.kind == zenoh.SampleKind.PUT})

    def _on_alive_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._on_alive(reply.ok)

    def close(self) -> None:
        """Undeclare and close."""
        for entity in self._entities:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        try:
            self._session.close()
        except zenoh.ZError:
            pass


def query_range(
    session: zenoh.Session, robot_id: str, parameters: str, *, timeout_s: float = 2.0
) -> list[tuple[bool, Any]]:
    """Ask ``ranging/<id>/range?<parameters>``; returns [(ok, decoded payload), ...]."""
    out = []
    for reply in session.get(f"{keys(robot_id)['range']}?{parameters}", timeout=timeout_s):
        if reply.ok is not None:
            out.append((True, unpack(reply.ok.payload.to_bytes())))
        else:
            raw = reply.err.payload.to_bytes()
            try:
                out.append((False, unpack(raw)))
            except Exception:  # zenoh's own errors (a timeout) are plain text
                out.append((False, {"error": raw.decode("utf-8", "replace")}))
    return out


def wait_for(predicate: Callable[[], bool], timeout_s: float, *, step_s: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` passes (monotonic clock)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step_s)
    return predicate()
