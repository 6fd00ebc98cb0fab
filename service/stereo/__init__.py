"""The matcher (CBMA and the OpenCV baselines): ``disparity(left, right, *, method=...)`` and its stages.

The public names, imported on first use (importing ``service.stereo`` loads no kernel)."""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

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


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
