"""Camera faults against the real ``ranging serve`` process, on ``file:`` recordings of the
simulated rig (real rendered PNGs, the rig's calibration file) changed on disk while it runs:

- the source stalls (a 3 s gap in ``stamps.csv``: nothing is due),
- the source returns nothing (every PNG gone),
- frames of the wrong size (every PNG replaced by a 160×120 one),
- corrupt frames (every PNG cut to its first half),
- only one camera (the right views gone),
- the cameras missing at start (``v4l2:`` devices that do not exist),

each → ``degraded`` on ``ranging/<id>/status`` within about a status period, no ``WATCHDOG=1``
while no pair is processed (a real AF_UNIX socket as NOTIFY_SOCKET), recovery when the frames
return. Pairs whose skew exceeds ``cameras.max_skew_ms`` come only from two real cameras; that
case runs the daemon in-process with the V4L2 source's capture path on MJPG captures, the right
camera's grab delayed every other frame.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from pathlib import Path

import cv2
import pytest

from tests.support import faultkit as fk

pytestmark = pytest.mark.system

FRAME_S = 1 / 30
DEGRADED_WITHIN_S = 1.25  # one status period (1 Hz) plus scheduling slack on a loaded machine


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("cam")
    fk.write_sim_recording(d / "pairs", 4)
    fk.write_sim_calibration(d / "calibration.yaml")
    small = d / "small"
    small.mkdir()
    for p in (d / "pairs").glob("*.png"):
        cv2.imwrite(str(small / p.name), cv2.resize(cv2.imread(str(p)), (160, 120), interpolation=cv2.INTER_AREA))
    port = fk.free_port()
    router = fk.router(port)
    yield dict(dir=d, port=port, router=router)
    router.close()


def make_recording(base: dict, directory: Path, n: int, stamps_ns: list[int] | None = None) -> Path:
    """``n`` pairs (the 4 rendered ones repeated); optional stamps.csv."""
    directory.mkdir(parents=True)
    pairs = base["dir"] / "pairs"
    for k in range(n):
        for side in "LR":
            os.link(pairs / f"{k % 4:06d}_{side}.png", directory / f"{k:06d}_{side}.png")
    if stamps_ns is not None:
        (directory / "stamps.csv").write_text(
            "index,stamp_ns\n" + "".join(f"{k},{s}\n" for k, s in enumerate(stamps_ns))
        )
    return directory


def _degraded(m: dict) -> bool:
    return m["state"] == "degraded"


def _ok(m: dict) -> bool:
    return m["state"] == "ok"


class Running:
    def __init__(self, base, directory: Path, robot: str, recording: Path, **extra):
        self.notify = fk.NotifySocket()
        self.collector = fk.Collector(base["router"], robot)
        settings = fk.file_settings(robot, base["port"], recording, base["dir"] / "calibration.yaml", **extra)
        self.serve = fk.Serve(directory, settings, notify=self.notify)

    def close(self):
        code = self.serve.stop()
        self.collector.close()
        self.notify.close()
        return code


def _fault_cycle(run: Running, inject, restore, what: str, hold_s: float = 2.0) -> dict:
    """Inject a fault, hold it, restore; assert degraded in time, no watchdog meanwhile, recovery."""
    assert run.collector.wait_status(_ok, 10.0, since=time.monotonic()), (
        f"not ok before {what}: {run.collector.last_status()}"
    )
    inject()
    t_fault = time.monotonic()
    got = run.collector.wait_status(_degraded, 4.0, since=t_fault)
    assert got, f"{what}: never degraded; statuses {[m['detail'] for m in run.collector.messages('status', t_fault)]}"
    degraded_s = got[0] - t_fault
    time.sleep(max(0.0, hold_s - (time.monotonic() - t_fault)))
    t_restore = time.monotonic()
    dog = run.notify.times("WATCHDOG=1", since=t_fault + 0.2, until=t_restore)
    objects = run.collector.of("objects", since=t_fault + 0.2, until=t_restore)
    restore()
    again = run.collector.wait_status(lambda m: _ok(m) and m["fps"] > 10, 6.0, since=t_restore)
    assert again, f"{what}: no recovery; statuses {[m['detail'] for m in run.collector.messages('status', t_restore)]}"
    first_pair = run.collector.of("objects", since=t_restore)
    assert first_pair and run.notify.times("WATCHDOG=1", since=t_restore)
    out = dict(
        degraded_s=degraded_s,
        detail=got[1]["detail"],
        watchdog=len(dog),
        objects=len(objects),
        pairs_back_s=first_pair[0][0] - t_restore,
        ok_back_s=again[0] - t_restore,
        status=got[1],
    )
    print(
        f"{what}: degraded after {degraded_s:.2f} s ({out['detail'][:90]!r}); {out['watchdog']} WATCHDOG=1 and "
        f"{out['objects']} objects while faulty; pairs back {out['pairs_back_s']:.2f} s, "
        f"ok {out['ok_back_s']:.2f} s after the fix"
    )
    assert dog == [], f"{what}: WATCHDOG=1 sent while no pair was processed"
    assert objects == []
    assert degraded_s <= DEGRADED_WITHIN_S, f"{what}: degraded only after {degraded_s:.2f} s"
    return out


# -- faults injected into one running service -----------------------------------------------------


@pytest.fixture(scope="module")
def running(base, tmp_path_factory):
    d = tmp_path_factory.mktemp("running")
    recording = make_recording(base, d / "rec", 12)
    run = Running(base, d, "camfaults", recording, **{"cameras.fps": 30.0})
    run.recording = recording
    try:
        run.serve.wait_serving()
        assert run.collector.wait_status(lambda m: _ok(m) and m["counters"]["frames"] > 10, 20.0), run.serve.logs()
        yield run
    finally:
        code = run.close()
    assert code == 0, run.serve.logs()


def _move(paths, into: Path):
    into.mkdir(exist_ok=True)
    for p in paths:
        os.replace(p, into / p.name)


def _back(frm: Path, to: Path):
    for p in sorted(frm.iterdir()):
        os.replace(p, to / p.name)


def test_source_returns_nothing(running):
    rec, gone = running.recording, running.recording.parent / "gone"
    out = _fault_cycle(
        running, lambda: _move(sorted(rec.glob("*.png")), gone), lambda: _back(gone, rec), "all frames gone"
    )
    assert "unreadable" in out["detail"]
    assert out["status"]["cameras"]["unreadable"] > 0


def test_frames_of_the_wrong_size(running, base):
    rec, keep = running.recording, running.recording.parent / "keep"
    small = base["dir"] / "small"

    def inject():
        keep.mkdir(exist_ok=True)
        for p in sorted(rec.glob("*.png")):
            os.link(p, keep / p.name)
            tmp = rec / f".{p.name}.small"
            shutil.copy(small / f"{int(p.name[:6]) % 4:06d}_{p.name[7]}.png", tmp)
            os.replace(tmp, p)

    out = _fault_cycle(running, inject, lambda: _back(keep, rec), "wrong-size frames")
    assert "160x120" in out["detail"] and "320x240" in out["detail"]
    assert out["status"]["cameras"]["wrong_size"] > 0


def test_corrupt_frames(running):
    """Every PNG replaced by its first half (a recorder killed mid-write): counted unreadable, degraded."""
    rec, keep = running.recording, running.recording.parent / "keep_corrupt"

    def inject():
        keep.mkdir(exist_ok=True)
        for p in sorted(rec.glob("*.png")):
            os.link(p, keep / p.name)
            data = p.read_bytes()
            tmp = rec / f".{p.name}.half"
            tmp.write_bytes(data[: len(data) // 2])
            os.replace(tmp, p)

    out = _fault_cycle(running, inject, lambda: _back(keep, rec), "truncated PNGs")
    assert out["status"]["cameras"]["unreadable"] > 0


def test_only_one_camera(running):
    rec, gone = running.recording, running.recording.parent / "gone_right"
    out = _fault_cycle(
        running, lambda: _move(sorted(rec.glob("*_R.png")), gone), lambda: _back(gone, rec), "right views gone"
    )
    assert "_R.png" in out["detail"]


# -- faults of their own ---------------------------------------------------------------------------


def test_source_stalls(base, tmp_path):
    """A recording that stops delivering for 3 s (its stamps jump): nothing is due, nothing fails."""
    period = round(FRAME_S * 1e9)
    stamps = [k * period for k in range(15)] + [15 * period + 3_000_000_000 + k * period for k in range(75)]
    recording = make_recording(base, tmp_path / "rec", len(stamps), stamps)
    run = Running(base, tmp_path, "camstall", recording, **{"cameras.fps": "auto", "cameras.loop": False})
    try:
        run.serve.wait_serving()
        assert fk.wait_until(lambda: len(run.collector.of("objects")) >= 15, 20.0), run.serve.logs()
        msgs = run.collector.of("objects")
        t_last = next(t for t, m in msgs if m["frame"] == 14)
        t_stall = t_last + FRAME_S  # when frame 15 would have been due without the gap
        got = run.collector.wait_status(_degraded, 5.0, since=t_last)
        assert got, [m["detail"] for m in run.collector.messages("status")]
        assert fk.wait_until(lambda: any(m["frame"] == 15 for m in run.collector.messages("objects")), 6.0)
        t_resume = next(t for t, m in run.collector.of("objects") if m["frame"] == 15)
        dog = run.notify.times("WATCHDOG=1", since=t_last + 0.1, until=t_resume - 0.05)
        again = run.collector.wait_status(lambda m: _ok(m) and m["fps"] > 5, 2.4, since=t_resume)
    finally:
        code = run.close()
    degraded_s = got[0] - t_stall
    print(
        f"stall: degraded {degraded_s:.2f} s after the first missing frame ({got[1]['detail']!r}); "
        f"{len(dog)} WATCHDOG=1 during the {t_resume - t_last:.1f} s gap; ok again "
        f"{(again[0] - t_resume) if again else float('nan'):.2f} s after frames resumed"
    )
    assert code == 0
    assert dog == []
    assert again, "no recovery after the stall"
    # a stall is only known once a pair is overdue: the daemon's threshold is 1 s without a pair,
    # then the next 1 Hz status reports it
    assert degraded_s <= 1.0 + DEGRADED_WITHIN_S, f"degraded only {degraded_s:.2f} s after the stall began"


def test_cameras_missing_at_start(base, tmp_path):
    """Two v4l2 devices that do not exist: the service runs degraded, retrying; the watchdog is never fed."""
    missing = tmp_path / "dev"
    run = Running(
        base,
        tmp_path,
        "camgone",
        tmp_path,
        **{
            "cameras.left": f"v4l2:{missing / 'left'}",
            "cameras.right": f"v4l2:{missing / 'right'}",
            "cameras.fps": 30.0,
        },
    )
    try:
        t0 = run.serve.wait_serving()
        got = run.collector.wait_status(_degraded, 5.0)
        time.sleep(2.0)
        alive = run.serve.alive()
        statuses = run.collector.messages("status")
    finally:
        code = run.close()
    assert got, run.serve.logs()
    assert got[0] - t0 <= DEGRADED_WITHIN_S
    assert "no such device" in got[1]["detail"], got[1]["detail"]
    assert alive and code == 0
    assert len(statuses) >= 2 and all(m["state"] == "degraded" for m in statuses)
    assert statuses[-1]["cameras"]["reopens"] >= 2  # retrying with backoff
    assert run.notify.times("WATCHDOG=1") == []


# -- skew (two real cameras' capture path, in-process) ----------------------------------------------


class _SlowGrab:
    """A capture whose grab() is late by ``delay_s`` every other frame (a camera on a busy hub)."""

    def __init__(self, path: str, delay_s: float):
        self._cap = cv2.VideoCapture(path)
        self._delay = delay_s
        self._n = 0

    def grab(self):
        self._n += 1
        if self._n % 2 == 0:
            time.sleep(self._delay)
        return self._cap.grab()

    def __getattr__(self, name):
        return getattr(self._cap, name)


def run_skewed_daemon(base, tmp_path) -> dict:
    """The daemon in-process on two MJPG captures, the right one late by 50 ms every other grab; its status."""
    from service.core.config import load_config
    from service.daemon.loop import Daemon
    from service.io.cameras import V4L2Source

    frames = [cv2.imread(str(base["dir"] / "pairs" / f"{k % 4:06d}_{s}.png")) for k in range(60) for s in "LR"]
    paths = {}
    for side, offset in (("left", 0), ("right", 1)):
        path = tmp_path / f"{side}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
        for frame in frames[offset::2]:
            writer.write(frame)
        writer.release()
        paths[side] = str(path)
    robot = "camskew"
    collector = fk.Collector(base["router"], robot)
    config = load_config(
        None,
        [
            f"robot_id={robot}",
            f"cameras.left=v4l2:{paths['left']}",
            f"cameras.right=v4l2:{paths['right']}",
            f"calibration={base['dir'] / 'calibration.yaml'}",
            "cameras.max_skew_ms=20",
            "zenoh.mode=client",
            f'zenoh.connect=["tcp/127.0.0.1:{base["port"]}"]',
            "zenoh.multicast_scouting=false",
        ],
    )
    daemon = Daemon(config, env={})
    daemon.setup()
    daemon.source.close()
    daemon.source = V4L2Source(
        paths["left"],
        paths["right"],
        max_skew_ms=config.cameras.max_skew_ms,
        capture_factory=lambda d: _SlowGrab(d, 0.05 if d == paths["right"] else 0.0),
    )
    thread = threading.Thread(target=daemon.run, kwargs={"install_signals": False}, daemon=True)
    thread.start()
    try:
        got = collector.wait_status(
            lambda m: m["cameras"].get("dropped_skew", 0) >= 10 and m["counters"]["frames"] >= 5, 12.0
        )
    finally:
        daemon.request_stop()
        thread.join(5.0)
        collector.close()
    assert got, collector.last_status()
    return got[1]


def test_pairs_over_the_skew_bound_are_dropped_and_counted(base, tmp_path):
    status = run_skewed_daemon(base, tmp_path)
    print(
        f"skew: {status['cameras']['dropped_skew']} pairs dropped over the 20 ms bound, counters {status['counters']}"
    )
    assert status["cameras"]["dropped_skew"] >= 10  # counted, on the status
    assert status["counters"]["frames"] >= 5  # the pairs within the bound go through
    assert status["skew_ms"] is not None and status["skew_ms"] <= 20.0  # and only those
