"""What the daemon is made of, from its configuration and files alone: `assemble(config) -> Parts`.

The calibration and its rectification, the floor table and the floor model (the table's, else a
known mount's, ``[rig]``, else the sim's pose; none: the processor estimates it from the pairs),
the colour classes, the stereo search range and the processor's settings; for a ``sim:`` source
the simulated rig too (it supplies the calibration, the table and its own pose). No device is opened
here (no camera, no Zenoh session, no serial port): `service.daemon.loop.Daemon.setup` opens
those after this.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

from calibration_tables.table import load_table, table_from_bytes
from service.calib.calibration import Rectification, StereoCalibration, load_calibration
from service.core.errors import CalibrationError, ConfigError
from service.core.geometry import RigGeometry
from service.daemon.motion import MotionSettings
from service.daemon.processor import CBMA_METHODS, FrameProcessor
from service.detect.classes import ColourClass, classes_from_config
from service.fusion import depth
from service.fusion import estimate as fusion
from service.sim.build import make_sim, sim_table

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProcessorSettings:
    """`FrameProcessor`'s settings besides its calibration, classes, geometry and table (same names)."""

    method: str
    max_disparity: int
    window: int
    stereo_options: dict | None
    row_check_frames: int
    row_compensation: bool
    obstacles: bool
    obstacle_max_distance_cm: float
    obstacle_min_area_px: int
    obstacle_min_height_m: float
    obstacle_max_height_m: float
    sector_count: int
    sector_max_distance_cm: float
    floor_moved_height_cm: float
    floor_moved_angle_deg: float
    temporal: bool = True  # CBMA: the previous pair's disparities narrow the search
    floor_source: str | None = None  # where Parts.geometry came from (table, mount, sim; None: none)
    motion: MotionSettings | None = None  # [motion] (None: off)
    markers: dict | None = None  # [detect.markers] when enabled (FrameProcessor's markers=)
    colour_scan_every: int = 1  # detect.colour_scan_every (FrameProcessor's colour_scan_every=)
    colour_chroma: bool = False  # detect.colour_chroma

    def kwargs(self) -> dict:
        """The settings as keyword arguments of `FrameProcessor`."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class Parts:
    """The daemon's parts that need no device (see the module docstring)."""

    calibration: StereoCalibration
    rect: Rectification
    table: object | None  # calibration_tables.table.FloorTable
    geometry: RigGeometry | None  # None: estimated from the pairs by the processor
    classes: tuple[ColourClass, ...]
    settings: ProcessorSettings
    sim: object | None = None  # service.sim.rig.SimRig for a sim: source

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the cameras' images, px."""
        return tuple(self.calibration.image_size)

    @property
    def max_disparity(self) -> int:
        """The stereo search range (disparities 0 … max_disparity - 1, px)."""
        return self.settings.max_disparity

    def processor(self) -> FrameProcessor:
        """A new `FrameProcessor` on these parts."""
        return FrameProcessor(
            self.calibration, classes=self.classes, geometry=self.geometry, table=self.table, **self.settings.kwargs()
        )


class _Quiet:
    """The default progress of `assemble`: no step announced, no time kept."""

    def step(self, text: str) -> None:
        pass

    def done(self, name: str) -> None:
        pass


def assemble(config, *, sim=None, progress=None) -> Parts:
    """The daemon's parts from ``config`` (`service.core.config.Config`) and the files it names.

    Parameters
    ----------
    config : service.core.config.Config
    sim : SimRig, optional
        The simulated rig of a ``sim:`` source when already built (else built here).
    progress : optional
        Told of the long steps: ``step(text)`` before one (the daemon tells systemd), ``done(name)``
        after it (the daemon times its set-up phases).

    Returns
    -------
    Parts

    Raises
    ------
    ConfigError
        No calibration file for a camera or file: source.
    CalibrationError
        The calibration or the table cannot be read, or is for another image size.
    """
    progress = progress or _Quiet()
    check_floor_settings(config)
    size = (config.cameras.width, config.cameras.height)
    if sim is None and config.cameras.left.startswith("sim:"):
        progress.step("building the simulated rig")
        sim = make_sim(config)
        progress.done("sim")
    progress.step("loading the calibration and the floor table")
    calibration = load_rig_calibration(config, sim)
    rect = calibration.rectification()
    table = load_floor_table(config, sim)
    progress.done("calibration+table")
    geometry, source = floor_geometry(table, rect, sim, mount=config.rig)
    settings = processor_settings(config, stereo_search_range(config.stereo, rect, size[0]))
    return Parts(
        calibration=calibration,
        rect=rect,
        table=table,
        geometry=geometry,
        classes=detector_classes(config.detect.colours, sim, recorded_ball_radius_cm=sim_ball_radius(config, sim)),
        settings=dataclasses.replace(settings, floor_source=source),
        sim=sim,
    )


