"""`BufferPool`: a set comes back only when nothing outside the pool refers to any of its arrays."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.buffers import BufferPool


def _make():
    owner = np.zeros(10, np.uint8)
    return owner, owner[:5], owner[5:]


def test_a_set_is_reused_only_once_every_reference_to_it_is_gone():
    pool = BufferPool(_make, keep=2)
    first = pool.take()
    held = first[1]  # one of the set's own views
    del first
    second = pool.take()
    assert pool.made == 2 and pool.reused == 0 and second[1] is not held
    del second
    assert pool.take()[0] is not held.base  # the free one, not the held one
    assert pool.reused == 1
    derived = held[1:3]  # a view of a view: refers to the owner only
    del held
    again = [pool.take() for _ in range(3)]  # the other set in use each time
    assert all(s[0] is not derived.base for s in again) and pool.made == 4  # one reused, two new (not kept)
    del again
    del derived
    owners = {id(pool.take()[0]) for _ in range(4)}
    assert len(owners) == 1 and pool.made == 4  # both free again: the first found, each time


def test_writes_to_a_held_set_never_happen():
    pool = BufferPool(_make, keep=3)
    kept = []
    for k in range(10):
        arrays = pool.take()
        arrays[0][:] = k
        if k % 3 == 0:
            kept.append((k, arrays[2]))  # a pair kept by a consumer
        del arrays
    for k, view in kept:
        assert (view == k).all()


def test_keep_must_be_positive():
    with pytest.raises(ValueError, match="keep"):
        BufferPool(_make, keep=0)


def test_holding_the_taken_tuple_holds_the_set():
    pool = BufferPool(_make)
    taken = pool.take()
    assert pool.take()[0] is not taken[0] and pool.made == 2
