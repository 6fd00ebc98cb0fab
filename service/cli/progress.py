"""The status line of the long-running set-up steps (chessboard detection, live capture, samples)."""

from __future__ import annotations

import sys


class Progress:
    """One status line on stderr: rewritten in place on a terminal, else a line every ``every``
    updates (0: only the forced ones). The CLI's one progress line (set-up steps, ``evaluate``)."""

    def __init__(self, stream=None, *, every: int = 5) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = every
        self._n = 0
        self._open = False

    def update(self, text: str, *, force: bool = False) -> None:
        self._n += 1
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self._open = True
        elif force or (self.every and self._n % self.every == 0):
            self.stream.write(text + "\n")
        self.stream.flush()

    def line(self, text: str) -> None:
        """A line of its own (ends the status line first)."""
        if self._open:
            self.stream.write("\n")
            self._open = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def done(self, *, clear: bool = False) -> None:
        """Ends the status line: kept on its own line, or wiped (``clear``) on a terminal."""
        if self._open:
            self.stream.write("\r\x1b[K" if clear else "\n")
            self._open = False
        self.stream.flush()
