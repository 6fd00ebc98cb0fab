"""A pseudo-terminal for the demo's serial link: the service opens one end, a user the other.

Two pseudo-terminals and a relay thread between their masters (what ``socat pty pty`` does):
the service's `firmware_link.link.SerialLink` opens ``service_path`` (exclusively, as it would a
USB serial device), the controller side — a user's tool, a test — opens ``user_path``. Bytes are
copied both ways. While nobody reads ``user_path``, at most ``stale_bytes`` of old output wait
there (the rest is discarded), so whoever connects gets live frames after at most one partial one.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import select
import termios
import threading
import tty

log = logging.getLogger(__name__)


class PtyRelay:
    """Create the pair and start relaying; ``close()`` stops and closes everything."""

    def __init__(self, *, stale_bytes: int = 8192) -> None:
        self._stale = int(stale_bytes)
        self._service_master, service_slave = os.openpty()
        self._user_master, self._user_slave = os.openpty()
        self.service_path = os.ttyname(service_slave)
        self.user_path = os.ttyname(self._user_slave)
        for fd in (service_slave, self._user_slave):
            tty.setraw(fd)  # no echo, no line discipline: frames are binary
        os.close(service_slave)  # the SerialLink opens it by path
        for fd in (self._service_master, self._user_master):
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_NONBLOCK)
        self.bytes_to_user = 0
        self.bytes_from_user = 0
        self.discarded = 0
        # An upper bound of what waits unread on the user's side: only what this relay wrote there
        # adds to it, so while it stays within stale_bytes the FIONREAD ioctl is not needed.
        self._unread_bound = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pty-relay", daemon=True)
        self._thread.start()

    def _pending_for_user(self) -> int:
        try:
            return int.from_bytes(fcntl.ioctl(self._user_slave, termios.FIONREAD, b"\0\0\0\0"), "little")
        except OSError:
            return 0

    def _run(self) -> None:
        poller = select.poll()  # registered once: one poll(2) a wake, no fd lists built
        for fd in (self._service_master, self._user_master):
            poller.register(fd, select.POLLIN)
        while not self._stop.is_set():
            try:
                ready = poller.poll(100)
            except (OSError, ValueError):
                return
            for fd, _ in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError as exc:
                    if exc.errno in (errno.EAGAIN, errno.EIO):  # EIO: the other side not open right now
                        continue
                    return
                if not data:
                    continue
                if fd == self._service_master:
                    if self._unread_bound > self._stale:
                        self._unread_bound = self._pending_for_user()
                        if self._unread_bound > self._stale:  # nobody is reading: drop the backlog
                            termios.tcflush(self._user_slave, termios.TCIFLUSH)
                            self.discarded += 1
                            self._unread_bound = 0
                    self._write(self._user_master, data)
                    self._unread_bound += len(data)
                    self.bytes_to_user += len(data)
                else:
                    self._write(self._service_master, data)
                    self.bytes_from_user += len(data)

    @staticmethod
    def _write(fd: int, data: bytes) -> None:
        try:
            os.write(fd, data)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EIO):
                log.debug("pty relay write: %s", exc)

    def close(self) -> None:
        """Stop the relay and close both pseudo-terminals."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self._service_master, self._user_master, self._user_slave):
            try:
                os.close(fd)
            except OSError:
                pass
