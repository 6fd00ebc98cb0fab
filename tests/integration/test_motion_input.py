"""The robot's yaw rate on ``ranging/<id>/motion/in`` (``[motion] source = "zenoh"``, issue 18), over
real Zenoh sessions (a router on 127.0.0.1 inside the test, scouting off): msgpack and JSON maps
reach the compensation; bad payloads are counted, never raised; a stale rate is not used."""

from __future__ import annotations

import json
import time

import msgpack
import pytest

from service.daemon.motion import MotionSettings, SkewCompensation
from service.io.zenoh_io import ZenohOutput, motion_input, open_session, wait_for
from tests.support import turning_scenes as ts
from tests.support.zenoh_sessions import zc


def test_motion_input_decodes_msgpack_and_json_and_refuses_the_rest():
    assert motion_input(msgpack.packb({"yaw_rate_rad_s": 1.25})) == 1.25
    assert motion_input(json.dumps({"yaw_rate_rad_s": -2}).encode()) == -2.0
    for bad, why in (
        (b"\xc1\xff", "msgpack or JSON"),
        (msgpack.packb([1.0]), "map"),
        (msgpack.packb({"yaw_rate": 1.0}), "yaw_rate_rad_s"),
        (msgpack.packb({"yaw_rate_rad_s": float("nan")}), "finite"),
        (json.dumps({"yaw_rate_rad_s": True}).encode(), "finite"),
    ):
        with pytest.raises(ValueError, match=why):
            motion_input(bad)


def test_yaw_rates_published_on_zenoh_reach_the_compensation(router, endpoint):
    settings = MotionSettings(source="zenoh", zenoh_timeout_ms=300.0)
    proc = ts.processor(0, motion=True)
    comp = SkewCompensation(settings, proc.rect, (ts.W, ts.H))
    out = ZenohOutput(zc("client", connect=[endpoint]), "r1", None, comp.yaw_rate)
    pair = ts.pairs(0, [], yaw_rate_rad_s=0.0, skew_s=0.012, seed=1, frames=1)[0]
    grey = pair.left[..., 1]

    def motion():
        m = comp.for_pair(pair, grey)
        return m.velocity_px_s, m.state

    pub = open_session(zc("client", connect=[endpoint]))
    try:
        assert wait_for(lambda: out.stats()["state"] == "connected", 10.0)
        key = "ranging/r1/motion/in"

        def sent(payload: bytes, field: str, value: int) -> bool:
            def check():
                pub.put(key, payload)
                time.sleep(0.05)
                return out.stats()[field] >= value

            return wait_for(check, 10.0)

        assert sent(b"not a map", "bad_motion_inputs", 1)
        assert out.stats()["motion_inputs"] == 0
        assert sent(msgpack.packb({"yaw_rate_rad_s": 1.5}), "motion_inputs", 1)
        velocity, state = motion()
        assert state == "ok" and velocity[0] == pytest.approx(1.5 * 293.0, rel=0.06)  # ~ f·ω, scene sliding right
        assert sent(json.dumps({"yaw_rate_rad_s": -0.5}).encode(), "motion_inputs", 2)
        assert motion()[0][0] < 0 and comp.last.shift_px[0] < 0
        time.sleep(0.4)  # no rate for longer than zenoh_timeout_ms: not known
        assert motion() == (None, "stale_rate") and comp.last.flagged
    finally:
        pub.close()
        out.close()


def _twist_cdr(yaw_rate: float) -> bytes:
    from service.wire.ros2 import typestore

    store = typestore()
    vector = store.types["geometry_msgs/msg/Vector3"]
    twist = store.types["geometry_msgs/msg/Twist"](
        linear=vector(x=0.2, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=yaw_rate)
    )
    return bytes(store.serialize_cdr(twist, "geometry_msgs/msg/Twist"))


def test_a_ros2_twist_topic_gives_the_yaw_rate(router, endpoint):
    """``motion.twist_topic`` with [ros2] on: a CDR Twist put on rmw_zenoh's key of the topic reaches
    the handler (angular.z); a foreign payload is counted; the config refuses the topic without [ros2]."""
    from service.core.config import load_config
    from service.io.ros2_motion import TwistInput, twist_yaw_rate
    from service.wire.ros2 import topic_key

    assert twist_yaw_rate(_twist_cdr(-1.75)) == -1.75
    with pytest.raises(ValueError, match="CDR"):
        twist_yaw_rate(b"\x00\x01")
    got = []
    sub = open_session(zc("client", connect=[endpoint]))
    pub = open_session(zc("client", connect=[endpoint]))
    try:
        twist = TwistInput(sub, domain_id=3, topic="/robot1/cmd_vel", handler=got.append)
        key = topic_key(3, "/robot1/cmd_vel", "geometry_msgs/msg/Twist")
        assert twist.key == key and key.startswith("3/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_")

        def delivered():
            pub.put(key, _twist_cdr(0.9))
            time.sleep(0.05)
            return bool(got)

        assert wait_for(delivered, 10.0) and got[0] == 0.9
        assert wait_for(lambda: (pub.put(key, b"junk"), time.sleep(0.05), twist.counts["bad_twists"] >= 1)[2], 10.0)
        twist.close()
    finally:
        pub.close()
        sub.close()
    with pytest.raises(Exception, match="motion.twist_topic"):
        load_config(overrides=["motion.twist_topic=/cmd_vel"])
    ok = load_config(overrides=["motion.twist_topic=/cmd_vel", "motion.source=zenoh", "ros2.enabled=true"])
    assert ok.motion.twist_topic == "/cmd_vel"
