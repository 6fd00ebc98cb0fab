"""``ranging record --out FILE.mcap``: pairs from any source as one MCAP file (see `service.cli.tools`).

The file is `service.io.mcap_files.McapRecorder`'s: both views as foxglove.CompressedImage, each
with its own capture time as log time, the calibration attached (and CameraCalibration channels) when there
is one — the config's ``calibration``, else the sim's own or an ``mcap:`` source's — and the floor
table likewise, so that ``cameras.left = "mcap:FILE"`` replays it with no other file.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

from calibration_tables.table import save_table
from service.calib.calibration import save_calibration
from service.cli.limits import check_limits
from service.core.errors import CameraError, ConfigError
from service.core.fileio import check_writable
from service.daemon.assemble import load_floor_table, load_rig_calibration, sim_ball_radius
from service.io.cameras import open_pair_source
from service.io.mcap_files import McapRecorder
from service.sim.build import make_sim

__all__ = ["record_mcap", "run_record_mcap"]


def record_mcap(
    source,
    out: str | Path,
    *,
    robot_id: str,
    calibration: str | Path | None = None,
    table: str | Path | None = None,
    image_format: str = "jpeg",
    count: int | None = None,
    seconds: float | None = None,
    stop: threading.Event | None = None,
    read_timeout_s: float = 0.5,
    sim_ball_radius_cm: float | None = None,
) -> dict:
    """Write pairs from ``source`` to the MCAP file ``out`` (must not exist); a summary dict.

    Stops as `record` does; the file appears (renamed into place) when the recording ends, also
    on an error or Ctrl-C.
    """
    check_limits(count, seconds)
    out = Path(out)
    if out.exists():
        raise CameraError(f"{out}: already exists (choose a new file name)")
    stop = stop or threading.Event()
    t_end = None if seconds is None else time.monotonic() + seconds
    recorder = McapRecorder(
        out,
        robot_id,
        calibration=calibration,
        table=table,
        image_format=image_format,
        sim_ball_radius_cm=sim_ball_radius_cm,
    )
    try:
        while not stop.is_set():
            if count is not None and recorder.pairs >= count:
                break
            if t_end is not None and time.monotonic() >= t_end:
                break
            timeout = read_timeout_s if t_end is None else max(0.0, min(read_timeout_s, t_end - time.monotonic()))
            pair = source.read(timeout)
            if pair is None:
                if source.status().get("state") in ("ended", "failed"):
                    break
                continue
            recorder.write_pair(pair)
    finally:
        if recorder.pairs:
            recorder.close()
        else:
            recorder.abort()  # nothing recorded: no empty file left behind
    return {"pairs": recorder.pairs, "out": str(out), "source": source.status()}


def _recording_files(config, sim, scratch: Path) -> tuple[str | Path | None, str | Path | None]:
    """The calibration and table files an MCAP recording attaches: the config's, else the sim's or an
    ``mcap:`` source's (written to ``scratch``); None for what there is none of."""
    calibration = config.calibration or None
    if calibration is None and (sim is not None or config.cameras.left.startswith("mcap:")):
        try:
            calibration = save_calibration(load_rig_calibration(config, sim), scratch / "calibration.yaml")
        except ConfigError:  # an mcap: recording without one
            calibration = None
    table = config.table or None
    if table is None and (sim is not None or config.cameras.left.startswith("mcap:")):
        floor = load_floor_table(config, sim)
        table = None if floor is None else save_table(floor, scratch / "table.npz")
    return calibration, table


def run_record_mcap(args: argparse.Namespace, config, stop: threading.Event) -> dict:
    """``ranging record --out FILE.mcap``: the source of ``config``, its files, the recording; a summary."""
    if Path(args.out).exists():
        raise CameraError(f"{args.out}: already exists (choose a new file name)")
    check_writable(args.out)  # before the cameras are opened
    sim = make_sim(config) if config.cameras.left.startswith("sim:") else None
    with tempfile.TemporaryDirectory(prefix="ranging-record-") as scratch:
        calibration, table = _recording_files(config, sim, Path(scratch))
        source = open_pair_source(config.cameras, sim=sim, sim_config=config.sim)
        try:
            return record_mcap(
                source,
                args.out,
                robot_id=config.robot_id,
                calibration=calibration,
                table=table,
                image_format=config.record.image_format,
                count=args.count,
                seconds=args.seconds,
                stop=stop,
                sim_ball_radius_cm=sim_ball_radius(config, sim),
            )
        except KeyboardInterrupt:  # Ctrl-C: record_mcap's finally closed the file
            return {"pairs": "?", "out": args.out, "source": source.status()}
        finally:
            source.close()
