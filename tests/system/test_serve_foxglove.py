"""``[foxglove] enabled = true`` end to end: the real ``ranging serve`` on the sim and a plain
WebSocket client speaking the Foxglove protocol (the client and its protobuf decoder are those of
tests/integration/test_foxglove.py, written from the specifications; not the project's encoder).

Without a client nothing is encoded (the status's counters say so); a client sees the five
channels advertised, the left rectified view decodes to 320×240 at ≥ 15 fps from the running
daemon, and the scan, objects and status are the frame's (matched to the msgpack messages by the
capture stamp, the log time).
"""

from __future__ import annotations

import json
import math
import time

import cv2
import numpy as np
import pytest

from tests.support import faultkit as fk
from tests.support.foxglove_client import FoxgloveClient, decode

pytestmark = [pytest.mark.system, pytest.mark.slow]

ROBOT = "fgbot"
CHANNELS = {
    f"/{ROBOT}/left": "foxglove.CompressedImage",
    f"/{ROBOT}/disparity": "foxglove.CompressedImage",
    f"/{ROBOT}/scan": "foxglove.LaserScan",
    f"/{ROBOT}/objects": "foxglove.SceneUpdate",
    f"/{ROBOT}/points": "foxglove.PointCloud",
    f"/{ROBOT}/status": "ranging.Status",
}


@pytest.fixture
def rig(tmp_path):
    port, ws_port = fk.free_port(), fk.free_port()
    router = fk.router(port)
    collector = fk.Collector(router, ROBOT)
    settings = fk.sim_settings(ROBOT, port, **{"foxglove.enabled": True, "foxglove.listen": f"127.0.0.1:{ws_port}"})
    serve = fk.Serve(tmp_path, settings)
    try:
        serve.wait_serving()
        yield serve, ws_port, collector
    finally:
        serve.stop()
        collector.close()
        router.close()


def test_the_live_view_of_the_running_daemon(rig):
    serve, ws_port, collector = rig
    assert f"foxglove: ws://127.0.0.1:{ws_port}" in serve.stdout()
    # no client: nothing built or encoded, frames go on
    got = collector.wait_status(lambda s: s["counters"]["frames"] > 60, 20.0)
    assert got, serve.logs()
    idle = got[1]["outputs"]["foxglove"]
    assert idle["clients"] == 0 and idle["encoded"] == {"left": 0, "disparity": 0}, idle

    client = FoxgloveClient(ws_port)
    try:
        client.handshake()
        deadline = time.monotonic() + 5.0
        while set(client.channels) != set(CHANNELS) and time.monotonic() < deadline:
            client._on_text(json.loads(client.frame()[1]))
        assert {t: c["schemaName"] for t, c in client.channels.items()} == CHANNELS
        ids = {topic: 100 + i for i, topic in enumerate(CHANNELS)}
        for topic, sub in ids.items():
            client.subscribe(topic, sub)
        names = {sub: topic.rsplit("/", 1)[1] for topic, sub in ids.items()}
        received: dict[str, list[tuple[float, int, bytes]]] = {name: [] for name in names.values()}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 4.0:
            sub, log_time, payload = client.message()
            received[names[sub]].append((time.monotonic(), log_time, payload))
        types = {name: client.types(f"/{ROBOT}/{name}") for name in ("left", "disparity", "scan", "objects", "points")}
    finally:
        client.close()

    # the left view: ≥ 15 fps over the last 3 s (the first second: subscriptions settling)
    left = [r for r in received["left"] if r[0] >= t0 + 1.0]
    span = left[-1][0] - left[0][0]
    fps = (len(left) - 1) / span
    assert fps >= 15, f"{fps:.1f} fps"
    for _, log_time, payload in left[-5:]:
        msg = decode(types["left"], "foxglove.CompressedImage", payload)
        assert msg["format"] == "jpeg" and msg["frame_id"] == "left_camera"
        ts = msg["timestamp"]
        assert ts.get("seconds", 0) * 1_000_000_000 + ts.get("nanos", 0) == log_time
        image = cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (240, 320, 3) and image.std() > 10  # a real view, not a blank frame
    disparity = decode(types["disparity"], "foxglove.CompressedImage", received["disparity"][-1][2])
    assert cv2.imdecode(np.frombuffer(disparity["data"], np.uint8), cv2.IMREAD_COLOR).shape == (240, 320, 3)

    # scan and objects: the frame's, by capture stamp
    sectors = {m["stamp_ns"]: m for m in collector.messages("sectors")}
    objects = {m["stamp_ns"]: m for m in collector.messages("objects")}
    scans = [(t, p) for _, t, p in received["scan"] if t in sectors]
    assert len(scans) >= 30, (len(received["scan"]), len(scans))
    for log_time, payload in scans[-10:]:
        laser = decode(types["scan"], "foxglove.LaserScan", payload)
        values = sectors[log_time]["distances_m"]
        for expected, got_m in zip(values, laser["ranges"][::-1]):
            if expected is None:
                assert math.isnan(got_m) or got_m == math.inf
            else:
                assert got_m == pytest.approx(expected, abs=2e-4)
    updates = [(t, p) for _, t, p in received["objects"] if t in objects]
    assert len(updates) >= 30
    seen = 0
    for log_time, payload in updates:
        update = decode(types["objects"], "foxglove.SceneUpdate", payload)
        entities = {e["id"]: e for e in update["entities"]}
        packed = objects[log_time]["objects"]
        assert set(entities) == {str(o["id"]) for o in packed}
        for o in packed:
            p = entities[str(o["id"])]["spheres"][0]["pose"]["position"]
            assert p["x"] == pytest.approx(o["forward_m"], abs=1e-4) and p["y"] == pytest.approx(
                -o["lateral_m"], abs=1e-4
            )
            seen += 1
    assert seen >= 20
    # the points: the matched blocks in the floor frame (the sim's pose), most of them on the floor
    assert len(received["points"]) >= 30
    cloud = decode(types["points"], "foxglove.PointCloud", received["points"][-1][2])
    assert cloud["frame_id"] == "base_link" and cloud["point_stride"] == 12
    assert [(f["name"], f.get("offset", 0)) for f in cloud["fields"]] == [("x", 0), ("y", 4), ("z", 8)]
    xyz = np.frombuffer(cloud["data"], "<f4").reshape(-1, 3)
    assert len(xyz) > 40 and np.all(xyz[:, 0] > 0.5) and abs(float(np.median(xyz[:, 2]))) < 0.03
    status = json.loads(received["status"][-1][2])
    assert status["state"] in ("ok", "degraded") and status["outputs"]["foxglove"]["clients"] >= 1
    print(f"foxglove: left {fps:.1f} fps at 320x240 from the daemon; {len(updates)} updates matched ({seen} objects)")
