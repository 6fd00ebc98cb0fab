"""Atomic file writes: temp file in the same folder, fsync, rename. A killed writer leaves the old file.

:func:`check_writable` tells early (before a long calibration or table build) whether an output
file can be written where it is asked for, with one message naming the folder.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["NotWritableError", "atomic_write_bytes", "atomic_write_text", "check_writable"]


class NotWritableError(OSError):
    """An output that cannot be written where asked (an OSError: the CLI prints one line, exit 2)."""

    def __init__(self, message: str, errno_: int | None = None):
        super().__init__(message)
        self.errno = errno_

    def __str__(self) -> str:
        return str(self.args[0])


def _exists(path: Path) -> bool:
    """Whether ``path`` can be seen to exist (False too when a folder above it is not searchable)."""
    try:
        os.stat(path)
        return True
    except OSError:
        return False


def _nearest_existing(folder: Path) -> Path:
    folder = folder.absolute()
    while not _exists(folder) and folder != folder.parent:
        folder = folder.parent
    return folder


def _not_writable(folder: Path, name: str, exc: OSError) -> NotWritableError:
    reason = exc.strerror or str(exc)
    return NotWritableError(
        f"{folder}: cannot write {name} in this folder ({reason}); choose a folder you can write, "
        f"e.g. --out ~/ranging/{name}",
        exc.errno,
    )


def check_writable(path: str | os.PathLike, *, is_dir: bool = False) -> Path:
    """Raise :class:`NotWritableError` (one line naming the folder) unless ``path`` can be written.

    ``path`` is an output file (``is_dir``: an output folder). Its folder, or the nearest one that
    exists when folders are to be created, must be a folder in which a file can be created: this
    is tried for real (a temporary file, removed at once), so permissions, read-only file systems
    and pseudo file systems all count. Returns ``path`` as a Path. Call it before the work.
    """
    path = Path(path).expanduser()
    name = path.name or str(path)
    target = path if is_dir else path.parent
    try:
        here, folder_here = path.exists(), path.is_dir()
    except PermissionError as exc:  # a folder above it is not searchable
        raise _not_writable(_nearest_existing(target), name, exc) from None
    if folder_here and not is_dir:
        raise NotWritableError(f"{path}: is a folder; give a file name, e.g. --out {path / 'out'}")
    if here and is_dir and not folder_here:
        raise NotWritableError(f"{path}: exists and is not a folder")
    folder = _nearest_existing(target)
    if not folder.is_dir():
        raise NotWritableError(f"{folder}: is a file, not a folder; {name} cannot be written under it")
    try:
        fd, probe = tempfile.mkstemp(prefix=".ranging-write-check.", dir=folder)
    except OSError as exc:
        raise _not_writable(folder, name, exc) from None
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError:
        pass
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (the previous file stays intact until the rename)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:  # name the folder, not a temporary file
        raise _not_writable(_nearest_existing(path.parent), path.name, exc) from None
    try:
        # mkstemp makes the file 0600: give it the mode a plain open() would (the existing file's,
        # else 0666 less the umask), so a table written by one user stays readable by the service.
        try:
            mode = os.stat(path).st_mode & 0o7777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))
