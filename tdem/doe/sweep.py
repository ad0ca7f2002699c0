"""Run every design point of a study, locally or on a Dask cluster, resumably.

Each run calls ``runner(scene_path, out_dir, overrides) -> summary dict``
(default :func:`tdem.run.run_scene_file`, imported lazily inside the worker,
so Taichi is initialised in the worker process and never in a parent that
forks). Local workers are a ``ProcessPoolExecutor`` with the *spawn* start
method; with a scheduler address runs are submitted to Dask distributed.

Only the parent process writes the SQLite store; a row is committed when its
run has ended, so stopping the sweep (Ctrl-C, SIGKILL) loses only runs that
were still going, and a rerun with the same --out does exactly those.
A run that raises is recorded with status "failed" and its error; the sweep
goes on. Failed and incomplete runs are tried again by a rerun.
"""
from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

from tdem import io as tio
from tdem.doe.store import STATUS_FAILED, STATUS_INCOMPLETE, STATUS_OK, RunStore
from tdem.doe.study import RunSpec, Study, load_study
from tdem.errors import DataError

Runner = Callable[[str, str, List[str]], dict]


def _default_runner():
    from tdem.run import run_scene_file  # lazy: importing tdem.run must not happen in the parent unasked
    return run_scene_file


def _one_line(err: BaseException) -> str:
    msg = str(err).strip().splitlines()
    return f"{type(err).__name__}: {msg[0] if msg else ''}"[:2000]


def _scene_hash(spec: dict) -> str:
    try:
        from tdem.scene import load_scene, scene_hash  # optional until the scene package provides it
        return str(scene_hash(load_scene(spec["scene_path"], list(spec["overrides"]))))
    except Exception:
        return spec["spec_hash"]


def execute_run(spec: dict, out_dir: str, runner: Optional[Runner] = None) -> dict:
    """Run one design point; never raises (the error goes into the returned dict). Runs in the worker."""
    t0 = time.perf_counter()
    result = {"run_id": spec["run_id"], "summary": None, "error": None}
    try:
        fn = runner if runner is not None else _default_runner()
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        summary = fn(spec["scene_path"], out_dir, list(spec["overrides"]))
        if not isinstance(summary, dict):
            raise TypeError(f"the runner returned {type(summary).__name__}, not a summary dict")
        result["summary"] = summary
        result["scene_hash"] = str(summary.get("scene_hash") or _scene_hash(spec))
    except BaseException as err:  # a failed run is data, not a reason to stop the sweep
        if isinstance(err, KeyboardInterrupt):
            raise
        result["error"] = _one_line(err)
        result["traceback"] = traceback.format_exc()
    result["elapsed_s"] = time.perf_counter() - t0
    return result


def execute_batch(specs: Sequence[dict], out_dirs: Sequence[str]) -> List[dict]:
    """Run design points as one batched ensemble (:func:`tdem.run.run_ensemble`); never raises.

    A point whose scene does not load, or that fails on its own, gets its error;
    the others run. Points that cannot share fields (a different number of
    walls or materials, bonds formed later) run one after another instead.
    """
    from tdem.errors import SceneError, TdemError
    from tdem.run import run_ensemble
    from tdem.scene import load_scene

    t0 = time.perf_counter()
    results = {}
    scenes, members = [], []
    for spec, d in zip(specs, out_dirs):
        try:
            scenes.append(load_scene(spec["scene_path"], list(spec["overrides"])))
            members.append((spec, d))
        except TdemError as err:
            results[spec["run_id"]] = {"run_id": spec["run_id"], "summary": None, "error": _one_line(err)}
    if members:
        try:
            outcome = run_ensemble(scenes, [d for _, d in members])
        except SceneError:
            outcome = None   # these points cannot be batched together: run them one by one
        except BaseException as err:
            if isinstance(err, KeyboardInterrupt):
                raise
            outcome = [err] * len(members)
        for k, (spec, d) in enumerate(members):
            if outcome is None:
                results[spec["run_id"]] = execute_run(spec, d)
                continue
            res = {"run_id": spec["run_id"], "summary": None, "error": None}
            got = outcome[k]
            if isinstance(got, dict):
                res["summary"] = got
                res["scene_hash"] = str(got.get("scene_hash") or _scene_hash(spec))
            else:
                res["error"] = _one_line(got)
            res["elapsed_s"] = time.perf_counter() - t0
            results[spec["run_id"]] = res
    return [results[spec["run_id"]] for spec in specs]


