"""Shared fixtures: where the real data lives, and a clear skip when it is absent; how pytest-xdist
shares the work (`make test`, `--dist loadgroup`)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENDORED = ROOT / "tests" / "data"
# ../shared/data beside the checkout; RANGING_SHARED_DATA names it for a checkout elsewhere (a worktree).
SHARED_DATA = Path(os.environ.get("RANGING_SHARED_DATA") or ROOT.parent / "shared" / "data").resolve()


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason when it is not there."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs ../shared/data/{'/'.join(parts)} (not in a user's clone; CI has it)")
    return path


@pytest.fixture
def shared_data() -> Path:
    return shared_path()


def pytest_configure(config):
    if os.environ.get("RANGING_SHARED_DATA"):  # the library's own default (evaluate's scenes) follows
        from service.stereo import evaluation

        evaluation.SHARED_MIDDLEBURY = SHARED_DATA / "middlebury"


def pytest_sessionfinish(session):
    """The rendered scenes' cache (tests/support/scene_cache.py) drops what no run used for a week."""
    if not hasattr(session.config, "workerinput"):  # once, in the controller (or a run without xdist)
        from tests.support import scene_cache

        scene_cache.prune()


def pytest_collection_modifyitems(items):
    """A module whose tests share a module-scoped fixture (a rendered scene, a built library, a
    running service) runs on one xdist worker, so that the fixture is made once, not once a worker.
    Under `--dist loadgroup` the groups are dealt out first (the most tests first), then the
    single tests in collection order: the `slow` ones first, then the `system` ones, so that the
    long tests start early and the short ones fill the end (a group keeps its order)."""
    _group_modules_with_shared_fixtures(items)
    rank: dict[str, int] = {}  # per unit of work (a group or a single test): its first kind
    for item in items:
        unit = _group_of(item) or item.nodeid
        rank[unit] = min(_kind(item), rank.get(unit, 3))
    items.sort(key=lambda item: rank[_group_of(item) or item.nodeid])  # stable: groups keep their order


def _kind(item) -> int:
    if item.get_closest_marker("slow") is not None:
        return 0
    if item.get_closest_marker("system") is not None or "tests/system/" in item.nodeid:
        return 1
    return 2


def _group_of(item) -> str | None:
    group = item.get_closest_marker("xdist_group")
    return group.args[0] if group is not None and group.args else None


def _group_modules_with_shared_fixtures(items) -> None:
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        if any(
            fixturedef.scope in ("module", "class", "package")
            for name in item.fixturenames
            for fixturedef in info.name2fixturedefs.get(name, ())
        ):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
