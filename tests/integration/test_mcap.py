"""MCAP recordings: written by McapRecorder, checked with the ``mcap`` library's reader (CRCs
validated) and a protobuf decoder driven by the file's own schemas, and read back by McapReplay."""

from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from service.calib.calibration import load_calibration
from service.core.errors import CameraError
from service.core.model import ObjectEstimate, StereoPair
from service.fusion.sectors import SectorScan
from service.io.mcap_files import McapRecorder, McapReplay
from service.wire import foxglove as fm
from tests.support.foxglove_client import decode, message_types

ROOT = Path(__file__).resolve().parents[2]
RIG = ROOT / "calibration_tables" / "examples" / "rig.yaml"
W, H = 320, 240
T0 = 1_700_000_000_123_456_789
PERIOD_NS = 33_333_333


def _pair(k: int) -> tuple[np.ndarray, np.ndarray]:
    """A smooth textured pair (the kind of image a camera gives), different for each k."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = 128 + 60 * np.sin(xx / 9.0 + k / 5.0) * np.cos(yy / 13.0) + 40 * np.sin((xx + yy) / 31.0 + k / 7.0)
    left = np.clip(np.dstack([base, base * 0.8 + 20, 255 - base]), 0, 255).astype(np.uint8)
    return left, np.roll(left, -6, axis=1)


@pytest.fixture
def table(tmp_path) -> Path:
    path = tmp_path / "floor.npz"
    buffer = io.BytesIO()
    np.savez(buffer, distance_cm=np.arange(100, dtype=np.float32), header=np.array([1, 2, 3]))
    path.write_bytes(buffer.getvalue())
    return path


def _record(path, count=100, **options):
    pairs = []
    with McapRecorder(path, "robot1", **options) as recorder:
        for k in range(count):
            left, right = _pair(k)
            stamp = T0 + k * PERIOD_NS + (k % 3)  # exact ns, not a multiple of anything
            recorder.write_pair(left, right, stamp)
            pairs.append((left, right, stamp))
    return pairs


def test_100_pairs_read_back_in_order_with_exact_stamps_and_attachments(tmp_path, table):
    path = tmp_path / "run.mcap"
    pairs = _record(path, calibration=RIG, table=table)
    with McapReplay(path, fps=0) as replay:
        assert replay.robot_id == "robot1" and replay.count == 100
        assert replay.topics == {"left": "/robot1/left/image", "right": "/robot1/right/image"}
        got = list(replay.pairs())
        assert replay.calibration_name == "rig.yaml" and replay.calibration == RIG.read_bytes()
        assert replay.table_name == "floor.npz" and replay.table == table.read_bytes()
        assert replay.load_calibration().image_size == (W, H)
        assert replay.counts == {"pairs": 100, "unpaired": 0, "unreadable": 0}
    assert [g[2] for g in got] == [p[2] for p in pairs]
    errors = []
    for (left, right, _), (want_left, want_right, _) in zip(got, pairs):
        assert left.shape == (H, W, 3) and right.shape == (H, W, 3)
        errors += [np.abs(left.astype(int) - want_left).mean(), np.abs(right.astype(int) - want_right).mean()]
    assert max(errors) < 2.0, f"JPEG q90 error {max(errors):.2f} grey levels"


def test_the_file_passes_the_mcap_reader_and_decodes_with_its_own_schemas(tmp_path, table):
    path = tmp_path / "run.mcap"
    pairs = _record(path, count=40, calibration=RIG, table=table)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=True))  # every chunk's CRC checked
        attachments = {a.name: a.data for a in reader.iter_attachments()}  # attachment CRCs too
        (metadata,) = [m for m in reader.iter_metadata() if m.name == "ranging"]
    with open(path, "rb") as f:  # the linear reader checks the data section's CRC as well
        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > len(messages)
    assert attachments == {"rig.yaml": RIG.read_bytes(), "floor.npz": table.read_bytes()}
    assert metadata.metadata["calibration"] == "rig.yaml" and metadata.metadata["table"] == "floor.npz"
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics == {
        "/robot1/left/image": "foxglove.CompressedImage",
        "/robot1/right/image": "foxglove.CompressedImage",
        "/robot1/left/calibration": "foxglove.CameraCalibration",
        "/robot1/right/calibration": "foxglove.CameraCalibration",
    }
    assert summary.statistics.message_count == len(messages)
    by_topic: dict[str, list] = {}
    for schema, channel, message in messages:
        assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
        types = message_types(schema.data)
        by_topic.setdefault(channel.topic, []).append((message.log_time, decode(types, schema.name, message.data)))
    stamps = [p[2] for p in pairs]
    for side, index in (("left", 0), ("right", 1)):
        images = by_topic[f"/robot1/{side}/image"]
        assert [t for t, _ in images] == stamps  # log time = capture time
        for (log_time, msg), pair in zip(images, pairs):
            assert msg["timestamp"]["seconds"] * 10**9 + msg["timestamp"]["nanos"] == log_time
            assert msg["format"] == "jpeg" and msg["frame_id"] == f"{side}_camera"
            image = cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_COLOR)
            assert np.abs(image.astype(int) - pair[index]).mean() < 2.0
    # CameraCalibration at the first pair, then once a second of capture time (40 pairs: twice)
    rect = load_calibration(RIG).rectification()
    left_cal = by_topic["/robot1/left/calibration"]
    right_cal = by_topic["/robot1/right/calibration"]
    second = next(s for s in stamps if s >= stamps[0] + 10**9)
    assert [t for t, _ in left_cal] == [stamps[0], second] == [t for t, _ in right_cal]
    cal = right_cal[0][1]
    assert (cal["width"], cal["height"], cal["distortion_model"], cal["frame_id"]) == (
        W,
        H,
        "plumb_bob",
        "right_camera",
    )
    assert np.allclose(np.reshape(cal["K"], (3, 3)), load_calibration(RIG).M2)
    P = np.reshape(cal["P"], (3, 4))
    assert P[0, 3] == pytest.approx(rect.P2[0, 3] / 100.0)  # Tx = -f·B in metres
    assert np.allclose(np.reshape(left_cal[0][1]["R"], (3, 3)), rect.R1)


def test_png_recordings_are_lossless(tmp_path):
    path = tmp_path / "run.mcap"
    pairs = _record(path, count=5, image_format="png")
    with McapReplay(path, fps=0) as replay:
        got = list(replay.pairs())
        assert replay.calibration is None and replay.table is None and replay.load_calibration() is None
    for (left, right, stamp), want in zip(got, pairs):
        assert np.array_equal(left, want[0]) and np.array_equal(right, want[1]) and stamp == want[2]


def test_replay_paces_at_the_recorded_rate_or_fps(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path, count=10)  # 9 intervals of 33.3 ms: 0.30 s
    for fps, low, high in ((None, 0.28, 0.6), (50.0, 0.17, 0.45), (0, 0.0, 0.15)):
        with McapReplay(path, fps=fps) as replay:
            t0 = time.monotonic()
            assert len(list(replay)) == 10
            elapsed = time.monotonic() - t0
        assert low <= elapsed <= high, (fps, elapsed)


def test_objects_scan_and_status_channels(tmp_path):
    path = tmp_path / "serve.mcap"
    obj = ObjectEstimate(5, "ball", 1.5, -0.2, 1.47, -0.3, 100.0, 150.0, 0.8, "table")
    scan = SectorScan(-0.4, 0.2, np.array([120.0, np.nan, 90.0, -np.inf, 300.0]))
    with McapRecorder(path, "robot1") as recorder:
        left, right = _pair(0)
        recorder.write_pair(StereoPair(left, right, T0, 0, 0))
        recorder.write_objects(fm.scene_update([obj], stamp_ns=T0), T0)
        recorder.write_scan(fm.laser_scan(scan, stamp_ns=T0), T0)
        recorder.write_status({"stamp_ns": T0 + 1, "state": "ok", "latency_ms": math.inf})
    with open(path, "rb") as f:
        messages = {c.topic: (s, m) for s, c, m in make_reader(f, validate_crcs=True).iter_messages()}
    schema, message = messages["/robot1/objects"]
    update = decode(message_types(schema.data), "foxglove.SceneUpdate", message.data)
    assert update["entities"][0]["texts"][0]["text"] == "ball 1.50 m" and message.log_time == T0
    schema, message = messages["/robot1/scan"]
    laser = decode(message_types(schema.data), "foxglove.LaserScan", message.data)
    assert laser["ranges"][0] == pytest.approx(3.0) and laser["ranges"][1] == -math.inf
    schema, message = messages["/robot1/status"]
    assert schema.name == "ranging.Status" and message.log_time == T0 + 1
    assert json.loads(message.data) == {"stamp_ns": T0 + 1, "state": "ok", "latency_ms": None}


def test_the_file_appears_only_when_closed(tmp_path):
    path = tmp_path / "run.mcap"
    recorder = McapRecorder(path, "robot1")
    recorder.write_pair(*_pair(0), T0)
    assert not path.exists() and len(list(tmp_path.glob(".run.mcap.*.tmp"))) == 1
    assert recorder.close() == path and path.exists() and not list(tmp_path.glob("*.tmp"))
    with pytest.raises(FileExistsError):
        McapRecorder(path, "robot1")
    other = McapRecorder(tmp_path / "gone.mcap", "robot1")
    other.write_pair(*_pair(1), T0)
    other.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    with pytest.raises(RuntimeError), McapRecorder(tmp_path / "crash.mcap", "robot1") as recorder:
        recorder.write_pair(*_pair(2), T0)
        raise RuntimeError("the daemon stopped")
    with McapReplay(tmp_path / "crash.mcap") as replay:  # what was written stays valid
        assert replay.count == 1


def test_unreadable_recordings_are_camera_errors(tmp_path):
    with pytest.raises(CameraError, match="cannot open"):
        McapReplay(tmp_path / "missing.mcap")
    (tmp_path / "text.mcap").write_text("not an mcap file at all\n" * 10)
    with pytest.raises(CameraError, match="not a readable MCAP"):
        McapReplay(tmp_path / "text.mcap")
    path = tmp_path / "run.mcap"
    _record(path, count=3)
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(CameraError):
        McapReplay(tmp_path / "cut.mcap")
    data = bytearray(data)
    data[data.index(b"\xff\xd8\xff") + 200] ^= 0xFF  # a bit flipped inside a JPEG
    (tmp_path / "flipped.mcap").write_bytes(bytes(data))
    with McapReplay(tmp_path / "flipped.mcap") as replay, pytest.raises(CameraError, match="corrupt"):
        list(replay.pairs())
    McapRecorder(tmp_path / "empty.mcap", "robot1").close()
    with pytest.raises(CameraError, match="holds no stereo pairs"):
        McapReplay(tmp_path / "empty.mcap")


# --------------------------------------------------------------------------------------------
# each view's capture time (issue 18)

SKEWS_NS = (12_000_000, -7_000_000, 0, 16_000_000, -16_000_000, 3_000_001)


def _timed_pairs(count: int) -> list[StereoPair]:
    """Pairs of two free-running cameras: the right view a signed skew from the left, up to half a frame."""
    out = []
    for k in range(count):
        left, right = _pair(k)
        left_ns = T0 + k * PERIOD_NS + (k % 3)
        right_ns = left_ns + SKEWS_NS[k % len(SKEWS_NS)]
        out.append(StereoPair(left, right, left_ns, 0, k, right_ns - left_ns, left_ns, right_ns))
    return out


def test_each_view_keeps_its_own_capture_time_as_log_time_and_header_stamp(tmp_path):
    path = tmp_path / "run.mcap"
    pairs = _timed_pairs(12)
    with McapRecorder(path, "robot1", image_format="png") as recorder:
        for pair in pairs:
            recorder.write_pair(pair)
    with open(path, "rb") as f:
        messages = list(make_reader(f, validate_crcs=True).iter_messages(log_time_order=True))
    for side in ("left", "right"):
        images = [(s, m) for s, c, m in messages if c.topic == f"/robot1/{side}/image"]
        assert [m.log_time for _, m in images] == [getattr(p, f"{side}_ns") for p in pairs]
        for schema, message in images:
            stamp = decode(message_types(schema.data), schema.name, message.data)["timestamp"]
            assert stamp["seconds"] * 10**9 + stamp["nanos"] == message.log_time
    with McapReplay(path, fps=0) as replay:
        got = list(replay.timed_pairs())
        assert replay.counts == {"pairs": 12, "unpaired": 0, "unreadable": 0}
    assert [(g[2], g[3]) for g in got] == [(p.left_ns, p.right_ns) for p in pairs]
    for (left, right, _, _), pair in zip(got, pairs):
        assert np.array_equal(left, pair.left) and np.array_equal(right, pair.right)


def test_a_view_lost_from_a_recording_costs_only_its_pair(tmp_path):
    """A recording whose right view of pair 4 is missing (written by hand): the other pairs come
    back as recorded, the lone left view counted unpaired."""
    path = tmp_path / "gap.mcap"
    pairs = _timed_pairs(9)
    with McapRecorder(path, "robot1") as recorder:
        for pair in pairs:
            if pair.frame == 4:  # the left view alone
                recorder._channels["left"].log(
                    fm.compressed_image(pair.left, stamp_ns=pair.left_ns, frame_id="l"), log_time=pair.left_ns
                )
                continue
            recorder.write_pair(pair)
    with McapReplay(path, fps=0) as replay:
        got = [(g[2], g[3]) for g in replay.timed_pairs()]
        assert replay.counts["unpaired"] == 1
    assert got == [(p.left_ns, p.right_ns) for p in pairs if p.frame != 4]


def test_mcap_source_carries_both_times_whatever_the_pace(tmp_path):
    from service.io.cameras.mcap import McapSource

    path = tmp_path / "run.mcap"
    pairs = _timed_pairs(4)
    with McapRecorder(path, "robot1") as recorder:
        for pair in pairs:
            recorder.write_pair(pair)
    want = [(p.left_ns, p.right_ns, p.skew_ns) for p in pairs]
    for fps in (0, 5.0, None):
        source = McapSource(path, fps=fps)
        got = [source.read(1.0) for _ in range(4)]
        source.close()
        assert [(p.left_ns, p.right_ns, p.skew_ns) for p in got] == want, fps
        assert [p.stamp_ns for p in got] == [p.left_ns for p in pairs]
    source = McapSource(path, fps=0, loop=True)
    looped = [source.read(1.0) for _ in range(8)]
    source.close()
    assert [p.skew_ns for p in looped[4:]] == [p.skew_ns for p in looped[:4]]
    assert looped[4].left_ns - looped[3].left_ns == PERIOD_NS  # the next loop follows on


def test_record_mcap_from_a_two_view_file_recording_round_trips(tmp_path):
    """``ranging record --out FILE.mcap`` of a ``file:`` recording with index,left_ns,right_ns
    stamps: the MCAP replays with the same two times (and back to a file: recording again)."""
    from service.cli.record_mcap import record_mcap
    from service.cli.tools import record
    from service.io.cameras import FileSource
    from service.io.cameras.mcap import McapSource

    pairs = _timed_pairs(5)
    src = tmp_path / "src"
    src.mkdir()
    for pair in pairs:
        cv2.imwrite(str(src / f"{pair.frame:06d}_L.png"), pair.left)
        cv2.imwrite(str(src / f"{pair.frame:06d}_R.png"), pair.right)
    (src / "stamps.csv").write_text("".join(f"{p.frame},{p.left_ns},{p.right_ns}\n" for p in pairs))
    summary = record_mcap(FileSource(src, fps=0), tmp_path / "run.mcap", robot_id="robot1")
    assert summary["pairs"] == 5
    want = [(p.left_ns, p.right_ns) for p in pairs]
    source = McapSource(tmp_path / "run.mcap", fps=0)
    assert [(p.left_ns, p.right_ns) for p in (source.read(1.0) for _ in range(5))] == want
    source.close()
    record(McapSource(tmp_path / "run.mcap", fps=0), tmp_path / "back")
    back = FileSource(tmp_path / "back", fps=0)
    assert [(p.left_ns, p.right_ns) for p in (back.read(1.0) for _ in range(5))] == want


def test_image_topics_of_another_schema_are_a_camera_error(tmp_path):
    """A recording whose image topics are not protobuf CompressedImage (here JSON): one message at open."""
    from mcap.writer import Writer

    path = tmp_path / "json.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema("ranging.Image", "jsonschema", b"{}")
        for side in ("left", "right"):
            channel = writer.register_channel(f"/robot1/{side}/image", "json", schema)
            writer.add_message(channel, log_time=1, data=b'{"data": ""}', publish_time=1)
        writer.finish()
    with pytest.raises(
        CameraError, match=r"json.mcap: the image topics are not foxglove.CompressedImage \(not a protobuf"
    ):
        McapReplay(path)
