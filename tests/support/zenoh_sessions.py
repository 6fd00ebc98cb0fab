"""Shared by the Zenoh tests: a Zenoh config with scouting off (the sessions of a test find each other by
the endpoints given). The fixtures ``endpoint`` and ``router`` are in tests/integration/conftest.py."""

from __future__ import annotations

from service.core.config import ZenohConfig


def zc(mode: str, connect=(), listen=(), **kw) -> ZenohConfig:
    return ZenohConfig(mode=mode, connect=tuple(connect), listen=tuple(listen), multicast_scouting=False, **kw)
