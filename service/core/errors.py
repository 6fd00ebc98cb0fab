"""The error family raised at the edges; the CLI and the daemon catch `RangingError` once.

`LinkError` is the serial link's own error, defined in `firmware_link.errors` (firmware_link
imports nothing from service) and re-exported here: an `OSError`, not a `RangingError`; the CLI
reports both the same way (one line, exit code 2).
"""

from __future__ import annotations

from firmware_link.errors import LinkError

__all__ = ["RangingError", "ConfigError", "CalibrationError", "CameraError", "LinkError"]


class RangingError(Exception):
    """Base of every error the service reports to a user (one clear message, no traceback)."""


class ConfigError(RangingError):
    """A bad configuration file or ``--set`` value."""


class CalibrationError(RangingError):
    """A missing, corrupt or mismatched calibration or table file."""


class CameraError(RangingError):
    """A camera or frame source that cannot be opened or read."""
