"""Signals against the real ``ranging serve`` process: SIGTERM / SIGINT → exit 0 within 2 s with a
final status published; after SIGKILL a restarted process (same config: the same listen port and
serial port) is healthy — status ok, objects flowing — within 3 s of its start."""

from __future__ import annotations

import signal
import time

import pytest

from tests.support import faultkit as fk
from tests.support.link_pty import PtyPort

pytestmark = pytest.mark.system


@pytest.fixture
def zenoh_router():
    port = fk.free_port()
    session = fk.router(port)
    yield port, session
    session.close()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_stop_signal_exits_0_within_2s_with_a_final_status(tmp_path, zenoh_router, signum):
    port, session = zenoh_router
    robot = f"sig{int(signum)}"
    notify = fk.NotifySocket()
    collector = fk.Collector(session, robot)
    serve = fk.Serve(tmp_path, fk.sim_settings(robot, port), notify=notify)
    try:
        serve.wait_serving()
        assert fk.wait_until(lambda: len(collector.messages("objects")) >= 10, 15.0), serve.logs()
        t0 = time.monotonic()
        serve.signal(signum)
        code = serve.wait(5.0)
        stop_s = time.monotonic() - t0
        time.sleep(0.3)  # the final status is in flight when the process ends
    finally:
        serve.stop()
        collector.close()
        notify.close()
    print(f"{signal.Signals(signum).name}: exit {code} {stop_s:.2f} s after the signal")
    assert code == 0, serve.logs()
    assert stop_s < 2.0, f"stopped {stop_s:.2f} s after the signal"
    finals = [(t, m) for t, m in collector.of("status", since=t0) if "stopping" in m["detail"]]
    assert finals, f"no final status after the signal: {[m['detail'] for m in collector.messages('status')]}"
    assert finals[0][0] - t0 < 2.0
    assert finals[0][1]["counters"]["frames"] >= 10
    assert notify.times("STOPPING=1", since=t0), notify.items[-5:]
    assert "Traceback" not in serve.stderr()


@pytest.mark.slow
def test_restart_after_sigkill_is_healthy_within_3s(tmp_path, zenoh_router):
    """The service as deployed: cameras (a file: recording here), a calibration and a table file, a
    peer listening on a fixed port, the serial port opened exclusively. SIGKILL cleans nothing up;
    the new process must get the same port and device at once."""
    from calibration_tables.ribbon import ribbon_from_dict
    from calibration_tables.table import build_table, save_table

    port, session = zenoh_router
    listen_port = fk.free_port()
    pty = PtyPort(tmp_path)
    collector = fk.Collector(session, "killed")
    rig = fk.sim_rig()
    recording = fk.write_sim_recording(tmp_path / "rec", 4)
    calibration = fk.write_sim_calibration(tmp_path / "calibration.yaml")
    table = save_table(
        build_table([rig.ribbon_image()], ribbon_from_dict(rig.ribbon_spec(), source="sim ribbon")),
        tmp_path / "table.npz",
    )
    settings = fk.file_settings(
        "killed",
        port,
        recording,
        calibration,
        **{
            "zenoh.mode": "peer",
            "zenoh.listen": [f"tcp/127.0.0.1:{listen_port}"],
            "serial.url": pty.path,
            "table": str(table),
            "cameras.fps": 30.0,
        },
    )
    first = fk.Serve(tmp_path / "first", settings)
    second = None
    try:
        first.wait_serving()
        assert collector.wait_status(lambda m: m["state"] == "ok" and m["serial"]["state"] == "connected", 15.0), (
            first.logs()
        )
        first.signal(signal.SIGKILL)
        first.wait(5.0)
        t_start = time.monotonic()
        second = fk.Serve(tmp_path / "second", settings)
        healthy = collector.wait_status(
            lambda m: m["state"] == "ok" and 0 < m["counters"]["frames"] < 200 and m["serial"]["state"] == "connected",
            20.0,
            since=t_start,
        )
        assert healthy, second.logs()
        t_healthy = healthy[0]
        # objects flowing from the new process, at the recording's rate
        assert fk.wait_until(lambda: len(collector.of("objects", since=t_healthy)) >= 15, 5.0), second.logs()
        first_new = collector.of("objects", since=t_start)[0][0]
        ready_s = max(first_new, t_healthy) - t_start
        assert second.alive()
    finally:
        first.stop()
        if second is not None:
            second.stop()
        collector.close()
        pty.close()
    print(f"restart after SIGKILL: healthy {ready_s:.2f} s after the new process started")
    assert ready_s <= 3.0, f"healthy only {ready_s:.2f} s after the restart"


@pytest.mark.slow
def test_controller_that_never_reads_then_sigterm(tmp_path, zenoh_router):
    """The controller does not read: the pty fills (after ~8 s), writes block, the bounded queue
    drops its oldest frames and counts them; the pipeline never waits for the port (Zenoh keeps its
    rate); SIGTERM with a write blocked still exits 0 within 2 s."""
    port, session = zenoh_router
    pty = PtyPort(tmp_path, reading=False)
    collector = fk.Collector(session, "sigblocked")
    serve = fk.Serve(tmp_path, fk.sim_settings("sigblocked", port, **{"serial.url": pty.path}))
    try:
        t_serving = serve.wait_serving()
        backed_up = collector.wait_status(lambda m: m["serial"]["frames_dropped"] > 0, 20.0)
        assert backed_up, serve.logs()
        t0 = time.monotonic()
        time.sleep(1.0)
        status = collector.wait_status(lambda m: True, 3.0, since=time.monotonic())
        rate = collector.rate("objects", t0, time.monotonic())
        t0 = time.monotonic()
        serve.signal(signal.SIGTERM)
        code = serve.wait(5.0)
        stop_s = time.monotonic() - t0
    finally:
        serve.stop()
        collector.close()
        pty.close()
    dropped = status[1]["serial"]["frames_dropped"]
    print(
        f"controller never reading: the line backed up {backed_up[0] - t_serving:.1f} s after start; {dropped} frames "
        f"dropped and counted; Zenoh {rate:.1f} objects/s meanwhile; SIGTERM → exit {code} in {stop_s:.2f} s"
    )
    assert rate >= 20
    assert dropped > backed_up[1]["serial"]["frames_dropped"]  # still counting
    assert code == 0, serve.logs()
    assert stop_s < 2.0, f"stopped {stop_s:.2f} s after SIGTERM with the line blocked"


def test_notify_socket_gone_mid_run(tmp_path, zenoh_router):
    """systemd's socket vanishes (or was never there): notifications fail, the service does not care."""
    port, session = zenoh_router
    notify = fk.NotifySocket()
    collector = fk.Collector(session, "nosocket")
    serve = fk.Serve(tmp_path, fk.sim_settings("nosocket", port), notify=notify)
    try:
        serve.wait_serving()
        assert fk.wait_until(lambda: len(notify.times("WATCHDOG=1")) > 10, 10.0), serve.logs()
        notify.close()  # socket file removed: every sd_notify now fails (ENOENT)
        t0 = time.monotonic()
        time.sleep(2.0)
        rate = collector.rate("objects", t0 + 0.2, time.monotonic())
        status = collector.wait_status(lambda m: True, 3.0, since=time.monotonic())
        alive = serve.alive()
        serve.signal(signal.SIGTERM)
        code = serve.wait(5.0)
    finally:
        serve.stop()
        collector.close()
    assert alive and code == 0, serve.logs()
    assert rate >= 20, f"{rate:.1f} objects/s after the notify socket went away"
    assert status and status[1]["state"] == "ok"
    assert serve.stderr().count("sd_notify") <= 1  # logged once, not per frame
