"""Stable obstacle ids across frames: `ObstacleTracker` (nearest neighbour on the floor, greedy; pure:
the state is an immutable `ObstacleTracks`). Re-exported by `service.detect.obstacles`."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol, TypeVar

__all__ = ["ObstacleTrack", "ObstacleTracker", "ObstacleTracks"]


class Placed(Protocol):
    """What the tracker reads of an obstacle (`service.detect.obstacles.Obstacle`, a frozen dataclass
    it copies with ``id`` set)."""

    distance_cm: float
    forward_cm: float
    lateral_cm: float
    id: int


T = TypeVar("T", bound=Placed)  # an obstacle type


@dataclass(frozen=True)
class ObstacleTrack:
    """One tracked obstacle: its id, last floor position (lateral, forward cm) and frames unseen."""

    id: int
    lateral_cm: float
    forward_cm: float
    missed: int = 0


@dataclass(frozen=True)
class ObstacleTracks:
    """The tracker's state: the tracks and the next id to give (1 … 65535, then around again)."""

    tracks: tuple[ObstacleTrack, ...] = ()
    next_id: int = 1


@dataclass(frozen=True)
class ObstacleTracker:
    """Stable obstacle ids by nearest-neighbour association on the floor (pure: state in `ObstacleTracks`).

    An obstacle takes the id of the nearest track whose last floor point is within
    max(``gate_cm``, ``gate_rel`` × its distance) of its own (pairs taken nearest first, each
    track and obstacle once), else a new id. A track unseen for more than ``max_missed`` frames
    is dropped.
    """

    gate_cm: float = 25.0
    gate_rel: float = 0.15
    max_missed: int = 5

    def update(self, state: ObstacleTracks | None, obstacles: list[T]) -> tuple[ObstacleTracks, list[T]]:
        """Ids for this frame's ``obstacles`` → (next state, the obstacles with ``id`` set, same order)."""
        state = ObstacleTracks() if state is None else state
        tracks = list(state.tracks)
        pairs = []
        for i, ob in enumerate(obstacles):
            gate = max(self.gate_cm, self.gate_rel * ob.distance_cm)
            for j, tr in enumerate(tracks):
                dist = math.hypot(ob.lateral_cm - tr.lateral_cm, ob.forward_cm - tr.forward_cm)
                if dist <= gate:
                    pairs.append((dist, i, j))
        pairs.sort()
        ids = [0] * len(obstacles)
        used = set()
        for _, i, j in pairs:
            if ids[i] or j in used:
                continue
            ids[i] = tracks[j].id
            used.add(j)
        next_id = state.next_id
        taken = {t.id for t in tracks}
        for i in range(len(obstacles)):
            if not ids[i]:
                while next_id in taken:
                    next_id = next_id % 0xFFFF + 1
                ids[i] = next_id
                taken.add(next_id)
                next_id = next_id % 0xFFFF + 1
        new_tracks = [ObstacleTrack(ids[i], ob.lateral_cm, ob.forward_cm, 0) for i, ob in enumerate(obstacles)] + [
            replace(t, missed=t.missed + 1)
            for j, t in enumerate(tracks)
            if j not in used and t.missed < self.max_missed
        ]
        labelled = [replace(ob, id=ids[i]) for i, ob in enumerate(obstacles)]
        return ObstacleTracks(tuple(new_tracks), next_id), labelled
