"""``ranging serve``: the daemon (see service/daemon/loop.py).

``ranging serve --demo`` runs anywhere without hardware: the simulated rig, its own calibration and
floor table (built with the table builder at start, cached), Zenoh as a peer on loopback, the
serial link on a pseudo-terminal it creates and prints (unless ``serial.url`` is set).

``ranging serve --record FILE.mcap`` (``record.mcap``) also records an MCAP file: both views as
captured, the objects, the scan and the status, the calibration and the table attached; replay it
with ``--set cameras.left=mcap:FILE.mcap`` (no other file needed).
"""

from __future__ import annotations

import json
import logging
import os
import sys


def register(subparsers) -> None:
    """Add ``serve`` to the ``ranging`` parser."""
    p = subparsers.add_parser(
        "serve",
        help="run the ranging daemon (cameras → distances on Zenoh and serial)",
        description="Run the ranging daemon until SIGTERM or SIGINT (exit 0). "
        "Without --config the built-in defaults apply (deploy/ranging.toml).",
    )
    p.add_argument(
        "--config", metavar="FILE", help="TOML configuration (default: built-in defaults = deploy/ranging.toml)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=(
            "override a config key (repeatable), e.g. --set cameras.fps=15 "
            "--set 'zenoh.connect=[\"tcp/10.0.0.1:7447\"]'"
        ),
    )
    p.add_argument(
        "--demo",
        action="store_true",
        help="simulated rig, its own calibration and table, Zenoh peer on loopback, serial on a new pty",
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (tests, benchmarks)")
    p.add_argument(
        "--record",
        metavar="FILE.mcap",
        default=None,
        help="also record an MCAP file (a new file): both views, objects, scan, status, calibration and table "
        "(= --set record.mcap=FILE.mcap); replay with --set cameras.left=mcap:FILE.mcap",
    )
    p.set_defaults(func=run_serve)


def run_serve(args) -> int:
    """Build the config, set the daemon up and run it."""
    from service.core.config import load_config
    from service.daemon.loop import Daemon

    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be a positive number of seconds, got {args.duration}")
    overrides = list(args.overrides)
    if args.record is not None:
        if not args.record.endswith(".mcap"):
            raise ValueError(f"--record {args.record!r}: an MCAP file name ending in .mcap")
        overrides.append(f"record.mcap={json.dumps(args.record)}")
    config = load_config(args.config, overrides, demo=args.demo)

    def announce(line: str) -> None:
        print(line, flush=True)

    daemon = Daemon(config, announce=announce)
    try:
        daemon.setup()
    except BaseException:
        daemon._shutdown()
        raise
    print(f"ranging: serving robot {config.robot_id} from {config.cameras.left} (Ctrl-C to stop)", flush=True)
    code = daemon.run(duration_s=args.duration)
    print(
        f"ranging: stopped after {daemon.counts['frames']} pairs ({daemon.counts['dropped']} dropped)",
        file=sys.stderr,
        flush=True,
    )
    # Everything is closed; the interpreter's own teardown (the Zenoh runtime's threads, JIT
    # modules) can take seconds on a loaded machine, past systemd's and the 2 s. Leave now.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
