"""Frame sources by URL — the only package opening cameras.

One module per URL scheme, found by the scheme's name (``cameras.left = "<scheme>:..."`` opens
``service.io.cameras.<scheme>``):

- `service.io.cameras.v4l2` — ``v4l2:/dev/...`` (``cameras.left`` and ``cameras.right``): two
  UVC webcams, captured in a thread, reopened with backoff when one vanishes.
- `service.io.cameras.file` — ``file:DIR`` (one URL, both views): a recording replayed.
- `service.io.cameras.mcap` — ``mcap:FILE`` (one URL, both views): an MCAP recording replayed,
  its attached calibration and table used when the config names none.
- `service.io.cameras.sim` — ``sim:`` (one URL, both views): the simulated rig
  (`service.sim.source.SimSource`), truth attached.

Every source follows `PairSource` (`service.io.cameras.base`). Frames of the wrong size (not
``cameras.width`` × ``cameras.height``) are counted and dropped.
"""

from __future__ import annotations

import importlib

from service.core.config import CamerasConfig, SimConfig
from service.core.errors import CameraError
from service.io.cameras.base import PairSource
from service.io.cameras.file import FileSource, read_capture_times, read_stamps, scan_recording
from service.io.cameras.v4l2 import V4L2Source, lock_controls
from service.sim.source import SimSource

__all__ = [
    "SCHEMES",
    "PairSource",
    "FileSource",
    "SimSource",
    "V4L2Source",
    "lock_controls",
    "open_pair_source",
    "scan_recording",
    "read_capture_times",
    "read_stamps",
]

SCHEMES = ("v4l2", "file", "mcap", "sim")  # the scheme modules of this package, in the order messages list them


def _scheme_module(url: str):
    """The module of ``url``'s scheme; CameraError naming the known URL forms for any other."""
    scheme, colon, _ = url.partition(":")
    if not colon or scheme not in SCHEMES:
        forms = ", ".join(importlib.import_module(f"{__name__}.{name}").URL_FORM for name in SCHEMES)
        raise CameraError(f"cameras.left: unknown source URL {url!r} ({forms})")
    return importlib.import_module(f"{__name__}.{scheme}")


def open_pair_source(config: CamerasConfig, *, sim=None, sim_config: SimConfig | None = None) -> PairSource:
    """The source named by ``config.left`` (and ``config.right`` for ``v4l2:``).

    ``sim``: an existing rig (anything with ``pair(index) -> (left, right, truth)``) for ``sim:``;
    else one is built from ``sim_config``. Raises CameraError for a source that cannot exist
    (a missing recording); a missing camera device is not an error (degraded, retried).
    """
    return _scheme_module(config.left).open_source(config, sim=sim, sim_config=sim_config)
