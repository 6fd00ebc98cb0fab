"""The daemon with a calibration and no table (issue 11): a ``file:`` recording of boxes on a rendered
floor replayed through `Daemon.run`, read on a real Zenoh router and a real pseudo-terminal.

What a new user with an unknown rig gets: the floor estimated from the pairs (the status says so),
the boxes as separate obstacles with their size, sectors measured or clear (``inf`` on Zenoh,
65535 mm on the serial link), the colour counters in the status.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty

import cv2
import msgpack
import numpy as np
import pytest

from firmware_link import framing as fr
from service.calib.calibration import ideal_calibration, save_calibration
from service.core.config import load_config
from service.daemon.loop import Daemon
from service.sim.degrade import degrade_webcam
from service.wire import messages
from tests.support import floor_scenes as fs
from tests.support.faultkit import free_port
from tests.support.faultkit import router as _router

pytestmark = [pytest.mark.system, pytest.mark.slow]

RIG = 12  # 394 px, 12.9 cm baseline, 36.6 cm high, pitched 18°, rolled 2.6°


def _write_recording(directory, n: int) -> list[list]:
    """``n`` pairs cycling through the rig's layouts (webcam-degraded PNGs); per pair the truth of
    its boxes that the block grid can see (`floor_scenes.detectable`)."""
    directory.mkdir(parents=True, exist_ok=True)
    setup = fs.rig_setup(RIG)
    rng = np.random.default_rng(41)
    layouts = []
    for k, kind in enumerate(("single", "side", "empty", "behind")):
        boxes = fs.layout(setup, rng, kind, seed=900 + 10 * k)
        seen = [t for t in fs.box_truth(setup, boxes) if fs.detectable(t)]
        layouts.append((seen, fs.render_view(setup, "left", boxes), fs.render_view(setup, "right", boxes)))
    truth = []
    for i in range(n):
        boxes, left, right = layouts[(i // 3) % len(layouts)]  # each layout for three pairs
        cv2.imwrite(str(directory / f"{i:06d}_L.png"), degrade_webcam(left, rng=rng))
        cv2.imwrite(str(directory / f"{i:06d}_R.png"), degrade_webcam(right, rng=rng))
        truth.append(boxes)
    return truth


def test_a_calibration_alone_gives_obstacles_sectors_and_the_floor(tmp_path):
    p = fs.rig_params(RIG)
    truth = _write_recording(tmp_path / "rec", 24)
    save_calibration(
        ideal_calibration(f_px=p["f_px"], baseline_cm=p["baseline_cm"], width=fs.W, height=fs.H), tmp_path / "cal.yaml"
    )
    master, slave = os.openpty()
    tty.setraw(slave)
    port = free_port()
    router = _router(port)
    got: dict[str, list] = {"objects": [], "status": [], "sectors": []}
    subs = [
        router.declare_subscriber(
            f"ranging/r11/{name}", lambda s, n=name: got[n].append(msgpack.unpackb(s.payload.to_bytes()))
        )
        for name in got
    ]
    config = load_config(
        None,
        [
            "robot_id=r11",
            f"cameras.left=file:{tmp_path / 'rec'}",
            "cameras.right=",
            "cameras.fps=30",
            "cameras.loop=true",
            f"calibration={tmp_path / 'cal.yaml'}",
            "zenoh.mode=client",
            f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
            "zenoh.multicast_scouting=false",
            f"serial.url={os.ttyname(slave)}",
        ],
    )
    daemon = Daemon(config)
    daemon.setup()
    assert daemon.processor.geometry is None  # no table, no mount: nothing known before the pairs
    thread = threading.Thread(target=daemon.run, kwargs={"install_signals": False}, daemon=True)
    thread.start()
    serial_bytes = bytearray()
    try:
        deadline = time.monotonic() + 4.0
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.1)
            if ready:
                serial_bytes += os.read(master, 4096)
    finally:
        daemon.request_stop()
        thread.join(timeout=5.0)
        for s in subs:
            s.undeclare()
        router.close()
        os.close(master)
        os.close(slave)
    # the floor, estimated: in the status with its state, within 2 cm and 0.5° of the truth
    floor = got["status"][-1]["floor"]
    assert floor["source"] == "estimate" and floor["state"] in ("converged", "held"), floor
    assert abs(floor["height_cm"] - p["camera_height_cm"]) <= 2.0 and abs(floor["pitch_deg"] - p["pitch_deg"]) <= 0.5
    assert set(got["status"][-1]["colours"]["ball"]) == {"blobs", "implausible", "no_stereo", "published"}
    # obstacles: separate objects with their size, near the boxes of their pair
    with_boxes = [m for m in got["objects"] if truth[m["frame"]]]
    found = [o for m in with_boxes for o in m["objects"] if o["label"] == "obstacle"]
    assert not any(o["too_close"] for m in got["objects"] for o in m["objects"])  # nothing within 0.3 m
    assert len(found) >= len(with_boxes), (len(found), len(with_boxes))
    assert all({"width_m", "height_m"} <= set(o) and 0.1 < o["width_m"] < 1.0 for o in found)
    two = [m for m in with_boxes if len(truth[m["frame"]]) == 2]
    assert two and all(sum(o["label"] == "obstacle" for o in m["objects"]) == 2 for m in two[-3:])
    nearest = [
        (min(o["distance_m"] for o in m["objects"]), min(t["distance_cm"] for t in truth[m["frame"]]) / 100.0)
        for m in with_boxes
        if m["objects"]
    ]
    assert np.median([abs(a / b - 1) for a, b in nearest]) <= 0.03, nearest
    empty = [m for m in got["objects"] if not truth[m["frame"]] and m["seq"] > 5]
    assert empty and all(not m["objects"] for m in empty)
    # sectors: clear (inf) where nothing stands, measured where a box does; 65535 on the serial link
    assert got["sectors"] and any(math.inf in m["distances_m"] for m in got["sectors"])
    assert any(d is not None and math.isfinite(d) and d > 0 for m in got["sectors"] for d in m["distances_m"])
    packets = fr.FrameDecoder(accept=fr.SERVICE_TYPES).feed(bytes(serial_bytes))
    scans = [p.payload[2] for p in packets if p.type == fr.TYPE_SECTORS]
    assert scans and any(messages.SERIAL_CLEAR_MM in s for s in scans)
    obstacle_rows = [row for p in packets if p.type == fr.TYPE_OBJECTS for row in p.payload if row[1] == 0]
    assert obstacle_rows  # class 0: the obstacles
