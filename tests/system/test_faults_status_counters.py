"""Faults that must show on the status: serial frames of unknown types, replayed and out-of-order
controller frames (counted by the link: SerialLink.stats() unknown_frames, replayed, out_of_order,
carried on the Zenoh status under ``serial``), and pairs the capture drops for skew (also in the
daemon's own ``counters.skew_dropped``)."""

from __future__ import annotations

import pytest

from tests.oracles.link_spec_decoder import spec_frame
from tests.system.test_faults_camera import base, run_skewed_daemon  # noqa: F401
from tests.system.test_faults_serial import PING, rig  # noqa: F401  (the module-scoped serial rig)

pytestmark = pytest.mark.system


def test_unknown_type_frames_are_counted_on_status(rig):  # noqa: F811
    before = rig.settled_status()
    frames = [rig.frame(ptype, [1]) for ptype in (0x00, 0x04, 0x42, 0x80, 0x84, 0xFF) for _ in range(20)]
    rig.pty.write(b"".join(frames))
    after = rig.settled_status()
    counted = {
        k: after["serial"].get(k, 0) - before["serial"].get(k, 0)
        for k in after["serial"]
        if isinstance(after["serial"].get(k), int)
    }
    counted["bad_serial_frames"] = after["counters"]["bad_serial_frames"] - before["counters"]["bad_serial_frames"]
    assert any(v == len(frames) for v in counted.values()), (
        f"{len(frames)} unknown-type frames; status deltas {counted}"
    )


def test_replayed_and_out_of_order_frames_are_counted_on_status(rig):  # noqa: F811
    before = rig.settled_status()
    seq = (rig.ctrl_seq + 10) & 0xFFFF
    good = spec_frame(PING, seq, 1, [7])
    rig.pty.write(good)
    for k in range(30):
        rig.pty.write(good)  # replayed
        rig.pty.write(spec_frame(PING, (seq - 1 - k) & 0xFFFF, 1, [8]))  # out of order
    rig.ctrl_seq = (seq + 1) & 0xFFFF
    after = rig.settled_status()
    text = repr({k: v for k, v in after.items() if k in ("serial", "counters")})
    assert "replayed" in text and "out_of_order" in text, f"status carries no replay counters: {text}"
    assert after["serial"]["replayed"] - before["serial"].get("replayed", 0) == 30
    assert after["serial"]["out_of_order"] - before["serial"].get("out_of_order", 0) == 30


# -- skew counters ---------------------------------------------------------------------------------


def test_skew_drops_in_the_daemon_counters(base, tmp_path):  # noqa: F811
    status = run_skewed_daemon(base, tmp_path)
    assert status["counters"]["dropped"] >= status["cameras"]["dropped_skew"] - 1, status["counters"]
    assert status["counters"]["skew_dropped"] >= status["cameras"]["dropped_skew"] - 1, status["counters"]
