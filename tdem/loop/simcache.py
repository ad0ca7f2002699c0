"""Simulated curves on demand, cached on disk by scene hash.

The loop asks for many simulations that differ only in a few ``--set``
overrides (design points of a surrogate, packing seeds, synthetic
specimens). :func:`simulate` runs those not yet on disk, in parallel worker
processes started with the *spawn* method (each worker calls ``ti.init``
once and reuses the runtime for the runs it gets), and returns their curves.

Cache key: :func:`tdem.runkey.run_key` of the scene *after* the overrides
(the canonical SI scene plus the files it names) and of the engine, builder,
scene and curve sources (:func:`tdem.runkey.code_hash`), so an edited scene
or data file or a changed engine never reuses a stale curve. Each entry is a folder ``CACHE/<hash>/`` with
the ordinary ``curve.csv`` and ``summary.json`` of ``tdem run``.
"""
from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import multiprocessing
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tdem.errors import DataError
from tdem.runkey import run_key


@dataclass(frozen=True)
class SimCurve:
    """One simulated force-displacement curve and its run summary."""

    overrides: Tuple[str, ...]
    scene_hash: str
    displacement_mm: np.ndarray
    force_N: np.ndarray
    summary: dict
    cached: bool           # True when it came from disk without running


def scene_key(scene_path, overrides: Sequence[str]) -> str:
    """The cache folder's name: the run key of the DOE sweep too (:func:`tdem.runkey.run_key`)."""
    return run_key(scene_path, overrides)


def _read_curve(folder: Path) -> Tuple[np.ndarray, np.ndarray]:
    with open(folder / "curve.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    d = np.array([float(r["displacement_mm"]) for r in rows])
    f = np.array([float(r["force_N"]) for r in rows])
    return d, f


def _worker(scene_path: str, out_dir: str, overrides: List[str]) -> Tuple[dict, float]:
    from tdem.run import run_scene_file  # Taichi starts here, in the worker

    t0 = time.perf_counter()
    summary = run_scene_file(scene_path, out_dir, overrides)
    return summary, time.perf_counter() - t0


class SimCache:
    """Folder of finished runs keyed by scene hash; counts what it ran."""

    def __init__(self, folder, workers: int = 1, log: Optional[Callable[[str], None]] = None):
        self.folder = Path(folder)
        self.workers = max(1, int(workers))
        self.runs_done = 0
        self.run_seconds = 0.0
        # a design of 20-30 coarse runs takes tens of minutes: say when each one ends
        self.log = log
        self._batch = (0, 0)       # (finished, to run) in the current simulate() call
        self._labels: Dict[str, str] = {}

    def _entry(self, key: str) -> Path:
        return self.folder / key

    def _complete(self, key: str) -> bool:
        p = self._entry(key) / "summary.json"
        if not p.exists() or not (self._entry(key) / "curve.csv").exists():
            return False
        try:
            return bool(json.loads(p.read_text()).get("complete"))
        except (OSError, ValueError):
            return False

    def simulate(self, scene_path, override_sets: Sequence[Sequence[str]]) -> List[SimCurve]:
        """Curves for each override set, running the missing ones in parallel."""
        scene_path = str(scene_path)
        keys = [scene_key(scene_path, o) for o in override_sets]
        todo: Dict[str, List[str]] = {}
        for k, o in zip(keys, override_sets):
            if not self._complete(k) and k not in todo:
                todo[k] = list(o)
        cached = {k: k not in todo for k in keys}
        if todo:
            self.folder.mkdir(parents=True, exist_ok=True)
            jobs = list(todo.items())
            self._batch = (0, len(jobs))
            self._labels = {k: " ".join(o) or "scene as written" for k, o in jobs}
            if self.log:
                self.log(f"  {len(jobs)} simulation(s) to run, {len(keys) - len(jobs)} from the cache {self.folder}")
            if self.workers == 1 or len(jobs) == 1:
                for k, o in jobs:  # in this process: one ti.init for all of them
                    self._finish(k, *_worker(scene_path, str(self._entry(k)), o))
            else:
                ctx = multiprocessing.get_context("spawn")
                with cf.ProcessPoolExecutor(max_workers=min(self.workers, len(jobs)),
                                            mp_context=ctx) as pool:
                    futs = {pool.submit(_worker, scene_path, str(self._entry(k)), o): k for k, o in jobs}
                    for fut in cf.as_completed(futs):
                        self._finish(futs[fut], *fut.result())
        out = []
        for k, o in zip(keys, override_sets):
            folder = self._entry(k)
            summary = json.loads((folder / "summary.json").read_text())
            d, f = _read_curve(folder)
            out.append(SimCurve(tuple(o), k, d, f, summary, cached[k]))
        return out

    def _finish(self, key: str, summary: dict, seconds: float) -> None:
        self.runs_done += 1
        self.run_seconds += seconds
        done, total = self._batch[0] + 1, self._batch[1]
        self._batch = (done, total)
        if self.log:
            self.log(f"  simulation {done}/{total} finished in {seconds:.0f} s: {self._labels.get(key, key)}")
        if not summary.get("complete"):
            raise DataError(f"simulation {key} did not complete ({summary.get('error')}); "
                            f"see {self._entry(key)}")
