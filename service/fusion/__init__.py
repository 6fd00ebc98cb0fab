"""Distances from disparity: z = f·B/d, the search range, a region's depth (``service.fusion.depth``).

The public names, imported on first use."""

from __future__ import annotations

from typing import TYPE_CHECKING

import service  # the package root: its lazy_face (no stage of its own)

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


__getattr__, __dir__ = service.lazy_face(globals(), _PUBLIC)
