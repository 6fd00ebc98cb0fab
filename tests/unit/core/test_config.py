"""load_config: TOML + --set overrides, validated at load with one clear message."""

from __future__ import annotations

import dataclasses
import string

import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.config import DEFAULT_CONFIG_PATH, Config, load_config, parse_override, to_dict
from service.core.errors import ConfigError


def write(tmp_path, text, name="r.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_deploy_file_is_the_builtin_defaults():
    from_file = load_config(DEFAULT_CONFIG_PATH)
    assert from_file == load_config()
    assert from_file.source == str(DEFAULT_CONFIG_PATH)
    # every key of the dataclasses is documented in the file (a full round trip, not a subset)
    import tomllib

    documented = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    expected = to_dict(Config())
    for none_key in ("fps", "exposure", "gain", "white_balance"):
        assert documented["cameras"][none_key] == "auto"
        documented["cameras"][none_key] = None
    expected.pop("demo")
    assert documented == expected


def test_defaults_are_the_documented_values():
    c = load_config()
    assert (c.cameras.width, c.cameras.height) == (320, 240)
    assert (c.stereo.method, c.stereo.max_disparity, c.stereo.window) == ("cbma", 0, 13)  # 0: from min_range_m
    assert (c.stereo.min_range_m, c.stereo.cost, c.stereo.row_check_frames) == (0.3, "xsobel", 30)
    assert (c.stereo.row_error_max_px, c.stereo.row_compensation) == (1.0, False)
    assert c.sectors.count == 16 and c.status_hz == 1.0
    ball = c.detect.colours[0]
    assert (ball.label, ball.kind) == ("ball", "ball") and ball.radius_cm > 0
    assert c.zenoh.mode == "peer" and c.serial.url == "" and not c.demo


def test_config_is_frozen():
    c = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.robot_id = "x"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.cameras.fps = 3  # type: ignore[misc]


def test_file_then_overrides_in_order(tmp_path):
    path = write(
        tmp_path, 'robot_id = "alpha"\n[zenoh]\nmode = "client"\nconnect = ["tcp/10.1.2.3:7447"]\n[cameras]\nfps = 15\n'
    )
    c = load_config(path, ["cameras.fps=0", "robot_id=beta", "robot_id=gamma", 'zenoh.listen=["tcp/0.0.0.0:7447"]'])
    assert c.robot_id == "gamma"
    assert c.cameras.fps == 0.0 and isinstance(c.cameras.fps, float)
    assert c.zenoh.mode == "client" and c.zenoh.connect == ("tcp/10.1.2.3:7447",)
    assert c.zenoh.listen == ("tcp/0.0.0.0:7447",)
    # untouched keys keep their defaults
    assert c.serial.baud == 115200 and c.cameras.width == 320


@pytest.mark.parametrize(
    "text, key, value",
    [
        ('zenoh.connect=["tcp/127.0.0.1:7447"]', "zenoh.connect", ("tcp/127.0.0.1:7447",)),
        (
            "zenoh.connect=['tcp/127.0.0.1:7447', 'udp/1.2.3.4:1']",
            "zenoh.connect",
            ("tcp/127.0.0.1:7447", "udp/1.2.3.4:1"),
        ),
        ("cameras.loop=true", "cameras.loop", True),
        ("cameras.fps=12.5", "cameras.fps", 12.5),
        ("cameras.fps=auto", "cameras.fps", None),
        ("cameras.exposure=150", "cameras.exposure", 150.0),
        ("cameras.left=file:/data/run 1", "cameras.left", "file:/data/run 1"),
        ('cameras.left="sim:"', "cameras.left", "sim:"),
        ("serial.url=loop://", "serial.url", "loop://"),
        ("detect.colours.0.min_area_px=44", "detect.colours", None),
        ("stereo.method=sgbm", "stereo.method", "sgbm"),
    ],
)
def test_set_values(text, key, value):
    c = load_config(overrides=[text])
    node = c
    for part in key.split("."):
        node = getattr(node, part)
    if key == "detect.colours":
        assert node[0].min_area_px == 44
    else:
        assert node == value


def test_set_a_whole_list_of_colour_classes_as_json():
    colours = (
        '[{"label": "post", "hsv_low": [20, 100, 100], "hsv_high": [35, 255, 255], "kind": "post"}, '
        '{"label": "red", "hsv_low": [170, 80, 80], "hsv_high": [8, 255, 255], "kind": "blob"}]'
    )
    c = load_config(overrides=[f"detect.colours={colours}"])
    assert [k.label for k in c.detect.colours] == ["post", "red"]
    assert c.detect.colours[1].hsv_low == (170, 80, 80)  # a wrapping hue range is allowed


def test_colour_classes_from_a_file_replace_the_default(tmp_path):
    path = write(
        tmp_path,
        '[[detect.colours]]\nlabel = "goal"\nhsv_low = [20, 90, 90]\nhsv_high = [35, 255, 255]\nkind = "post"\n',
    )
    assert [k.label for k in load_config(path).detect.colours] == ["goal"]


@pytest.mark.parametrize(
    "override, message",
    [
        ("cameras.fps=-1", "cameras.fps: must be >= 0.0, got -1.0 (--set cameras.fps=-1)"),
        ("zenoh.mode=hub", "zenoh.mode: must be one of 'peer', 'client', 'router', got 'hub'"),
        ("cameras.width=wide", "cameras.width: expected an integer, got 'wide'"),
        ("cameras.width=320.5", "cameras.width: expected an integer"),
        ("cameras.loop=1", "cameras.loop: expected true or false, got 1"),
        ('zenoh.connect=["localhost"]', "zenoh.connect.0: must be a Zenoh endpoint"),
        ('zenoh.connect="tcp/1.2.3.4:5"', "zenoh.connect: expected a list"),
        ("robot_id=a/b", "robot_id: must be 1-64 characters"),
        ("robot_id=", "robot_id: must be 1-64 characters"),
        ("nosuch.key=1", "nosuch: unknown key"),
        ("cameras.colour=1", "cameras.colour: unknown key (known here:"),
        ("stereo.max_disparity=-1", "stereo.max_disparity: must be >= 0"),
        ("stereo.min_range_m=0", "stereo.min_range_m: must be >= 0.05"),
        ("stereo.cost=census", "stereo.cost: must be one of"),
        ("detect.colours.0.hsv_low=[5, 120]", "detect.colours.0.hsv_low: expected a list of 3 values"),
        ("detect.colours.0.hsv_high=[200, 255, 255]", "H must be within 0..179"),
        ("detect.colours.0.radius_cm=0", "detect.colours.0.radius_cm: a ball needs its radius"),
        ("detect.colours.3.label=x", "detect.colours.3: no element 3"),
        ("cameras.left=rtsp://cam", "cameras.left: must be a source URL"),
        ("cameras.right=v4l2:/dev/ranging/left", "cameras.right: must be a different device"),
        ("zenoh.retry_min_ms=5000", "zenoh.retry_min_ms: must be <= zenoh.retry_max_ms"),
        ("cameras.fps=nan", "cameras.fps: expected a finite number"),
        ("robot_id.x=1", "robot_id: is a value, not a table"),
        ("novalue", "expected key=value"),
    ],
)
def test_bad_overrides_name_the_key_and_the_origin(override, message):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override])
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_file_values_name_the_key_and_the_file(tmp_path):
    path = write(tmp_path, "[cameras]\nheight = 5\n")
    with pytest.raises(ConfigError, match=r"cameras.height: must be >= 16, got 5 \(.*r.toml\)"):
        load_config(path)
    path = write(tmp_path, "[camera]\nheight = 240\n")
    with pytest.raises(ConfigError, match=r"camera: unknown key .*r.toml"):
        load_config(path)
    path = write(tmp_path, "cameras = 3\n")
    with pytest.raises(ConfigError, match=r"cameras: expected a table, got 3"):
        load_config(path)


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="nothere.toml: config file not found"):
        load_config(tmp_path / "nothere.toml")
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_config(write(tmp_path, "[zenoh\nmode = 1", "bad.toml"))
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="bin.toml: not valid TOML"):
        load_config(binary)


