"""The Verlet skin of each replica, widened while its tables are rebuilt often.

A table lists every pair closer than r_i + r_j + skin and lasts until a sphere
has moved half the skin. Before rupture a quasi-static test rebuilds every few
hundred steps and the scene's skin suits it. After rupture loose spheres
rattle on their last bond or fly off at tens of times the platen speed, and
a table lasts 4 to 10 steps: the coarse stalk then spends a third of its time
rebuilding (a rebuild costs 2 to 4 force steps, docs/benchmarks.md).

So every ``WINDOW_STEPS`` steps the engine asks :class:`SkinControl` about
each replica's rebuilds in that window. More than one per ``GROW_BELOW_STEPS``
steps and the skin grows by ``GROWTH`` (at most ``MAX_FACTOR`` times the
scene's, and only while the estimated candidate count stays under half the
pair table); fewer than one per ``SHRINK_ABOVE_STEPS`` and it steps back
towards the scene's. The hash cells follow the skin (cell_size), so that a
small sphere still searches its 27 cells.

A wider skin lists more candidates and nothing else: the tables are sorted
by partner, so every force is summed in the same order, and a run computes
the same bits whatever its skin (tests/test_neighbours.py). The decisions
depend only on the rebuild counts, so every kernel takes the same ones.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np

WINDOW_STEPS = 250
GROW_BELOW_STEPS = 20
SHRINK_ABOVE_STEPS = 200
GROWTH = 1.5
MAX_FACTOR = 4.0
# a candidate count that may reach this share of the pair table after a growth stops it
CAPACITY_SHARE = 0.5


def cell_size_m(radius_m: np.ndarray, skin_m: float) -> float:
    """Hash cells fit the bulk of the spheres (the 95th percentile); a larger one searches further."""
    return 2.0 * float(np.quantile(radius_m, 0.95)) + skin_m


def reach_of(radius_m: np.ndarray, skin_m: float, cell_m: float) -> np.ndarray:
    """Cells an owner searches in each direction: its partners are no larger than itself."""
    return np.maximum(1, np.ceil((2.0 * radius_m + skin_m) / cell_m)).astype(np.int32)


@dataclass
class ReplicaSkin:
    scene_skin_m: float
    skin_m: float
    radius_m: np.ndarray
    median_radius_m: float
    pair_capacity: int
    rebuilds_at_window_start: int = 0
    largest_skin_m: float = 0.0


@dataclass(frozen=True)
class SkinChange:
    replica: int
    skin_m: float
    cell_m: float
    reach: np.ndarray
    # a wider skin needs a table built with it before spheres may move half of it; the table
    # of a wider skin serves a narrower one until its next rebuild
    rebuild_now: bool


class SkinControl:
    """Which replica's skin to change at the end of a window (the engine applies the changes)."""

    def __init__(self, models, enabled: bool = True):
        self.enabled = enabled
        self.steps = 0
        self.replicas: List[ReplicaSkin] = [
            ReplicaSkin(m.skin_m, m.skin_m, m.assembly.radius, float(np.median(m.assembly.radius)), m.pair_capacity,
                        largest_skin_m=m.skin_m) for m in models]

    def steps_to_window_end(self) -> int:
        return WINDOW_STEPS - self.steps % WINDOW_STEPS

    def at_window_end(self) -> bool:
        return self.enabled and self.steps % WINDOW_STEPS == 0

    def changes(self, rebuilds: np.ndarray, pairs: np.ndarray, active: np.ndarray) -> List[SkinChange]:
        """The changes a window's rebuild counts call for (rebuilds since the start, per replica)."""
        changes = []
        for r, rep in enumerate(self.replicas):
            count = int(rebuilds[r]) - rep.rebuilds_at_window_start
            rep.rebuilds_at_window_start = int(rebuilds[r])
            if not active[r]:
                continue
            new = rep.skin_m
            if count * GROW_BELOW_STEPS > WINDOW_STEPS:
                grown = min(rep.skin_m * GROWTH, rep.scene_skin_m * MAX_FACTOR)
                # candidates scale as the volume a typical pair's cut-off sweeps
                ratio = (2.0 * rep.median_radius_m + grown) / (2.0 * rep.median_radius_m + rep.skin_m)
                if int(pairs[r]) * ratio**3 <= CAPACITY_SHARE * rep.pair_capacity:
                    new = grown
            elif count * SHRINK_ABOVE_STEPS < WINDOW_STEPS and rep.skin_m > rep.scene_skin_m:
                new = max(rep.skin_m / GROWTH, rep.scene_skin_m)
            if new != rep.skin_m:
                grows = new > rep.skin_m
                rep.skin_m = new
                rep.largest_skin_m = max(rep.largest_skin_m, new)
                cell = cell_size_m(rep.radius_m, new)
                changes.append(SkinChange(r, new, cell, reach_of(rep.radius_m, new, cell), grows))
        return changes
