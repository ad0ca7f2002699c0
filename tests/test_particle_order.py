"""Spatial particle order and the split-run CPU kernel: what they promise, and their errors.

The split run's bits against the serial kernel are checked on a whole mini compression in
tests/test_orss_compression.py.
"""
from pathlib import Path

import numpy as np
import pytest

from tdem.errors import SceneError

MINI = Path(__file__).resolve().parents[1] / "scenes" / "orss_mini.toml"


def test_spatial_order_renumbers_within_bodies_and_keeps_neighbours_close():
    """simulation.particle_order = "spatial": a permutation of each body's particles along a
    Z-order curve; explicit bonds follow their ends; consecutive particles end up close."""
    from tdem.specimen import Assembly, spatially_ordered

    rng = np.random.default_rng(3)
    n0, n1 = 400, 300
    pos = rng.uniform(0.0, 10e-3, (n0 + n1, 3))
    rad = rng.uniform(0.2e-3, 0.3e-3, n0 + n1)
    bonds = np.array([[0, 5], [17, 399], [400, 699], [450, 401]])
    a = Assembly(pos, rad, rng.normal(size=(n0 + n1, 3)), np.zeros((n0 + n1, 3)),
                 np.r_[np.zeros(n0, np.int32), np.ones(n1, np.int32)], np.zeros(n0 + n1, np.int8), bonds,
                 {"bodies": [{"n_particles": n0}, {"n_particles": n1}]})
    b = spatially_ordered(a, 1e-3)
    # each body keeps its range and its particles (the materials mark the bodies)
    assert np.all(b.material[:n0] == 0) and np.all(b.material[n0:] == 1)
    for lo, hi in ((0, n0), (n0, n0 + n1)):
        assert sorted(map(tuple, b.position[lo:hi])) == sorted(map(tuple, a.position[lo:hi]))
    # a bond joins the same two particles as before
    for (i, j), (bi, bj) in zip(a.bonds, b.bonds):
        assert np.array_equal(a.position[[i, j]], b.position[[bi, bj]])
        assert np.array_equal(a.velocity[[i, j]], b.velocity[[bi, bj]])
    # consecutive particles are neighbours in space: a Z-order step is mostly within a cell or two
    def mean_step(p):
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).mean())
    assert mean_step(b.position[:n0]) < 0.4 * mean_step(a.position[:n0])


def test_cpu_workers_beyond_the_threads_is_a_one_line_error():
    from tdem.engine.simulation import Simulation
    from tdem.engine.runtime import cpu_thread_count
    from tdem.scene import load_scene

    # the runtime may not be started yet: start it with the mini scene itself, then ask for too many
    probe = load_scene(MINI)
    from tdem.engine.runtime import ensure_runtime

    ensure_runtime(probe.simulation.backend, probe.simulation.precision, probe.simulation.threads)
    scene = load_scene(MINI,
                       [f"simulation.cpu_workers={cpu_thread_count() + 1}"])
    with pytest.raises(SceneError, match=r"simulation.cpu_workers = \d+ but Taichi runs \d+ CPU thread"):
        Simulation(scene)
