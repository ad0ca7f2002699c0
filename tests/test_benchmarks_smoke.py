"""Smoke test of the benchmark scripts: they run on a very small case and write valid JSON.

No timing is asserted (benchmarks are measurements; see docs/benchmarks.md).
Each script runs in a subprocess because it initialises Taichi itself.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _run(args, tmp_path, timeout=120):
    env = dict(os.environ)
    env.setdefault("TDEM_CACHE_DIR", str(REPO / ".tdem-cache"))
    venv_lib = Path(sys.executable).parent.parent / "lib"
    env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (str(venv_lib), env.get("LD_LIBRARY_PATH", "")) if p)
    proc = subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc


def test_run_quick_packing_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    _run([str(REPO / "benchmarks" / "run.py"), "--quick", "--cases", "packing", "--packing-n", "216", "--reps", "2",
          "--steps", "5", "--out", str(out)], tmp_path)
    report = json.loads(out.read_text())
    assert report["backend"] == "cpu"
    assert report["machine"]["cpu_model"]
    (case,) = report["results"]
    assert case["case"] == "packing"
    assert case["n_particles"] == 6**3
    # at t = 0 every lattice neighbour overlaps (spacing 1.98 mm plus jitter < the smallest sum of
    # radii, 1.99 mm) and no diagonal pair does: a side-6 cubic lattice has 3 * 6^2 * 5 neighbour pairs
    assert case["contacts_initial"] == 3 * 6 * 6 * 5
    assert len(case["repetitions"]) == 2
    for rep in case["repetitions"]:
        assert rep["steps"] == 5 and rep["seconds"] > 0.0
        assert 0 < rep["mean_contacts"] <= 3 * 6 * 6 * 5
        assert rep["particle_steps_per_s"] == pytest.approx(216 * 5 / rep["seconds"])


@pytest.mark.skipif(shutil.which("lmp") is None and not (Path(sys.executable).parent / "lmp").exists(),
                    reason="LAMMPS (pip install lammps mpich) not installed")
def test_lammps_side_by_side_quick_writes_json(tmp_path):
    out = tmp_path / "side.json"
    _run([str(REPO / "benchmarks" / "lammps_side_by_side.py"), "--quick", "--steps", "300", "--threads", "1",
          "--workdir", str(tmp_path / "work"), "--out", str(out)], tmp_path)
    report = json.loads(out.read_text())
    tdem, lammps = report["tdem"]["1"], report["lammps"]["1"]
    assert lammps["n_atoms"] == tdem["n_particles"] == report["specimen"]["n_particles"]
    assert lammps["timed_steps"] == 300
    # the platen has touched the stalk by step 300 in both codes (gap 0.02 mm at 0.1 m/s: ~60 steps)
    assert tdem["top_force_N"][-1] > 0.0 and lammps["top_force_N"][-1] > 0.0
    assert (out.with_suffix(".png")).exists()


def test_batch_benchmark_matches_separate_runs(tmp_path):
    out = tmp_path / "batch.json"
    _run([str(REPO / "benchmarks" / "batch.py"), "--scene", str(REPO / "scenes" / "orss_mini.toml"),
          "--replicas", "2", "--steps", "40", "--out", str(out)], tmp_path, timeout=300)
    report = json.loads(out.read_text())
    assert report["replicas"] == 2 and len(report["n_particles"]) == 2
    assert report["particles_total"] == sum(report["n_particles"])
    # the batched replicas end where the separate runs end, to the last bit (CPU, f64)
    assert report["max_position_difference_m"] == 0.0
    # interleaved timed windows, each with a throughput
    assert len(report["batched_particle_steps_per_s"]) == len(report["separate_particle_steps_per_s"]) == 3
    assert min(report["batched_particle_steps_per_s"] + report["separate_particle_steps_per_s"]) > 0
    assert report["batched_kernel"] in ("per_replica", "serial", "parallel")


def test_whole_run_against_the_same_tree_gives_the_same_curve(tmp_path):
    out = tmp_path / "whole.json"
    _run([str(REPO / "benchmarks" / "whole_run.py"), "--other", str(REPO), "--scene",
          str(REPO / "scenes" / "orss_mini.toml"), "--pairs", "1", "--set", 'walls.1.stop_displacement="0.3 mm"',
          "--out", str(out)], tmp_path, timeout=300)
    report = json.loads(out.read_text())
    (pair,) = report["pairs"]
    assert pair["same_curve"]
    assert pair["this"]["steps"] == pair["other"]["steps"] > 0
    assert pair["this"]["neighbour_rebuilds"] == pair["other"]["neighbour_rebuilds"]


def test_rebuild_ab_against_the_same_tree_builds_the_same_pairs(tmp_path):
    out = tmp_path / "rebuild.json"
    _run([str(REPO / "benchmarks" / "rebuild_ab.py"), str(REPO / "scenes" / "orss_mini.toml"), "--other", str(REPO),
          "--reps", "2", "--out", str(out)], tmp_path, timeout=300)
    report = json.loads(out.read_text())
    assert report["same_pair_sets"] and report["pairs"] > 0
    assert len(report["rebuild_this_s"]) == len(report["rebuild_other_s"]) == 2
