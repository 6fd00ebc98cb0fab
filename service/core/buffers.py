"""Frame buffers reused once nothing else refers to them: a source's pair in the same memory each time.

`BufferPool` keeps a few sets of arrays (buffers and views of them made once) and hands out one
that nobody holds any more: a set is free when each of its arrays has the reference count it had
when the set was made (``sys.getrefcount``): a pair, a view or a result still holding any of them
(numpy views refer to their base array) keeps the set out of reach. When every kept set is in use
a new one is made (kept while the pool has room), so a consumer that keeps a pair for as long as
it likes never sees its pixels change. A set must hold the arrays that own its memory, not only
views of them: a view taken of a view refers to the owner alone.
"""

from __future__ import annotations

import sys
from typing import Callable

__all__ = ["BufferPool"]


def _counts(arrays: list) -> list[int]:
    return [sys.getrefcount(a) for a in arrays]


class BufferPool:
    """Sets of arrays made by ``make()`` (a tuple), reused once unreferenced; counters ``made``, ``reused``."""

    def __init__(self, make: Callable[[], tuple], *, keep: int = 4) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self._make = make
        self._keep = int(keep)
        self._sets: list[tuple[list, list[int]]] = []  # (arrays, their counts when held by the pool alone)
        self.made = 0
        self.reused = 0

    def take(self) -> tuple:
        """A set nobody else holds (contents: whatever they held last), as a new tuple: holding the
        tuple holds the set."""
        for arrays, free in self._sets:
            if _counts(arrays) == free:
                self.reused += 1
                return tuple(arrays)
        arrays = list(self._make())
        self.made += 1
        if len(self._sets) < self._keep:
            self._sets.append((arrays, _counts(arrays)))
        return tuple(arrays)
