"""Run many simulations: in this process, in a local spawn pool, on Dask, batched.

The one executor of the DOE sweep (:mod:`tdem.doe.sweep`) and the loop's
simulation cache (:mod:`tdem.loop.simcache`). A *job* is one run, or with
``batch = B`` up to B runs; each job runs where the executor puts it:

* one worker (or one job): in this process, one after another, so Taichi is
  initialised once for all of them;
* ``workers = N``: a ``ProcessPoolExecutor`` with the *spawn* start method
  (a forked child of a parent that has started Taichi would inherit its
  runtime), at most 2 N jobs queued so Ctrl-C loses little;
* ``scheduler``: a Dask distributed scheduler address (or a ``Client``).

A run is ``runner(spec, out_dir) -> RunSummary or summary dict``. The
default runner, :func:`simulate`, runs the scene with :func:`tdem.run.run_scene_file`
(imported in the worker: Taichi starts there, never in a parent that
spawns); a batch of the default runner is one ensemble through
:func:`tdem.run.run_ensemble`, whose members advance together. An injected
runner (the tests' analytic stand-ins) runs a batch's specs one after another.

A run never stops the others: what it raises becomes the error of its
:class:`RunResult` (Ctrl-C still stops everything), and a worker that dies
(out of memory) fails the runs of its job.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Mapping, Optional, Sequence, Tuple, Union

from tdem.errors import DataError
from tdem.runs.spec import RunSpec
from tdem.runs.summary import RunSummary

Runner = Callable[[RunSpec, Path], Union[RunSummary, Mapping]]
Job = Tuple[List[RunSpec], List[str], Optional[Runner]]


@dataclass(frozen=True)
class RunResult:
    """How one run ended: its summary, or the one-line error that stopped it."""

    spec: RunSpec
    out_dir: str
    summary: Optional[RunSummary] = None
    error: Optional[str] = None
    traceback: Optional[str] = None
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.summary is not None and self.summary.complete


def simulate(spec: RunSpec, out_dir: Path) -> RunSummary:
    """The default runner: load the scene with the spec's overrides, run it, write its outputs."""
    from tdem.run import run_scene_file  # lazy: Taichi starts in the worker

    return RunSummary.from_dict(run_scene_file(spec.scene_path, out_dir, list(spec.overrides)))


def one_line(err: BaseException) -> str:
    msg = str(err).strip().splitlines()
    return f"{type(err).__name__}: {msg[0] if msg else ''}"[:2000]


def run_one(spec: RunSpec, out_dir, runner: Optional[Runner] = None) -> RunResult:
    """Run one spec into ``out_dir``; never raises but for Ctrl-C (the error goes into the result)."""
    t0 = time.perf_counter()
    try:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        got = (runner or simulate)(spec, Path(out_dir))
        if isinstance(got, Mapping):
            got = RunSummary.from_dict(got)
        if not isinstance(got, RunSummary):
            raise TypeError(f"the runner returned {type(got).__name__}, not a RunSummary or summary dict")
        return RunResult(spec, str(out_dir), summary=got, elapsed_s=time.perf_counter() - t0)
    except KeyboardInterrupt:
        raise
    except BaseException as err:  # a failed run is data, not a reason to stop the others
        return RunResult(spec, str(out_dir), error=one_line(err), traceback=traceback.format_exc(),
                         elapsed_s=time.perf_counter() - t0)


def run_batch(specs: Sequence[RunSpec], out_dirs: Sequence[str], runner: Optional[Runner] = None) -> List[RunResult]:
    """Run specs as one job; never raises but for Ctrl-C.

    An injected runner runs them one after another. The default runner runs
    them as one batched ensemble (:func:`tdem.run.run_ensemble`): a spec
    whose scene does not load, or that fails on its own, gets its error and
    the others run; specs that cannot share fields (another number of walls
    or materials, bonds formed later) run one after another instead.
    """
    if runner is not None or len(specs) == 1:
        return [run_one(s, d, runner) for s, d in zip(specs, out_dirs)]
    from tdem.errors import SceneError, TdemError
    from tdem.run import run_ensemble
    from tdem.scene import load_scene

    t0 = time.perf_counter()
    results = {}
    scenes, members = [], []
    for spec, d in zip(specs, out_dirs):
        try:
            scenes.append(load_scene(spec.scene_path, list(spec.overrides)))
            members.append((spec, d))
        except TdemError as err:
            results[spec.run_id] = RunResult(spec, str(d), error=one_line(err))
    try:
        outcome = run_ensemble(scenes, [d for _, d in members]) if members else []
    except SceneError:   # these specs cannot be batched together: run them one by one
        outcome = [run_one(spec, d) for spec, d in members]
    except KeyboardInterrupt:
        raise
    except BaseException as err:
        outcome = [err] * len(members)
    for (spec, d), got in zip(members, outcome):
        if isinstance(got, RunResult):
            results[spec.run_id] = got
        elif isinstance(got, dict):
            results[spec.run_id] = RunResult(spec, str(d), summary=RunSummary.from_dict(got),
                                             elapsed_s=time.perf_counter() - t0)
        else:
            results[spec.run_id] = RunResult(spec, str(d), error=one_line(got), elapsed_s=time.perf_counter() - t0)
    return [results[spec.run_id] for spec in specs]


