"""Bad input, fuzzed with hypothesis.

- The queryable ``ranging/<id>/range`` of the real ``ranging serve`` process, asked with garbage
  parameters: every query gets an error reply (or, for the rare well-formed one, a real answer),
  never an internal error, no timeout; the service stays alive and keeps publishing.
- Config files, ``--set`` values and CLI arguments through ``service.cli.main.main`` in-process (the
  same path from argv to exit code as the process; a few cases also as real processes): exit 2
  with one ``error:`` line, never a traceback, never a hang.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import string
import time

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.support import faultkit as fk

ROBOT = "fuzzed"


# -- the range queryable ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    port = fk.free_port()
    router = fk.router(port)
    collector = fk.Collector(router, ROBOT)
    serve = fk.Serve(tmp_path_factory.mktemp("fuzz"), fk.sim_settings(ROBOT, port))
    try:
        serve.wait_serving()
        assert fk.wait_until(lambda: len(collector.of("objects")) >= 5, 20.0), serve.logs()
        # the first answered query compiles the on-demand refinement (numba; seconds on a cold
        # cache) and queries queue behind it: take that one out of the fuzzing's timeouts
        t0 = time.monotonic()
        first = list(router.get(f"ranging/{ROBOT}/range?u=160;v=200", timeout=30.0))
        print(f"first range query answered in {time.monotonic() - t0:.2f} s")
        assert first and first[0].ok is not None, serve.logs()
        yield dict(router=router, serve=serve, collector=collector, replies=[])
    finally:
        code = serve.stop()
        collector.close()
        router.close()
    assert code == 0, serve.logs()
    assert "Traceback" not in serve.stderr(), serve.logs()


NUMBERS = st.one_of(
    st.integers(-(10**30), 10**30).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e309", "0x10", "1_0", "٣", "", " ", "1,2", "--1", "+", "1e-400", "0"]),
)
PARAMETERS = st.one_of(
    st.text(max_size=80),
    st.text(alphabet=string.printable, max_size=80),
    st.builds(lambda u, v: f"u={u};v={v}", NUMBERS, NUMBERS),
    st.builds(lambda *c: "roi=" + ",".join(c), NUMBERS, NUMBERS, NUMBERS, NUMBERS),
    st.builds(lambda xs: "roi=" + ",".join(xs), st.lists(NUMBERS, max_size=7)),
    st.builds(lambda k, v: f"{k}={v}", st.sampled_from(["u", "v", "roi", "U", "x", "u ", ""]), NUMBERS),
    st.builds(lambda a, b: f"{a};{b}", st.text(max_size=20), st.text(max_size=20)),
)


def _query(router, parameters: str):
    import zenoh

    try:
        replies = list(router.get(f"ranging/{ROBOT}/range?{parameters}", timeout=3.0))
    except (zenoh.ZError, ValueError, TypeError):
        return None  # not a selector zenoh accepts: refused on the asking side, never sent
    out = []
    for reply in replies:
        if reply.ok is not None:
            out.append((True, msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)))
        else:
            raw = reply.err.payload.to_bytes()
            try:
                out.append((False, msgpack.unpackb(raw, raw=False)))
            except Exception:
                out.append((False, {"error": raw.decode("utf-8", "replace"), "not_msgpack": True}))
    return out


# The fuzzing and the check after it share the module's service: under pytest-xdist (make test) both
# run on one worker, in file order.
RANGE_QUERY_GROUP = pytest.mark.xdist_group("range_query_fuzz")


@pytest.mark.system
@RANGE_QUERY_GROUP
@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck))
@given(parameters=PARAMETERS)
def test_range_query_with_garbage_parameters(service, parameters):
    replies = _query(service["router"], parameters)
    if replies is None:
        return
    assert len(replies) == 1, f"{parameters!r}: {replies}"  # one reply from the one service, no timeout
    ok, body = replies[0]
    service["replies"].append(ok)
    if ok:  # a well-formed query: a real answer about an in-image point
        assert {"frame", "u", "v", "depth_m"} <= set(body)
        assert 0 <= body["u"] <= 319 and 0 <= body["v"] <= 239
    else:
        assert not body.get("not_msgpack"), f"{parameters!r}: zenoh's own error (timeout?) {body}"
        assert isinstance(body.get("error"), str) and body["error"], body
        assert "internal error" not in body["error"], f"{parameters!r}: {body['error']}"


@pytest.mark.system
@RANGE_QUERY_GROUP
def test_service_survived_the_queries(service):
    """Runs after the fuzzing (file order): alive, still publishing at its rate, queries answered."""
    assert len(service["replies"]) >= 50
    serve, collector = service["serve"], service["collector"]
    assert serve.alive(), serve.logs()
    t0 = time.monotonic()
    time.sleep(1.5)
    assert collector.rate("objects", t0, time.monotonic()) >= 15
    good = _query(service["router"], "u=160;v=200")
    assert good and good[0][0], good


# -- config files, --set values, CLI arguments -----------------------------------------------------


class _Hang(Exception):
    pass


def _alarm(*_):
    raise _Hang()


def run_main(argv: list[str], cwd) -> tuple[int, str, str]:
    """``service.cli.main.main(argv)`` in-process: (exit code, stdout, stderr); _Hang after 20 s."""
    from service.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(20)
    here = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse's own exit (usage errors)
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        os.chdir(here)
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    return code, out.getvalue(), err.getvalue()


def assert_one_error(code: int, err: str, what) -> None:
    assert code == 2, f"{what!r}: exit {code}\n{err}"
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, f"{what!r}: {err!r}"


# Keys of the real config, for values of the wrong type or range.
KEYS = [
    "robot_id",
    "zenoh.mode",
    "zenoh.connect",
    "zenoh.listen",
    "zenoh.multicast_scouting",
    "zenoh.config_file",
    "zenoh.retry_min_ms",
    "serial.url",
    "serial.baud",
    "serial.queue_frames",
    "cameras.left",
    "cameras.right",
    "cameras.fps",
    "cameras.loop",
    "cameras.width",
    "cameras.max_skew_ms",
    "cameras.exposure",
    "cameras.fourcc",
    "cameras.format",
    "calibration",
    "table",
    "stereo.method",
    "stereo.max_disparity",
    "stereo.window",
    "stereo.temporal",
    "detect.colours",
    "detect.colours.0.hsv_low",
    "detect.colours.0.label",
    "detect.obstacles.enabled",
    "sectors.count",
    "status_hz",
    "sim.balls",
    "sim.seed",
    "nope",
    "cameras.nope",
    "cameras",
    "zenoh.connect.0",
]
SAFE_TEXT = st.text(max_size=30).filter(lambda s: "sim:" not in s)  # never a config that runs the sim
TOML_VALUES = st.recursive(
    st.one_of(st.integers(-(2**70), 2**70), st.floats(allow_nan=False), st.booleans(), SAFE_TEXT),
    lambda children: st.lists(children, max_size=4),
    max_leaves=8,
)


_toml = fk.toml_value  # tomli-w (±inf as inf, -inf)


CONFIG_TEXT = st.one_of(
    st.text(max_size=300),
    st.binary(max_size=300).map(lambda b: b.decode("latin-1")),
    st.lists(st.tuples(st.sampled_from(KEYS), TOML_VALUES), min_size=1, max_size=5).map(
        lambda kvs: "\n".join(f"{k} = {_toml(v)}" for k, v in kvs)
    ),
    st.lists(
        st.tuples(st.sampled_from(["cameras", "zenoh", "serial", "stereo", "x"]), st.sampled_from(KEYS), TOML_VALUES),
        min_size=1,
        max_size=4,
    ).map(lambda t: "\n".join(f"[{s}]\n{k.rsplit('.', 1)[-1]} = {_toml(v)}" for s, k, v in t)),
)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(text=CONFIG_TEXT)
def test_garbage_config_file(tmp_path, text):
    path = tmp_path / "garbage.toml"
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    code, _, err = run_main(["serve", "--config", str(path), "--duration", "0.1"], tmp_path)
    assert_one_error(code, err, text)


SET_VALUES = st.one_of(
    SAFE_TEXT,
    TOML_VALUES.map(_toml),
    st.sampled_from(['["tcp/1.2.3.4:1"', "{", "[[]]", "1e999", "-0", "true false", "'", '"', "\x00", "\n"]),
)


@settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    items=st.lists(
        st.tuples(st.one_of(st.sampled_from(KEYS), st.text(max_size=12)), SET_VALUES), min_size=1, max_size=3
    ),
    raw=st.booleans(),
)
def test_garbage_set_values(tmp_path, items, raw):
    argv = ["serve", "--duration", "0.1"]
    for key, value in items:
        if "sim:" in key:
            continue
        argv += ["--set", f"{key}{value}" if raw else f"{key}={value}"]
    code, _, err = run_main(argv, tmp_path)
    assert_one_error(code, err, argv)


def _commands():
    """(command words, option strings) of every sub-command that ends quickly on its own (no daemon,
    no listener, not ``evaluate`` whose defaults are a benchmark over all the shared scenes)."""
    from service.cli.main import build_parser

    parser = build_parser()
    out = []
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        if name in ("listen", "record", "evaluate"):  # run until stopped / evaluate every shared scene by default
            continue
        inner = [a for a in sp._actions if isinstance(a, argparse._SubParsersAction)]
        groups = [((name, n2), sp2) for n2, sp2 in inner[0].choices.items()] if inner else [((name,), sp)]
        for words, p in groups:
            options = [o for a in p._actions for o in a.option_strings if o not in ("-h", "--help", "--demo")]
            out.append((words, options))
    return out


COMMANDS = _commands()
TOKENS = st.one_of(
    st.text(max_size=20).filter(lambda s: "sim:" not in s and not s.startswith("-h") and s != "--help"),
    st.sampled_from(["-1", "0", "nan", "1e999", "7x6", "x", "..", "/", "/dev/null", "--", "-", "@", "u,v", "1,2,3"]),
)


@settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_garbage_cli_arguments(tmp_path, data):
    words, options = data.draw(st.sampled_from(COMMANDS))
    tokens = data.draw(st.lists(st.one_of(st.sampled_from(options), TOKENS) if options else TOKENS, max_size=6))
    argv = [*words, *tokens]
    if words == ("serve",):
        argv += ["--duration", "0.1"]  # a config that happened to be whole must still end
    code, out, err = run_main(argv, tmp_path)
    if code == 0:  # garbage that happened to be a valid command (e.g. `table ribbon scale1 --out x`)
        assert "Traceback" not in err
        return
    assert_one_error(code, err, argv)


@pytest.mark.system
@pytest.mark.parametrize(
    "argv",
    [
        ["serve", "--set", "cameras.fps=-3"],
        ["serve", "--set", 'zenoh.connect=["tcp/1.2.3.4:1"'],
        ["serve", "--config", "/dev/null/nope.toml"],
        ["table", "lookup", "/dev/null", "--point", "1,2"],
        ["calibrate", "stereo", "--pairs", "/nonexistent", "--board", "7x", "--square", "nan", "--out", "x.yaml"],
    ],
    ids=["set-range", "set-json", "config-missing", "table-lookup", "calibrate-board"],
)
def test_garbage_as_a_real_process(tmp_path, argv):
    result = fk.run_cli(argv, cwd=tmp_path, timeout_s=60.0)
    assert_one_error(result.returncode, result.stderr, argv)
