"""The rendered scenes' cache of the tests (tests/support/scene_cache.py): a stored scene is the
same bytes as a fresh render, anything it depends on names another entry, a generator's draws
after it are the same, a damaged entry is made again, and it can be turned off."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from service.sim import render
from service.sim.degrade import degrade_webcam
from tests.support import scene_cache


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("RANGING_SCENE_CACHE", str(tmp_path))
    return tmp_path


def _rig(**pose):
    return render.stereo_rig(f_px=300.0, baseline_cm=8.0, width=64, height=48, **pose)


def _entries(store):
    return sorted(p.name for p in store.glob("*.pickle.z"))


def test_a_stored_render_is_the_fresh_render_and_each_input_is_its_own_entry(store):
    left, right = _rig()
    floor = render.Floor(seed=3)
    first = scene_cache.render(left, [floor], supersample=1)
    assert len(_entries(store)) == 1
    fresh = render.render(left, [render.Floor(seed=3)], supersample=1)
    again = scene_cache.render(left, [render.Floor(seed=3)], supersample=1)  # an equal scene: read back
    assert len(_entries(store)) == 1
    assert np.array_equal(first, fresh) and np.array_equal(again, fresh) and again.dtype == np.uint8
    again[:] = 0  # a copy: the next read is unchanged
    assert np.array_equal(scene_cache.render(left, [floor], supersample=1), fresh)
    # another seed, camera, option or primitive: another entry, each the fresh render
    variants = [
        (left, [render.Floor(seed=4)], {}),
        (right, [floor], {}),
        (_rig(pitch_deg=21.0)[0], [floor], {}),
        (left, [floor], {"supersample": 2}),
        (left, [floor, render.Sphere([0.0, 100.0, 8.0], 8.0)], {}),
    ]
    for camera, primitives, options in variants:
        options = {"supersample": 1, **options}
        assert np.array_equal(
            scene_cache.render(camera, primitives, **options), render.render(camera, primitives, **options)
        )
    assert len(_entries(store)) == 1 + len(variants)


def test_a_generators_draws_after_a_stored_result_are_the_same(store):
    left, _ = _rig()
    clean = render.render(left, [render.Floor(seed=1)], supersample=1)
    rngs = [np.random.default_rng(7) for _ in range(3)]

    def views(rng):
        return scene_cache.cached("noisy", clean, lambda: degrade_webcam(clean, rng=rng), rng=rng)

    plain = degrade_webcam(clean, rng=rngs[0])
    made, read = views(rngs[1]), views(rngs[2])  # the first stores, the second reads back
    assert np.array_equal(made, plain) and np.array_equal(read, plain)
    assert rngs[0].random() == rngs[1].random() == rngs[2].random()
    later = np.random.default_rng(7)
    later.random()  # another state: another entry
    assert not np.array_equal(views(later), plain)
    assert len(_entries(store)) == 2


def test_the_key_holds_the_code_it_names_and_what_that_imports(store):
    files = {p.relative_to(scene_cache.ROOT).as_posix() for p in scene_cache._closure(["service.sim.degrade"])}
    assert {"service/sim/degrade.py", "service/sim/render.py", "service/sim/textures.py"} <= files
    assert {"service/core/geometry.py", "service/__init__.py", "service/sim/__init__.py"} <= files
    assert not any(f.startswith("service/daemon/") for f in files)  # only what the renderer imports
    with pytest.raises(TypeError, match="cannot describe"):
        scene_cache.cached("x", object(), lambda: 1)


def test_a_damaged_entry_is_made_again_and_off_renders_every_time(store, monkeypatch):
    calls = []

    def make():
        calls.append(1)
        return np.arange(5)

    assert scene_cache.cached("n", 1, make).tolist() == [0, 1, 2, 3, 4]
    (entry,) = store.glob("*.pickle.z")
    entry.write_bytes(entry.read_bytes()[:10])  # truncated
    assert scene_cache.cached("n", 1, make).tolist() == [0, 1, 2, 3, 4] and len(calls) == 2
    assert scene_cache.cached("n", 1, make).tolist() == [0, 1, 2, 3, 4] and len(calls) == 2  # stored again
    monkeypatch.setenv("RANGING_SCENE_CACHE", "off")
    assert scene_cache.folder() is None
    scene_cache.cached("n", 1, make)
    assert len(calls) == 3


def test_prune_removes_only_its_own_old_entries(store):
    scene_cache.cached("old", 1, lambda: 1)
    scene_cache.cached("new", 2, lambda: 2)
    other = store / "notes.txt"
    other.write_text("not the cache's")
    stale_tmp = store / ".abc.tmp"
    stale_tmp.write_bytes(b"")
    (old,) = store.glob("old-*.pickle.z")
    week_ago = time.time() - scene_cache.KEEP_S - 60
    for path in (old, other, stale_tmp):
        os.utime(path, (week_ago, week_ago))
    assert scene_cache.prune() == 2
    assert sorted(p.name for p in store.iterdir()) == sorted([*(_entries(store)), "notes.txt"])
    assert [n.split("-")[0] for n in _entries(store)] == ["new"]
