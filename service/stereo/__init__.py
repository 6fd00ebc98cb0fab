"""The matcher (CBMA and the OpenCV baselines): ``disparity(left, right, *, method=...)`` and its stages.

The public names, imported on first use (importing ``service.stereo`` loads no kernel)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import service  # the package root: its lazy_face (no stage of its own)

if TYPE_CHECKING:
    from service.stereo.matcher import METHODS, CbmaResult, cbma_stages, disparity, validate_pair, warm_up

_PUBLIC = {
    "disparity": "matcher",
    "cbma_stages": "matcher",
    "CbmaResult": "matcher",
    "METHODS": "matcher",
    "warm_up": "matcher",
    "validate_pair": "matcher",
}
# the keys of _PUBLIC (a literal list, so that linters and IDEs read it)
__all__ = ["CbmaResult", "METHODS", "cbma_stages", "disparity", "validate_pair", "warm_up"]


__getattr__, __dir__ = service.lazy_face(globals(), _PUBLIC)
