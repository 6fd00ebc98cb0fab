"""Rendered test scenes kept between runs: the inner loop ray-casts a scene once, not at every run.

`render` is `service.sim.render.render` and `cached` any other scene-making function; each result
is stored in ``.pytest_cache/ranging-scenes/`` (the checkout's pytest cache, ignored by git) under
a hash of everything it depends on: the arguments (cameras, primitives and other dataclasses by
their fields, arrays by their bytes), the source of the named project modules and of every project
module they import (read from the files, recursively), the calling file's source, and the numpy,
OpenCV and Python versions. A changed renderer, helper or library gives another name, so nothing
stale is read; the first run renders and stores, later runs read the same bytes back. Writes are
atomic (xdist workers share the folder); an unreadable entry is made again; entries unused for a
week are removed at the end of a run (`prune`). ``RANGING_SCENE_CACHE=off`` renders every scene
(as before this cache); ``RANGING_SCENE_CACHE=DIR`` keeps them in DIR. The renderer's own tests
(tests/unit/sim) do not use it.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import inspect
import os
import pickle
import platform
import sys
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any, Callable, Iterable

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PROJECT = ("service", "calibration_tables", "firmware_link", "bench", "tests")
KEEP_S = 7 * 24 * 3600.0  # `prune`: entries not read for a week go


def folder() -> Path | None:
    """Where the scenes are kept (None: the cache is off)."""
    setting = os.environ.get("RANGING_SCENE_CACHE", "")
    if setting.lower() in ("off", "0", "no", "false"):
        return None
    return Path(setting) if setting else ROOT / ".pytest_cache" / "ranging-scenes"


def render(camera, primitives, **options) -> np.ndarray:
    """`service.sim.render.render(camera, primitives, **options)`, read from the cache when it holds it."""
    from service.sim import render as _render

    make = lambda: _render.render(camera, primitives, **options)  # noqa: E731
    return cached("render", (camera, tuple(primitives), options), make, code=("service.sim.render",))


def scene_renderer(camera, static, **options):
    """`service.sim.scene_renderer.SceneRenderer(camera, static, **options)` with its background (the
    static scene, rendered and blurred) read from the cache when it holds it."""
    from service.sim.scene_renderer import SceneRenderer

    if options.get("background") is None:
        options.pop("background", None)
        options["background"] = cached(
            "background",
            (camera, tuple(static), options),
            lambda: SceneRenderer(camera, static, **options).background,
            code=("service.sim.scene_renderer",),
        )
    return SceneRenderer(camera, static, **options)


def cached(
    name: str, params: Any, make: Callable[[], Any], *, code: Iterable[str] = (), rng: np.random.Generator | None = None
) -> Any:
    """``make()``, or the result a former call with the same ``params`` stored.

    ``params`` must name everything the result depends on besides ``code`` (project modules, with
    what they import) and the source file of ``make``; the result must pickle. ``rng``: a generator
    ``make`` draws from: its state is part of the key, and a stored result leaves it in the state
    ``make`` left it in (the draws after it are the same either way).
    """
    where = folder()
    if where is None:
        return make()
    state = None if rng is None else _describe(rng)
    key = hashlib.sha256(
        repr((name, _describe(params), state, _code_hash(tuple(sorted(code)), _source_of(make)), _VERSIONS)).encode()
    ).hexdigest()[:32]
    path = where / f"{name.replace(' ', '_')}-{key}.pickle.z"
    try:
        value, after = pickle.loads(zlib.decompress(path.read_bytes()))
    except Exception:  # none yet, or a damaged one: made (again) below
        pass
    else:
        if rng is not None:
            rng.bit_generator.state = after
        try:
            os.utime(path)  # used: `prune` keeps it
        except OSError:
            pass
        return value
    value = make()
    _store(path, (value, None if rng is None else rng.bit_generator.state))
    return value


def prune(now: float | None = None) -> int:
    """Remove entries not read for `KEEP_S` (and stray temporary files); returns how many went."""
    where = folder()
    if where is None or not where.is_dir():
        return 0
    now = time.time() if now is None else now
    removed = 0
    for path in where.iterdir():
        if path.name.endswith(".pickle.z"):
            keep = KEEP_S
        elif path.name.startswith(".") and path.name.endswith(".tmp"):
            keep = 3600.0  # a write that never finished
        else:
            continue  # not this cache's
        try:
            if now - path.stat().st_mtime > keep:
                path.unlink()
                removed += 1
        except OSError:
            pass
    return removed


# --------------------------------------------------------------------------------------------


_VERSIONS = (np.__version__, cv2.__version__, sys.version, platform.machine())


def _store(path: Path, value) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:  # zlib's fastest level: 40 % of the size, 2 ms to read
                handle.write(zlib.compress(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL), 1))
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:  # a read-only checkout or a full disk: the scene is still returned
        pass


def _describe(value) -> Any:
    """A plain, exact description of ``value`` for the key (refuses what it cannot describe)."""
    if value is None or isinstance(value, (bool, int, str, bytes)):
        return value
    if isinstance(value, float):
        return float.hex(value)
    if isinstance(value, np.generic):
        return ("np", value.dtype.str, value.tobytes())
    if isinstance(value, np.ndarray):
        data = np.ascontiguousarray(value)
        return ("nd", data.dtype.str, data.shape, hashlib.sha256(data.tobytes()).hexdigest())
    if isinstance(value, (tuple, list)):
        return (type(value).__name__, tuple(_describe(v) for v in value))
    if isinstance(value, dict):
        return ("dict", tuple(sorted((str(k), _describe(v)) for k, v in value.items())))
    if isinstance(value, np.random.Generator):
        return ("rng", _describe(value.bit_generator.state))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        cls = type(value)
        fields = tuple((f.name, _describe(getattr(value, f.name))) for f in dataclasses.fields(value) if f.init)
        return ("dc", cls.__module__, cls.__qualname__, fields)
    raise TypeError(f"scene_cache cannot describe a {type(value).__name__} for its key")


def _source_of(make: Callable) -> str:
    try:
        return inspect.getsourcefile(make) or ""
    except TypeError:
        return ""


@functools.lru_cache(maxsize=None)
def _code_hash(modules: tuple[str, ...], caller: str) -> str:
    digest = hashlib.sha256()
    files = set(_closure(modules))
    if caller:
        files.add(Path(caller).resolve())
    for path in sorted(files):
        digest.update(str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path).encode())
        digest.update(_file_digest(path))
    return digest.hexdigest()


@functools.lru_cache(maxsize=None)
def _file_digest(path: Path) -> bytes:
    return hashlib.sha256(path.read_bytes()).digest()


def _closure(modules: Iterable[str]) -> list[Path]:
    """The files of ``modules`` and of every project module they import (any import statement)."""
    seen: dict[str, Path] = {}
    todo = list(modules)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            continue
        seen[name] = path
        parts = name.split(".")
        for package in (".".join(parts[:k]) for k in range(1, len(parts))):
            todo.append(package)
        todo.extend(_imports(path, name if path.name == "__init__.py" else ".".join(parts[:-1])))
    return list(seen.values())


def _module_file(name: str) -> Path | None:
    if name.split(".")[0] not in PROJECT:
        return None
    base = ROOT.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


@functools.lru_cache(maxsize=None)
def _imports(path: Path, package: str) -> tuple[str, ...]:
    names = []
    for node in ast.walk(ast.parse(path.read_bytes(), str(path))):
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            names.append(module)
            names.extend(f"{module}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return tuple(names)
