"""A real pseudo-terminal standing in for the controller's serial port, for the link tests.

The link is given a symlink (like /dev/serial/by-id/...) to the pty's slave; ``unplug()``
closes the pty (the link's reads then fail, as on a USB unplug) and ``replug()`` makes a new
pty and points the symlink at it atomically, as udev does when the device returns.
"""

from __future__ import annotations

import errno
import os
import pty
import select
import threading
import time
import tty
from pathlib import Path

from tests.oracles.link_spec_decoder import SpecDecoder


class PtyPort:
    def __init__(
        self, directory: Path, *, plugged: bool = True, reading: bool = True, drain_bytes_per_s: float | None = None
    ):
        """``drain_bytes_per_s``: read no faster than this (a UART's rate: baud / 10 for 8N1),
        so that a link producing more than the line carries backs up as on real hardware."""
        self.drain_bytes_per_s = drain_bytes_per_s
        self.path = str(Path(directory) / "ttyRANGING")
        self.decoder = SpecDecoder()
        self.bytes_read = 0
        self._master: int | None = None
        self._slave: int | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reading = threading.Event()
        if reading:
            self._reading.set()
        self._thread = threading.Thread(target=self._run, name="pty-master-reader", daemon=True)
        if plugged:
            self.replug()
        self._thread.start()

    # --------------------------------------------------------------- the controller's side

    def replug(self) -> None:
        master, slave = pty.openpty()
        tty.setraw(slave)  # no echo, no line discipline, before the link opens it
        tmp = self.path + ".new"
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        with self._lock:
            self._master, self._slave = master, slave

    def unplug(self) -> None:
        with self._lock:
            master, slave = self._master, self._slave
            self._master = self._slave = None
        if os.path.lexists(self.path):
            os.unlink(self.path)
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)

    def write(self, data: bytes) -> None:
        with self._lock:
            master = self._master
        view = memoryview(data)
        while view:
            _, ready, _ = select.select([], [master], [], 1.0)
            if ready:
                view = view[os.write(master, view) :]

    def pause_reading(self) -> None:
        self._reading.clear()

    def resume_reading(self) -> None:
        self._reading.set()

    def close(self) -> None:
        self._stop.set()
        self._reading.set()
        self._thread.join(timeout=2)
        self.unplug()

    # --------------------------------------------------------------- what the link sent

    def packets(self, ptype: int | None = None) -> list:
        with self._lock:
            items = list(self.decoder.packets)
        return [p for p in items if ptype is None or p.type == ptype]

    def wait_for(self, predicate, timeout_s: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.005)
        return predicate()

    def _run(self) -> None:
        budget, last = 0.0, time.monotonic()
        while not self._stop.is_set():
            self._reading.wait()
            want = 65536
            if self.drain_bytes_per_s:
                now = time.monotonic()
                budget = min(budget + (now - last) * self.drain_bytes_per_s, 64.0)
                last = now
                want = int(budget)
                if want < 1:
                    time.sleep(0.001)
                    continue
            with self._lock:  # held across select+read: unplug() cannot close the fd under us
                master = self._master
                if master is None:
                    data = b""
                else:
                    try:
                        ready, _, _ = select.select([master], [], [], 0.02)
                        data = os.read(master, want) if ready else b""
                    except OSError as exc:  # EIO while no slave is open
                        if exc.errno != errno.EIO:
                            raise
                        data = b""
                budget -= len(data)
                if data:
                    self.bytes_read += len(data)
                    self.decoder.feed(data, time.monotonic())
            if not data:
                time.sleep(0.002)
