"""Containers handed from stage to stage. The capture timestamp travels with the data."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class StereoPair:
    """Two views taken together.

    ``stamp_ns``: capture time, UNIX ns (the left view's); ``mono_ns``: the same instant on
    ``time.monotonic_ns()`` (latency and serial ``t_ms``); ``frame``: index at the source;
    ``skew_ns``: signed, the right view's capture time minus the left's (``right_ns - left_ns``;
    positive: the right view was taken later); ``left_ns`` / ``right_ns``: each view's own capture
    time, UNIX ns (None: not known apart, both at ``stamp_ns``); ``truth``: the scene's true
    objects (sim only);
    ``encoded``: the two views as the source delivered them (JPEG bytes) when it had them, so a
    recording keeps exactly what the pipeline saw instead of encoding the pixels again;
    ``grey``: the two views' luma as delivered (a YUYV camera's Y plane, H×W uint8) when the
    source had it, so the matcher's grey views need no colour conversion; ``yuyv``: the two
    views as a YUYV camera delivered them (H×W×2 uint8: Y, then U or V by pixel pair) when the
    source had them, so colour can be converted again where it is read (chroma interpolated:
    `service.daemon.colour_inputs`).
    """

    left: np.ndarray
    right: np.ndarray
    stamp_ns: int
    mono_ns: int
    frame: int
    skew_ns: int = 0
    left_ns: int | None = None
    right_ns: int | None = None
    truth: tuple["TruthObject", ...] | None = None
    encoded: tuple[bytes, bytes] | None = field(default=None, repr=False, compare=False)
    grey: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)
    yuyv: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class TruthObject:
    """A simulated object's exact geometry (world frame, cm; see ARCHITECTURE.md)."""

    id: int
    label: str
    distance_m: float  # ground distance from the foot point of the left camera
    x_cm: float
    y_cm: float
    radius_cm: float


@dataclass(frozen=True)
class Detection:
    """An object found in the left rectified image (pixels)."""

    label: str
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (x1, y1 exclusive)
    u: float  # image point the distance refers to (ball: centre column)
    v: float
    contact_v: float  # row of the floor contact point (ball: bottom of the blob)
    mask: np.ndarray | None = field(default=None, repr=False)  # bool, bbox-sized, optional
    score: float = 1.0


@dataclass(frozen=True)
class ObjectEstimate:
    """One object as published (metres, radians; see the objects message)."""

    id: int
    label: str
    distance_m: float
    bearing_rad: float
    forward_m: float
    lateral_m: float
    u: float
    v: float
    confidence: float
    source: str  # "stereo", "table" or "fused"
    range_m: float | None = None
    stereo_m: float | None = None
    table_m: float | None = None
    too_close: bool = False  # nearer than the matcher's search range: distance_m is an upper bound
    motion_flagged: bool = False  # the rig's motion over the pair's skew was not known: distance unsure


@dataclass(frozen=True)
class MarkerEstimate(ObjectEstimate):
    """A fiducial marker as published (label ``marker``): ``range_m`` to its centre; ``yaw_rad``
    its face's turn (0: facing the robot squarely, positive clockwise seen from above, as
    bearings); ``stereo_m`` / ``size_range_m`` the two ranges (None: not measured); ``agree``
    whether they agree (None: only one); ``source`` "stereo", "size" or "both"; ``height_m`` its
    centre above the floor (None: no floor known); ``side_m`` its printed side (None: unknown)."""

    marker_id: int = 0
    yaw_rad: float = 0.0
    size_range_m: float | None = None
    agree: bool | None = None
    height_m: float | None = None
    side_m: float | None = None
