"""Replaying a recording of the sim as a user does (issue 19 item 4): ``ranging record --left sim:
--out FILE.mcap``, then ``ranging serve --set cameras.left=mcap:FILE`` with the default config — no
``detect.colours`` set. The recording carries the sim's ball radius (10 cm, the default class says
6 cm), the replay takes it and says so, finds the balls, and at the end of the recording
(``cameras.loop = false``) the service says so in one line and exits 0 by itself. The real processes,
the file read with the ``mcap`` library's own reader."""

from __future__ import annotations

import pytest
from mcap.reader import make_reader

from tests.support import faultkit as fk

pytestmark = [pytest.mark.system, pytest.mark.slow]

PAIRS = 30


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "sim.mcap"
    done = fk.run_cli(["record", "--left", "sim:", "--out", str(path), "--count", str(PAIRS)], timeout_s=180)
    assert done.returncode == 0 and f"recorded {PAIRS} pairs" in done.stdout, done.stderr
    return path


def test_a_recording_of_the_sim_carries_its_ball_radius(recording):
    with open(recording, "rb") as f:
        metadata = {m.name: dict(m.metadata) for m in make_reader(f, validate_crcs=True).iter_metadata()}
    assert metadata["ranging"]["sim_ball_radius_cm"] == "10.0"


def test_the_replay_finds_the_balls_with_the_default_config_and_ends_by_itself(recording, tmp_path):
    port = fk.free_port()
    router = fk.router(port)
    collector = fk.Collector(router, "replayend")
    settings = fk.sim_settings("replayend", port, **{"cameras.left": f"mcap:{recording}", "cameras.fps": 0.0})
    assert not any(key.startswith("detect") for key in settings)  # the default colour classes (6 cm balls)
    serve = fk.Serve(tmp_path, settings)
    try:
        serve.wait_serving()
        code = serve.wait(timeout_s=60.0)  # no signal: the end of the recording stops it
    finally:
        serve.stop()
        collector.close()
        router.close()
    assert code == 0, serve.logs()
    out = serve.stdout().splitlines()
    said = [line for line in out if line.startswith("replay: ")]
    assert said == [
        f"replay: mcap:{recording} is a recording of the sim: its balls' radius 10 cm for the ball classes, "
        "as in the live run"
    ], out
    ended = [line for line in out if "the recording is over" in line]
    assert ended == [
        f"ranging: end of mcap:{recording} after {PAIRS} pairs (loop off): the recording is over, stopping "
        "(cameras.loop = true repeats it)"
    ], out
    assert "Traceback" not in serve.stderr()
    balls = [m for m in collector.messages("objects") if any(o["label"] == "ball" for o in m["objects"])]
    assert len(balls) >= 0.8 * PAIRS, f"{len(balls)} of {PAIRS} pairs with a ball"
    final = collector.messages("status")[-1]
    assert "stopping" in final["detail"] and final["counters"]["frames"] == PAIRS
