"""What every frame source shares: the `PairSource` protocol and the scheme modules' contract.

A scheme module (``service/io/cameras/<scheme>.py``, found by the URL's scheme) defines
``URL_FORM`` (how its URL looks, for messages) and
``open_source(config, *, sim=None, sim_config=None) -> PairSource``.
"""

from __future__ import annotations

from typing import Protocol

from service.core.model import StereoPair
from service.sim.pacing import DEFAULT_FPS, Pacer, check_timeout

__all__ = ["DEFAULT_FPS", "Pacer", "PairSource", "check_timeout", "strip_scheme"]


class PairSource(Protocol):
    def read(self, timeout_s: float) -> StereoPair | None: ...  # None: nothing within timeout
    def status(self) -> dict: ...  # {"state": "ok"|"degraded"|"ended"|"closed", "detail": str, ...}
    def close(self) -> None: ...


def strip_scheme(url: str, scheme: str) -> str:
    """``url`` without its leading ``scheme:``."""
    return url[len(scheme) + 1 :]
