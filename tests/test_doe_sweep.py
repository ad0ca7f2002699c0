"""Sweep runner and SQLite store: resumable, no duplicates, failures recorded, local pool and Dask.

The runner here is a real deterministic analytic response (a quadratic in
the overridden values, plus a seed-dependent offset standing in for packing
scatter), so every stored response can be checked against an independent
evaluation of the same formula.
"""
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tdem.runs import store as st
from tdem.doe.sweep import run_study
from tdem.errors import DataError

STUDY = """
[study]
name = "analytic"
scene = "scene.toml"
responses = ["rupture_force_N", "rupture_displacement_mm"]
seed = 7

[design]
type = "full_factorial"
centre_points = 3

[[factor]]
code = "R"
key = "bond.disk_radius"
unit = "mm"
low = 0.6
high = 1.0

[[factor]]
code = "C"
key = "interactions.0.static_friction"
unit = "-"
low = 0.2
high = 0.8

[[factor]]
code = "S"
key = "bond.normal_stiffness_per_area"
unit = "N/m^3"
low = 3.2e7
high = 6.4e7
"""


def parse_overrides(overrides):
    vals = {}
    for o in overrides:
        k, v = o.split("=", 1)
        parts = v.split()
        x = float(parts[0])
        if len(parts) > 1 and parts[1] == "mm":
            x *= 1e-3
        vals[k] = x
    return vals


def force_N(radius_m, mu, stiffness, seed):
    """Analytic stand-in for the rupture force, SI inputs, plus a seed offset of +-0.1 N."""
    r_mm = radius_m * 1e3
    return 10 + 150 * (r_mm - 0.6) + 40 * (mu - 0.2) + 2e-7 * (stiffness - 3.2e7) + 0.1 * np.sin(seed)


def analytic_runner(spec, out_dir):
    overrides = spec.overrides
    v = parse_overrides(overrides)
    if v.get("interactions.0.static_friction", 0) > 0.79 and v.get("bond.disk_radius", 0) > 0.99e-3:
        raise ValueError("analytic runner refuses mu 0.8 with R 1.0 mm")
    seed = int(v["simulation.seed"])
    f = force_N(v["bond.disk_radius"], v["interactions.0.static_friction"], v["bond.normal_stiffness_per_area"], seed)
    Path(out_dir, "marker.txt").write_text(" ".join(overrides))
    return {"rupture_force_N": f, "rupture_displacement_mm": 3.0 + v["interactions.0.static_friction"],
            "n_bonds": 100, "n_bonds_broken": 5, "wall_time_s": 0.01, "complete": True}


def ok_runner(spec, out_dir):
    v = parse_overrides(spec.overrides)
    seed = int(v["simulation.seed"])
    f = force_N(v["bond.disk_radius"], v["interactions.0.static_friction"], v["bond.normal_stiffness_per_area"], seed)
    return {"rupture_force_N": f, "rupture_displacement_mm": 3.0, "wall_time_s": 0.01, "complete": True}


@pytest.fixture
def study_file(tmp_path):
    (tmp_path / "scene.toml").write_text("# scene stand-in: hashed, not parsed\n")
    p = tmp_path / "analytic.toml"
    p.write_text(STUDY)
    return p


def _check_rows(out, n_expected):
    con = sqlite3.connect(str(out / st.DB_NAME))
    rows = pd.read_sql_query("SELECT * FROM runs", con)
    con.close()
    assert len(rows) == n_expected
    assert rows["run_id"].is_unique
    return rows


def test_sweep_records_every_run_with_independent_responses(study_file, tmp_path):
    out = tmp_path / "out"
    res = run_study(study_file, out, runner=analytic_runner, progress=False)
    assert res.n_runs == 11 and res.n_ok == 9 and res.n_failed == 2
    rows = _check_rows(out, 11)
    ok = rows[rows.status == "ok"]
    expect = force_N(ok["R"] * 1e-3, ok["C"], ok["S"], ok["seed"])
    np.testing.assert_allclose(ok["rupture_force_N"], expect, rtol=1e-12)
    bad = rows[rows.status == "failed"]
    assert bad["rupture_force_N"].isna().all()
    assert "ValueError: analytic runner refuses" in bad["error"].iloc[0]
    # centre replicates carry distinct seeds 7, 8, 9; corner runs the study seed
    cen = rows[rows.point_type == "centre"]
    assert sorted(cen["seed"]) == [7, 8, 9]
    assert set(rows[rows.point_type == "factorial"]["seed"]) == {7}
    assert all(len(h) == 64 for h in rows["scene_hash"])
    csv = pd.read_csv(out / "runs.csv")
    assert len(csv) == 11 and list(csv.columns[:4]) == ["run_id", "std_order", "point_type", "seed"]
    assert (out / "runs" / "ff-001" / "marker.txt").read_text().endswith("simulation.seed=7")


def test_failed_corner_is_the_one_refused(study_file, tmp_path):
    # 2^3 in standard order: ff-004 (R+, C+, S-) and ff-008 (R+, C+, S+) both have R 1.0 mm and mu 0.8
    run_study(study_file, tmp_path / "o", runner=analytic_runner, progress=False)
    rows = _check_rows(tmp_path / "o", 11)
    failed = set(rows[rows.status == "failed"]["run_id"])
    both_high = set(rows[(rows.R_coded == 1) & (rows.C_coded == 1)]["run_id"])
    assert failed == both_high


