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

from tdem.engine.simulation import Simulation
from tdem.errors import SceneError, SimulationAborted
from tdem.scene.schema import Scene


class Ensemble:
    def __init__(self, scenes: Sequence[Scene], assemblies: Optional[Sequence] = None):
        from tdem.engine.engine import Engine
        from tdem.engine.setup import prepare

        scenes = list(scenes)
        if not scenes:
            raise SceneError("an ensemble needs at least one scene")
        for sc in scenes:
            if sc.bond is not None and sc.bond.formation_time_s > 0.0:
                raise SceneError(f"{sc.source_path or 'scene'}: batched runs need bonds formed at the start "
                                 "(bond.formation_time = 0); run this scene on its own")
        assemblies = list(assemblies) if assemblies is not None else [None] * len(scenes)
        self.engine = Engine([prepare(sc, a) for sc, a in zip(scenes, assemblies)])
        self.members: List[Simulation] = [Simulation(sc, engine=self.engine, replica=r)
                                          for r, sc in enumerate(scenes)]
        self._retired = [False] * len(scenes)
        self.errors: Dict[int, str] = {}
        for r, m in enumerate(self.members):
            self._check(r)

    def __len__(self) -> int:
        return len(self.members)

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
        n = int(min([n] + [self.members[r]._end_step - self.members[r].steps for r in live]
                    # stop exactly where a member's settling ends, as a Simulation does on its own
                    + [self.members[r].settle_steps - self.members[r].steps for r in live
                       if not self.members[r]._settled]))
        if n <= 0:
            return 0
        self.engine.advance(n)
        for r in live:
            m = self.members[r]
            m.steps += n
            m.time_s = m.steps * m.dt_s
            if not m._settled and m.steps >= m.settle_steps:
                self.engine.end_settling(r)
                m._settled = True
            self._check(r)
        return n

    def _check(self, r: int):
        try:
            self.members[r]._check_overflow()
        except SimulationAborted as exc:
            self.retire(r, str(exc))
