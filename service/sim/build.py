"""The one builder of the simulated rig and its floor table (the daemon and the sim: cameras use it)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

from calibration_tables.ribbon import ribbon_from_dict
from calibration_tables.table import build_table, load_table, save_table
from service.core.errors import CalibrationError
from service.core.memory import release_free_memory
from service.sim.cache import BackgroundCache

log = logging.getLogger(__name__)


def cache_dir() -> Path:
    """The user's cache folder of the simulator ($XDG_CACHE_HOME/ranging or ~/.cache/ranging)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ranging"


def make_sim_rig(
    sim_config, *, width: int, height: int, fps: float | None, cache: bool = True, pixel_format: str = "mjpg"
):
    """The simulated rig (`service.sim.rig.SimRig`) of ``sim_config`` (`service.core.config.SimConfig`).

    ``cache``: keep its rendered backgrounds in the user's cache folder (start-up time).
    ``pixel_format``: the camera's (`service.sim.source.camera_format`): a YUYV camera's frames
    carry no MJPEG artefacts.
    """
    from service.sim.rig import SimRig

    rig = SimRig(
        seed=sim_config.seed,
        balls=sim_config.balls,
        degrade=sim_config.noise,
        width=width,
        height=height,
        fps=fps if fps else 30.0,
        jpeg_quality=None if pixel_format == "yuyv" else 75,
        background_store=BackgroundCache(cache_dir()) if cache else None,
        turn_rate_rad_s=getattr(sim_config, "turn_rate_rad_s", 0.0),
        skew_ms=getattr(sim_config, "skew_ms", 0.0),
    )
    release_free_memory()  # rendering the backgrounds freed ~100 MB that glibc would keep (RSS)
    return rig


def make_sim(config, *, cache: bool = True):
    """The demo's simulated rig from ``config.sim`` and ``config.cameras``."""
    cams = config.cameras
    from service.sim.source import camera_format

    return make_sim_rig(
        config.sim, width=cams.width, height=cams.height, fps=cams.fps, cache=cache, pixel_format=camera_format(cams)
    )


def sim_table(sim, *, cache: bool = True):
    """The sim's floor table, built with the table builder from ``sim.ribbon_image()`` (cached on disk)."""
    spec = sim.ribbon_spec()
    key = json.dumps(
        {
            "spec": spec,
            "intrinsics": sim.intrinsics(),
            "pose": getattr(sim, "pose", None),
            "seed": getattr(sim, "seed", None),
            "degrade": getattr(sim, "degrade", None),
        },
        sort_keys=True,
        default=str,
    )
    path = cache_dir() / f"sim_table_{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"
    size = (sim.intrinsics()["width"], sim.intrinsics()["height"])
    if cache and path.exists():
        try:
            return load_table(path, image_size=size)
        except (CalibrationError, OSError, ValueError) as exc:
            log.warning("cached sim table %s unusable (%s): rebuilding", path, exc)
    table = build_table([sim.ribbon_image()], ribbon_from_dict(spec, source="sim ribbon"), camera_id="sim")
    if cache:
        try:
            save_table(table, path)
        except OSError as exc:
            log.warning("cannot cache the sim table at %s: %s", path, exc)
    return table
