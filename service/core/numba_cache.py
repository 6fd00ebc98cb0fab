"""Make numba's on-disk cache follow the kernels a cached kernel calls from other modules.

numba's index of a ``njit(cache=True)`` function stamps only the source file that defines it;
a kernel that calls (compiles in) kernels of another module keeps running their OLD code from its
cache after that other module is edited. :func:`follow`, called at the top of such a kernels
module (after importing its dependencies, before its compiled definitions), hashes the sources of
the modules it depends on (and of theirs, when they follow too) and compares the hash with a stamp
kept beside numba's cache files of the module; when they differ (or no stamp is there) it removes
the module's cached index and data files (``<module>.*.nbi`` / ``.nbc``), so numba compiles afresh,
and writes the new stamp atomically. The directories are numba's own (numba/core/caching.py
locators): ``$NUMBA_CACHE_DIR/<parent>_<sha1 of the folder>`` when set, the ``__pycache__``
beside the file, the user-wide cache folder. It never fails an import: an unreadable source or
a read-only folder is logged at debug level and left alone.

Cost at import: the read and SHA-256 of a few small files, ~0.1-0.2 ms a module. The stamp is
the content, so any edit of a dependency (a comment too) recompiles the module once, as numba does
for the module's own file. Not covered: a process that imported the OLD dependency and compiles a
new signature after a newer process re-stamped the folder writes old code under the new stamp
(numba's own index has the same blind spot for its file); the daemon compiles at its warm-up.
"""

from __future__ import annotations

import glob
import hashlib
import importlib.util
import logging
import os
import sys

__all__ = ["cache_dirs", "follow", "STAMP_SUFFIX"]

_log = logging.getLogger(__name__)

#: The stamp beside numba's files: ``<module>.deps-stamp`` (matches none of numba's names).
STAMP_SUFFIX = ".deps-stamp"

# Source file of each module that called follow() -> the source files it depends on (transitive).
_FOLLOWED: dict[str, tuple[str, ...]] = {}


def _source_file(name: str) -> str | None:
    """The source file of module ``name`` (without importing it when it is not imported yet)."""
    module = sys.modules.get(name)
    path = getattr(module, "__file__", None)
    if path is None:
        spec = importlib.util.find_spec(name)
        path = spec.origin if spec is not None else None
    return os.path.abspath(path) if path else None


def cache_dirs(py_file: str) -> list[str]:
    """The folders numba may cache the functions of ``py_file`` in, in numba's order of choice."""
    from numba.core import config
    from numba.core.caching import _CacheLocator

    subpath = _CacheLocator.get_suitable_cache_subpath(py_file)
    dirs = []
    if config.CACHE_DIR:
        dirs.append(os.path.join(config.CACHE_DIR, subpath))
    dirs.append(os.path.join(os.path.dirname(os.path.abspath(py_file)), "__pycache__"))
    try:
        from numba.misc.appdirs import AppDirs

        dirs.append(os.path.join(AppDirs(appname="numba", appauthor=False).user_cache_dir, subpath))
    except Exception:  # noqa: BLE001 - the user-wide folder is the last resort; never fail an import
        _log.debug("numba_cache: no user-wide cache folder")
    return dirs


def _stamp(files: tuple[str, ...]) -> str:
    digest = hashlib.sha256()
    for path in files:
        with open(path, "rb") as handle:
            data = handle.read()
        digest.update(os.path.basename(path).encode())
        digest.update(len(data).to_bytes(8, "little"))
        digest.update(data)
    return digest.hexdigest()


def _check_dir(folder: str, modname: str, stamp: str, create: bool) -> None:
    from service.core.fileio import atomic_write_text

    stamp_path = os.path.join(folder, modname + STAMP_SUFFIX)
    try:
        with open(stamp_path, encoding="utf-8") as handle:
            if handle.read().strip() == stamp:
                return
    except OSError:
        pass
    if not os.path.isdir(folder):
        if not create:
            return
        os.makedirs(folder, exist_ok=True)  # numba makes it too, when it saves
    pattern = glob.escape(os.path.join(folder, modname)) + ".*.nb"
    stale = glob.glob(pattern + "i") + glob.glob(pattern + "c")
    for path in stale:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
    atomic_write_text(stamp_path, stamp + "\n")
    if stale:
        _log.debug("numba_cache: %s: dependencies changed, %d cached files removed", modname, len(stale))


def follow(py_file: str, dependencies: tuple[str, ...] | list[str]) -> None:
    """Drop numba's cache of module ``py_file`` when the sources of ``dependencies`` changed.

    ``dependencies`` are module names (``"service.stereo.kernels"``) whose compiled functions the
    module's kernels call; those that follow() in turn bring their own dependencies in.
    """
    try:
        py_file = os.path.abspath(py_file)
        files: list[str] = []
        for name in dependencies:
            path = _source_file(name)
            if path is None:
                raise OSError(f"no source file for {name}")
            for dep in (path, *_FOLLOWED.get(path, ())):
                if dep not in files and dep != py_file:
                    files.append(dep)
        deps = tuple(files)
        _FOLLOWED[py_file] = deps
        stamp = _stamp(deps)
        modname = os.path.splitext(os.path.basename(py_file))[0]
        for index, folder in enumerate(cache_dirs(py_file)):
            try:
                _check_dir(folder, modname, stamp, create=index == 0)
            except OSError as exc:  # a read-only install: numba falls back or does not cache
                _log.debug("numba_cache: %s: %s left alone (%s)", modname, folder, exc)
    except Exception as exc:  # noqa: BLE001 - never fail the import of a kernels module
        _log.debug("numba_cache: %s not checked (%s)", py_file, exc)