def test_rerun_skips_finished_and_retries_failed(study_file, tmp_path):
    out = tmp_path / "out"
    run_study(study_file, out, runner=analytic_runner, progress=False)
    before = _check_rows(out, 11).set_index("run_id")
    res = run_study(study_file, out, runner=ok_runner, progress=False)
    assert res.n_skipped == 9 and res.n_ok == 2 and res.n_failed == 0
    after = _check_rows(out, 11).set_index("run_id")
    assert (after.status == "ok").all()
    same = before.index[before.status == "ok"]
    assert (after.loc[same, "finished_at"] == before.loc[same, "finished_at"]).all()
    assert run_study(study_file, out, runner=ok_runner, progress=False).n_skipped == 11


def test_changed_levels_refuse_to_mix_into_old_results(study_file, tmp_path):
    out = tmp_path / "out"
    run_study(study_file, out, runner=ok_runner, progress=False)
    files = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    study_file.write_text(STUDY.replace("high = 1.0", "high = 1.2"))
    with pytest.raises(DataError, match="different scene, overrides or engine"):
        run_study(study_file, out, runner=ok_runner, progress=False)
    # the refusal leaves the folder as it was: the study description, the table and its csv
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == files
    assert {"study.json", "runs.sqlite", "runs.csv"} <= set(files)


def test_process_pool_spawn_two_workers(study_file, tmp_path):
    out = tmp_path / "pool"
    res = run_study(study_file, out, workers=2, runner=analytic_runner, progress=False, batch=3)
    assert res.n_ok == 9 and res.n_failed == 2
    rows = _check_rows(out, 11)
    ok = rows[rows.status == "ok"]
    np.testing.assert_allclose(ok["rupture_force_N"], force_N(ok["R"] * 1e-3, ok["C"], ok["S"], ok["seed"]), rtol=1e-12)


def test_dask_local_cluster(study_file, tmp_path):
    distributed = pytest.importorskip("distributed")
    import cloudpickle
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        res = run_study(study_file, tmp_path / "dask", scheduler=cl.scheduler_address, runner=analytic_runner,
                        progress=False)
    assert res.n_ok == 9 and res.n_failed == 2
    rows = _check_rows(tmp_path / "dask", 11)
    ok = rows[rows.status == "ok"]
    np.testing.assert_allclose(ok["rupture_force_N"], force_N(ok["R"] * 1e-3, ok["C"], ok["S"], ok["seed"]), rtol=1e-12)


def test_sigkill_mid_sweep_is_recoverable(study_file, tmp_path):
    out = tmp_path / "killed"
    script = textwrap.dedent(f"""
        import time, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_doe_sweep import ok_runner
        from tdem.doe.sweep import run_study
        def slow(spec, out):
            time.sleep(0.4)
            return ok_runner(spec, out)
        run_study({str(study_file)!r}, {str(out)!r}, runner=slow, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script])
    db = out / st.DB_NAME
    deadline = time.time() + 60
    n = 0
    while time.time() < deadline:
        if db.exists():
            try:
                con = sqlite3.connect(str(db))
                n = con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
                con.close()
            except sqlite3.OperationalError:
                n = 0
            if n >= 3:
                break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= n < 11, "the sweep must be killed mid-way for this test to mean anything"
    con = sqlite3.connect(str(db))
    kept = pd.read_sql_query("SELECT * FROM runs", con)
    con.close()
    assert kept["run_id"].is_unique
    assert (kept.status == "ok").all()
    res = run_study(study_file, out, runner=ok_runner, progress=False)
    assert res.n_skipped == len(kept) and res.n_skipped + res.n_ok == 11
    final = _check_rows(out, 11).set_index("run_id")
    k = kept.set_index("run_id")
    assert (final.loc[k.index, "finished_at"] == k["finished_at"]).all()


def test_bad_workers_and_missing_study(tmp_path, study_file):
    with pytest.raises(DataError, match="does not exist"):
        run_study(tmp_path / "nope.toml", tmp_path / "o", runner=ok_runner)
    with pytest.raises(DataError, match="workers"):
        run_study(study_file, tmp_path / "o", workers=0, runner=ok_runner)


def test_other_study_in_same_folder_is_refused(study_file, tmp_path):
    out = tmp_path / "out"
    run_study(study_file, out, runner=ok_runner, progress=False)
    other = tmp_path / "other.toml"
    other.write_text(STUDY.replace('code = "S"', 'code = "T"'))
    with pytest.raises(DataError, match="other factors"):
        run_study(other, out, runner=ok_runner, progress=False)


# --------------------------------------------------------------------------- the run key (issue 16)

def test_resumed_sweep_refuses_results_of_another_engine(study_file, tmp_path, monkeypatch):
    from tdem.runs import key as runkey

    out = tmp_path / "out"
    run_study(study_file, out, runner=ok_runner, progress=False)
    assert run_study(study_file, out, runner=ok_runner, progress=False).n_skipped == 11
    monkeypatch.setattr(runkey, "_CODE_HASH", "f" * 8)
    with pytest.raises(DataError, match="engine"):
        run_study(study_file, out, runner=ok_runner, progress=False)
