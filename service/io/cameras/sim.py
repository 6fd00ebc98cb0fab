"""``sim:``: the simulated rig as a frame source (one URL, both views).

The rig (`service.sim.rig.SimRig`, built by `service.sim.build.make_sim_rig` unless the caller
passes one) is played by `service.sim.source.SimSource` at ``cameras.fps`` (None = 30), paced on
the monotonic clock without drift, truth attached (``StereoPair.truth``); its loop is rendered
once in worker processes at a first start and stored in the user's cache folder. It serves its
frames as a camera of ``cameras.format`` would: YUYV (``auto``: up to 640×480 at 30 fps, as most
UVC webcams) or MJPG (JPEG, decoded per pair).
"""

from __future__ import annotations

from service.core.config import CamerasConfig, SimConfig
from service.core.errors import CameraError
from service.io.cameras.base import DEFAULT_FPS
from service.sim.source import SimSource, camera_format

__all__ = ["URL_FORM", "SimSource", "open_source"]

URL_FORM = "sim:"


def _make_sim(sim_config: SimConfig, config: CamerasConfig):
    from service.sim.build import make_sim_rig

    fps = config.fps if config.fps else DEFAULT_FPS
    try:
        return make_sim_rig(
            sim_config,
            width=config.width,
            height=config.height,
            fps=fps,
            cache=False,
            pixel_format=camera_format(config),
        )
    except ValueError as exc:  # e.g. more balls than fit in the view
        raise CameraError(f"sim: {exc}") from None


def open_source(config: CamerasConfig, *, sim=None, sim_config: SimConfig | None = None) -> SimSource:
    """``sim`` (anything with ``pair(index) -> (left, right, truth)``) or the rig of ``sim_config``."""
    rig = sim if sim is not None else _make_sim(sim_config or SimConfig(), config)
    return SimSource(
        rig,
        fps=config.fps,
        width=config.width,
        height=config.height,
        prerender=True,
        pixel_format="yuyv" if camera_format(config) == "yuyv" else "jpeg",
    )
