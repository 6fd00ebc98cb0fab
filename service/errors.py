"""The error family raised at the edges; the CLI and the daemon catch `RangingError` once."""


class RangingError(Exception):
    """Base of every error the service reports to a user (one clear message, no traceback)."""


class ConfigError(RangingError):
    """A bad configuration file or ``--set`` value."""


class CalibrationError(RangingError):
    """A missing, corrupt or mismatched calibration or table file."""


class CameraError(RangingError):
    """A camera or frame source that cannot be opened or read."""


class LinkError(RangingError):
    """A serial link that cannot be opened or written."""
