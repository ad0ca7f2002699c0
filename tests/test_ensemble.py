"""Batched ensembles: B replicas in one set of fields give the runs they would give alone.

The members differ in packing seed, bond stiffness (so in time step), bond
strength scatter, friction, local damping and stroke (so in end step). On the
CPU in f64 every number they write must be bitwise what a separate run
writes: the replicas share launches, never data. A member that fails (its
contact table overflows) is retired with its error while the others go on.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from tdem.engine.runtime import cpu_thread_count
from tdem.errors import SceneError, SimulationAborted
from tdem.scene import load_scene

SCENE = "scenes/orss_mini.toml"
MEMBERS = [
    ["walls.1.stop_displacement=2.4 mm", "simulation.seed=1"],
    ["walls.1.stop_displacement=1.5 mm", "simulation.seed=2", "bond.normal_stiffness_per_area=9.0e7",
     "bond.strength_scatter=0.3"],
    # max_neighbours 1 overflows at the first build: this member fails, alone
    ["walls.1.stop_displacement=1.0 mm", "simulation.max_neighbours=1"],
    ["walls.1.stop_displacement=2.0 mm", "simulation.seed=3", "interactions.0.static_friction=0.2",
     "simulation.local_damping=0.05"],
]
FAILING = 2


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from tdem.run import run_ensemble, run_scene

    root = tmp_path_factory.mktemp("ensemble")
    scenes = [load_scene(SCENE, ov) for ov in MEMBERS]
    batched = run_ensemble(scenes, [root / f"batch{r}" for r in range(len(scenes))])
    alone = {}
    for r, sc in enumerate(scenes):
        if r == FAILING:
            continue
        alone[r] = run_scene(sc, root / f"alone{r}", progress=False)
    return root, batched, alone


def _curve(path):
    return (path / "curve.csv").read_text()


def test_members_write_what_separate_runs_write(runs):
    root, batched, alone = runs
    dts = set()
    for r, summary in alone.items():
        b = batched[r]
        assert isinstance(b, dict) and b["complete"], r
        # the same curve, sample for sample and digit for digit
        assert _curve(root / f"batch{r}") == _curve(root / f"alone{r}")
        fa = np.load(root / f"alone{r}" / "final_state.npz")
        fb = np.load(root / f"batch{r}" / "final_state.npz")
        assert sorted(fa.files) == sorted(fb.files)
        for key in fa.files:
            assert np.array_equal(fa[key], fb[key], equal_nan=True), (r, key)
        for key in ("steps", "dt_s", "neighbour_rebuilds", "n_bonds", "n_bonds_broken", "rupture_force_N",
                    "peak_force_N", "quasi_static_ratio"):
            assert b[key] == summary[key], (r, key)
        assert b["batch"]["size"] == len(MEMBERS) and b["batch"]["index"] == r
        # on a multi-core CPU each thread steps whole replicas (tdem/engine/stepper.py)
        if cpu_thread_count() > 1:
            assert b["batch"]["kernel"] == "per_replica", b["batch"]
        dts.add(b["dt_s"])
    # the members really differ: time steps and end steps, and bonds broke in some of them
    assert len(dts) == len(alone)
    assert len({batched[r]["steps"] for r in alone}) == len(alone)
    assert any(batched[r]["n_bonds_broken"] > 0 for r in alone)


def test_a_failing_member_is_retired_alone(runs):
    root, batched, _ = runs
    err = batched[FAILING]
    assert isinstance(err, SimulationAborted)
    assert "max_neighbours" in str(err) and "incomplete" in str(err)
    summary = json.loads((root / f"batch{FAILING}" / "summary.json").read_text())
    assert summary["complete"] is False and summary["steps"] == 0


def test_threads_owning_replicas_compute_the_shared_kernels_bits():
    """The per-replica kernel (each worker steps whole replicas) against the shared serial one.

    Forced on, with two workers, whatever this machine's thread count: the members have their
    own packings, stiffness (so time step) and friction, and the window runs through the end of
    settling and the platen's first contacts, so neighbour rebuilds happen inside it.
    """
    from tdem.engine.ensemble import Ensemble

    members = [MEMBERS[0], MEMBERS[1], MEMBERS[3]]
    states = {}
    for per_replica in (False, True):
        ens = Ensemble([load_scene(SCENE, ov) for ov in members])
        eng = ens.engine
        assert eng.serial
        eng.per_replica, eng.threads = per_replica, 2
        done = 0
        while done < 6000:
            done += ens.step(6000 - done)
        rebuilds = eng.s.n_rebuilds.to_numpy()
        assert np.all(rebuilds > 3), rebuilds
        states[per_replica] = {name: eng.read(name).copy() for name in ("x", "v", "w", "hist", "b_fn", "b_state")}
        states[per_replica]["rebuilds"] = rebuilds
        states[per_replica]["time"] = eng.read("time").copy()
        del ens, eng
    for key, value in states[False].items():
        assert np.array_equal(value, states[True][key]), key


def test_bonds_formed_later_are_refused_with_a_clear_message():
    from tdem.engine.ensemble import Ensemble

    scenes = [load_scene(SCENE, ["bond.formation_time=1 ms"])]
    with pytest.raises(SceneError, match="formation_time = 0"):
        Ensemble(scenes)


STUDY = """
[study]
name = "batched"
scene = "{scene}"
responses = ["rupture_force_N", "peak_force_N", "n_bonds_broken", "neighbour_rebuilds"]
seed = 4
set = ["walls.1.stop_displacement=1.2 mm"]

[design]
type = "full_factorial"
centre_points = 1

[[factor]]
code = "G"
key = "bond.normal_stiffness_per_area"
unit = "N/m^3"
low = 3.2e7
high = 6.4e7

[[factor]]
code = "B"
key = "interactions.0.static_friction"
unit = "-"
low = 0.2
high = 0.8
"""


def test_doe_run_batch_records_what_separate_runs_record(tmp_path):
    """`tdem doe run --batch 3`: 5 design points in batches of 3 and 2, against one by one."""
    import os

    import pandas as pd

    from tdem.cli import main

    study = tmp_path / "study.toml"
    study.write_text(STUDY.format(scene=os.path.abspath(SCENE)))
    assert main(["doe", "run", str(study), "--out", str(tmp_path / "batched"), "--batch", "3", "--no-progress"]) == 0
    assert main(["doe", "run", str(study), "--out", str(tmp_path / "alone"), "--no-progress"]) == 0
    a = pd.read_csv(tmp_path / "batched" / "runs.csv").set_index("run_id").sort_index()
    b = pd.read_csv(tmp_path / "alone" / "runs.csv").set_index("run_id").sort_index()
    assert len(a) == 5 and (a.status == "ok").all()
    cols = ["rupture_force_N", "peak_force_N", "n_bonds_broken", "neighbour_rebuilds", "scene_hash"]
    pd.testing.assert_frame_equal(a[cols], b[cols])
    sizes = sorted(json.loads((tmp_path / "batched" / "runs" / rid / "summary.json").read_text())["batch"]["size"]
                   for rid in a.index)
    assert sizes == [2, 2, 3, 3, 3]
