"""Colour classes: what the colour detector looks for, and the pixels of an image in a class.

A class is a label, one or more HSV boxes (OpenCV's HSV: H 0–179, S and V 0–255; a box whose hue
low end is above its high end wraps around red, e.g. ``(170, 10)``), a minimum blob area and a
kind (``ball``, ``post``, ``blob``: see `service.detect.colour`). The service's configuration
names them in ``[[detect.colours]]`` (`service.core.config.ColourConfig`); `classes_from_config`
turns those entries into the detector's classes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable

import cv2
import numpy as np

if TYPE_CHECKING:
    from service.core.config import ColourConfig

KINDS = ("ball", "post", "blob")


@dataclass(frozen=True)
class ColourClass:
    """A colour class to detect (see the module docstring of `service.detect.colour`).

    ``hsv_ranges``: tuple of ``((h_lo, s_lo, v_lo), (h_hi, s_hi, v_hi))``; ``min_area_px``: blobs
    smaller than this (pixels) are ignored; ``radius_cm``: a ball's known radius (None: estimate it
    from stereo); ``class_id``: the serial link's class number; ``on_floor``: whether its contact
    point rests on the floor (the table applies).
    """

    label: str
    hsv_ranges: tuple
    min_area_px: int = 12
    kind: str = "ball"
    class_id: int = 1
    radius_cm: float | None = None
    on_floor: bool = True
    max_count: int = 4

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or not self.label:
            raise ValueError(f"colour class label must be a non-empty string, got {self.label!r}")
        if self.kind not in KINDS:
            raise ValueError(f"colour class {self.label!r}: kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        ranges = tuple(self.hsv_ranges)
        if not ranges:
            raise ValueError(f"colour class {self.label!r}: needs at least one HSV range")
        checked = []
        for box in ranges:
            try:
                lo, hi = (tuple(int(x) for x in corner) for corner in box)
            except (TypeError, ValueError):
                raise ValueError(
                    f"colour class {self.label!r}: an HSV range must be ((h,s,v), (h,s,v)), got {box!r}"
                ) from None
            if len(lo) != 3 or len(hi) != 3:
                raise ValueError(f"colour class {self.label!r}: an HSV range must be ((h,s,v), (h,s,v)), got {box!r}")
            for name, a, b, top in (("H", lo[0], hi[0], 179), ("S", lo[1], hi[1], 255), ("V", lo[2], hi[2], 255)):
                if not (0 <= a <= top and 0 <= b <= top):
                    raise ValueError(f"colour class {self.label!r}: {name} must be within 0..{top}, got {a}..{b}")
            if lo[1] > hi[1] or lo[2] > hi[2]:
                raise ValueError(f"colour class {self.label!r}: S and V ranges must be low ≤ high, got {box!r}")
            checked.append((lo, hi))
        object.__setattr__(self, "hsv_ranges", tuple(checked))
        if not isinstance(self.min_area_px, (int, np.integer)) or self.min_area_px < 1:
            raise ValueError(
                f"colour class {self.label!r}: min_area_px must be a positive integer, got {self.min_area_px!r}"
            )
        if self.radius_cm is not None and not (float(self.radius_cm) > 0):
            raise ValueError(f"colour class {self.label!r}: radius_cm must be positive, got {self.radius_cm!r}")
        if not isinstance(self.max_count, (int, np.integer)) or self.max_count < 1:
            raise ValueError(
                f"colour class {self.label!r}: max_count must be a positive integer, got {self.max_count!r}"
            )


def classes_from_config(colours: Iterable[ColourConfig]) -> tuple[ColourClass, ...]:
    """The detector's classes of the configuration's ``[[detect.colours]]`` entries.

    Each entry's one HSV box (``hsv_low``, ``hsv_high``) becomes the class's range; class ids
    (the serial link's class numbers) are 1, 2, … in the configuration's order; a radius of 0
    (unknown) becomes None, so the ball's radius is estimated from stereo.
    """
    return tuple(
        ColourClass(
            label=c.label,
            hsv_ranges=((tuple(c.hsv_low), tuple(c.hsv_high)),),
            min_area_px=int(c.min_area_px),
            kind=c.kind,
            class_id=index + 1,
            radius_cm=float(c.radius_cm) if c.radius_cm and c.radius_cm > 0 else None,
        )
        for index, c in enumerate(colours)
    )


# The RoboCup classic: an orange ball. Hue 4–24 of 180 covers orange under warm and cool light;
# S ≥ 140 keeps skin, wood and beige floors out (an oak floor is orange at S ≈ 110); V ≥ 50 keeps
# the shaded underside of the ball.
ORANGE_BALL = ColourClass(
    label="ball", hsv_ranges=(((4, 140, 50), (24, 255, 255)),), kind="ball", class_id=1, min_area_px=12
)
DEFAULT_CLASSES = (ORANGE_BALL,)
# An orange (BGR) inside ORANGE_BALL's ranges (hue ≈ 14, S ≈ 234, V = 235): the discs of `colour.warm_kernels`.
ORANGE_BGR = (20, 120, 235)


def colour_mask(hsv: np.ndarray, colour_class: ColourClass) -> np.ndarray:
    """uint8 mask (255 inside) of the pixels of ``hsv`` (H×W×3, OpenCV HSV) in the class's ranges."""
    mask = None
    for a, b in _range_parts(colour_class.hsv_ranges):
        m = cv2.inRange(hsv, a, b)
        mask = m if mask is None else cv2.bitwise_or(mask, m)
    return mask


_PARTS: dict = {}  # per HSV ranges (and kind of bounds): what `_range_parts` and `range_bounds` made


def _cached(key, build):
    """``build()``, kept in `_PARTS` under ``key`` (made every call when the key is unhashable)."""
    try:
        value = _PARTS.get(key)
    except TypeError:  # unhashable (not a ColourClass's normalised tuples)
        return build()
    if value is None:
        if len(_PARTS) > 256:
            _PARTS.clear()
        value = _PARTS[key] = build()
    return value


def _range_parts(ranges) -> list:
    """``inRange`` bounds (uint8 arrays) of the HSV boxes ``ranges``, a hue wrap (179 → 0) split in
    two; made once per ranges (not twice a box on every call)."""

    def build() -> list:
        parts = []
        for lo, hi in ranges:
            pairs = [(lo, hi)] if lo[0] <= hi[0] else [(lo, (179, hi[1], hi[2])), ((0, lo[1], lo[2]), hi)]
            parts += [(np.array(a, np.uint8), np.array(b, np.uint8)) for a, b in pairs]
        return parts

    return _cached(ranges, build)


def range_bounds(colour_class: ColourClass) -> tuple[np.ndarray, np.ndarray]:
    """The class's `_range_parts` as two K×3 uint8 arrays (lows, highs): the compiled mask's
    (`service.detect.mask_kernels.class_mask_crop`) bounds, made once per ranges."""
    ranges = colour_class.hsv_ranges

    def build() -> tuple[np.ndarray, np.ndarray]:
        parts = _range_parts(ranges)
        lows = np.array([a for a, _ in parts], np.uint8).reshape(-1, 3)
        return lows, np.array([b for _, b in parts], np.uint8).reshape(-1, 3)

    return _cached(("bounds", ranges), build)
