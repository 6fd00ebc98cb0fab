"""The ``sim:`` source: pacing and truth, ``ranging record`` from it, its loop rendered once (cached,
stored, prerendered)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from service.core.config import CamerasConfig
from service.core.errors import CameraError
from service.core.model import TruthObject
from service.io.cameras import FileSource, SimSource, open_pair_source, scan_recording
from service.sim.rig import SimRig
from tests.support.cameras import read_n, run_cli

# --------------------------------------------------------------------------------------------
# sim:


class RenderedRig:
    """A real rendered scene (service.sim.render): a ball rolling towards the rig on a textured floor.

    Poses are rendered once (cheap tests); ``pair(k)`` returns pose ``k % n`` with its truth.
    """

    def __init__(self, n=4, size=(320, 240)):
        from service.sim import render

        left_cam, right_cam = render.stereo_rig(f_px=300.0, baseline_cm=6.0, width=size[0], height=size[1])
        floor = render.Floor(seed=3)
        self.frames = []
        for k in range(n):
            y = 150.0 - 20.0 * k
            ball = render.Sphere(centre_cm=np.array([10.0, y, 6.0]), radius_cm=6.0)
            left = render.render(left_cam, [floor, ball], supersample=1)
            right = render.render(right_cam, [floor, ball], supersample=1)
            truth = [
                TruthObject(
                    id=1, label="ball", distance_m=float(np.hypot(10.0, y)) / 100, x_cm=10.0, y_cm=y, radius_cm=6.0
                )
            ]
            self.frames.append((left, right, truth))
        self.calls = []

    def pair(self, index):
        self.calls.append(index)
        return self.frames[index % len(self.frames)]


@pytest.fixture(scope="module")
def rig():
    return RenderedRig()


def test_sim_pacing_without_drift_and_truth(rig):
    rig.calls.clear()
    source = SimSource(rig, fps=30.0)
    pairs = read_n(source, 16)
    assert [p.frame for p in pairs] == list(range(16)) == rig.calls
    span = (pairs[-1].mono_ns - pairs[0].mono_ns) / 1e9
    assert abs(span - 15 / 30) < 0.02, span
    # capture stamps: when each frame became available (after its render, as a camera's grab),
    # wall and monotonic stamps moving together, on average exactly 1/fps apart
    stamps = np.array([p.stamp_ns for p in pairs])
    monos = np.array([p.mono_ns for p in pairs])
    assert np.all(np.diff(stamps) > 0)
    assert np.array_equal(np.diff(stamps), np.diff(monos))
    assert abs((stamps[-1] - stamps[0]) / 15 - 1e9 / 30) < 2e6
    for pair in pairs:
        assert pair.truth is not None and isinstance(pair.truth, tuple)
        assert pair.truth[0].distance_m == rig.frames[pair.frame % 4][2][0].distance_m
        assert pair.left.shape == (240, 320, 3) and pair.skew_ns == 0
    status = source.status()
    assert status["state"] == "ok" and status["frames"] == 16 and status["skipped"] == 0


def test_sim_skips_frames_when_the_reader_is_slow(rig):
    source = SimSource(rig, fps=50.0)
    first = source.read(1.0)
    time.sleep(0.2)  # ten frame periods without reading
    second = source.read(1.0)
    assert second.frame >= first.frame + 8  # the newest frame, like a camera with one buffer
    assert source.status()["skipped"] == second.frame - first.frame - 1
    # still on the original grid: each stamp lies within one period after its frame's due time
    expected = (second.frame - first.frame) * round(1e9 / 50)
    assert abs((second.stamp_ns - first.stamp_ns) - expected) < round(1e9 / 50)


def test_sim_unpaced(rig):
    source = SimSource(rig, fps=0)
    t0 = time.monotonic()
    pairs = read_n(source, 20)
    assert time.monotonic() - t0 < 0.5
    assert [p.frame for p in pairs] == list(range(20))


def test_sim_wrong_size_counted(rig):
    source = SimSource(rig, fps=0, width=640, height=480)
    assert source.read(0.05) is None
    status = source.status()
    assert status["wrong_size"] >= 1 and status["state"] == "degraded"


def test_sim_url_with_a_given_rig(rig):
    source = open_pair_source(CamerasConfig(left="sim:", right="", fps=15.0), sim=rig)
    assert isinstance(source, SimSource) and source.fps == 15.0
    assert source.read(1.0).truth


def test_bad_timeouts_are_value_errors(tmp_path, rig):
    with pytest.raises(ValueError, match="timeout_s must be >= 0"):
        SimSource(rig).read(-1)
    with pytest.raises(ValueError, match="timeout_s must be >= 0"):
        SimSource(rig).read(float("nan"))


# --------------------------------------------------------------------------------------------
# ranging record from sim:


def test_record_from_sim_keeps_truth_and_renumbers(tmp_path, rig):
    from service.cli.tools import record

    source = SimSource(rig, fps=0)
    source.read(1.0)  # start mid-run: the recording still starts at 000000
    summary = record(source, tmp_path / "out", count=5)
    assert summary["pairs"] == 5
    assert scan_recording(tmp_path / "out") == [0, 1, 2, 3, 4]
    truth_lines = (tmp_path / "out" / "truth.csv").read_text().splitlines()
    assert truth_lines[0] == "index,id,label,distance_m,x_cm,y_cm,radius_cm"
    # frames 1..5 of the rig became 0..4; their truth goes with them
    expected = [rig.frames[(k + 1) % 4][2][0].distance_m for k in range(5)]
    got = [float(line.split(",")[3]) for line in truth_lines[1:]]
    assert np.allclose(got, expected, atol=1e-6)
    replay = read_n(FileSource(tmp_path / "out", fps=0), 5)
    np.testing.assert_array_equal(replay[0].left, rig.frames[1][0])


def test_record_seconds_limit_and_refuses_to_overwrite(tmp_path, rig):
    from service.cli.tools import record

    t0 = time.monotonic()
    summary = record(SimSource(rig, fps=20.0), tmp_path / "out", seconds=0.5)
    assert time.monotonic() - t0 < 1.5
    assert 6 <= summary["pairs"] <= 12
    with pytest.raises(CameraError, match="already holds a recording"):
        record(SimSource(rig, fps=0), tmp_path / "out", count=1)
    with pytest.raises(ValueError, match="--count must be >= 1"):
        record(SimSource(rig, fps=0), tmp_path / "out2", count=0)


@pytest.mark.system
def test_record_cli_from_sim(tmp_path):
    pytest.importorskip("service.sim.rig", reason="service/sim/rig.py not written yet")
    result = run_cli("record", "--left", "sim:", "--out", str(tmp_path / "out"), "--count", "3", "--fps", "0")
    assert result.returncode == 0, result.stderr
    # the project's rig built from the config (sim: URL, SimConfig): three pairs with their truth
    assert scan_recording(tmp_path / "out") == [0, 1, 2]
    pairs = read_n(FileSource(tmp_path / "out", fps=0), 3)
    assert all(p.left.shape == (240, 320, 3) for p in pairs)
    truth = (tmp_path / "out" / "truth.csv").read_text().splitlines()[1:]
    assert {int(line.split(",")[0]) for line in truth} == {0, 1, 2}
    assert all(0.3 < float(line.split(",")[3]) < 5.0 for line in truth)  # balls at 0.6-4 m


# --------------------------------------------------------------------------------------------
# the sim's loop: rendered once, kept as JPEG, stored


def test_sim_loop_cache_renders_each_loop_frame_once():
    from service.sim.rig import SimRig

    sim = SimRig(supersample=1, loop_s=0.2, fps=30.0)  # a 6-frame loop
    assert sim.loop_frames == 6
    source = SimSource(sim, fps=0)
    pairs = [source.read(1.0) for _ in range(13)]
    counts = source.status()
    assert counts["rendered"] == 6 and counts["cached"] == 7 and counts["frames"] == 13
    for p in pairs[6:]:
        first = pairs[p.frame % 6]
        assert np.array_equal(p.left, first.left) and np.array_equal(p.right, first.right)  # the same every pass
        assert p.truth == first.truth
    # the JPEG (quality 90) adds little to the sim's own degradation (noise sigma 2, MJPEG 75)
    left, right, truth = sim.pair(3)
    assert np.abs(pairs[3].left.astype(int) - left).mean() < 1.5
    assert np.abs(pairs[3].right.astype(int) - right).mean() < 1.5
    assert pairs[3].truth == tuple(truth)
    plain = SimSource(sim, fps=0, cache_quality=None)
    for _ in range(8):
        plain.read(1.0)
    assert plain.status()["rendered"] == 8 and plain.status()["cached"] == 0
    with pytest.raises(ValueError, match="cache_quality"):
        SimSource(sim, cache_quality=0)


def _read_loop(sim, n):
    source = SimSource(sim, fps=0)
    pairs = [source.read(1.0) for _ in range(n)]
    source.close()
    return source, pairs


def test_sim_loop_is_stored_and_a_restart_renders_nothing(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    first, pairs = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 7)
    assert first.status()["rendered"] == 6 and first.status()["stored"] == 0
    assert len(list(tmp_path.glob("sim_loop_*.npz"))) == 1 and not list(tmp_path.glob(".*.tmp"))
    again, replayed = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 7)
    status = again.status()
    assert status["rendered"] == 0 and status["stored"] == 6 and status["cached"] == 7
    for a, b in zip(pairs, replayed):  # the same frames and truth as the run that rendered them
        assert a.frame == b.frame and a.truth == b.truth
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    # another rig (another seed) is another loop: rendered, not taken from the store
    other, _ = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=5, background_store=store), 2)
    assert other.status()["stored"] == 0 and other.status()["rendered"] == 2


def test_a_damaged_stored_sim_loop_is_rendered_again(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    _, pairs = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    (path,) = tmp_path.glob("sim_loop_*.npz")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a truncated file
    source, again = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    assert source.status()["stored"] == 0 and source.status()["rendered"] == 6
    assert all(np.array_equal(a.left, b.left) for a, b in zip(pairs, again))
    # a stored image that does not decode: that frame alone is rendered again
    with np.load(path) as stored:
        data = {name: stored[name] for name in stored.files}
    blob = data["jpeg"].copy()
    blob[data["offsets"][2] : data["offsets"][3]] = 0  # frame 1's left view
    store.save_arrays(source._store_key, {"jpeg": blob, "offsets": data["offsets"]}, prefix="sim_loop")
    source, again = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    assert source.status()["stored"] == 6 and source.status()["rendered"] == 1
    assert all(np.array_equal(a.left, b.left) and a.truth == b.truth for a, b in zip(pairs, again))


def test_sim_loop_prerendered_in_worker_processes_matches_the_in_process_render(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    rig = SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store)
    source = SimSource(rig, fps=0, prerender=2)
    status = source.status()
    assert status["prerendered"] == 6 and status["rendered"] == 0  # this process rendered nothing
    assert len(list(tmp_path.glob("sim_loop_*.npz"))) == 1  # stored before the first frame
    pairs = [source.read(1.0) for _ in range(8)]
    assert source.status()["rendered"] == 0 and source.status()["cached"] == 8
    _, reference = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3), 8)  # no store: rendered here
    for a, b in zip(pairs, reference):
        assert a.frame == b.frame and a.truth == b.truth
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    # a restart reads the stored loop: no workers, nothing rendered
    again = SimSource(SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store), fps=0, prerender=2)
    assert again.status()["stored"] == 6 and again.status()["prerendered"] == 0


def test_stored_sim_loop_is_read_from_its_file_and_survives_the_file_shrinking(tmp_path):
    from service.sim.cache import BackgroundCache
    from service.sim.rig import SimRig

    store = BackgroundCache(tmp_path)
    _, pairs = _read_loop(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), 6)
    (path,) = tmp_path.glob("sim_loop_*.npz")
    source = SimSource(SimRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store), fps=0)
    assert source.status()["stored"] == 6
    first = source.read(1.0)  # frame 0, read from the file
    assert np.array_equal(first.left, pairs[0].left)
    with open(path, "r+b") as handle:  # the file loses its second half while the source runs
        handle.truncate(path.stat().st_size // 2)
    again = [source.read(1.0) for _ in range(5)]
    source.close()
    status = source.status()
    assert status["rendered"] >= 1 and status["cached"] + status["rendered"] == 6  # unreadable frames rendered
    for a, b in zip(pairs[1:], again):
        assert a.frame == b.frame and a.truth == b.truth
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)


class _UnrebuildableRig(SimRig):
    """A rig whose copy in a worker process cannot be built (its constructor gets an unknown argument)."""

    @property
    def rebuild_args(self) -> dict:
        return {**super().rebuild_args, "no_such_argument": 1}


def test_sim_prerender_failing_in_the_workers_falls_back_to_rendering_on_demand(tmp_path, caplog):
    from service.sim.cache import BackgroundCache

    store = BackgroundCache(tmp_path)
    rig = _UnrebuildableRig(supersample=1, loop_s=0.2, fps=30.0, background_store=store)
    with caplog.at_level("WARNING", logger="service.sim.source"):
        source = SimSource(rig, fps=0, prerender=2)
    assert "rendering on demand" in caplog.text and "no_such_argument" in caplog.text  # the worker's error
    assert source.status()["prerendered"] == 0
    pairs = [source.read(1.0) for _ in range(7)]
    source.close()
    assert source.status()["rendered"] == 6 and source.status()["cached"] == 1
    assert all(p is not None and p.left.shape == (240, 320, 3) for p in pairs)


def test_sim_yuyv_serves_the_y_plane_and_stores_the_loop_uncompressed(tmp_path):
    """``pixel_format="yuyv"``: the loop kept as a YUYV camera delivers it (two bytes a pixel);
    each pair carries its BGR views and their Y planes (``StereoPair.grey``), nothing decoded."""
    import cv2

    from service.core.yuyv import to_yuyv
    from service.sim.cache import BackgroundCache

    store = BackgroundCache(tmp_path)
    rig = SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store)
    source = SimSource(rig, fps=0, prerender=2, pixel_format="yuyv")
    assert source.status()["prerendered"] == 6 and source.status()["rendered"] == 0
    pairs = [source.read(1.0) for _ in range(7)]
    assert source.status()["cached"] == 7 and source.status()["rendered"] == 0
    left, right, truth = SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3).pair(2)
    p = pairs[2]
    assert p.truth == tuple(truth) and p.encoded is None
    for view, rendered, y in ((p.left, left, p.grey[0]), (p.right, right, p.grey[1])):
        assert view.shape == (240, 320, 3) and y.shape == (240, 320) and y.dtype == np.uint8
        expected_y = np.frombuffer(to_yuyv(rendered), np.uint8).reshape(240, 320, 2)[:, :, 0]
        assert np.array_equal(y, expected_y)  # the camera's luma, exactly
        grey = cv2.cvtColor(rendered, cv2.COLOR_BGR2GRAY).astype(float)
        assert np.abs(y - (16.0 + 219.0 / 255.0 * grey)).max() <= 2  # BT.601 video range, as webcams send
        assert np.abs(view.astype(int) - rendered).mean() < 2.0  # 4:2:2 chroma: close to the render
    for view, y, raw_view, rendered in zip((p.left, p.right), p.grey, p.yuyv, (left, right)):
        assert raw_view.shape == (240, 320, 2) and np.array_equal(raw_view[:, :, 0], y)  # the camera's buffer
        assert np.array_equal(raw_view.reshape(-1), np.frombuffer(to_yuyv(rendered), np.uint8))
        assert np.array_equal(cv2.cvtColor(raw_view, cv2.COLOR_YUV2BGR_YUYV), view)
    assert np.array_equal(pairs[6].grey[0], pairs[0].grey[0])  # the loop again
    (stored,) = tmp_path.glob("sim_loop_*.npz")
    with np.load(stored) as data:
        assert "yuyv" in data.files and data["yuyv"].size == 6 * 2 * 2 * 320 * 240
    again = SimSource(
        SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store), fps=0, pixel_format="yuyv"
    )
    assert again.status()["stored"] == 6
    assert np.array_equal(again.read(1.0).grey[1], pairs[0].grey[1])
    # the JPEG loop of the same rig is another entry: not mistaken for this one
    jpeg = SimSource(SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store), fps=0)
    assert jpeg.status()["stored"] == 0 and jpeg.read(1.0).grey is None
    with pytest.raises(ValueError, match="pixel_format"):
        SimSource(rig, pixel_format="nv12")


def test_sim_camera_format_auto_is_yuyv_where_a_webcam_offers_it():
    from service.sim.source import camera_format as pixel_format

    assert pixel_format(CamerasConfig(left="sim:")) == "yuyv"  # 320x240, 30 fps
    assert pixel_format(CamerasConfig(left="sim:", format="mjpg")) == "mjpg"
    assert pixel_format(CamerasConfig(left="sim:", width=1280, height=720)) == "mjpg"
    assert pixel_format(CamerasConfig(left="sim:", fps=60.0)) == "mjpg"
    assert pixel_format(CamerasConfig(left="sim:", width=1280, height=720, format="yuyv")) == "yuyv"
    assert pixel_format(CamerasConfig(left="sim:", fourcc="YUYV", width=1280, height=720)) == "yuyv"


def test_sim_yuyv_pairs_read_from_the_stored_file_are_the_rendered_pairs_bit_for_bit(tmp_path):
    """A stored YUYV loop is read a pair at a time (both views in one read and one conversion):
    every array of its pairs is what the pass that rendered them served."""
    from service.sim.cache import BackgroundCache

    store = BackgroundCache(tmp_path)
    first = SimSource(
        SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=5, background_store=store), fps=0, pixel_format="yuyv"
    )
    rendered = [first.read(1.0) for _ in range(6)]
    assert first.status()["rendered"] == 6
    first.close()
    again = SimSource(
        SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=5, background_store=store), fps=0, pixel_format="yuyv"
    )
    assert again.status()["stored"] == 6
    for old, new in zip(rendered, [again.read(1.0) for _ in range(6)]):
        assert old.frame == new.frame and new.encoded is None
        for a, b in ((old.left, new.left), (old.right, new.right), *zip(old.grey, new.grey), *zip(old.yuyv, new.yuyv)):
            assert a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
        assert new.left.flags.c_contiguous and new.right.flags.c_contiguous and new.grey[1].flags.c_contiguous
    assert again.status()["cached"] == 6 and again.status()["rendered"] == 0
    again.close()


def test_stored_yuyv_pairs_reuse_their_buffers_only_once_nobody_holds_them(tmp_path):
    """The stored YUYV loop is read into buffers kept by the source (`service.core.buffers.BufferPool`):
    every pair equals the conversion of the file's bytes into new arrays (`from_yuyv_joined`), a
    pair dropped lends its memory to a later one, a pair (or a view of it) still held keeps its
    pixels while many more are read; the YUYV views stay read-only."""
    from service.core.yuyv import from_yuyv_joined
    from service.sim.cache import BackgroundCache

    store = BackgroundCache(tmp_path)
    rig = SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store)
    SimSource(rig, fps=0, prerender=2, pixel_format="yuyv").close()  # renders and stores the loop
    source = SimSource(
        SimRig(supersample=1, loop_s=0.2, fps=30.0, seed=3, background_store=store), fps=0, pixel_format="yuyv"
    )
    assert source.status()["stored"] == 6
    held = source.read(1.0)
    held_copy = [a.copy() for a in (held.left, held.right, *held.grey, *held.yuyv)]
    kept_view = source.read(1.0).grey[1][10:20]  # a view of a pair otherwise dropped
    kept_copy = kept_view.copy()
    for k in range(2, 20):
        pair = source.read(1.0)
        entry = source._cache[k % 6]
        (left, right), greys, yuyv = from_yuyv_joined(source._reader.read(entry[0].start, entry[1].stop), 320, 240)
        for got, want in zip((pair.left, pair.right, *pair.grey, *pair.yuyv), (left, right, *greys, *yuyv)):
            assert got.shape == want.shape and got.dtype == want.dtype and np.array_equal(got, want)
        assert not pair.yuyv[0].flags.writeable and not pair.yuyv[1].flags.writeable
        del pair, got  # (the loop variable held its last view)
    assert source._buffers.reused >= 15 and source._buffers.made == 3  # the held pair's, the view's, one in turn
    for got, want in zip((held.left, held.right, *held.grey, *held.yuyv), held_copy):
        assert np.array_equal(got, want)
    assert np.array_equal(kept_view, kept_copy)
    source.close()
