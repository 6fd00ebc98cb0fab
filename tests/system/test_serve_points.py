"""``/<robot_id>/ranging/points`` end to end: the real ``ranging serve`` on the demo's sim, a real Zenoh
router; a plain Zenoh subscriber on rmw_zenoh's exact key of the PointCloud2, decoded by rosbags'
own Jazzy typestore. The points, taken to the floor with the sim's pose, lie on the floor and on
the balls where the sim's truth (``ranging/<robot_id>/sim/truth``, matched by the capture stamp)
puts them."""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from service.core.config import load_config
from service.daemon.assemble import assemble
from tests.support import faultkit as fk

pytestmark = [pytest.mark.system, pytest.mark.slow]

ROBOT = "robot1"
POINTS_KEY = (
    "0/robot1/ranging/points/sensor_msgs::msg::dds_::PointCloud2_/"
    "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
)


class Raw:
    def __init__(self, session, key):
        self.items: list[bytes] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def get(self):
        with self._lock:
            return list(self.items)


def test_points_on_rmw_zenohs_key_are_the_demos_floor_and_balls(tmp_path):
    port = fk.free_port()
    settings = fk.sim_settings(ROBOT, port, **{"ros2.enabled": True, "stereo.min_range_m": 0.6})
    router = fk.router(port)
    listener = fk.client_session(port)
    collector = fk.Collector(listener, ROBOT)
    raw = Raw(listener, POINTS_KEY)
    serve = fk.Serve(tmp_path, settings)
    try:
        serve.wait_serving()
        assert fk.wait_until(lambda: len(raw.get()) >= 60, 40.0), serve.logs()
    finally:
        serve.stop()
        collector.close()
        listener.close()
        router.close()
    config = load_config(None, [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in settings.items()])
    geometry = assemble(config).geometry  # the sim's own pose, as the service used it
    store = get_typestore(Stores.ROS2_JAZZY)
    seq_of = {m["stamp_ns"]: m["seq"] for m in collector.messages("objects")}
    truth_of = {m["seq"]: m["objects"] for m in collector.messages("sim/truth")}
    floor_z, ball_err, frames = [], [], 0
    for payload in raw.get():
        msg = store.deserialize_cdr(payload, "sensor_msgs/msg/PointCloud2")
        assert msg.header.frame_id == "robot1/ranging_left_optical"
        assert [(f.name, f.offset, f.datatype) for f in msg.fields[:3]] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
        assert msg.height == 1 and msg.point_step == 12 and msg.is_dense and 40 < msg.width <= 5000
        pts = np.frombuffer(bytes(msg.data), "<f4").reshape(-1, 3).astype(np.float64)
        assert np.all(np.isfinite(pts)) and np.all(pts[:, 2] > 0.5)  # measured blocks only, none nearer the range
        world = geometry.camera_to_world(pts * 100.0)  # cm, X right, Y forward, Z up
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        truth = truth_of.get(seq_of.get(stamp))
        if truth is None:
            continue
        frames += 1
        on_ball = np.zeros(len(world), bool)
        for ball in truth:
            # the truth message gives ground distance and bearing: the centre is a radius above the floor
            r_cm = 10.0  # service.sim.rig.BALL_RADIUS_CM
            d = 100.0 * ball["distance_m"]
            centre = np.array([d * math.sin(ball["bearing_rad"]), d * math.cos(ball["bearing_rad"]), r_cm])
            gap = np.linalg.norm(world - centre, axis=1)
            near = gap < 1.5 * r_cm
            on_ball |= near
            rng = np.linalg.norm(world[near] - geometry.origin, axis=1)
            ball_err += list(np.abs(gap[near] - r_cm) / rng)
        floor_z += list(world[~on_ball, 2])
    assert frames >= 20, frames
    floor_z = np.array(floor_z)
    # the floor where it is: the points off the balls within 3 cm of Z = 0 (the ribbon and carpet)
    assert np.median(np.abs(floor_z)) <= 1.0 and np.mean(np.abs(floor_z) <= 3.0) >= 0.95, np.percentile(
        floor_z, [1, 50, 99]
    )
    # the balls where they are: their points on the sphere within 2 % of the range
    ball_err = np.array(ball_err)
    assert ball_err.size >= 10 * frames, ball_err.size
    assert np.median(ball_err) <= 0.02 and np.percentile(ball_err, 90) <= 0.05, np.percentile(ball_err, [50, 90])
