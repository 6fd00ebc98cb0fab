"""`service.core.numba_cache`: a cached kernel that calls another module's kernel follows its edits.

A tiny package in tmp_path (``dep_kernels`` and two callers of it: ``caller_kernels`` calls
``numba_cache.follow``, ``plain_kernels`` does not), run in real subprocesses with their own
``NUMBA_CACHE_DIR`` (or the in-tree ``__pycache__``), numba's cache statistics read back.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from numba.core import config as numba_config
from numba.core.caching import _CacheLocator

from service.core import numba_cache

ROOT = Path(__file__).resolve().parents[3]

DEP = """from numba import njit


@njit(cache=True)
def value(x):
    return x + {value}
"""

CALLER = """from numba import njit

from service.core import numba_cache
from tpkg.dep_kernels import value

numba_cache.follow(__file__, ("tpkg.dep_kernels",))


@njit(cache=True)
def call(x):
    return value(x) * 10
"""

PLAIN = """from numba import njit

from tpkg.dep_kernels import value


@njit(cache=True)
def call(x):
    return value(x) * 10
"""

RUN = """import json
from tpkg import caller_kernels, plain_kernels

out = {}
for name, module in (("caller", caller_kernels), ("plain", plain_kernels)):
    result = module.call(1)
    stats = module.call.stats
    out[name] = [result, sum(stats.cache_hits.values()), sum(stats.cache_misses.values())]
print(json.dumps(out))
"""


def _package(tmp_path: Path, value: int) -> Path:
    pkg = tmp_path / "tpkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "dep_kernels.py").write_text(DEP.format(value=value))
    (pkg / "caller_kernels.py").write_text(CALLER)
    (pkg / "plain_kernels.py").write_text(PLAIN)
    return pkg


def _edit(path: Path, text: str) -> None:
    """Rewrite ``path`` with a modification time clearly past the old one: the edits here keep the
    size, and Python's bytecode check (whole seconds) or numba's index (the file system's coarse
    clock) could otherwise take the edited file for the old one."""
    old = path.stat().st_mtime_ns
    path.write_text(text)
    os.utime(path, ns=(old + 2_000_000_000, old + 2_000_000_000))


def _run(tmp_path: Path, cache_dir: str | None) -> dict[str, list[int]]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), str(ROOT)])
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("NUMBA_DISABLE_JIT", None)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    done = subprocess.run(
        [sys.executable, "-c", RUN], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=240
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # compiles a tiny package in subprocesses, ~5 s each
@pytest.mark.parametrize("where", ["NUMBA_CACHE_DIR", "__pycache__"])
def test_caller_follows_an_edited_dependency_and_keeps_its_cache_otherwise(tmp_path, where):
    cache_dir = str(tmp_path / "numba-cache") if where == "NUMBA_CACHE_DIR" else None
    pkg = _package(tmp_path, value=1)

    first = _run(tmp_path, cache_dir)
    assert first["caller"] == [20, 0, 1]  # compiled, saved
    assert first["plain"] == [20, 0, 1]

    again = _run(tmp_path, cache_dir)
    assert again["caller"] == [20, 1, 0]  # unchanged sources: loaded from the cache, no compile
    assert again["plain"] == [20, 1, 0]

    _edit(pkg / "dep_kernels.py", DEP.format(value=2))
    edited = _run(tmp_path, cache_dir)
    assert edited["caller"] == [30, 0, 1]  # the new dependency, compiled afresh
    # Without follow() numba runs the old compiled-in dependency (why the helper exists).
    assert edited["plain"] == [20, 1, 0]

    after = _run(tmp_path, cache_dir)
    assert after["caller"] == [30, 1, 0]  # and the new cache is kept

    # The stamp sits beside numba's files of the caller, in the folder numba used.
    if cache_dir is None:
        used = pkg / "__pycache__"
    else:
        used = Path(cache_dir) / _CacheLocator.get_suitable_cache_subpath(str(pkg / "caller_kernels.py"))
    assert list(used.glob("caller_kernels.call-*.nbi"))
    assert (used / ("caller_kernels" + numba_cache.STAMP_SUFFIX)).is_file()


def test_an_unwritable_cache_dir_never_fails_the_import(tmp_path):
    # NUMBA_CACHE_DIR is a plain file: nothing can be made under it; numba falls back to __pycache__.
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    pkg = _package(tmp_path, value=1)
    first = _run(tmp_path, str(blocker))
    assert first["caller"][0] == 20, first
    _edit(pkg / "dep_kernels.py", DEP.format(value=3))
    edited = _run(tmp_path, str(blocker))
    assert edited["caller"][0] == 40, edited  # [result, cache hits, misses]
    assert blocker.read_text() == ""


def test_follow_never_raises(tmp_path):
    numba_cache.follow(str(tmp_path / "x_kernels.py"), ("no.such.module_kernels",))
    numba_cache.follow(str(tmp_path / "missing" / "y_kernels.py"), ())


def _compiled_in_dependencies(module) -> set[str]:
    """The project modules whose numba dispatchers ``module``'s globals hold (by name or module)."""
    from numba.core.registry import CPUDispatcher

    found = set()
    for value in vars(module).values():
        if isinstance(value, CPUDispatcher) and value.__module__ != module.__name__:
            found.add(value.__module__)
        elif isinstance(value, type(os)) and value.__name__.startswith(("service.", "firmware_link.")):
            if any(isinstance(v, CPUDispatcher) for v in vars(value).values()):
                found.add(value.__name__)
    return found


