"""Fixtures of the integration tests: ``endpoint`` (a free loopback port for Zenoh) and ``router`` (a Zenoh
router session listening on it; tests whose module defines its own take that one)."""

from __future__ import annotations

import pytest

from service.io.zenoh_io import open_session
from tests.support.faultkit import free_port
from tests.support.zenoh_sessions import zc


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router(endpoint):
    session = open_session(zc("router", listen=[endpoint]))
    yield session
    session.close()
