"""The serial link's own error (firmware_link imports nothing from service).

`LinkError` is an `OSError`, as pyserial's ``SerialException`` is: a port that cannot be opened
or written is an I/O failure. `service.core.errors` re-exports this same class, and the CLI's
``except (ValueError, OSError)`` prints it as one line with exit code 2, as it does a `RangingError`.
"""

from __future__ import annotations


class LinkError(OSError):
    """A serial link that cannot be opened or written (e.g. a malformed port URL)."""
