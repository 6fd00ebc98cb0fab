"""The demo's pseudo-terminal relay: bytes both ways, and a backlog nobody reads kept short."""

from __future__ import annotations

import os
import select
import time

from service.io.pty_relay import PtyRelay


def _read_for(fd: int, want: int, timeout_s: float = 5.0) -> bytes:
    got = b""
    deadline = time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready:
            got += os.read(fd, 65536)
    return got


def _open_raw(path: str) -> int:
    return os.open(path, os.O_RDWR | os.O_NOCTTY)  # the relay made both raw (no TCSAFLUSH here)


def _wait(check, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check() and time.monotonic() < deadline:
        time.sleep(0.005)


def test_bytes_cross_both_ways():
    relay = PtyRelay()
    service = _open_raw(relay.service_path)
    user = _open_raw(relay.user_path)
    try:
        os.write(service, b"frame-1\x00\xff")
        assert _read_for(user, 9) == b"frame-1\x00\xff"
        os.write(user, b"command")
        assert _read_for(service, 7) == b"command"
        _wait(lambda: relay.bytes_from_user == 7)
        assert (relay.bytes_to_user, relay.bytes_from_user, relay.discarded) == (9, 7, 0)
    finally:
        os.close(service)
        os.close(user)
        relay.close()


def test_unread_backlog_is_dropped_and_a_late_reader_gets_live_bytes():
    relay = PtyRelay(stale_bytes=1000)
    service = _open_raw(relay.service_path)
    try:
        chunk = bytes(range(200))
        for _ in range(100):  # 20 kB while nobody reads the user side
            os.write(service, chunk)
            time.sleep(0.002)
        _wait(lambda: relay.bytes_to_user >= 100 * len(chunk))
        assert relay.bytes_to_user == 100 * len(chunk)
        assert relay.discarded >= 10  # about one flush per 1000 bytes past the first
        user = _open_raw(relay.user_path)
        try:
            backlog = _read_for(user, 10**6, timeout_s=0.3)
            assert 0 < len(backlog) <= 1000 + 4096  # at most stale_bytes and one read's worth
            os.write(service, b"live")
            assert _read_for(user, 4).endswith(b"live")
        finally:
            os.close(user)
    finally:
        os.close(service)
        relay.close()


def test_a_reading_user_loses_nothing():
    relay = PtyRelay(stale_bytes=1000)
    service = _open_raw(relay.service_path)
    user = _open_raw(relay.user_path)
    try:
        sent = b"".join(bytes([k % 256]) * 100 for k in range(200))  # 20 kB, read as it comes
        got = b""
        for k in range(200):
            os.write(service, sent[100 * k : 100 * k + 100])
            got += _read_for(user, 100 * (k + 1) - len(got), timeout_s=2.0)
        assert got == sent
        assert relay.discarded == 0
    finally:
        os.close(service)
        os.close(user)
        relay.close()
