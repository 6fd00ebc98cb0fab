"""The ``--count`` / ``--seconds`` limits of the recording and listening commands (`service.cli.tools`,
`service.cli.record_mcap`)."""

from __future__ import annotations

import math


def check_limits(count: int | None, seconds: float | None) -> None:
    """`ValueError` naming the option when ``--count`` < 1 or ``--seconds`` is not a positive number."""
    if count is not None and count < 1:
        raise ValueError(f"--count must be >= 1, got {count}")
    if seconds is not None and not (seconds > 0 and math.isfinite(seconds)):
        raise ValueError(f"--seconds must be > 0, got {seconds}")
