"""The ``ranging`` console script: parses arguments and dispatches; nothing else reads argv.

Each command group lives in its own module exposing ``register(subparsers)``; a registered
sub-parser sets ``func`` (called with the parsed namespace, returns an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from service.core.errors import RangingError

# Modules that add sub-commands, in the order they appear in --help.
COMMAND_MODULES = (
    "service.cli.stereo",  # disparity, evaluate
    "service.cli.measure",  # measure
    "service.cli.calibrate",  # calibrate stereo | regression | ros
    "service.cli.setup",  # setup
    "service.cli.table",  # table build | lookup | report | ribbon
    "service.cli.daemon",  # serve
    "service.cli.tools",  # listen, record
    "service.cli.sim",  # sim chessboard
)

# The module of each command: `ranging CMD ...` imports only CMD's module (the matcher and numba load
# for the commands that match, not for `record`, `calibrate` or `listen`); `ranging --help`, no
# command or an unknown one register them all (tests/unit/test_cli_words.py checks the two agree).
COMMANDS = {
    "disparity": "service.cli.stereo",
    "evaluate": "service.cli.stereo",
    "measure": "service.cli.measure",
    "calibrate": "service.cli.calibrate",
    "setup": "service.cli.setup",
    "table": "service.cli.table",
    "serve": "service.cli.daemon",
    "listen": "service.cli.tools",
    "record": "service.cli.tools",
    "sim": "service.cli.sim",
}

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse with exit code 2 and one line of error (argparse's own behaviour, made explicit)."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``ranging`` parser: every command, or only ``command``'s module's when it is one of `COMMANDS`."""
    parser = _Parser(prog="ranging", description="Stereo ranging service for small robots.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    subparsers.required = True
    for name in (COMMANDS[command],) if command in COMMANDS else COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def _command(argv: list[str]) -> str | None:
    """The command word of ``argv``: the first argument that is not one of the top-level options."""
    for arg in argv:
        if arg in ("-v", "--verbose") or (arg.startswith("-v") and set(arg[1:]) == {"v"}):
            continue
        return None if arg.startswith("-") else arg
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(_command(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except RangingError as exc:
        print(f"ranging: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, OSError) as exc:  # bad input files or values: one line, no traceback
        print(f"ranging: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
