"""docs/ros2.md's snippet that decodes vision_msgs/Detection3DArray outside ROS (issue 19 item 7), run as
written: a real process, with neither ROS nor this project imported, subscribed on a real Zenoh router to
the service's ROS 2 output (`service.io.ros2.Ros2Output`); what it prints is checked against the objects
sent. Also: rosbags' stock typestore does lack vision_msgs (the reason for the snippet), and the
project's `service.wire.ros2.typestore()` decodes the same bytes."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time

import pytest
from rosbags.typesys import Stores, get_typestore

from service.core.config import ZenohConfig
from service.io.ros2 import Ros2Output
from service.io.zenoh_io import open_session
from service.wire import ros2 as rm
from tests.support.estimates import estimate
from tests.support.faultkit import ROOT, free_port

DOC = ROOT / "docs" / "ros2.md"
STAMP_NS = 1_700_000_123_456_000_000


def _snippet() -> str:
    text = DOC.read_text()
    section = text.split("## Decoding the objects outside ROS", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


OBJECTS = [estimate(4, "ball", 1.25, 0.3, 0.9), estimate(7, "obstacle", 2.5, -0.75, 0.5)]


def test_the_stock_typestore_lacks_vision_msgs_and_the_projects_has_them():
    raw = rm.objects_message(OBJECTS, STAMP_NS, "robot1/ranging_floor", radius_m={"ball": 0.06})
    with pytest.raises(KeyError):
        get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(raw, "vision_msgs/msg/Detection3DArray")
    msg = rm.typestore().deserialize_cdr(raw, "vision_msgs/msg/Detection3DArray")
    assert [d.id for d in msg.detections] == ["4", "7"]


def test_the_documented_snippet_prints_the_objects_sent(tmp_path):
    script = tmp_path / "decode_objects.py"
    script.write_text(_snippet())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohConfig(mode="router", listen=(endpoint,), multicast_scouting=False))
    peer = open_session(
        ZenohConfig(mode="peer", connect=(endpoint,), listen=("tcp/127.0.0.1:0",), multicast_scouting=False)
    )
    out = Ros2Output(peer, "robot1", range_min_m=0.3, range_max_m=5.0, radius_m={"ball": 0.06})
    stop = threading.Event()

    def publish():
        while not stop.is_set():
            out.publish_objects(OBJECTS, STAMP_NS)  # sent only once the snippet's subscriber matches
            time.sleep(0.05)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        # cwd outside the checkout and no PYTHONPATH: the snippet imports only zenoh and rosbags
        proc = subprocess.run(
            [sys.executable, str(script), endpoint, "3"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=60,
            env={"PATH": "/usr/bin:/bin"},
        )
    finally:
        stop.set()
        thread.join(timeout=5)
        out.close()
        peer.close()
        router.close()
    assert proc.returncode == 0, proc.stderr
    assert not re.search(r"^\s*(import|from) service", _snippet(), re.M)  # no import of the project
    lines = proc.stdout.splitlines()
    # three messages of two objects, nearest first; x forward, y left (REP 103: −lateral)
    assert lines == 3 * [
        "1700000123.456 id 4 ball 0.90: x 1.250 m, y -0.300 m",
        "1700000123.456 id 7 obstacle 0.50: x 2.500 m, y 0.750 m",
    ], proc.stdout
