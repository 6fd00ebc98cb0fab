"""Distances from disparity: z = f·B/d, the search range, a region's depth (``service.fusion.depth``).

The public names, imported on first use."""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from service.fusion.depth import (
        RoiMeasurement,
        depth_from_disparity,
        measure_roi,
        nearest_measurable_cm,
        parse_roi,
        search_range_px,
    )

_PUBLIC = {
    "depth_from_disparity": "depth",
    "search_range_px": "depth",
    "nearest_measurable_cm": "depth",
    "measure_roi": "depth",
    "RoiMeasurement": "depth",
    "parse_roi": "depth",
}
# the keys of _PUBLIC (a literal list, so that linters and IDEs read it)
__all__ = [
    "RoiMeasurement",
    "depth_from_disparity",
    "measure_roi",
    "nearest_measurable_cm",
    "parse_roi",
    "search_range_px",
]


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
