"""sd_notify without libsystemd: one datagram to ``$NOTIFY_SOCKET`` (python-systemd's behaviour).

``NOTIFY_SOCKET`` unset → every call returns False and does nothing (running outside systemd).
A leading ``@`` names an abstract socket (Linux). Errors sending are logged once and return False:
a notification never stops the service.
"""

from __future__ import annotations

import logging
import os
import socket
from typing import Mapping

log = logging.getLogger(__name__)

__all__ = ["notify", "ready", "watchdog", "status", "stopping", "watchdog_interval_s", "Notifier"]


def _address(env: Mapping[str, str]) -> str | bytes | None:
    path = env.get("NOTIFY_SOCKET", "")
    if not path:
        return None
    if path.startswith("@"):
        return b"\0" + path[1:].encode()  # abstract namespace
    if path.startswith("/"):
        return path
    return None  # vsock and other forms are not used on our targets


_warned = False


def notify(state: str, *, env: Mapping[str, str] | None = None) -> bool:
    """Send ``state`` (e.g. ``"READY=1"``, newline-separated assignments); True when sent."""
    global _warned
    address = _address(os.environ if env is None else env)
    if address is None:
        return False
    if not state:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(state.encode("utf-8"))
    except OSError as exc:
        if not _warned:
            log.warning("sd_notify to %r failed: %s", address, exc)
            _warned = True
        return False
    return True


def listening(*, env: Mapping[str, str] | None = None) -> bool:
    """Whether a service manager listens (``NOTIFY_SOCKET`` names a socket `notify` can send to)."""
    return _address(os.environ if env is None else env) is not None


def ready(*, env: Mapping[str, str] | None = None) -> bool:
    """``READY=1``: cameras, Zenoh and serial are up."""
    return notify("READY=1", env=env)


def watchdog(*, env: Mapping[str, str] | None = None) -> bool:
    """``WATCHDOG=1``: a pair was processed (systemd restarts us when these stop)."""
    return notify("WATCHDOG=1", env=env)


def status(text: str, *, env: Mapping[str, str] | None = None) -> bool:
    """``STATUS=<text>`` (one line, shown by ``systemctl status``)."""
    one_line = " ".join(str(text).split())
    return notify(f"STATUS={one_line}", env=env)


def starting(step: str, *, allow_s: float, env: Mapping[str, str] | None = None) -> bool:
    """``EXTEND_TIMEOUT_USEC`` + ``STATUS=starting: <step>``: the next start-up step may take up
    to ``allow_s`` seconds from now (systemd ≥ 236 extends ``TimeoutStartSec`` to at least that;
    a first start compiles numba's kernels, ~25 s here and several times that on a small ARM
    board), and what it is doing shows in ``systemctl status``."""
    if not (allow_s > 0):
        raise ValueError(f"allow_s must be positive, got {allow_s!r}")
    one_line = " ".join(str(step).split())
    return notify(f"EXTEND_TIMEOUT_USEC={int(allow_s * 1e6)}\nSTATUS=starting: {one_line}", env=env)


def stopping(*, env: Mapping[str, str] | None = None) -> bool:
    """``STOPPING=1``: shutting down."""
    return notify("STOPPING=1", env=env)


def watchdog_interval_s(*, env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout from ``WATCHDOG_USEC`` (seconds), or None when not enabled for us.

    ``WATCHDOG_PID``, when set, must be our pid (systemd's rule); ping at half this interval.
    """
    env = os.environ if env is None else env
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    return usec / 1e6


class Notifier:
    """Rate-limited watchdog pings for the pipeline loop: ``ping()`` after each processed pair.

    Sends ``WATCHDOG=1`` at most every ``interval/4`` (no datagram per frame at 30 fps); does
    nothing when systemd did not ask for a watchdog.
    """

    def __init__(self, *, env: Mapping[str, str] | None = None, clock=None):
        import time

        self._env = dict(os.environ if env is None else env)
        self._clock = clock or time.monotonic
        interval = watchdog_interval_s(env=self._env)
        self.period_s = None if interval is None else interval / 4
        self._last = float("-inf")
        self.sent = 0

    def ping(self) -> bool:
        """A pair was processed: send ``WATCHDOG=1`` if one is due."""
        if self.period_s is None:
            return False
        now = self._clock()
        if now - self._last < self.period_s:
            return False
        if watchdog(env=self._env):
            self._last = now
            self.sent += 1
            return True
        return False