def _results_of(fut, job: Job) -> List[RunResult]:
    """A finished job's results; when its worker died (e.g. out of memory), a failed result per run."""
    try:
        return fut.result()
    except Exception as err:
        specs, dirs, _ = job
        return [RunResult(s, d, error=one_line(err)) for s, d in zip(specs, dirs)]


class Executor:
    """Runs (spec, output folder) pairs where its settings say; see the module docstring.

    ``log`` gets one line as each run ends (a design of 20-30 coarse runs
    takes tens of minutes); ``on_result`` of :meth:`run` gets each
    :class:`RunResult` in this process as it arrives, so a store can commit
    it before the next one ends.
    """

    def __init__(self, workers: int = 1, scheduler=None, batch: Optional[int] = None,
                 runner: Optional[Runner] = None, log: Optional[Callable[[str], None]] = None):
        if int(workers) < 1:
            raise DataError(f"--workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.scheduler = scheduler
        self.batch = max(1, int(batch or 1))
        self.runner = runner
        self.log = log

    def run(self, pairs: Sequence[Tuple[RunSpec, object]],
            on_result: Optional[Callable[[RunResult], None]] = None) -> List[RunResult]:
        """Run every (spec, output folder); the results in the order of ``pairs``."""
        pairs = [(s, str(d)) for s, d in pairs]
        jobs: List[Job] = [([s for s, _ in pairs[k:k + self.batch]], [d for _, d in pairs[k:k + self.batch]],
                            self.runner) for k in range(0, len(pairs), self.batch)]
        done: List[RunResult] = []

        def arrived(results: List[RunResult]) -> None:
            for r in results:
                done.append(r)
                if self.log:
                    how = "finished" if r.ok else f"failed ({r.error or (r.summary and r.summary.error)})"
                    self.log(f"  run {len(done)}/{len(pairs)} {how} in {r.elapsed_s:.0f} s: {r.spec.describe()}")
                if on_result is not None:
                    on_result(r)

        if self.scheduler is not None:
            _run_dask(self.scheduler, jobs, arrived)
        elif self.workers == 1 or len(jobs) == 1:
            for job in jobs:
                arrived(run_batch(*job))
        else:
            _run_pool(min(self.workers, len(jobs)), jobs, arrived)
        order = {s.run_id: k for k, (s, _) in enumerate(pairs)}
        return sorted(done, key=lambda r: order[r.spec.run_id])


def _run_pool(workers: int, jobs: List[Job], arrived) -> None:
    window = 2 * workers
    ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    it = iter(jobs)
    live = {}
    try:
        def top_up():
            for job in it:
                live[ex.submit(run_batch, *job)] = job
                if len(live) >= window:
                    return
        top_up()
        while live:
            finished, _ = cf.wait(list(live), return_when=cf.FIRST_COMPLETED)
            for fut in finished:
                arrived(_results_of(fut, live.pop(fut)))
            top_up()
    except BaseException:
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def _run_dask(scheduler, jobs: List[Job], arrived) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise DataError("--scheduler needs dask distributed (pip install 'dask[distributed]')") from None
    own = not hasattr(scheduler, "submit")
    try:
        client = Client(scheduler, timeout=30) if own else scheduler
    except OSError as err:
        raise DataError(f"cannot reach the Dask scheduler at {scheduler}: {err}; start it with "
                        f"'dask scheduler' and give its tcp://HOST:PORT") from None
    futs = {}
    try:
        for job in jobs:
            key = f"tdem-run-{job[0][0].run_id}-{time.time_ns()}"
            futs[client.submit(run_batch, *job, pure=False, key=key)] = job
        for fut in as_completed(list(futs)):
            arrived(_results_of(fut, futs.pop(fut)))
    except BaseException:
        for f in list(futs):
            f.cancel()
        raise
    finally:
        if own:
            client.close()
