"""Run every design point of a study, locally or on a Dask cluster, resumably.

The runs go through the one executor of :mod:`tdem.runs.executor` (in this
process, a local spawn pool, Dask, ``--batch B`` ensembles); an injected
``runner(spec, out_dir) -> RunSummary or summary dict`` replaces the
simulation (the tests' analytic responses).

Only this process writes the SQLite store (:class:`tdem.runs.store.RunStore`);
a row is committed when its run has ended, so stopping the sweep (Ctrl-C,
SIGKILL) loses only runs that were still going, and a rerun with the same
--out does exactly those. A run that raises is recorded with status
"failed" and its error; the sweep goes on. Failed and incomplete runs are
tried again by a rerun.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from tdem import io as tio
from tdem.doe.study import DesignRun, Study, load_study
from tdem.errors import DataError
from tdem.runs.executor import Executor, Runner, RunResult
from tdem.runs.store import STATUS_FAILED, STATUS_INCOMPLETE, STATUS_OK, RunStore


def _scene_hash(run: DesignRun, spec_hash: str) -> str:
    try:
        from tdem.scene import load_scene, scene_hash
        return str(scene_hash(load_scene(run.scene_path, list(run.overrides))))
    except Exception:   # an injected runner's stand-in scene: its run key names it
        return spec_hash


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


def _row_for(run: DesignRun, spec_hash: str, result: RunResult, responses: Sequence[str]) -> dict:
    row = {"run_id": run.run_id, "std_order": run.std_order, "point_type": run.point_type, "seed": run.seed,
           "spec_hash": spec_hash}
    for c, v in run.coded.items():
        row[f"{c}_coded"] = v
    row.update(run.actual)
    summ = result.summary
    if summ is None:
        row.update(status=STATUS_FAILED, error=result.error or "unknown error", wall_time_s=result.elapsed_s,
                   scene_hash=spec_hash)
        return row
    for r in responses:
        row[r] = _number(summ.response(r))
    row["wall_time_s"] = _number(summ.wall_time_s) or result.elapsed_s
    row["scene_hash"] = summ.scene_hash or _scene_hash(run, spec_hash)
    if not summ.complete:
        row.update(status=STATUS_INCOMPLETE, error=str(summ.error or "run ended before it was complete"))
    else:
        row.update(status=STATUS_OK, error=None)
    return row


def _check_columns(study: Study):
    reserved = {"run_id", "std_order", "point_type", "seed", "status", "error", "wall_time_s", "scene_hash",
                "spec_hash", "finished_at"}
    names = [f.code for f in study.varied] + [f"{f.code}_coded" for f in study.varied] + list(study.responses)
    for n in names:
        if n in reserved or names.count(n) > 1:
            raise DataError(f"{study.source or study.name}: name {n!r} clashes with another column of the run "
                            f"table; rename the factor code or response")


def _pending(store: RunStore, runs: Sequence[DesignRun], hashes: Dict[str, str], out: Path) -> List[DesignRun]:
    """The runs not finished yet; refuses a folder whose finished runs computed something else."""
    done = store.finished()
    for rid, row in done.items():
        if rid in hashes and row["spec_hash"] != hashes[rid]:
            raise DataError(f"{out}: run {rid} was finished with a different scene, overrides or engine than "
                            f"this study asks for (scene or data files, factor levels or tdem's code "
                            f"changed); use a new --out folder")
    return [r for r in runs if r.run_id not in done]


def run_specs(study: Study, out_dir, workers: int = 1, scheduler=None, runner: Optional[Runner] = None,
              progress: bool = True, batch: Optional[int] = None,
              specs: Optional[List[DesignRun]] = None) -> SweepResult:
    """Run the study's design points (or ``specs``) into ``out_dir``; resumable."""
    _check_columns(study)
    if not Path(study.scene_path).is_file():
        raise DataError(f"{study.source or study.name}: [study] scene {study.scene_path} does not exist; "
                        f"give the scene file's path relative to the study file")
    executor = Executor(workers=workers, scheduler=scheduler, batch=batch, runner=runner)
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    runs = study.runs() if specs is None else specs
    store = RunStore(out, [f.code for f in study.varied], study.responses)
    try:
        hashes = {r.run_id: r.spec_hash() for r in runs}
        # refuse a folder of other results before anything in it is rewritten
        pending = _pending(store, runs, hashes, out)
        store.set_meta("study", study.to_dict())
        tio.write_json(out / "study.json", study.to_dict())
        res = SweepResult(str(out), str(store.path), str(out / "runs.csv"), len(runs), len(runs) - len(pending),
                          0, 0)
        store.export_csv()
        if pending:
            _sweep(executor, store, study, pending, hashes, res, progress)
        return res
    finally:
        store.close()


def _sweep(executor: Executor, store: RunStore, study: Study, pending: List[DesignRun], hashes: Dict[str, str],
           res: SweepResult, progress: bool) -> None:
    """Run ``pending``, committing each row (and counting it in ``res``) as its run ends."""
    from tqdm import tqdm

    out = Path(res.out_dir)
    by_id = {r.run_id: r for r in pending}
    bar = tqdm(total=len(pending), desc=study.name, unit="run", disable=not progress, dynamic_ncols=True)

    def commit(result: RunResult):
        run = by_id[result.spec.run_id]
        row = _row_for(run, hashes[run.run_id], result, study.responses)
        store.record(row)
        store.export_csv()
        if row["status"] == STATUS_OK:
            res.n_ok += 1
        else:
            res.n_failed += 1
            res.failed[run.run_id] = row["error"]
            if result.traceback:
                tio.write_text(out / "runs" / run.run_id / "error.txt", result.traceback)
        bar.update(1)
        bar.set_postfix(ok=res.n_ok + res.n_skipped, failed=res.n_failed)

    try:
        executor.run([(r.spec, out / "runs" / r.run_id) for r in pending], on_result=commit)
    finally:
        bar.close()


def run_study(study_path, out_dir, workers: int = 1, scheduler=None, runner: Optional[Runner] = None,
              progress: bool = True, batch: Optional[int] = None) -> SweepResult:
    """Load a study file and sweep it into ``out_dir`` (see :func:`run_specs`)."""
    study = study_path if isinstance(study_path, Study) else load_study(study_path)
    return run_specs(study, out_dir, workers=workers, scheduler=scheduler, runner=runner, progress=progress,
                     batch=batch)
