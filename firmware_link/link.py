"""The serial link to the robot's controller: the only module here that opens a port.

One reader thread owns the connection (open, read, decode, reconnect with backoff); one
writer thread drains a bounded queue of ready frames through one locked write path.  The
callers' ``send_*`` methods only encode and enqueue: they never block on the port, and when
the port is slower than the data the oldest queued frame is dropped and counted.  On a posix
port (opened non-blocking) the caller's thread writes the queue itself when nothing is in
flight, without blocking (what the port does not take at once stays queued for the writer
thread): no thread wake-up a frame; `SerialLink.batch` sends a pair's frames in one write.

Inbound controller frames can change nothing but the stream selection: a ping is answered
with a pong, a select sets which of objects / sectors are streamed; anything else (unknown
types, bad CRCs, broken frames, replayed or out-of-order seq) is counted and dropped.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import fcntl
import logging
import os
import select
import threading
import time
from typing import Callable, Sequence

import serial

from firmware_link import framing as fr
from firmware_link.errors import LinkError

log = logging.getLogger(__name__)

STATES = ("connected", "disconnected", "reconnecting")


def monotonic_ms() -> int:
    """Milliseconds on the monotonic clock, wrapped to u32 (the packets' ``t_ms``)."""
    return (time.monotonic_ns() // 1_000_000) & 0xFFFFFFFF


def line_load(frames_per_s: float, frame_len: int, baud: int, *, bits_per_byte: int = 10) -> float:
    """Fraction of the line a stream of frames takes (8N1: 10 bits a byte on the wire).

    E.g. 30 objects frames/s of 4 objects (65 bytes each, at most) at 115200 baud:
    30 * 65 = 1950 bytes/s of 11520, a load of 0.17.
    """
    return frames_per_s * frame_len * bits_per_byte / baud


def _nonblocking_fd(port) -> int | None:
    """The file descriptor of a posix port opened non-blocking (pyserial's `serial.Serial` on
    posix), which the callers may write without blocking; None for any other port."""
    fd = getattr(port, "fd", None)
    if not isinstance(port, serial.Serial) or not isinstance(fd, int) or fd < 0:
        return None
    try:
        return fd if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_NONBLOCK else None
    except OSError:
        return None


class SerialLink:
    """The service's end of the serial link (see firmware_link/PROTOCOL.md).

    Parameters
    ----------
    url
        A device path (``/dev/ttyACM0``, a symlink such as ``/dev/serial/by-id/…``) or a
        pyserial URL (``loop://``, ``socket://host:port``, …).
    baud
        Line rate, bits/s.
    queue_frames
        Frames the write queue holds; when full, the oldest is dropped and counted.
    on_state_change
        Called with the new state (``"connected"``, ``"disconnected"``, ``"reconnecting"``)
        from the link's thread; exceptions it raises are logged and ignored.
    reconnect_min_s, reconnect_max_s
        Backoff between attempts to reopen a lost port (doubling from min to max, s).
    read_timeout_s
        How long one read waits (s): how fast the reader notices ``close()`` or a failed write
        on ports that cannot cancel a read (both cancel it where the port can: posix, loop://).
        Each timeout wakes the reader thread (20 wake-ups/s at 0.05 s cost ~3 ms of CPU a second).
    preamble
        Bytes written first on every (re)connect: ``b"\\x00"`` ends whatever partial COBS frame
        the controller holds; ``b""`` for another protocol on the line (MAVLink).
    on_receive
        For another protocol on the line: called with every chunk of bytes read (from the link's
        thread; exceptions it raises are logged and ignored) instead of the COBS decoder. The
        ``send_*`` frames of PROTOCOL.md are then not used: the caller sends its own bytes with
        `send_raw`.
    """

    def __init__(
        self,
        url: str,
        baud: int = 115200,
        *,
        queue_frames: int = 8,
        on_state_change: Callable[[str], None] | None = None,
        reconnect_min_s: float = 0.05,
        reconnect_max_s: float = 0.5,
        read_timeout_s: float = 0.25,
        preamble: bytes = b"\x00",
        on_receive: Callable[[bytes], None] | None = None,
    ):
        if not isinstance(url, str) or not url:
            raise ValueError(f"url must be a non-empty string, got {url!r}")
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise ValueError(f"baud must be a positive int, got {baud!r}")
        if isinstance(queue_frames, bool) or not isinstance(queue_frames, int) or queue_frames < 1:
            raise ValueError(f"queue_frames must be an int >= 1, got {queue_frames!r}")
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ValueError(f"need 0 < reconnect_min_s <= reconnect_max_s, got {reconnect_min_s}, {reconnect_max_s}")
        self.url = url
        self.baud = baud
        self.queue_frames = queue_frames
        self.on_state_change = on_state_change
        self._backoff = (float(reconnect_min_s), float(reconnect_max_s))
        self._read_timeout_s = float(read_timeout_s)
        self._preamble = bytes(preamble)
        self._on_receive = on_receive

        self._lock = threading.Lock()  # counters, queue, selection, seq
        self._queue_ready = threading.Condition(self._lock)
        self._queue: collections.deque[bytes] = collections.deque()
        self._write_lock = threading.Lock()  # the one path to port.write (and port swaps)
        self._port: serial.SerialBase | None = None
        self._direct_fd: int | None = None  # the port's fd when the callers may write it (posix, non-blocking)
        self._inflight = False  # the writer thread took frames it has not written yet
        self._partial = False  # the queue's head is the rest of a frame partly written
        self._batching = 0  # `batch` blocks open: frames wait for its end
        self._stop = threading.Event()
        self._write_failed = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._ever_connected = False

        self._decoder = fr.FrameDecoder(accept=fr.CONTROLLER_TYPES)
        self._window = fr.SeqWindow()
        self._seq = 0
        self._state = "disconnected"
        self._selection = fr.SELECT_ALL
        self._low_latency = False
        self._exclusive = False
        self._last_error: str | None = None
        self._counts = dict.fromkeys(
            (
                "frames_sent",
                "bytes_sent",
                "frames_dropped",  # queue full (oldest dropped) or a write that failed
                "frames_discarded",  # sent while no port was connected
                "frames_suppressed",  # a stream the controller deselected
                "pings",
                "selects",
                "replayed",
                "out_of_order",
                "reconnects",
            ),
            0,
        )

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Open the port (or keep retrying in the background) and start the threads.

        Raises
        ------
        LinkError
            If the URL itself is malformed (unknown protocol, bad baud); a missing or busy
            port is not an error here, the link keeps retrying.
        """
        if self._started:
            return
        self._started = True
        try:
            self._connect()
        except ValueError as exc:
            self._started = False
            raise LinkError(f"serial port {self.url!r}: {exc}") from None
        except (serial.SerialException, OSError) as exc:
            self._note_error(f"open {self.url}: {exc}")
            log.warning("serial port %s not available (%s); retrying in the background", self.url, exc)
            self._set_state("reconnecting")
        for name, target in (("serial-reader", self._run_reader), ("serial-writer", self._run_writer)):
            thread = threading.Thread(target=target, name=f"{name} {self.url}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self, *, flush_timeout_s: float = 0.2) -> None:
        """Send what is queued (up to ``flush_timeout_s``), stop the threads, close the port."""
        if not self._started:
            return
        deadline = time.monotonic() + flush_timeout_s
        with self._lock:
            while self._queue and self._port is not None and time.monotonic() < deadline:
                self._queue_ready.wait(0.01)
        self._stop.set()
        with self._lock:
            self._queue_ready.notify_all()
        port = self._port
        if port is not None:
            for cancel in ("cancel_read", "cancel_write"):
                try:
                    getattr(port, cancel, lambda: None)()
                except (OSError, serial.SerialException):
                    pass
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        self._disconnect()
        self._set_state("disconnected")
        self._started = False
        self._stop.clear()

    def __enter__(self) -> SerialLink:
        self.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # ------------------------------------------------------------------ sending (never blocks)

    def send_objects(self, objects: Sequence[Sequence[int]], t_ms: int) -> None:
        """Queue an objects frame: ``[id, class_id, distance_mm, bearing_cdeg, confidence_pct]``
        each (sorted nearest first and truncated to fit here); ``t_ms`` the capture time."""
        if self._selected(fr.SELECT_OBJECTS):
            self._enqueue(fr.TYPE_OBJECTS, t_ms, fr.pack_objects(objects))

    def send_heartbeat(self, state: int, fps_x10: int, health_bits: int, t_ms: int) -> None:
        """Queue a heartbeat (the caller sends one a second; codes in framing.STATE_*/HEALTH_*)."""
        self._enqueue(fr.TYPE_HEARTBEAT, t_ms, fr.pack_heartbeat(state, fps_x10, health_bits))

    def send_sectors(self, first_bearing_cdeg: int, step_cdeg: int, distances_mm: Sequence[int], t_ms: int) -> None:
        """Queue a sector scan (distance 0 = unknown)."""
        if self._selected(fr.SELECT_SECTORS):
            self._enqueue(fr.TYPE_SECTORS, t_ms, fr.pack_sectors(first_bearing_cdeg, step_cdeg, distances_mm))

    def send_pair(
        self,
        objects: Sequence[Sequence[int]],
        sectors: tuple[int, int, Sequence[int]] | None,
        t_ms: int,
    ) -> None:
        """A pair's objects frame and sector scan (``(first_bearing_cdeg, step_cdeg, distances_mm)``
        or None) in one write: `send_objects` then `send_sectors` in one `batch` (the same frames,
        seqs, counters; a scan's ValueError raised once the objects are sent), with one lock."""
        selection = self._selection
        payload = fr.pack_objects(objects) if selection & fr.SELECT_OBJECTS else None
        failure = scan = None
        if sectors is not None and selection & fr.SELECT_SECTORS:
            try:
                scan = fr.pack_sectors(*sectors)
            except ValueError as exc:
                failure = exc
        with self._lock:
            counts = self._counts
            deselected = sectors is not None and scan is None and failure is None
            counts["frames_suppressed"] += (payload is None) + deselected
            for ptype, body in ((fr.TYPE_OBJECTS, payload), (fr.TYPE_SECTORS, scan)):
                if body is None:
                    continue
                if self._port is None:
                    counts["frames_discarded"] += 1
                    continue
                self._batching += 1  # `_push` queues; one `_send_queued` below writes both
                try:
                    self._push(fr.encode_frame(ptype, self._seq, t_ms, body))
                finally:
                    self._batching -= 1
                self._seq = (self._seq + 1) & 0xFFFF
            if not self._batching and self._queue:
                self._send_queued()
        if failure is not None:
            raise failure

    def send_raw(self, data: bytes) -> None:
        """Queue ready bytes as one item (another protocol's whole frames: sent as they are, or
        dropped whole when the queue is full)."""
        data = bytes(data)
        if not data:
            return
        with self._lock:
            if self._port is None:
                self._counts["frames_discarded"] += 1
                return
            self._push(data)

    @property
    def selection(self) -> int:
        """The stream mask the controller selected (framing.SELECT_*; all after a (re)connect)."""
        return self._selection

    @property
    def state(self) -> str:
        return self._state

    def stats(self) -> dict:
        """Counters and state (a snapshot; safe from any thread)."""
        with self._lock:
            counters = dict(self._decoder.counters)
            out = dict(self._counts)
            out.update(
                state=self._state,
                url=self.url,
                baud=self.baud,
                selection=self._selection,
                queue_depth=len(self._queue),
                queue_frames=self.queue_frames,
                bad_frames=self._decoder.bad_frames,
                unknown_frames=counters["unknown_type"],
                frames_received=counters["frames"],
                decoder=counters,
                low_latency=self._low_latency,
                exclusive=self._exclusive,
                last_error=self._last_error,
            )
        return out

    # ------------------------------------------------------------------ internals

    def _selected(self, bit: int) -> bool:
        if self._selection & bit:
            return True
        with self._lock:
            self._counts["frames_suppressed"] += 1
        return False

    def _enqueue(self, ptype: int, t_ms: int, payload: bytes) -> None:
        with self._lock:
            if self._port is None:
                self._counts["frames_discarded"] += 1
                return
            frame = fr.encode_frame(ptype, self._seq, t_ms, payload)
            self._seq = (self._seq + 1) & 0xFFFF
            self._push(frame)

    @contextlib.contextmanager
    def batch(self):
        """Frames sent inside the block go out together when it ends, in one write (a pair's
        objects and sectors: one wake-up of the port's reader, not two)."""
        with self._lock:
            self._batching += 1
        try:
            yield self
        finally:
            with self._lock:
                self._batching -= 1
                if not self._batching and self._queue:
                    self._send_queued()

    def _push(self, frame: bytes) -> None:
        # under self._lock
        if len(self._queue) >= self.queue_frames:
            if not self._partial:
                self._queue.popleft()
                self._counts["frames_dropped"] += 1
            elif len(self._queue) > 1:  # never the rest of a frame partly written: the next one
                del self._queue[1]
                self._counts["frames_dropped"] += 1
        self._queue.append(frame)
        if not self._batching:
            self._send_queued()

    def _send_queued(self) -> None:
        """Under self._lock: write the queue from this thread when the port takes bytes without
        blocking and nothing is in flight (whatever it does not take stays queued), else wake the
        writer thread."""
        fd = self._direct_fd
        if fd is not None and not self._inflight and self._write_lock.acquire(blocking=False):
            try:
                if self._direct_fd == fd and self._port is not None:
                    self._write_direct(fd)
            finally:
                self._write_lock.release()
        if self._queue:
            self._queue_ready.notify_all()

    def _write_direct(self, fd: int) -> None:
        # under self._lock and self._write_lock
        data = self._queue[0] if len(self._queue) == 1 else b"".join(self._queue)
        try:
            written = os.write(fd, data)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                self._direct_fd = None  # the writer thread meets the error and reconnects
            return
        self._counts["bytes_sent"] += written
        while self._queue and written >= len(self._queue[0]):
            written -= len(self._queue.popleft())
            self._counts["frames_sent"] += 1
        self._partial = written > 0
        if written:
            self._queue[0] = self._queue[0][written:]

    def _set_state(self, state: str) -> None:
        with self._lock:
            if state == self._state:
                return
            self._state = state
        log.info("serial link %s: %s", self.url, state)
        if self.on_state_change is not None:
            try:
                self.on_state_change(state)
            except Exception:  # a caller's callback must not kill the link's thread
                log.exception("serial link on_state_change callback failed")

    def _note_error(self, text: str) -> None:
        with self._lock:
            self._last_error = text

    def _open_port(self) -> serial.SerialBase:
        options = dict(baudrate=self.baud, timeout=self._read_timeout_s, write_timeout=None)
        try:
            port = serial.serial_for_url(self.url, exclusive=True, **options)
            exclusive = True
        except (TypeError, ValueError) as exc:
            # not every URL handler takes `exclusive`; a bad URL fails again below
            log.debug("serial %s: exclusive open refused (%s); opening shared", self.url, exc)
            port = serial.serial_for_url(self.url, **options)
            exclusive = False
        low_latency = False
        set_low_latency = getattr(port, "set_low_latency_mode", None)
        if set_low_latency is not None:
            try:
                set_low_latency(True)
                low_latency = True
            except (OSError, ValueError, NotImplementedError, serial.SerialException):
                pass  # ptys, USB CDC and URL handlers have no ASYNC_LOW_LATENCY
        with self._lock:
            self._exclusive = exclusive and isinstance(port, serial.Serial)
            self._low_latency = low_latency
        return port

    def _connect(self) -> None:
        port = self._open_port()
        try:
            if self._preamble:
                port.write(self._preamble)  # b"\x00" ends whatever partial frame the controller holds
        except (serial.SerialException, OSError):
            port.close()
            raise
        self._decoder.reset()
        self._window.reset()
        self._write_failed.clear()
        direct_fd = _nonblocking_fd(port)
        with self._write_lock, self._lock:
            self._port = port
            self._direct_fd = direct_fd
            self._partial = False
            self._selection = fr.SELECT_ALL
        self._ever_connected = True
        self._set_state("connected")

    def _disconnect(self) -> None:
        port = self._port
        if port is None:
            return
        try:
            getattr(port, "cancel_write", lambda: None)()
        except (OSError, serial.SerialException):
            pass
        with self._write_lock:
            with self._lock:
                self._port = None
                self._direct_fd = None
                self._counts["frames_discarded"] += len(self._queue)
                self._queue.clear()
                self._partial = False
            try:
                port.close()
            except (OSError, serial.SerialException):
                pass

    def _run_reader(self) -> None:
        backoff = self._backoff[0]
        failures = 0
        while not self._stop.is_set():
            if self._port is None:
                was_connected = self._ever_connected
                try:
                    self._connect()
                except (serial.SerialException, OSError, ValueError) as exc:
                    self._note_error(f"open {self.url}: {exc}")
                    (log.warning if failures == 0 else log.debug)("serial %s: open failed: %s", self.url, exc)
                    failures += 1
                    self._set_state("reconnecting")
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2.0, self._backoff[1])
                    continue
                with self._lock:
                    self._counts["reconnects"] += int(was_connected)
                failures = 0
            connected_at = time.monotonic()
            try:
                self._read_until_error()
            except Exception as exc:  # SerialException, OSError, or a URL handler's own
                if self._stop.is_set():
                    break
                self._note_error(f"{self.url}: {exc}")
                log.warning("serial %s lost: %s; reconnecting", self.url, exc)
                self._disconnect()
                self._set_state("reconnecting")
                if time.monotonic() - connected_at > 1.0:
                    backoff = self._backoff[0]  # a connection that lived: start over fast
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self._backoff[1])

    def _read_until_error(self) -> None:
        port = self._port
        while not self._stop.is_set():
            if self._write_failed.is_set():
                raise serial.SerialException("write failed")
            waiting = port.in_waiting
            data = port.read(waiting if waiting else 1)
            if data and self._on_receive is not None:
                try:
                    self._on_receive(data)
                except Exception:  # a caller's callback must not kill the link's thread
                    log.exception("serial link on_receive callback failed")
            elif data:
                for packet in self._decoder.feed(data):
                    self._handle(packet)

    def _handle(self, packet: fr.Packet) -> None:
        verdict = self._window.check(packet.seq)
        if verdict != "fresh":
            with self._lock:
                self._counts[verdict] += 1
            return
        if packet.type == fr.TYPE_PING:
            with self._lock:
                self._counts["pings"] += 1
            self._enqueue(fr.TYPE_PONG, monotonic_ms(), fr.pack_pong(packet.payload[0]))
        elif packet.type == fr.TYPE_SELECT:
            with self._lock:
                self._counts["selects"] += 1
                self._selection = packet.payload[0] & fr.SELECT_ALL
            log.info("serial %s: controller selected streams 0x%02x", self.url, self._selection)

    def _writable(self, port) -> bool:
        """Wait until a non-blocking posix port takes bytes (False: its write was cancelled,
        `close`): pyserial's write spins on a full port without looking at its cancel pipe, and
        the callers' own writes (`_send_queued`) may have filled it. Other ports: True."""
        fd = _nonblocking_fd(port)
        abort = getattr(port, "pipe_abort_write_r", None)
        if fd is None or not isinstance(abort, int):
            return True
        cancelled, _, _ = select.select([abort], [fd], [], None)
        return not cancelled

    def _run_writer(self) -> None:
        while True:
            with self._lock:
                while not self._queue and not self._stop.is_set():
                    self._queue_ready.wait()
                if self._stop.is_set():
                    return
                # everything queued goes out in one write (the same bytes: frames are
                # self-delimited): the pipeline queues objects and sectors back to back, and one
                # wake-up and one write per pair cost half of two
                frames = list(self._queue)
                self._queue.clear()
                self._partial = False
                self._inflight = True  # the callers' writes wait until these are out
                self._queue_ready.notify_all()  # close() waits for an empty queue
            try:
                with self._write_lock:
                    port = self._port
                    if port is None:
                        with self._lock:
                            self._counts["frames_discarded"] += len(frames)
                        continue
                    data = frames[0] if len(frames) == 1 else b"".join(frames)
                    if not self._writable(port):
                        with self._lock:
                            self._counts["frames_dropped"] += len(frames)
                        continue
                    try:
                        port.write(data)
                    except Exception as exc:  # SerialException, OSError, or a URL handler's own
                        with self._lock:
                            self._counts["frames_dropped"] += len(frames)
                        self._note_error(f"write {self.url}: {exc}")
                        self._write_failed.set()
                        try:  # wake the reader now (it reconnects), not at its read timeout
                            getattr(port, "cancel_read", lambda: None)()
                        except Exception:  # best effort: the reader's timeout catches it anyway
                            pass
                        continue
                with self._lock:
                    self._counts["frames_sent"] += len(frames)
                    self._counts["bytes_sent"] += len(data)
            finally:
                with self._lock:
                    self._inflight = False