def check_floor_settings(config) -> None:
    """The floor and obstacle keys that only make sense together (ConfigError naming the key)."""
    o, rig = config.detect.obstacles, config.rig
    if o.min_height_m >= o.max_height_m:
        raise ConfigError(
            f"detect.obstacles.min_height_m: must be below detect.obstacles.max_height_m ({o.max_height_m} m), "
            f"got {o.min_height_m} ({config.source})"
        )
    if rig.height_m == 0 and (rig.pitch_deg or rig.roll_deg):
        name = "pitch_deg" if rig.pitch_deg else "roll_deg"
        raise ConfigError(
            f"rig.{name}: a known mount needs rig.height_m too (0: not known, the floor is estimated) ({config.source})"
        )


def load_rig_calibration(config, sim=None) -> StereoCalibration:
    """The calibration file of ``config``, else the sim's own (or an ``mcap:`` recording's attached
    one); checked against the cameras' size."""
    size = (config.cameras.width, config.cameras.height)
    if config.calibration:
        calibration = load_calibration(config.calibration)
    elif sim is not None:
        calibration = sim.calibration()
    elif (recorded := _recorded(config, "calibration")) is not None:
        calibration = recorded
    else:
        raise ConfigError(
            "calibration: a calibration file is needed for camera and file: sources "
            "(`ranging calibrate stereo`), e.g. --set calibration=/var/lib/ranging/rig.yaml"
        )
    if tuple(calibration.image_size) != size:
        raise CalibrationError(
            f"{config.calibration or 'the sim calibration'} is for "
            f"{calibration.image_size[0]}x{calibration.image_size[1]} images, "
            f"cameras are {size[0]}x{size[1]}"
        )
    return calibration


def _recorded(config, what: str):
    """An ``mcap:`` recording's attached calibration (parsed) or table (name, bytes); None without."""
    if not config.cameras.left.startswith("mcap:"):
        return None
    # imported here: reading a recording's attachments opens no device, and the other sources
    # assemble without any service.io module
    from service.io.cameras import mcap

    return (mcap.recorded_calibration if what == "calibration" else mcap.recorded_table)(config.cameras)


def load_floor_table(config, sim=None):
    """The floor table file of ``config``, else the sim's or an ``mcap:`` recording's attached one
    (None: none, or the sim's cannot be built)."""
    if config.table:
        return load_table(config.table, image_size=(config.cameras.width, config.cameras.height))
    if (recorded := _recorded(config, "table")) is not None:
        name, data = recorded
        return table_from_bytes(data, source=name, image_size=(config.cameras.width, config.cameras.height))
    if sim is not None:
        try:
            return sim_table(sim)
        except CalibrationError as exc:  # the demo runs on, stereo only
            log.warning("no floor table for the sim (%s): stereo distances only", exc)
    return None


def floor_geometry(table, rect: Rectification, sim=None, *, mount=None) -> tuple[RigGeometry | None, str | None]:
    """The left rectified camera's pose over the floor: fitted to the table, else a known mount,
    else the sim's own pose.

    Parameters
    ----------
    table : FloorTable or None
        The floor table; its distances fix the camera's height, pitch and roll.
    rect : Rectification
        The rectified rig (focal length, principal point, baseline, the left rotation).
    sim : SimRig, optional
        The simulated rig: its pose when there is no table.
    mount : service.core.config.RigConfig, optional
        A known mount (``height_m`` > 0): the pose when there is no table.

    Returns
    -------
    (RigGeometry or None, str or None)
        The pose and where it came from (``table``, ``mount``, ``sim``); (None, None) without any
        (the processor then estimates the floor from the pairs). A table fit worse than 5 % rms is
        logged as a warning (floor coordinates are then approximate).
    """
    if table is not None:
        geometry, rms = fusion.geometry_from_table(
            table,
            focal_px=rect.focal_px,
            cx=rect.cx,
            cy=rect.cy,
            baseline_cm=rect.baseline_cm,
            rect_rotation=None if rect.identity else rect.R1,
        )
        log.info(
            "floor from the table: camera %.1f cm high, pitch %.2f°, roll %.2f° (rms %.2f %%)",
            geometry.height_cm,
            geometry.pitch_deg,
            geometry.roll_deg,
            100 * rms,
        )
        if rms > 0.05:
            log.warning(
                "the table does not fit a flat floor seen by this calibration (rms %.1f %%): "
                "floor coordinates are approximate",
                100 * rms,
            )
        if mount is not None and mount.height_m > 0:
            log.warning("[rig] height_m / pitch_deg / roll_deg ignored: the floor table gives the floor")
        return geometry, "table"
    if mount is not None and mount.height_m > 0:
        geometry = RigGeometry.from_rectification(
            rect, height_cm=100.0 * mount.height_m, pitch_deg=mount.pitch_deg, roll_deg=mount.roll_deg
        )
        log.info(
            "floor from the known mount ([rig]): camera %.1f cm high, pitch %.2f°, roll %.2f°",
            geometry.height_cm,
            geometry.pitch_deg,
            geometry.roll_deg,
        )
        return geometry, "mount"
    pose = getattr(sim, "pose", None) if sim is not None else None
    if pose:  # the sim knows its own pose
        geometry = RigGeometry.from_rectification(
            rect,
            height_cm=pose["camera_height_cm"],
            pitch_deg=pose["pitch_deg"],
            roll_deg=pose.get("roll_deg", 0.0),
        )
        return geometry, "sim"
    log.info("no floor table nor known mount ([rig] height_m): the floor is estimated from the pairs")
    return None, None


