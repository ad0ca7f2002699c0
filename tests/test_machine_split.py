"""A single run that has the machine to itself is split between the cores by default.

`tdem run` and `tdem view` claim the machine (tdem.engine.engine.claim_machine); sweeps,
ensembles and the loop do not. The split run computes the serial kernel's bits
(tests/test_orss_compression.py, test_split_run_on_two_cpu_workers_computes_the_serial_bits), so
the default changes how fast a run goes, never what it computes.
"""
import dataclasses
import os
from types import SimpleNamespace

import numpy as np
import pytest

from tdem.engine import engine as eng
from tdem.engine import runtime


@pytest.fixture
def owned(monkeypatch):
    monkeypatch.delenv(eng.AUTO_SPLIT_ENV, raising=False)
    monkeypatch.setattr(runtime, "busy_cores", lambda interval_s=0.1: 0.0)
    eng.claim_machine()
    yield
    eng.claim_machine(False)


def _model(order="spatial", **kw):
    return SimpleNamespace(**{"cpu_workers": None, "serial_below_particles": None,
                              "assembly": SimpleNamespace(info={"particle_order": order}), **kw})


def test_a_single_run_on_idle_cores_is_split_between_them(owned):
    n = eng.SPLIT_FROM_PARTICLES
    assert eng.automatic_split_workers(_model(), n, 1, 2) == 2
    assert eng.automatic_split_workers(_model(), n, 1, 16) == min(16, eng.MAX_WORKERS)


def test_what_keeps_a_run_on_the_automatic_kernel(owned, monkeypatch):
    n = eng.SPLIT_FROM_PARTICLES
    assert eng.automatic_split_workers(_model(), n - 1, 1, 2) == 0           # too small to pay
    assert eng.automatic_split_workers(_model(), n, 2, 2) == 0               # an ensemble: per replica
    assert eng.automatic_split_workers(_model(), n, 1, 1) == 0               # one thread
    assert eng.automatic_split_workers(_model(cpu_workers=1), n, 1, 2) == 0  # the scene says
    assert eng.automatic_split_workers(_model(serial_below_particles=0), n, 1, 2) == 0
    assert eng.automatic_split_workers(_model(order="as_built"), n, 1, 2) == 0   # split by index: slower
    monkeypatch.setattr(runtime, "busy_cores", lambda interval_s=0.1: 1.0)   # another process holds a core
    assert eng.automatic_split_workers(_model(), n, 1, 2) == 0
    monkeypatch.setattr(runtime, "busy_cores", lambda interval_s=0.1: 0.0)
    monkeypatch.setenv(eng.AUTO_SPLIT_ENV, "0")
    assert eng.automatic_split_workers(_model(), n, 1, 2) == 0
    monkeypatch.delenv(eng.AUTO_SPLIT_ENV)
    eng.claim_machine(False)                                                  # a sweep worker
    assert eng.automatic_split_workers(_model(), n, 1, 2) == 0


def test_busy_cores_reads_the_machine():
    busy = runtime.busy_cores(0.05)
    assert 0.0 <= busy <= (os.cpu_count() or 1) + 1e-9


def test_the_cli_run_claims_the_machine_and_the_engine_splits_it(owned, taichi_cpu):
    from conftest import particle_scene
    from tdem.engine.simulation import Simulation

    if runtime.cpu_thread_count() < 2:
        pytest.skip("one CPU thread in this process")
    side = 8                                    # 512 spheres, 3 mm apart: no contacts
    g = np.arange(side) * 3e-3
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    scene = particle_scene(pos, np.full(len(pos), 1e-3), dt=1e-6, duration=1e-5)
    scene = dataclasses.replace(scene, simulation=dataclasses.replace(scene.simulation, particle_order="spatial"))
    sim = Simulation(scene)
    # (not stepped here: the suite's other worker holds a core, and the split run's barriers
    # would wait on it; tests/test_orss_compression.py steps a split run)
    assert sim.engine.kernel == "workers" and sim.engine.split_workers == 2
    eng.claim_machine(False)
    assert Simulation(scene).engine.kernel == "serial"
    eng.claim_machine()
    as_built = dataclasses.replace(scene, simulation=dataclasses.replace(scene.simulation, particle_order="as_built"))
    assert Simulation(as_built).engine.kernel == "serial"
