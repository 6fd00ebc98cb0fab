"""The status' skew from each view's capture time, end to end: the real ``ranging serve`` on a
``file:`` recording of the simulated rig whose ``stamps.csv`` gives ``index,left_ns,right_ns``
(the right view a signed skew from the left, as two free-running webcams give it): the status'
``skew_ms`` (the last second's median) and ``cameras.skew_ms`` (the last pair's) are that signed
skew; pairs over ``cameras.max_skew_ms`` are dropped and counted (``counters.skew_dropped``)."""

from __future__ import annotations

import os

import pytest

from tests.support import faultkit as fk

pytestmark = pytest.mark.system

PERIOD_NS = 33_333_333


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("skew")
    fk.write_sim_recording(d / "pairs", 4)
    fk.write_sim_calibration(d / "calibration.yaml")
    port = fk.free_port()
    router = fk.router(port)
    yield dict(dir=d, port=port, router=router)
    router.close()


def _recording(base, directory, skews_ms):
    directory.mkdir()
    lines = ["index,left_ns,right_ns"]
    for k in range(30):
        for side in "LR":
            os.link(base["dir"] / "pairs" / f"{k % 4:06d}_{side}.png", directory / f"{k:06d}_{side}.png")
        left = 1_700_000_000_000_000_000 + k * PERIOD_NS
        lines.append(f"{k},{left},{left + round(skews_ms[k % len(skews_ms)] * 1e6)}")
    (directory / "stamps.csv").write_text("\n".join(lines) + "\n")
    return directory


@pytest.mark.parametrize("skews_ms, median_ms", [((-9.5,), -9.5), ((6.0, 6.0, 30.0), 6.0)])
def test_the_status_reports_the_signed_skew_of_the_capture_times(base, tmp_path, skews_ms, median_ms):
    robot = f"skew{abs(int(median_ms))}"
    recording = _recording(base, tmp_path / "rec", skews_ms)
    collector = fk.Collector(base["router"], robot)
    settings = fk.file_settings(robot, base["port"], recording, base["dir"] / "calibration.yaml")
    settings["cameras.max_skew_ms"] = 20.0
    serve = fk.Serve(tmp_path / "run", settings)
    try:
        # pairs published in the last second (the machine may be slow to start the pipeline)
        got = collector.wait_status(lambda m: m["fps"] >= 2 and m["counters"]["frames"] >= 10, 90.0)
        assert got, (str(collector.last_status()), serve.logs())
        status = got[1]
        assert status["skew_ms"] == pytest.approx(median_ms, abs=0.01)
        assert status["cameras"]["skew_ms"] in [pytest.approx(s, abs=0.01) for s in skews_ms]
        if max(skews_ms) > 20.0:  # every third pair 30 ms apart: over the bound, dropped and counted
            assert status["counters"]["skew_dropped"] >= 3
            assert status["state"] == "degraded" and "dropped for skew" in status["detail"]
        else:
            assert status["counters"]["skew_dropped"] == 0 and status["state"] == "ok"
    finally:
        serve.stop()
        collector.close()