def test_every_cached_kernels_module_follows_the_kernels_it_compiles_in():
    # Found, not listed: a new kernels file that calls another file's kernels fails here until it
    # calls numba_cache.follow with them (fused_kernels, temporal_kernels, obstacle_chain_kernels).
    import importlib

    from numba.core.registry import CPUDispatcher

    checked = []
    for path in sorted([*ROOT.glob("service/**/*.py"), *ROOT.glob("firmware_link/**/*.py")]):
        if "cache=True" not in path.read_text():
            continue
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        module = importlib.import_module(name)
        own = [v for v in vars(module).values() if isinstance(v, CPUDispatcher) and v.__module__ == name]
        deps = _compiled_in_dependencies(module)
        if not own or not deps:
            continue
        followed = numba_cache._FOLLOWED.get(os.path.abspath(module.__file__), ())
        want = {os.path.abspath(sys.modules[dep].__file__) for dep in deps}
        assert want <= set(followed), (name, sorted(deps))
        checked.append(name)
    assert {"service.stereo.fused_kernels", "service.stereo.temporal_kernels"} <= set(checked)
    assert "service.daemon.obstacle_chain_kernels" in checked


def test_dependencies_of_dependencies_are_followed(tmp_path, monkeypatch):
    pkg = tmp_path / "tpkg2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for stem in ("a_kernels", "b_kernels", "c_kernels"):
        (pkg / f"{stem}.py").write_text(f"# {stem}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(numba_config, "CACHE_DIR", "")  # the in-tree __pycache__ first
    numba_cache.follow(str(pkg / "b_kernels.py"), ("tpkg2.c_kernels",))
    numba_cache.follow(str(pkg / "a_kernels.py"), ("tpkg2.b_kernels",))
    followed = numba_cache._FOLLOWED[str(pkg / "a_kernels.py")]
    assert [os.path.basename(p) for p in followed] == ["b_kernels.py", "c_kernels.py"]
    stamp = (pkg / "__pycache__" / "a_kernels.deps-stamp").read_text().strip()
    (pkg / "c_kernels.py").write_text("# c_kernels, edited\n")
    (pkg / "__pycache__" / "a_kernels.call-3.py311.nbi").write_bytes(b"stale")
    numba_cache.follow(str(pkg / "a_kernels.py"), ("tpkg2.b_kernels",))
    assert (pkg / "__pycache__" / "a_kernels.deps-stamp").read_text().strip() != stamp
    assert not (pkg / "__pycache__" / "a_kernels.call-3.py311.nbi").exists()
