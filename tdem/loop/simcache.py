"""Simulated curves on demand, cached on disk by run key.

The loop asks for many simulations that differ only in a few ``--set``
overrides (design points of a surrogate, packing seeds, synthetic
specimens). :meth:`SimCache.simulate` runs those not yet on disk through
the one executor (:class:`tdem.runs.executor.Executor`: in this process for
one worker, else in spawned worker processes that each call ``ti.init``
once) and returns their curves.

Cache key: :meth:`tdem.runs.spec.RunSpec.key` of the scene *after* the
overrides (the canonical SI scene plus the files it names) and of the
engine, builder, scene and curve sources, so an edited scene or data file
or a changed engine never reuses a stale curve. Each entry is a folder
``CACHE/<key>/`` (:class:`tdem.runs.store.FolderStore`) with the ordinary
``curve.csv`` and ``summary.json`` of ``tdem run``. An injected runner's
curves are keyed apart (:func:`tdem.runs.key.runner_key`), so a stand-in
never serves a curve to a real run from a shared cache folder.
"""
from __future__ import annotations

import csv
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from tdem.errors import DataError
from tdem.runs.executor import Executor, Runner
from tdem.runs.key import runner_key
from tdem.runs.spec import RunSpec
from tdem.runs.store import FolderStore
from tdem.runs.summary import RunSummary


@dataclass(frozen=True)
class SimCurve:
    """One simulated force-displacement curve and its run summary."""

    overrides: Tuple[str, ...]
    scene_hash: str        # the run key: the cache folder's name
    displacement_mm: np.ndarray
    force_N: np.ndarray
    summary: RunSummary
    cached: bool           # True when it came from disk without running


def scene_key(scene_path, overrides: Sequence[str]) -> str:
    """The cache folder's name: the run key of the DOE sweep too (:meth:`tdem.runs.spec.RunSpec.key`)."""
    return RunSpec("", str(scene_path), tuple(overrides)).key()


def _read_curve(folder: Path) -> Tuple[np.ndarray, np.ndarray]:
    with open(folder / "curve.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    d = np.array([float(r["displacement_mm"]) for r in rows])
    f = np.array([float(r["force_N"]) for r in rows])
    return d, f


class SimCache:
    """Folder of finished runs keyed by run key; counts what it ran.

    ``runner`` replaces the simulation (:data:`tdem.runs.executor.Runner`:
    it must write ``curve.csv`` and ``summary.json`` into the folder it is
    given); None runs the scene.
    """

    def __init__(self, folder, workers: int = 1, log: Optional[Callable[[str], None]] = None,
                 runner: Optional[Runner] = None):
        self.folder = Path(folder)
        self.store = FolderStore(self.folder, required=("summary.json", "curve.csv"))
        self.workers = max(1, int(workers))
        self.runner = runner
        self.runs_done = 0
        self.run_seconds = 0.0
        # a design of 20-30 coarse runs takes tens of minutes: say when each one ends
        self.log = log

    def key(self, scene_path, overrides: Sequence[str]) -> str:
        key = scene_key(scene_path, overrides)
        return key if self.runner is None else runner_key(key, self.runner)

    def simulate(self, scene_path, override_sets: Sequence[Sequence[str]]) -> List[SimCurve]:
        """Curves for each override set, running the missing ones in parallel."""
        scene_path = str(scene_path)
        keys = [self.key(scene_path, o) for o in override_sets]
        todo = {}
        for k, o in zip(keys, override_sets):
            if k not in todo and self.store.get(k) is None:
                todo[k] = RunSpec(k, scene_path, tuple(o))
        if todo:
            self._run(list(todo.values()), len(keys))
        out = []
        for k, o in zip(keys, override_sets):
            folder = self.store.folder(k)
            d, f = _read_curve(folder)
            out.append(SimCurve(tuple(o), k, d, f, RunSummary.read(folder), k not in todo))
        return out

    def _run(self, specs: List[RunSpec], n_asked: int) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.log:
            self.log(f"  {len(specs)} simulation(s) to run, {n_asked - len(specs)} from the cache {self.folder}")
        ex = Executor(workers=self.workers, runner=self.runner, log=self.log)
        # each run in a staging folder of its own, moved into place when it has ended (FolderStore)
        staged = {s.run_id: self.store.staging_folder(s.run_id) for s in specs}
        try:
            results = ex.run([(s, staged[s.run_id]) for s in specs],
                             on_result=lambda r: self.store.publish(r.spec.run_id, staged[r.spec.run_id]))
        finally:
            for folder in staged.values():
                shutil.rmtree(folder, ignore_errors=True)
        for r in results:
            self.runs_done += 1
            self.run_seconds += r.elapsed_s
            if not r.ok:
                why = r.error or (r.summary.error if r.summary else None)
                raise DataError(f"simulation {r.spec.describe()} did not complete ({why}); "
                                f"see {self.store.folder(r.spec.run_id)}")

