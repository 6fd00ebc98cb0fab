"""What a newcomer reads first says what the program does (issue 19 item 1): ``ranging --help``, the
help of ``table build`` and ``setup``, the daemon's start-up line, the README's Commands table."""

from __future__ import annotations

import re

from service.cli.main import build_parser
from service.core.config import load_config
from service.daemon.loop import Daemon
from tests.conftest import ROOT


def _subparsers(parser):
    return next(a for a in parser._actions if a.dest in ("command", "table_command", "calibrate_command"))


def test_top_level_help_names_every_calibrate_mode_and_both_setup_paths():
    text = " ".join(build_parser().format_help().split())
    calibrate = re.search(r"calibrate (.*?) setup ", text).group(1)
    for mode in ("chessboard", "cameras", "ROS", "ideal", "regression"):
        assert mode in calibrate, calibrate
    setup = re.search(r"setup (.*?) table ", text).group(1)
    assert "on the cameras or from files" in setup, setup


def test_table_build_and_setup_help_say_that_shipped_ribbon_names_work():
    table = _subparsers(build_parser()).choices["table"]
    for name in ("build", "ribbon"):
        text = " ".join(_subparsers(table).choices[name].format_help().split())
        assert "a shipped name: scale1, scale2" in text, text
    setup = " ".join(_subparsers(build_parser()).choices["setup"].format_help().split())
    assert "--ribbon RIBBON.toml the ribbon laid: a file or a shipped name (default scale2)" in setup


def test_the_start_up_line_names_the_token_and_the_queryable():
    lines: list[str] = []
    daemon = Daemon(load_config(None, ["robot_id=r7", 'zenoh.listen=["tcp/127.0.0.1:7999"]']), announce=lines.append)
    daemon._announce_endpoints()
    zenoh_line = next(line for line in lines if line.startswith("zenoh: "))
    assert "keys ranging/r7/objects|sectors|status," in zenoh_line
    assert "liveliness token ranging/r7/alive" in zenoh_line
    assert "queryable ranging/r7/range?u=U;v=V or ?roi=X0,Y0,X1,Y1" in zenoh_line


def test_the_commands_table_lists_every_serve_option():
    readme = (ROOT / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| `ranging serve "))
    serve = _subparsers(build_parser()).choices["serve"]
    options = [o for a in serve._actions for o in a.option_strings if o.startswith("--") and o != "--help"]
    assert options and all(f"[{o}" in row for o in options), (options, row)


def test_the_status_line_shows_the_turn_and_its_compensation():
    """`ranging listen` on a turning robot: the motion over the skew next to the skew (issue 18)."""
    from service.cli.tools import format_status

    still = {"state": "ok", "fps": 30.0, "skew_ms": 0.0, "counters": {"frames": 3}}
    assert format_status("robot1", still) == "robot1 status ok fps=30.0 skew_ms=0.0 frames=3"
    turning = dict(still, skew_ms=10.0, motion_px_s=[-441.5, 2.04], skew_compensation_px=-4.415)  # [vx, vy]
    line = format_status("robot1", turning)
    assert "skew_ms=10.0 motion_px_s=-441.5,2.0 skew_compensation_px=-4.4 frames=3" in line


def test_a_command_alone_gives_the_same_parser_and_imports_only_its_module():
    """`ranging CMD` registers only CMD's module (`COMMANDS`): each module's commands are the ones
    mapped to it, each gets the help of the full parser, and `record` runs without the matcher."""
    import subprocess
    import sys

    from service.cli.main import COMMAND_MODULES, COMMANDS

    full = _subparsers(build_parser()).choices
    assert sorted(full) == sorted(COMMANDS) and set(COMMANDS.values()) == set(COMMAND_MODULES)
    for command, module in COMMANDS.items():
        alone = _subparsers(build_parser(command)).choices
        assert sorted(alone) == sorted(c for c, m in COMMANDS.items() if m == module), command
        assert alone[command].format_help() == full[command].format_help(), command
    probe = (
        "import contextlib, sys\n"
        "from service.cli.main import main\n"
        "with contextlib.suppress(SystemExit):\n"
        "    main(['-v', 'record', '--help'])\n"
        "print('loaded:', sorted(m for m in ('numba', 'service.stereo.matcher') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "usage: ranging record" in out.stdout and "loaded: []" in out.stdout, out.stdout + out.stderr
