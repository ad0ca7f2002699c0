"""`Ensemble`: B independent runs advanced together in one set of fields.

DOE runs differ only in parameters and packing seed. An Ensemble puts their
replicas side by side in one :class:`~tdem.engine.engine.Engine`, so every
phase of a step is one launch over all of them, which keeps a GPU busy where
one stalk alone would not, and saves the per-launch cost on the CPU. Each
member is a :class:`~tdem.engine.simulation.Simulation` and reads like one;
members may have different time steps and end steps, and a member that has
finished (or failed) is frozen while the others go on.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence

from tdem.engine.model import Model
from tdem.engine.simulation import Simulation
from tdem.errors import SceneError, SimulationAborted


class Ensemble:
    """Models (or Scenes, set up here with their ``assemblies``) advanced together in one Engine."""

    def __init__(self, models: Sequence, assemblies: Optional[Sequence] = None):
        from tdem.engine.engine import Engine

        sources = list(models)
        if not sources:
            raise SceneError("an ensemble needs at least one scene")
        assemblies = list(assemblies) if assemblies is not None else [None] * len(sources)
        if not all(isinstance(m, Model) for m in sources):
            from tdem.prepare import set_up

            models = [m if isinstance(m, Model) else set_up(m, a) for m, a in zip(sources, assemblies)]
        for m in models:
            if m.bond is not None and m.bond_pairs is None:
                raise SceneError(f"{m.source}: batched runs need bonds formed at the start "
                                 "(bond.formation_time = 0); run this scene on its own")
        self.engine = Engine(models)
        # a member built from a Scene keeps it, for its .scene
        self.members: List[Simulation] = [Simulation(src, engine=self.engine, replica=r)
                                          for r, src in enumerate(sources)]
        self._retired = [False] * len(sources)
        self.errors: Dict[int, str] = {}
        for r, m in enumerate(self.members):
            self._check(r)

    def __len__(self) -> int:
        return len(self.members)

    @property
    def n_particles(self) -> int:
        """Particles of all members together."""
        return int(self.engine.s.N)

    @property
    def live(self) -> List[int]:
        """Members still running."""
        return [r for r, m in enumerate(self.members) if not self._retired[r] and not m.finished]

    def retire(self, r: int, error: Optional[str] = None):
        """Freeze member r (finished, or failed with ``error``); the others go on."""
        if not self._retired[r]:
            self._retired[r] = True
            self.engine.set_active(r, False)
            if error:
                self.errors[r] = error

    def step(self, n: int) -> int:
        """Advance every live member by up to n steps (never past the earliest end). Returns steps done."""
        for r, m in enumerate(self.members):
            if m.finished:
                self.retire(r)
        live = self.live
        if not live:
            return 0
        # stop exactly where a member ends or its settling ends, as a Simulation does on its own
        n = int(min([n] + [self.members[r].steps_left() for r in live]))
        if n <= 0:
            return 0
        self.engine.advance(n)
        for r in live:
            self.members[r].advanced(n)
            self._check(r)
        return n

    def _check(self, r: int):
        try:
            self.members[r].check_overflow()
        except SimulationAborted as exc:
            self.retire(r, str(exc))
