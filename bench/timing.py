"""CPU timers for the daemon benches, through the service's public calls only.

`CpuTimers.wrap(owner, name)` replaces the public function or method ``owner.name`` (a module's
function, a class's or an instance's method) with one that adds the calling thread's CPU time
(`time.thread_time`) to ``timers.seconds[key]``; a call nested in another timed call of the same
key counts once. Private names (a leading underscore) are refused: the benches time what the
service exposes. `observe_calls(owner, name, on_call)` likewise calls ``on_call()`` before each
call of a public ``owner.name`` while a ``with`` block runs (to count calls, untimed), then puts
the original back.

`CpuTimers.time_loop(source)` times a `Daemon.run` loop from its source's side (``read`` is the
`PairSource` protocol, service.io.cameras.base): ``source.read`` is the reads themselves, ``loop``
the main thread's CPU from a read's return to the next read — per pair the processor, the
messages, the Zenoh puts and serial frames, and the 1 Hz status when it falls due.

`ReplaySource` is a `PairSource` handing out prepared pairs as fast as the loop asks, then asking
the daemon to stop. `demo_daemon()` is the demo's `Daemon`, set up in this process. `interpreter()`
names the Python running the bench (its build moves the figures' Python parts).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import platform
import sys
import threading
import time

from service.core.model import StereoPair


def interpreter() -> str:
    """Which Python runs this process (a figure's Python parts depend on its build): the executable,
    its version and compiler, and whether libpython is a shared library (``--enable-shared``, as
    pyenv builds it; Debian's ``/usr/bin/python3``, built with profile-guided and link-time
    optimisation, has it linked in). Both measured here: README, "Which Python"."""
    try:
        with open("/proc/self/maps") as maps:
            shared = any("libpython" in line for line in maps)
        linkage = "libpython shared" if shared else "libpython linked in"
    except OSError:
        linkage = "libpython linkage unknown"
    return f"{sys.executable} (CPython {platform.python_version()}, {platform.python_compiler()}, {linkage})"


def wait_gap(gap_s: float, spin: bool = False) -> None:
    """``gap_s`` of sleep, or of a busy wait on the clock (``spin``: the CPU never idles), as a
    daemon waits between two pairs."""
    if not spin:
        time.sleep(gap_s)
        return
    end = time.perf_counter() + gap_s
    while time.perf_counter() < end:
        pass


def _check_public(name: str) -> None:
    if name.startswith("_"):
        raise ValueError(f"{name}: a private name; time the public call that reaches it")


@contextlib.contextmanager
def observe_calls(owner, name: str, on_call):
    """Within the block, ``on_call()`` runs before every call of the public ``owner.name``."""
    _check_public(name)
    inner = getattr(owner, name)

    @functools.wraps(inner)
    def observed(*args, **kwargs):
        on_call()
        return inner(*args, **kwargs)

    setattr(owner, name, observed)
    try:
        yield
    finally:
        setattr(owner, name, inner)


class CpuTimers:
    """Thread-CPU seconds and call counts per key (``enabled`` False: the wrappers only pass through)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self.calls: collections.Counter = collections.Counter()
        self.enabled = True
        self._active = threading.local()

    def clear(self) -> None:
        self.seconds.clear()
        self.calls.clear()

    def add(self, key: str, seconds: float) -> None:
        self.seconds[key] += seconds
        self.calls[key] += 1

    def wrap(self, owner, name: str, key: str | None = None) -> None:
        """Time every call of the public ``owner.name`` under ``key`` (default: the name)."""
        _check_public(name)
        key = key or name
        inner = getattr(owner, name)
        active = self._active.__dict__  # per thread: the keys being timed, for nested calls

        @functools.wraps(inner)
        def timed(*args, **kwargs):
            if not self.enabled or active.get(key):
                return inner(*args, **kwargs)
            active[key] = True
            start = time.thread_time()
            try:
                return inner(*args, **kwargs)
            finally:
                self.add(key, time.thread_time() - start)
                active[key] = False

        setattr(owner, name, timed)

    def time_loop(self, source) -> None:
        """Time the loop reading ``source``: ``source.read`` and, after each pair read, ``loop``."""
        read = source.read
        since = [None]  # thread CPU when the last pair was handed out

        @functools.wraps(read)
        def timed_read(*args, **kwargs):
            start = time.thread_time()
            if since[0] is not None and self.enabled:
                self.add("loop", start - since[0])
            since[0] = None
            pair = read(*args, **kwargs)
            end = time.thread_time()
            if self.enabled:
                self.add("source.read", end - start)
            if pair is not None:
                since[0] = end
            return pair

        source.read = timed_read


class ReplaySource:
    """``(left, right, truth)`` triples handed out in order ``repeats`` times (frame numbers from 0 in
    each pass, capture stamps when read), then ``stop()`` is called and reads give None.
    ``on_pass(k)`` is called when pass k (from 0) is done, before the next pair is read."""

    def __init__(self, pairs, *, repeats: int = 1, stop, on_pass=None) -> None:
        self.pairs = list(pairs)
        self.repeats = int(repeats)
        self.stop = stop
        self.on_pass = on_pass
        self.index = 0

    def read(self, timeout_s: float) -> StereoPair | None:
        n = len(self.pairs)
        if self.index and self.index % n == 0 and self.on_pass is not None:
            self.on_pass(self.index // n - 1)
        if self.index >= n * self.repeats:
            self.on_pass = None
            self.stop()
            return None
        left, right, truth = self.pairs[self.index % n]
        pair = StereoPair(left, right, time.time_ns(), time.monotonic_ns(), self.index % n, truth=truth)
        self.index += 1
        return pair

    def status(self) -> dict:
        return {"state": "ok", "detail": "replay of prepared pairs", "frames": self.index}

    def close(self) -> None:
        pass


def demo_sim_pairs(frames: int, timeout_s: float = 1.0):
    """The demo's assembled parts (`service.daemon.assemble.assemble`, serial on ``loop://``) and the
    first ``frames`` pairs its sim camera serves (YUYV, unpaced, not stored): ``(parts, pairs)``."""
    from service.core.config import load_config
    from service.daemon.assemble import assemble
    from service.sim.source import SimSource

    parts = assemble(load_config(None, ["serial.url=loop://"], demo=True))
    source = SimSource(parts.sim, fps=0, store=None, pixel_format="yuyv")
    try:
        pairs = [source.read(timeout_s) for _ in range(frames)]
    finally:
        source.close()
    return parts, pairs


def demo_daemon(*overrides: str):
    """The `ranging serve --demo` daemon set up in this process (`Daemon.setup` done): Zenoh
    listening on a free loopback port, the serial link on ``loop://``, OpenCV on one thread,
    ``overrides`` as ``--set`` values."""
    import socket

    import cv2

    from service.core.config import load_config
    from service.daemon.loop import Daemon

    cv2.setNumThreads(1)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sets = [f'zenoh.listen=["tcp/127.0.0.1:{port}"]', "serial.url=loop://", *overrides]
    daemon = Daemon(load_config(None, sets, demo=True), announce=lambda line: None)
    daemon.setup()
    return daemon


def demo_daemon_pairs(count: int, *overrides: str):
    """`demo_daemon` and the first ``count`` pairs its sim source serves as the daemon reads them
    (paced, YUYV; the source closed after): ``(daemon, pairs)``."""
    daemon = demo_daemon(*overrides)
    pairs = []
    try:
        while len(pairs) < count:
            pair = daemon.source.read(1.0)
            if pair is not None:
                pairs.append(pair)
    finally:
        daemon.source.close()
    return daemon, pairs
