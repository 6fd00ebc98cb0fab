"""On-disk store of the simulated rig's rendered images (the demo's start-up time and CPU).

`BackgroundCache` keeps named arrays in ``.npz`` files named by a hash of a key and of the
renderer's and the sim's source code (a changed renderer never reuses old images): the static
backgrounds (`service.sim.rig.SimRig`) and the rendered loop (`service.sim.source.SimSource`).
`StoredBytes` reads a large stored byte array piecewise with ``os.pread`` instead of loading
it: the kernel's page cache holds it, not the process (RSS).
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import struct
import threading
import zipfile
from pathlib import Path

import numpy as np

from service.core.fileio import atomic_write_bytes

log = logging.getLogger(__name__)


class BackgroundCache:
    """The sim's rendered images on disk (``SimRig(background_store=...)``): one ``.npz`` per key
    and prefix (``sim_background``: the static backgrounds; ``sim_loop``: `SimSource`'s loop),
    named by a hash of the key and of the renderer's and the sim's source code (a changed
    renderer never reuses old images). Unreadable files are re-rendered; write failures are
    logged (the demo runs on)."""

    def __init__(self, directory) -> None:
        self.directory = Path(directory)

    def _path(self, key: str, prefix: str = "sim_background"):
        from service.sim import degrade, lanes, render, scene_renderer, textures
        from service.sim import rig as sim

        digest = hashlib.sha256(key.encode())
        for module in (textures, render, scene_renderer, degrade, lanes, sim):
            with open(module.__file__, "rb") as handle:
                digest.update(handle.read())
        return self.directory / f"{prefix}_{digest.hexdigest()[:16]}.npz"

    def load(self, key: str):
        """``[left, right]`` or None."""
        data = self.load_arrays(key)
        if data is None or not {"left", "right"} <= set(data):
            return None
        return [data["left"], data["right"]]

    def save(self, key: str, images) -> None:
        """Store ``[left, right]`` (atomically)."""
        self.save_arrays(key, {"left": images[0], "right": images[1]})

    def load_arrays(self, key: str, *, prefix: str = "sim_background", names=None) -> dict | None:
        """The named arrays stored under ``key`` (``names``: only those), or None (missing or
        unreadable: logged)."""
        path = self._path(key, prefix)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                return {name: data[name] for name in data.files if names is None or name in names}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            log.warning("cached sim data %s unusable (%s): rendering", path, exc)
            return None

    def open_bytes(self, key: str, name: str, *, prefix: str = "sim_background") -> "StoredBytes | None":
        """The 1-D uint8 array ``name`` stored under ``key``, read on demand from the file
        (`StoredBytes`: the page cache holds it, not this process), or None (missing, unreadable
        or not stored plainly: logged)."""
        path = self._path(key, prefix)
        if not path.exists():
            return None
        try:
            return StoredBytes(path, name)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            log.warning("cached sim data %s unusable (%s): rendering", path, exc)
            return None

    def save_arrays(self, key: str, arrays: dict, *, prefix: str = "sim_background") -> None:
        """Store named arrays under ``key`` (atomically; a failure is logged, not raised)."""
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        try:
            atomic_write_bytes(self._path(key, prefix), buf.getvalue())
        except OSError as exc:
            log.warning("cannot cache sim data in %s: %s", self.directory, exc)


class StoredBytes:
    """A 1-D uint8 array inside an uncompressed ``.npz``, read piecewise (``os.pread``).

    Raises ValueError when the member is compressed or not a 1-D uint8 array. The file stays
    open until `close`; replacing the file (an atomic rename) does not disturb a reader.
    """

    def __init__(self, path, name: str) -> None:
        self.path = Path(path)
        with zipfile.ZipFile(self.path) as archive:
            info = archive.getinfo(f"{name}.npy")
            if info.compress_type != zipfile.ZIP_STORED:
                raise ValueError(f"{name} is compressed in {self.path}")
            with archive.open(info) as member:
                version = np.lib.format.read_magic(member)
                read_header = (
                    np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                )
                shape, _, dtype = read_header(member)
                npy_header = member.tell()
        if dtype != np.uint8 or len(shape) != 1:
            raise ValueError(f"{name} in {self.path} is {dtype} {shape}, not a 1-D uint8 array")
        self._fd = os.open(self.path, os.O_RDONLY)
        try:
            local = os.pread(self._fd, 30, info.header_offset)
            signature, *_, name_len, extra_len = struct.unpack("<4s5H3L2H", local)
            if signature != b"PK\x03\x04":
                raise ValueError(f"{self.path}: no zip entry at {info.header_offset}")
            self._base = info.header_offset + 30 + name_len + extra_len + npy_header
            self.size = int(shape[0])
            if self._base + self.size > os.fstat(self._fd).st_size:
                raise ValueError(f"{self.path} is shorter than its {name} array")
        except BaseException:
            os.close(self._fd)
            raise
        self._lock = threading.Lock()

    def read(self, start: int, stop: int) -> bytes:
        """Bytes ``start:stop`` of the array (OSError when the file cannot be read)."""
        if not 0 <= start <= stop <= self.size:
            raise ValueError(f"range {start}:{stop} outside 0:{self.size}")
        with self._lock:
            if self._fd < 0:
                raise OSError(f"{self.path}: closed")
            data = os.pread(self._fd, stop - start, self._base + start)
        if len(data) != stop - start:
            raise OSError(f"{self.path}: short read at {start}")
        return data

    def read_into(self, start: int, out: np.ndarray) -> None:
        """Bytes ``start:start + out.size`` of the array into ``out`` (1-D uint8, writable: `read`
        without a new buffer); OSError when the file cannot be read."""
        stop = start + out.size
        if not 0 <= start <= stop <= self.size:
            raise ValueError(f"range {start}:{stop} outside 0:{self.size}")
        with self._lock:
            if self._fd < 0:
                raise OSError(f"{self.path}: closed")
            got = os.preadv(self._fd, [out], self._base + start)
        if got != out.size:
            raise OSError(f"{self.path}: short read at {start}")

    def close(self) -> None:
        """Close the file (reads raise OSError afterwards)."""
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1
