"""The daemon's overall state from its parts: cameras that never open make it *failed*."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest

from service.calib.calibration import ideal_calibration, save_calibration
from service.core.config import load_config
from service.daemon.loop import Daemon
from tests.support.faultkit import free_port, router

pytestmark = pytest.mark.system


def test_daemon_goes_failed_when_the_cameras_never_open(tmp_path):
    """Both V4L2 devices missing: the status names both and, after cameras.fail_after_s, the
    service's state is *failed* (not just degraded): no distances will come."""
    save_calibration(ideal_calibration(f_px=300.0, baseline_cm=10.0, width=320, height=240), tmp_path / "cal.yaml")
    port = free_port()
    statuses: list[dict] = []
    session = router(port)
    try:
        sub = session.declare_subscriber(
            "ranging/nocam/status", lambda s: statuses.append(msgpack.unpackb(s.payload.to_bytes()))
        )
        config = load_config(
            None,
            [
                "robot_id=nocam",
                f"cameras.left=v4l2:{tmp_path / 'video9'}",
                f"cameras.right=v4l2:{tmp_path / 'video8'}",
                "cameras.fail_after_s=1",
                f"calibration={tmp_path / 'cal.yaml'}",
                "zenoh.mode=client",
                f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
                "zenoh.multicast_scouting=false",
            ],
        )
        daemon = Daemon(config)
        daemon.setup()
        thread = threading.Thread(target=daemon.run, kwargs={"install_signals": False}, daemon=True)
        thread.start()
        try:
            time.sleep(3.2)
        finally:
            daemon.request_stop()
            thread.join(timeout=5.0)
            sub.undeclare()
    finally:
        session.close()
    assert statuses and statuses[0]["state"] == "degraded"
    last = [m for m in statuses if not m["detail"].startswith("stopping")][-1]
    assert last["state"] == "failed", last
    assert "video9" in last["detail"] and "video8" in last["detail"]