def _batched(jobs, size):
    return [jobs[k:k + size] for k in range(0, len(jobs), size)]


def _number(v):
    if v is None:
        return None
    if isinstance(v, bool):
        return float(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


@dataclass
class SweepResult:
    out_dir: str
    store_path: str
    csv_path: str
    n_runs: int
    n_skipped: int              # already finished before this call
    n_ok: int                   # finished by this call
    n_failed: int               # failed or incomplete in this call
    failed: Dict[str, str] = field(default_factory=dict)


def _row_for(spec: RunSpec, spec_hash: str, result: dict, responses: Sequence[str]) -> dict:
    row = {"run_id": spec.run_id, "std_order": spec.std_order, "point_type": spec.point_type, "seed": spec.seed,
           "spec_hash": spec_hash}
    for c, v in spec.coded.items():
        row[f"{c}_coded"] = v
    row.update(spec.actual)
    summ = result.get("summary")
    if summ is None:
        row["status"] = STATUS_FAILED
        row["error"] = result.get("error") or "unknown error"
        row["wall_time_s"] = result.get("elapsed_s")
        row["scene_hash"] = spec_hash
        return row
    for r in responses:
        row[r] = _number(summ.get(r))
    row["wall_time_s"] = _number(summ.get("wall_time_s")) or result.get("elapsed_s")
    row["scene_hash"] = result.get("scene_hash") or spec_hash
    if summ.get("complete", True) is False:
        row["status"] = STATUS_INCOMPLETE
        row["error"] = str(summ.get("error") or summ.get("message") or "run ended before it was complete")
    else:
        row["status"] = STATUS_OK
        row["error"] = None
    return row


def _check_columns(study: Study):
    reserved = {"run_id", "std_order", "point_type", "seed", "status", "error", "wall_time_s", "scene_hash",
                "spec_hash", "finished_at"}
    names = [f.code for f in study.varied] + [f"{f.code}_coded" for f in study.varied] + list(study.responses)
    for n in names:
        if n in reserved or names.count(n) > 1:
            raise DataError(f"{study.source or study.name}: name {n!r} clashes with another column of the run "
                            f"table; rename the factor code or response")


def run_specs(study: Study, out_dir, workers: int = 1, scheduler=None, runner: Optional[Runner] = None,
              progress: bool = True, batch: Optional[int] = None, specs: Optional[List[RunSpec]] = None) -> SweepResult:
    """Run the study's design points (or ``specs``) into ``out_dir``; resumable."""
    _check_columns(study)
    if not Path(study.scene_path).is_file():
        raise DataError(f"{study.source or study.name}: [study] scene {study.scene_path} does not exist; "
                        f"give the scene file's path relative to the study file")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    specs = study.runs() if specs is None else specs
    store = RunStore(out, [f.code for f in study.varied], study.responses)
    try:
        store.set_meta("study", study.to_dict())
        tio.write_json(out / "study.json", study.to_dict())
        hashes = {s.run_id: s.spec_hash() for s in specs}
        done = store.finished()
        for rid, row in done.items():
            if rid in hashes and row["spec_hash"] != hashes[rid]:
                raise DataError(f"{out}: run {rid} was finished with a different scene, overrides or engine than "
                                f"this study asks for (scene or data files, factor levels or tdem's code "
                                f"changed); use a new --out folder")
        pending = [s for s in specs if s.run_id not in done]
        res = SweepResult(str(out), str(store.path), str(out / "runs.csv"), len(specs), len(specs) - len(pending), 0, 0)
        store.export_csv()
        if not pending:
            return res
        from tqdm import tqdm
        bar = tqdm(total=len(pending), desc=study.name, unit="run", disable=not progress, dynamic_ncols=True)
        by_id = {s.run_id: s for s in pending}

        def commit(result: dict):
            spec = by_id[result["run_id"]]
            row = _row_for(spec, hashes[spec.run_id], result, study.responses)
            store.record(row)
            store.export_csv()
            if row["status"] == STATUS_OK:
                res.n_ok += 1
            else:
                res.n_failed += 1
                res.failed[spec.run_id] = row["error"]
                if result.get("traceback"):
                    tio.write_text(out / "runs" / spec.run_id / "error.txt", result["traceback"])
            bar.update(1)
            bar.set_postfix(ok=res.n_ok + res.n_skipped, failed=res.n_failed)

        jobs = [(asdict_spec(s), str(out / "runs" / s.run_id)) for s in pending]
        # a batch is B design points advanced together in one set of fields (one job);
        # a custom runner runs points one by one
        tasks = ([(execute_batch, [spec for spec, _ in chunk], [d for _, d in chunk])
                  for chunk in _batched(jobs, int(batch))] if batch and batch > 1 and runner is None else
                 [(execute_run, spec, d, runner) for spec, d in jobs])
        try:
            if scheduler is not None:
                _run_dask(scheduler, tasks, commit)
            elif workers <= 1:
                for fn, *args in tasks:
                    _commit_all(commit, fn(*args))
            else:
                _run_pool(workers, tasks, commit)
        finally:
            bar.close()
        return res
    finally:
        store.close()


def asdict_spec(s: RunSpec) -> dict:
    d = asdict(s)
    d["overrides"] = list(s.overrides)
    d["spec_hash"] = s.spec_hash()
    return d


def _commit_all(commit, result):
    for res in (result if isinstance(result, list) else [result]):
        commit(res)


def _task_ids(task) -> List[str]:
    fn, first = task[0], task[1]
    return [spec["run_id"] for spec in first] if fn is execute_batch else [first["run_id"]]


def _lost(task, err) -> List[dict]:
    """Results for the points of a task whose worker died (e.g. out of memory)."""
    return [{"run_id": rid, "summary": None, "error": _one_line(err)} for rid in _task_ids(task)]


def _run_pool(workers: int, tasks, commit):
    window = 2 * workers
    ctx = multiprocessing.get_context("spawn")
    ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    it = iter(tasks)
    live = {}
    try:
        def top_up():
            while len(live) < window:
                try:
                    task = next(it)
                except StopIteration:
                    return
                live[ex.submit(*task)] = task
        top_up()
        while live:
            finished, _ = cf.wait(list(live), return_when=cf.FIRST_COMPLETED)
            for fut in finished:
                task = live.pop(fut)
                try:
                    result = fut.result()
                except Exception as err:
                    result = _lost(task, err)
                _commit_all(commit, result)
            top_up()
    except BaseException:
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def _run_dask(scheduler, tasks, commit):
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
        for task in tasks:
            key = f"tdem-run-{_task_ids(task)[0]}-{time.time_ns()}"
            futs[client.submit(*task, pure=False, key=key)] = task
        for fut in as_completed(list(futs)):
            task = futs.pop(fut)
            try:
                result = fut.result()
            except Exception as err:
                result = _lost(task, err)
            _commit_all(commit, result)
    except BaseException:
        for f in list(futs):
            f.cancel()
        raise
    finally:
        if own:
            client.close()


def run_study(study_path, out_dir, workers: int = 1, scheduler=None, runner: Optional[Runner] = None,
              progress: bool = True, batch: Optional[int] = None) -> SweepResult:
    """Load a study file and sweep it into ``out_dir`` (see :func:`run_specs`)."""
    study = study_path if isinstance(study_path, Study) else load_study(study_path)
    if workers < 1:
        raise DataError(f"--workers must be >= 1, got {workers}")
    return run_specs(study, out_dir, workers=workers, scheduler=scheduler, runner=runner, progress=progress,
                     batch=batch)