def detector_classes(colours, sim=None, *, recorded_ball_radius_cm: float | None = None) -> tuple[ColourClass, ...]:
    """The configured colour classes; with a sim (or a replayed recording of one), its balls' radius for
    the ball classes."""
    classes = classes_from_config(colours)
    radius = float(sim.radius_cm) if sim is not None else recorded_ball_radius_cm
    if radius is not None:  # the sim knows its balls' size
        classes = tuple(dataclasses.replace(c, radius_cm=radius) if c.kind == "ball" else c for c in classes)
    return classes


def sim_ball_radius(config, sim=None) -> float | None:
    """The sim's ball radius (cm): the sim's own, or an ``mcap:`` recording of the sim's; None otherwise."""
    if sim is not None:
        return float(sim.radius_cm)
    if not config.cameras.left.startswith("mcap:"):
        return None
    from service.io.cameras import mcap  # as in _recorded: reading the recording opens no device

    return mcap.recorded_sim_ball_radius(config.cameras)


def stereo_search_range(stereo_config, rect, width: int) -> int:
    """Disparities the daemon searches.

    ``stereo.max_disparity`` when set, else what reaches ``stereo.min_range_m`` with this
    calibration (`service.fusion.depth.search_range_px`). Logged, with a warning when the image is
    too narrow for it: nearer objects are then reported too close from a larger distance.

    Parameters
    ----------
    stereo_config : service.core.config.StereoConfig
    rect : Rectification
        The rectified rig (focal length, px; baseline, cm).
    width : int
        Image width, px (the search stays below it).

    Returns
    -------
    int
        The search range, px.
    """
    if stereo_config.max_disparity:
        max_disparity = int(min(stereo_config.max_disparity, width - 1))
    else:
        max_disparity = depth.search_range_px(
            focal_px=rect.focal_px,
            baseline_cm=rect.baseline_cm,
            min_range_cm=100.0 * stereo_config.min_range_m,
            width=width,
        )
    nearest_m = depth.nearest_measurable_cm(max_disparity, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm) / 100.0
    log.info(
        "stereo search: %d disparities, nearest distance measured %.2f m; nearer is reported too close",
        max_disparity,
        nearest_m,
    )
    if nearest_m > stereo_config.min_range_m * 1.01:
        log.warning(
            "stereo.min_range_m = %.2f m is out of reach of this rig at %d px wide (f·B = %.0f px·cm): "
            "objects nearer than %.2f m are reported too close",
            stereo_config.min_range_m,
            width,
            rect.focal_px * rect.baseline_cm,
            nearest_m,
        )
    return max_disparity


def processor_settings(config, max_disparity: int) -> ProcessorSettings:
    """The processor's settings of ``config`` with the search range ``max_disparity``."""
    cfg = config
    return ProcessorSettings(
        method=cfg.stereo.method,
        max_disparity=max_disparity,
        window=cfg.stereo.window,
        stereo_options={"cost": cfg.stereo.cost} if cfg.stereo.method in CBMA_METHODS else None,
        row_check_frames=cfg.stereo.row_check_frames,
        row_compensation=cfg.stereo.row_compensation,
        temporal=cfg.stereo.temporal,
        obstacles=cfg.detect.obstacles.enabled,
        obstacle_max_distance_cm=100.0 * cfg.detect.obstacles.max_distance_m,
        obstacle_min_area_px=cfg.detect.obstacles.min_area_px,
        obstacle_min_height_m=cfg.detect.obstacles.min_height_m,
        obstacle_max_height_m=cfg.detect.obstacles.max_height_m,
        sector_count=cfg.sectors.count,
        sector_max_distance_cm=100.0 * cfg.sectors.max_distance_m,
        floor_moved_height_cm=100.0 * cfg.rig.moved_height_m,
        floor_moved_angle_deg=cfg.rig.moved_angle_deg,
        motion=MotionSettings.from_config(cfg.motion),
        markers=_marker_settings(cfg.detect.markers),
        colour_scan_every=cfg.detect.colour_scan_every,
        colour_chroma=cfg.detect.colour_chroma,
    )


def _marker_settings(m) -> dict | None:
    """`FrameProcessor`'s ``markers`` of ``[detect.markers]`` (None: off)."""
    if not m.enabled:
        return None
    return {
        "dictionary": m.dictionary,
        "size_cm": m.size_cm,
        "sizes_cm": {s.id: s.size_cm for s in m.sizes},
        "scan_every": m.scan_every,
    }