def test_demo_defaults_and_their_overrides(tmp_path):
    d = load_config(demo=True)
    assert d.demo and d.cameras.left == "sim:" and d.cameras.right == ""
    assert d.zenoh.mode == "peer" and not d.zenoh.multicast_scouting and d.zenoh.connect == ()
    assert d.zenoh.listen and all(e.startswith("tcp/127.0.0.1:") for e in d.zenoh.listen)
    assert d.serial.url == ""  # the pipeline creates a pseudo-terminal
    assert d.cameras.fps == 30.0
    d2 = load_config(demo=True, overrides=["serial.url=loop://", 'zenoh.listen=["tcp/127.0.0.1:0"]'])
    assert d2.serial.url == "loop://" and d2.zenoh.listen == ("tcp/127.0.0.1:0",) and d2.demo
    # a file on top of the demo defaults: its keys win, the rest stays demo
    path = write(tmp_path, 'robot_id = "sim7"\n')
    d3 = load_config(path, demo=True)
    assert d3.robot_id == "sim7" and d3.cameras.left == "sim:"


def test_file_and_sim_sources_give_both_views():
    c = load_config(overrides=["cameras.left=file:/tmp/rec"])
    assert c.cameras.left == "file:/tmp/rec"  # the default v4l2 right is ignored for file:
    with pytest.raises(ConfigError, match='cameras.right: must be "" when cameras.left'):
        load_config(overrides=["cameras.left=file:/tmp/rec", "cameras.right=sim:"])
    with pytest.raises(ConfigError, match="cameras.right: must be a v4l2: device"):
        load_config(overrides=["cameras.right=file:/x"])


