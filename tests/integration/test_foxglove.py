"""The Foxglove live view through a plain WebSocket client speaking the Foxglove protocol.

The client (RFC 6455 over a socket, subprotocol ``foxglove.sdk.v1``) and the protobuf decoder
(driven by the FileDescriptorSet the server advertises) are written here from the specifications:
nothing of the project's encoder or of its MCAP reader is reused.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.core.errors import ConfigError
from service.core.model import ObjectEstimate
from service.fusion.sectors import SectorScan
from service.io.foxglove_view import FoxgloveView, parse_listen
from service.wire import foxglove as fm
from tests.support.foxglove_client import FoxgloveClient, decode

ROOT = Path(__file__).resolve().parents[2]
W, H = 320, 240


def _until(predicate, timeout_s=3.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def _image(k: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return np.dstack([(xx + 3 * k) % 256, (yy * 2) % 256, ((xx + yy) // 2 + k) % 256]).astype(np.uint8)


@pytest.fixture
def view():
    v = FoxgloveView("robot1", "127.0.0.1:0")
    yield v
    v.close()


def test_six_channels_advertised_and_the_left_view_decodes_at_15_fps_or_more(view):
    client = FoxgloveClient(view.port)
    try:
        client.handshake()
        expected = {
            "/robot1/left": "foxglove.CompressedImage",
            "/robot1/disparity": "foxglove.CompressedImage",
            "/robot1/scan": "foxglove.LaserScan",
            "/robot1/objects": "foxglove.SceneUpdate",
            "/robot1/points": "foxglove.PointCloud",
            "/robot1/status": "ranging.Status",
        }
        assert {t: c["schemaName"] for t, c in client.channels.items()} == expected
        assert client.channels["/robot1/status"]["encoding"] == "json"
        types = client.types("/robot1/left")
        client.subscribe("/robot1/left", 7)
        assert _until(lambda: view.subscribed("left"))
        stop = threading.Event()
        stamps = []

        def publish():  # 30 fps, as the daemon
            k = 0
            next_t = time.monotonic()
            while not stop.is_set():
                stamp = 1_700_000_000_000_000_000 + k * 33_333_333
                stamps.append(stamp)
                view.publish_frame(_image(k), lambda: fm.disparity_image(np.zeros((H, W), np.float32)), stamp)
                k += 1
                next_t += 1 / 30
                time.sleep(max(0.0, next_t - time.monotonic()))

        thread = threading.Thread(target=publish, daemon=True)
        t0 = time.monotonic()
        thread.start()
        received = []
        while time.monotonic() - t0 < 2.0:
            received.append(client.message())
        elapsed = time.monotonic() - t0
        stop.set()
        thread.join()
        fps = len(received) / elapsed
        assert fps >= 15, f"{fps:.1f} fps"
        for sub, log_time, payload in received:
            assert sub == 7 and log_time in stamps
            msg = decode(types, "foxglove.CompressedImage", payload)
            assert msg["format"] == "jpeg" and msg["frame_id"] == "left_camera"
            ts = msg["timestamp"]
            assert ts.get("seconds", 0) * 1_000_000_000 + ts.get("nanos", 0) == log_time
            image = cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_UNCHANGED)
            assert image.shape == (H, W, 3)
        k = stamps.index(received[-1][1])
        assert np.abs(image.astype(int) - _image(k)).mean() < 3  # the published frame, up to JPEG
        assert view.stats()["encoded"]["disparity"] == 0  # no one subscribed to it
    finally:
        client.close()
    assert _until(lambda: not view.subscribed("left"))  # a client gone unsubscribes


@pytest.mark.parametrize("disparity_format", ["jpeg", "png"])
def test_a_subscribed_disparity_shows_unknown_black_and_too_close_magenta(disparity_format):
    d = np.full((H, W), 32.0, np.float32)
    d[:, : W // 2] = np.nan
    d[: H // 2, W // 2 :] = np.inf
    with FoxgloveView("robot1", "127.0.0.1:0", disparity_format=disparity_format) as view:
        client = FoxgloveClient(view.port)
        try:
            client.handshake()
            client.subscribe("/robot1/disparity", 3)
            assert _until(lambda: view.subscribed("disparity"))
            view.publish_frame(np.zeros((H, W, 3), np.uint8), lambda: fm.disparity_image(d, 64), 42)
            sub, log_time, payload = client.message()
        finally:
            client.close()
        assert view.stats()["encoded"] == {"left": 0, "disparity": 1}
    msg = decode(client.types("/robot1/disparity"), "foxglove.CompressedImage", payload)
    assert (sub, log_time, msg["format"]) == (3, 42, disparity_format)
    image = cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_COLOR).astype(int)
    tol = 0 if disparity_format == "png" else 12
    inner = (slice(8, H // 2 - 8), slice(8, W // 2 - 8))
    assert np.abs(image[inner] - fm.INVALID_BGR).max() <= tol
    inner = (slice(8, H // 2 - 8), slice(W // 2 + 8, W - 8))
    assert np.abs(image[inner] - fm.TOO_CLOSE_BGR).max() <= tol
    turbo = cv2.applyColorMap(np.array([[128]], np.uint8), cv2.COLORMAP_TURBO)[0, 0]
    assert np.abs(image[H // 2 + 8 : H - 8, W // 2 + 8 : W - 8] - turbo).max() <= tol


def test_without_a_client_nothing_is_built_or_encoded(view, monkeypatch):
    encodes = []
    real = cv2.imencode
    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: encodes.append(1) or real(*a, **k))
    built = []

    def lazy(value):
        return lambda: built.append(1) or value

    stamp = 1_700_000_000_000_000_000
    for k in range(50):
        view.publish_frame(_image(k), lazy(_image(k)), stamp + k)
        view.publish_scan(lazy(None), stamp + k)
        view.publish_objects(lazy(None), stamp + k)
        view.publish_points(lazy(None), stamp + k)
        view.publish_status(lazy({"state": "ok"}), stamp + k)
    assert encodes == [] and built == []
    stats = view.stats()
    assert stats["encoded"] == {"left": 0, "disparity": 0}
    assert set(stats["published"].values()) == {0} and not any(stats["subscribed"].values())


def test_scan_objects_and_status_decode_with_the_advertised_schemas(view):
    client = FoxgloveClient(view.port)
    try:
        client.handshake()
        for i, name in enumerate(("scan", "objects", "status")):
            client.subscribe(f"/robot1/{name}", 10 + i)
        assert _until(lambda: all(view.subscribed(n) for n in ("scan", "objects", "status")))
        stamp = 1_700_000_001_250_000_000
        scan = SectorScan(-0.5, 0.25, np.array([100.0, np.nan, -np.inf, 250.0, 80.0]))
        obj = ObjectEstimate(3, "ball", 1.2345, 0.1, 1.2, 0.3, 160.0, 120.0, 0.9, "fused")
        view.publish_scan(lambda: fm.laser_scan(scan, stamp_ns=stamp, frame_id="base_link"), stamp)
        view.publish_objects(fm.scene_update([obj], stamp_ns=stamp, frame_id="base_link"), stamp)
        view.publish_status({"stamp_ns": stamp, "state": "ok", "fps": math.nan, "n": np.int64(4)})
        got = {}
        while len(got) < 3:
            sub, log_time, payload = client.message()
            got[sub] = (log_time, payload)
        assert {t for t, _ in got.values()} == {stamp}
        laser = decode(client.types("/robot1/scan"), "foxglove.LaserScan", got[10][1])
        # REP 103: counter-clockwise angles, sector bearings (positive right) negated, in increasing order
        assert laser["start_angle"] == pytest.approx(-0.5) and laser["end_angle"] == pytest.approx(0.5)
        r = laser["ranges"]
        assert r[0] == pytest.approx(0.8) and r[1] == pytest.approx(2.5) and r[2] == -math.inf
        assert math.isnan(r[3]) and r[4] == pytest.approx(1.0) and laser["frame_id"] == "base_link"
        update = decode(client.types("/robot1/objects"), "foxglove.SceneUpdate", got[11][1])
        assert update["deletions"][0].get("type") == 1  # ALL: objects no longer seen disappear
        (entity,) = update["entities"]
        assert entity["id"] == "3" and entity["frame_id"] == "base_link"
        assert entity["texts"][0]["text"] == "ball 1.23 m"
        position = entity["spheres"][0]["pose"]["position"]
        assert position["x"] == pytest.approx(1.2) and position["y"] == pytest.approx(-0.3)
        assert json.loads(got[12][1]) == {"stamp_ns": stamp, "state": "ok", "fps": None, "n": 4}
    finally:
        client.close()


def test_points_decode_with_the_advertised_schema(view):
    client = FoxgloveClient(view.port)
    try:
        client.handshake()
        client.subscribe("/robot1/points", 20)
        assert _until(lambda: view.subscribed("points"))
        stamp = 1_700_000_002_000_000_000
        pts = np.array([[1.0, 0.2, 0.0], [2.5, -0.4, 0.1]], np.float32)
        view.publish_points(lambda: fm.point_cloud(pts, stamp_ns=stamp, frame_id="base_link"), stamp)
        sub, log_time, payload = client.message()
        assert sub == 20 and log_time == stamp
        cloud = decode(client.types("/robot1/points"), "foxglove.PointCloud", payload)
        assert cloud["frame_id"] == "base_link" and cloud["point_stride"] == 12
        assert [(f["name"], f.get("offset", 0), f["type"]) for f in cloud["fields"]] == [
            ("x", 0, 7),
            ("y", 4, 7),
            ("z", 8, 7),
        ]  # FLOAT32
        assert np.array_equal(np.frombuffer(cloud["data"], "<f4").reshape(-1, 3), pts)
    finally:
        client.close()


def test_disparity_colours_mark_unknown_black_and_too_close_magenta():
    d = np.full((4, 5), np.nan, np.float32)
    d[0, 0], d[1, 1], d[2, 2], d[3, 3] = np.inf, 0.0, 32.0, 80.0
    before = d.copy()
    image = fm.disparity_image(d, max_disparity=64)
    assert image.shape == (4, 5, 3) and image.dtype == np.uint8
    assert tuple(image[0, 0]) == fm.TOO_CLOSE_BGR and tuple(image[0, 1]) == fm.INVALID_BGR
    turbo = cv2.applyColorMap(np.array([[0, 128, 255]], np.uint8), cv2.COLORMAP_TURBO)[0]
    assert (image[1, 1] == turbo[0]).all() and (image[2, 2] == turbo[1]).all() and (image[3, 3] == turbo[2]).all()
    assert np.array_equal(d, before, equal_nan=True)  # the input is left alone


def test_object_labels():
    obj = ObjectEstimate(1, "ball", 0.3049, 0.0, 0.3, 0.0, 1.0, 1.0, 0.5, "stereo", too_close=True)
    assert fm.object_label(obj) == "ball <0.30 m"
    assert fm.object_label({"label": "box", "distance_m": 2.0}) == "box 2.00 m"


def test_the_layout_file_is_the_layout_of_robot1():
    text = (ROOT / "deploy" / "foxglove" / "ranging-layout.json").read_text()
    data = json.loads(text)
    assert data == fm.layout("robot1")
    config = data["configById"]
    assert config["Image!left"]["imageMode"]["imageTopic"] == "/robot1/left"
    assert config["Image!disparity"]["imageMode"]["imageTopic"] == "/robot1/disparity"
    assert set(config["3D!scene"]["topics"]) == {"/robot1/scan", "/robot1/objects", "/robot1/points"}
    assert config["RawMessages!status"]["topicPath"] == "/robot1/status"

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(data["layout"])) == sorted(config)


def test_listen_addresses():
    assert parse_listen("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_listen("[::1]:9000") == ("::1", 9000)
    for bad in ("8765", "host:", ":80", "h:99999", "h:x"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            parse_listen(bad)


def test_a_port_in_use_is_a_config_error(view):
    with pytest.raises(ConfigError, match=f"cannot listen on 127.0.0.1:{view.port}"):
        FoxgloveView("robot1", f"127.0.0.1:{view.port}")
