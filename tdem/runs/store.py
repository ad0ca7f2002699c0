"""Stores of finished runs: a sweep's SQLite table and the loop's folder cache.

:class:`RunStore` (the DOE sweep): one row per run, committed only when the
run has ended. The run id is the primary key, so a rerun can never
duplicate a row; each row carries its run key (``spec_hash``) so a resumed
sweep refuses results another scene or engine computed. A row is written in
one transaction after its run returned (finished or failed); a run killed
mid-way leaves no row and is simply run again next time. SQLite's journal
makes a SIGKILL during a commit safe: the row is there or not.

:class:`FolderStore` (the loop's simulation cache): one folder per run key
with the ordinary outputs of ``tdem run``; :meth:`FolderStore.get` finds a
finished run by its key. A run is written in a staging folder of its own and
moved into place when it has ended (:meth:`FolderStore.publish`), so two
processes sharing the store never remove each other's runs.
"""
from __future__ import annotations

import json
import os
import shutil
import sqlite3
import time
import uuid
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from tdem import io as tio
from tdem.errors import DataError
from tdem.runs.summary import RunSummary

DB_NAME = "runs.sqlite"
CSV_NAME = "runs.csv"
STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_INCOMPLETE = "incomplete"


def _q(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


class RunStore:
    """A sweep's runs in ``DIR/runs.sqlite``: the design columns, the responses, status and key."""

    def __init__(self, directory, factor_codes: Sequence[str], responses: Sequence[str]):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / DB_NAME
        self.factor_codes = list(factor_codes)
        self.responses = list(responses)
        self.con = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
        # rollback journal, not WAL: WAL needs shared memory and breaks on network file systems,
        # where a cluster sweep's folder is likely to live
        self.con.execute("PRAGMA journal_mode=DELETE")
        self.con.execute("PRAGMA synchronous=FULL")
        self._create()

    def columns(self) -> List[str]:
        cols = ["run_id", "std_order", "point_type", "seed"]
        cols += [f"{c}_coded" for c in self.factor_codes] + list(self.factor_codes)
        cols += list(self.responses)
        cols += ["status", "error", "wall_time_s", "scene_hash", "spec_hash", "finished_at"]
        return cols

    def _create(self):
        cols = self.columns()
        types = {"run_id": "TEXT PRIMARY KEY", "std_order": "INTEGER", "point_type": "TEXT", "seed": "INTEGER",
                 "status": "TEXT NOT NULL", "error": "TEXT", "wall_time_s": "REAL", "scene_hash": "TEXT",
                 "spec_hash": "TEXT NOT NULL", "finished_at": "TEXT"}
        ddl = ", ".join(f"{_q(c)} {types.get(c, 'REAL')}" for c in cols)
        self.con.execute(f"CREATE TABLE IF NOT EXISTS runs ({ddl})")
        self.con.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
        have = [r[1] for r in self.con.execute("PRAGMA table_info(runs)")]
        missing = [c for c in cols if c not in have]
        if missing:
            # a different study was swept into this folder before
            raise DataError(f"{self.path}: the store was made for other factors/responses (missing columns "
                            f"{', '.join(missing)}); use a new --out folder for this study")

    def set_meta(self, key: str, value) -> None:
        with self.con:
            self.con.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, json.dumps(value)))

    def finished(self) -> Dict[str, dict]:
        """run_id -> row for runs that ended with status ok."""
        return {r["run_id"]: r for r in self.rows() if r["status"] == STATUS_OK}

    def rows(self) -> List[dict]:
        cur = self.con.execute("SELECT * FROM runs ORDER BY std_order, run_id")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]

    def record(self, row: dict) -> None:
        cols = self.columns()
        vals = [row.get(c) for c in cols]
        if "finished_at" in cols and row.get("finished_at") is None:
            vals[cols.index("finished_at")] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        sql = (f"INSERT INTO runs ({', '.join(_q(c) for c in cols)}) VALUES ({', '.join('?' for _ in cols)}) "
               f"ON CONFLICT(run_id) DO UPDATE SET "
               + ", ".join(f"{_q(c)} = excluded.{_q(c)}" for c in cols if c != "run_id"))
        # "BEGIN IMMEDIATE ... COMMIT": the row is durable before we report it done
        self.con.execute("BEGIN IMMEDIATE")
        try:
            self.con.execute(sql, vals)
            self.con.execute("COMMIT")
        except BaseException:
            self.con.execute("ROLLBACK")
            raise

    def export_csv(self, path: Optional[Path] = None) -> Path:
        path = Path(path) if path else self.dir / CSV_NAME
        cols = self.columns()
        rows = self.rows()
        tio.write_csv(path, cols, ([r.get(c) if r.get(c) is not None else "" for c in cols] for r in rows))
        return path

    def close(self):
        self.con.close()


class FolderStore:
    """Finished runs as folders ``ROOT/<run key>/``, each with the outputs of ``tdem run``.

    A folder counts as finished when its summary says complete and every
    file in ``required`` is there: a run killed mid-way leaves a folder
    without a complete summary.json, and is run again.
    """

    def __init__(self, root, required: Sequence[str] = ("summary.json",)):
        self.root = Path(root)
        self.required = tuple(required)

    def folder(self, key: str) -> Path:
        return self.root / key

    def staging_folder(self, key: str) -> Path:
        """A fresh folder for one attempt at the run ``key``, under ``ROOT/.staging/``.

        A run's start removes the summary in its folder (tdem run does); run in place, a second
        process starting a run the first had just finished deleted the summary the first was
        about to read."""
        staging = self.root / ".staging"
        staging.mkdir(parents=True, exist_ok=True)
        return staging / f"{key}-{os.getpid()}-{uuid.uuid4().hex[:8]}"

    def publish(self, key: str, staged: Path) -> None:
        """Move a staging folder to ``ROOT/<key>``, unless another process finished that run first."""
        final = self.folder(key)
        for _ in range(3):
            if not staged.exists() or self.get(key) is not None:
                return
            shutil.rmtree(final, ignore_errors=True)   # a failed or killed earlier attempt
            try:
                os.rename(staged, final)
                return
            except OSError:
                continue   # another process published between the removal and the rename
        raise DataError(f"cannot move the finished run {staged} to {final}; check the folder's permissions")

    def get(self, key: str) -> Optional[RunSummary]:
        """The summary of the finished run with this key, or None."""
        folder = self.folder(key)
        if not all((folder / name).exists() for name in self.required):
            return None
        try:
            summary = RunSummary.read(folder)
        except (OSError, ValueError, TypeError):
            return None
        return summary if summary.complete else None
