"""``[detect.markers]`` end to end: a ``file:`` recording of a 20 cm AprilTag 36h11 (rendered, webcam
noise) replayed through `Daemon.run` on a known mount, read on a real Zenoh router (the objects
message and ROS 2's Detection3DArray on rmw_zenoh's key, decoded by rosbags) and a real
pseudo-terminal (the serial rows of class 254, decoded by the spec's own decoder)."""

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
from service.sim.markers import marker_plane
from service.sim.render import TexturedPlane, render, stereo_rig
from service.wire import ros2 as rm
from tests.oracles import link_spec_decoder as spec
from tests.support.faultkit import client_session, free_port
from tests.support.faultkit import router as _router

pytestmark = [pytest.mark.system, pytest.mark.slow]

F, B, W, H, HEIGHT_CM = 420.0, 8.0, 320, 240, 60.0
RANGE_CM, YAW_DEG, BEARING_DEG, MARKER_ID = 150.0, 25.0, 6.0, 77


def _write_recording(directory, n: int):
    directory.mkdir(parents=True, exist_ok=True)
    left, right = stereo_rig(f_px=F, baseline_cm=B, width=W, height=H, camera_height_cm=HEIGHT_CM, pitch_deg=0.0)
    plane, truth = marker_plane(left, range_cm=RANGE_CM, yaw_deg=YAW_DEG, bearing_deg=BEARING_DEG, marker_id=MARKER_ID)
    c2w = left.camera_to_world
    wall = TexturedPlane(
        centre_cm=left.position_cm + 450.0 * c2w[:, 2], normal=-c2w[:, 2], axis_u=c2w[:, 0], size_cm=None, seed=5
    )
    views = [render(cam, [plane, wall]) for cam in (left, right)]
    rng = np.random.default_rng(3)
    for i in range(n):
        cv2.imwrite(str(directory / f"{i:06d}_L.png"), degrade_webcam(views[0], rng=rng))
        cv2.imwrite(str(directory / f"{i:06d}_R.png"), degrade_webcam(views[1], rng=rng))
    return truth


def test_a_marker_on_zenoh_ros2_and_the_serial_link(tmp_path):
    truth = _write_recording(tmp_path / "rec", 12)
    save_calibration(ideal_calibration(f_px=F, baseline_cm=B, width=W, height=H), tmp_path / "cal.yaml")
    master, slave = os.openpty()
    tty.setraw(slave)
    port = free_port()
    router = _router(port)
    listener = client_session(port)
    got: list = []
    ros: list = []
    key = rm.topic_key(0, "/r21/ranging/objects", rm.DETECTION_3D_ARRAY)
    subs = [
        listener.declare_subscriber("ranging/r21/objects", lambda s: got.append(msgpack.unpackb(s.payload.to_bytes()))),
        listener.declare_subscriber(key, lambda s: ros.append(s.payload.to_bytes())),
    ]
    config = load_config(
        None,
        [
            "robot_id=r21",
            f"cameras.left=file:{tmp_path / 'rec'}",
            "cameras.right=",
            "cameras.fps=20",
            "cameras.loop=true",
            f"calibration={tmp_path / 'cal.yaml'}",
            f"rig.height_m={HEIGHT_CM / 100}",
            "rig.pitch_deg=0",
            "detect.markers.enabled=true",
            "detect.markers.size_cm=20",
            "ros2.enabled=true",
            "zenoh.mode=client",
            f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
            "zenoh.multicast_scouting=false",
            f"serial.url={os.ttyname(slave)}",
        ],
    )
    daemon = Daemon(config)
    daemon.setup()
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
        listener.close()
        router.close()
        os.close(master)
        os.close(slave)
    # Zenoh: the marker in (nearly) every pair, its id, range, facing and both ranges agreeing
    markers = [o for m in got for o in m["objects"] if o["label"] == "marker"]
    assert len(got) >= 20 and len(markers) >= 0.9 * len(got), (len(got), len(markers))
    assert {o["marker_id"] for o in markers} == {MARKER_ID}
    errors = [abs(o["range_m"] / (RANGE_CM / 100) - 1) for o in markers]
    assert np.median(errors) <= 0.01 and max(errors) <= 0.03
    assert all(o["source"] == "both" and o["agree"] is True for o in markers)
    assert np.median([abs(math.degrees(o["yaw_rad"]) - YAW_DEG) for o in markers]) <= 5.0
    x, _, z = truth.centre_cam_cm  # a level camera: the floor's forward/lateral are the camera's z/x
    assert all(abs(o["distance_m"] - math.hypot(x, z) / 100) <= 0.03 for o in markers)
    assert all(abs(o["bearing_rad"] - math.atan2(x, z)) <= 0.01 for o in markers)
    assert len({o["id"] for o in markers}) == 1  # the same published id while it is seen
    # ROS 2: Detection3DArray on rmw_zenoh's key, class_id marker:<id>, its centre's height
    assert ros
    store = rm.typestore()
    hits = [d for p in ros for d in store.deserialize_cdr(p, rm.DETECTION_3D_ARRAY).detections]
    marker_hits = [d for d in hits if d.results[0].hypothesis.class_id == f"marker:{MARKER_ID}"]
    assert marker_hits and all(abs(d.results[0].pose.pose.position.z - HEIGHT_CM / 100) < 0.03 for d in marker_hits)
    # the serial link: class 254 rows with the marker's id and its yaw in 0.01°
    packets = fr.FrameDecoder(accept=fr.SERVICE_TYPES).feed(bytes(serial_bytes))
    rows = [r for p in packets if p.type == fr.TYPE_OBJECTS for r in spec.object_rows([list(x) for x in p.payload])]
    marker_rows = [r for r in rows if r["class_id"] == 254]
    assert marker_rows and {r["marker_id"] for r in marker_rows} == {MARKER_ID}
    assert all(abs(r["yaw_cdeg"] - 100 * YAW_DEG) <= 500 for r in marker_rows)
