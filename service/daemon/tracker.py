"""Stable object ids across pairs for the daemon's estimates."""

from __future__ import annotations

import math


class Tracker:
    """Stable object ids: a detection takes the id of the nearest same-label object of the previous
    frame (image distance below a gate), else a new id (1 … 65535, then around again)."""

    def __init__(self) -> None:
        self._next = 1
        self._prev: list[tuple[str, float, float, float, int]] = []  # label, u, v, gate, id

    def assign(self, items: list[tuple[str, float, float, float]]) -> list[int]:
        """Ids for ``items`` = ``(label, u, v, gate_px)`` of this frame, matched greedily nearest first.

        Parameters
        ----------
        items : list of (str, float, float, float)
            Label, image position (px) and the gate radius (px) of each object of this frame.

        Returns
        -------
        list of int
            One id per item: the previous frame's id of the nearest same-label object within the
            larger of both gates, else a new id.
        """
        ids = [0] * len(items)
        free = list(self._prev)
        pairs = []
        for i, (label, u, v, gate) in enumerate(items):
            for j, (plabel, pu, pv, pgate, pid) in enumerate(free):
                if plabel == label:
                    dist = math.hypot(u - pu, v - pv)
                    if dist <= max(gate, pgate):
                        pairs.append((dist, i, j))
        pairs.sort()
        used_i, used_j = set(), set()
        for dist, i, j in pairs:
            if i in used_i or j in used_j:
                continue
            ids[i] = free[j][4]
            used_i.add(i)
            used_j.add(j)
        for i in range(len(items)):
            if ids[i] == 0:
                ids[i] = self._next
                self._next = self._next % 0xFFFF + 1
        self._prev = [(label, u, v, gate, ids[i]) for i, (label, u, v, gate) in enumerate(items)]
        return ids
