"""Zenoh faults against the real ``ranging serve`` process: the router down at start; the router
killed (SIGKILL: no goodbye on the wire) and restarted on the same port. The service must keep
running (pairs processed, serial side unaffected) and publish again within 5 s of the router's
return, in client mode and in peer mode (connecting to the router)."""

from __future__ import annotations

import time

import pytest

from tests.support import faultkit as fk

pytestmark = pytest.mark.system


def _wait_objects_via(port: int, robot: str, t_from: float, timeout_s: float = 12.0):
    """Open a client of the router on ``port``; arrival time of the first objects message (None if none)."""
    session = fk.client_session(port)
    collector = fk.Collector(session, robot)
    try:
        fk.wait_until(lambda: collector.of("objects"), timeout_s)
        got = collector.of("objects")
        status = collector.wait_status(lambda m: True, 3.0)
        return (got[0][0] if got else None), (status[1] if status else None)
    finally:
        collector.close()
        session.close()


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_router_down_at_start(tmp_path, mode):
    port = fk.free_port()
    robot = f"zdown{mode}"
    notify = fk.NotifySocket()
    serve = fk.Serve(tmp_path, fk.sim_settings(robot, port, mode=mode), notify=notify)
    router = None
    try:
        serve.wait_serving()
        # running without a router: pairs are processed (the watchdog is fed), nothing published
        assert fk.wait_until(lambda: len(notify.times("WATCHDOG=1")) >= 30, 10.0), serve.logs()
        time.sleep(1.0)
        assert serve.alive(), serve.logs()
        router = fk.RouterProcess(port)
        first, status = _wait_objects_via(port, robot, router.ready_s)
        assert first is not None, serve.logs()
        delay = first - router.ready_s
        assert serve.alive()
    finally:
        if router is not None:
            router.kill()
        code = serve.stop()
        notify.close()
    print(f"{mode}: router down at start → first objects {delay:.2f} s after the router came up")
    assert delay <= 5.0
    assert code == 0, serve.logs()
    assert status is not None and status["counters"]["frames"] > 30
    assert "Traceback" not in serve.stderr()


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_router_killed_and_restarted(tmp_path, mode):
    port = fk.free_port()
    robot = f"zkill{mode}"
    notify = fk.NotifySocket()
    router = fk.RouterProcess(port)
    serve = fk.Serve(tmp_path, fk.sim_settings(robot, port, mode=mode), notify=notify)
    try:
        serve.wait_serving()
        first, _ = _wait_objects_via(port, robot, time.monotonic())
        assert first is not None, serve.logs()
        router.kill()
        t_kill = time.monotonic()
        time.sleep(2.0)
        assert serve.alive(), serve.logs()
        pairs_while_down = len(notify.times("WATCHDOG=1", since=t_kill + 0.5))
        router = fk.RouterProcess(port)
        again, status = _wait_objects_via(port, robot, router.ready_s)
        assert again is not None, serve.logs()
        delay = again - router.ready_s
    finally:
        router.kill()
        code = serve.stop()
        notify.close()
    print(
        f"{mode}: router killed, back after 2 s → objects again {delay:.2f} s after its return; "
        f"{pairs_while_down} pairs processed while it was down"
    )
    assert delay <= 5.0
    assert pairs_while_down >= 20  # the pipeline never waited for Zenoh
    assert code == 0, serve.logs()
    assert status is not None and status["state"] in ("ok", "degraded")
    assert "Traceback" not in serve.stderr()
