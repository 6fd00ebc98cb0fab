"""MCAP record and replay end to end with the real ``ranging serve`` and ``ranging record``.

A 10 s ``ranging serve --record FILE.mcap`` of the sim replays through ``ranging serve`` with
``cameras.left = "mcap:FILE"`` and no other file (calibration and table from the recording's
attachments) at the recorded rate, giving the same objects as the live run (distances within
0.5 %, matched by capture stamp), for every object: with ``record.image_format = "png"``
(lossless) and with the default JPEG, which keeps the views as the source delivered them (the
sim's own JPEG frames, ``StereoPair.encoded``) rather than encoding the pixels again. The files
are read with the ``mcap`` library's own reader.
The sim's balls are 10 cm: the live run knows it from the sim, the replay from the recording's
``sim_ball_radius_cm`` (and the ``detect.colours`` given here says the same; without it:
tests/system/test_serve_replay_end.py).
"""

from __future__ import annotations

import json

import pytest
from mcap.reader import make_reader

from tests.support import faultkit as fk

pytestmark = [pytest.mark.system, pytest.mark.slow]

SIM_BALL_RADIUS = ["detect.colours.0.radius_cm=10"]


def summary(path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        s = reader.get_summary()
        counts = {c.topic: s.statistics.channel_message_counts.get(i, 0) for i, c in s.channels.items()}
        attachments = {a.name: a.media_type for a in reader.iter_attachments()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        log_times = [m.log_time for _, c, m in reader.iter_messages(topics=["/mcaplive/left/image"])]
    return counts, attachments, metadata, log_times


def replay_settings(robot: str, port: int, recording) -> dict:
    settings = fk.sim_settings(robot, port, **{"cameras.left": f"mcap:{recording}"})
    del settings["cameras.fps"]  # "auto": the recorded rate
    return settings


def run_until_ended(serve, collector, timeout_s: float = 60.0) -> dict:
    got = collector.wait_status(lambda s: s["cameras"].get("state") == "ended", timeout_s)
    assert got, serve.logs()
    return got[1]


@pytest.mark.parametrize("image_format", ["png", "jpeg"])
def test_a_10_s_recording_of_the_sim_replays_with_the_same_objects(tmp_path, image_format):
    recording = tmp_path / "run.mcap"
    port = fk.free_port()
    router = fk.router(port)
    live, replay = fk.Collector(router, "mcaplive"), fk.Collector(router, "mcapreplay")
    compared_labels = None  # every object, in both formats
    try:
        # the sim as an MJPG camera: a recording keeps the views exactly as the daemon read them (the
        # JPEG bytes as delivered, or PNG of their decoded pixels); a YUYV camera's grey views are its
        # Y planes, which a recording of the colour views does not keep (README, "Recording")
        extra = {"record.image_format": image_format, "cameras.format": "mjpg"}
        settings = fk.sim_settings("mcaplive", port, **extra)
        serve = fk.Serve(tmp_path / "live", settings, args=["--record", str(recording)])
        try:
            serve.wait_serving()
            assert fk.wait_until(lambda: len(live.messages("objects")) >= 300, 40.0), serve.logs()
        finally:
            assert serve.stop(timeout_s=20.0) == 0, serve.logs()
        assert f"record: {recording}" in serve.stdout()
        counts, attachments, metadata, log_times = summary(recording)
        pairs = counts["/mcaplive/left/image"]
        assert pairs == counts["/mcaplive/right/image"] >= 300
        assert (log_times[-1] - log_times[0]) / 1e9 >= 9.5  # 10 s of the sim
        assert counts["/mcaplive/objects"] >= 300 and counts["/mcaplive/scan"] >= 300
        assert counts["/mcaplive/status"] >= 9 and counts["/mcaplive/left/calibration"] >= 9
        assert attachments == {"calibration.yaml": "application/yaml", "table.npz": "application/octet-stream"}
        assert metadata["ranging"]["calibration"] == "calibration.yaml" and metadata["ranging"]["table"] == "table.npz"
        live_objects = {m["stamp_ns"]: m["objects"] for m in live.messages("objects")}
        assert set(log_times) >= set(live_objects), "a processed pair is missing from the recording"

        serve = fk.Serve(tmp_path / "replay", replay_settings("mcapreplay", port, recording), SIM_BALL_RADIUS)
        try:
            serve.wait_serving()
            status = run_until_ended(serve, replay)
        finally:
            serve.stop()
        assert "calibration" not in json.dumps(replay_settings("mcapreplay", port, recording))  # no other file
        assert status["counters"]["frames"] == pairs and status["counters"]["dropped"] == 0, status
        replayed = {m["stamp_ns"]: m["objects"] for m in replay.messages("objects")}
        rate = [m["fps"] for m in replay.messages("status")[1:-1] if m["fps"]]
        assert rate and 27 <= sorted(rate)[len(rate) // 2] <= 33, rate  # at the recorded 30 fps
    finally:
        live.close()
        replay.close()
        router.close()

    assert set(replayed) == set(log_times)  # every recorded pair, with its capture stamp
    frames = worst = compared = other_changed = 0
    for stamp, objects in live_objects.items():
        again = replayed[stamp]
        if compared_labels is not None:
            other_changed += [o for o in objects if o["label"] not in compared_labels] != [
                o for o in again if o["label"] not in compared_labels
            ]
            objects = [o for o in objects if o["label"] in compared_labels]
            again = [o for o in again if o["label"] in compared_labels]
        assert [o["label"] for o in again] == [o["label"] for o in objects], stamp
        for a, b in zip(objects, again):
            error = abs(b["distance_m"] - a["distance_m"]) / a["distance_m"]
            worst = max(worst, error)
            compared += 1
            assert error <= 0.005, (stamp, a, b)
        frames += 1
    assert frames >= 300 and compared >= 300, (frames, compared)
    print(
        f"mcap ({image_format}, {recording.stat().st_size / 1e6:.1f} MB): {pairs} pairs recorded; {frames} frames, "
        f"{compared} objects compared, worst {100 * worst:.3f} %"
        + (f"; frames whose other objects differ: {other_changed}" if compared_labels else "")
    )


def test_ranging_record_out_mcap_replays_with_no_other_file(tmp_path):
    recording = tmp_path / "sim.mcap"
    done = fk.run_cli(["record", "--left", "sim:", "--out", str(recording), "--count", "45"], timeout_s=120)
    assert done.returncode == 0 and "recorded 45 pairs" in done.stdout, done.stderr
    with open(recording, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        names = {a.name for a in reader.iter_attachments()}
    assert topics == {
        "/robot1/left/image",
        "/robot1/right/image",
        "/robot1/left/calibration",
        "/robot1/right/calibration",
    }
    assert names == {"calibration.yaml", "table.npz"}
    again = fk.run_cli(["record", "--left", "sim:", "--out", str(recording), "--count", "1"])
    assert fk.one_clear_error(again, names=[recording])

    port = fk.free_port()
    router = fk.router(port)
    collector = fk.Collector(router, "mcaprec")
    settings = replay_settings("mcaprec", port, recording)
    serve = fk.Serve(tmp_path, settings, ["cameras.fps=60"] + SIM_BALL_RADIUS)  # cameras.fps wins
    try:
        serve.wait_serving()
        status = run_until_ended(serve, collector)
    finally:
        serve.stop()
        collector.close()
        router.close()
    assert status["counters"]["frames"] == 45
    assert "mcap:" in status["cameras"]["source"] and status["cameras"]["pairs"] == 45
    objects = [m for m in collector.messages("objects") if m["objects"]]
    assert objects, "the replay finds the sim's balls (calibration and table from the recording)"