def test_parse_override_types():
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override('a={"x": 1}') == (["a"], {"x": 1})
    assert parse_override("a = hello world ") == (["a"], "hello world")
    assert parse_override("a=x=y") == (["a"], "x=y")


_SAFE = string.ascii_letters + string.digits + "._-=[]{}\"', :/\\#"


@settings(max_examples=300, deadline=None)
@given(
    key=st.sampled_from(
        [
            "robot_id",
            "a\nb",
            "cameras.fps",
            "zenoh.connect",
            "detect.colours",
            "detect.colours.0.hsv_low",
            "serial.baud",
            "sectors.count",
            "zenoh",
            "x",
            "cameras.left",
            "detect.colours.0",
        ]
    ),
    value=st.text(alphabet=_SAFE, max_size=40) | st.text(max_size=20),
)
def test_garbage_set_values_are_config_errors_never_crashes(key, value):
    try:
        config = load_config(overrides=[f"{key}={value}"])
    except ConfigError as exc:
        assert str(exc) and "\n" not in str(exc)
    else:
        assert isinstance(config, Config)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=200) | st.text(alphabet=_SAFE + "\n", max_size=200).map(str.encode))
def test_garbage_files_are_config_errors_never_crashes(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("cfg") / "garbage.toml"
    path.write_bytes(data)
    try:
        config = load_config(path)
    except ConfigError as exc:
        assert "garbage.toml" in str(exc) and "\n" not in str(exc)
    else:
        assert isinstance(config, Config)


def _has_none(value) -> bool:
    """TOML has no null: such values are left out of the file."""
    if isinstance(value, list):
        return any(_has_none(v) for v in value)
    if isinstance(value, dict):
        return any(_has_none(v) for v in value.values())
    return value is None


@settings(max_examples=150, deadline=None)
@given(
    table=st.dictionaries(
        st.sampled_from(["cameras", "zenoh", "detect", "serial", "robot_id", "sim", "sectors"]),
        st.recursive(
            st.none() | st.booleans() | st.integers(-5, 10**6) | st.floats(allow_nan=True) | st.text(max_size=8),
            lambda c: (
                st.lists(c, max_size=3)
                | st.dictionaries(
                    st.sampled_from(["left", "fps", "mode", "connect", "colours", "url", "baud", "count", "x"]),
                    c,
                    max_size=3,
                )
            ),
            max_leaves=8,
        ),
        max_size=4,
    )
)
def test_well_formed_toml_with_wrong_values_is_a_config_error(tmp_path_factory, table):
    path = tmp_path_factory.mktemp("cfg") / "typed.toml"
    path.write_text(tomli_w.dumps({key: value for key, value in table.items() if not _has_none(value)}))
    try:
        load_config(path)
    except ConfigError as exc:
        assert "\n" not in str(exc)
