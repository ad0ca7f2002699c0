"""Every mini-scene test of tests/test_loop.py again, with the engine's last bits changed on purpose.

Spheres numbered along a space-filling curve (``simulation.particle_order = "spatial"``) sum
each sphere's contact and bond forces in another order: the same physics, other rounding, and
so (bond breaking being chaotic) a new draw of every packing, design run and "measured"
specimen, as another CPU gives. The tests of tests/test_loop.py assert only what holds on
every draw; here they must pass on this draw too. pytest-xdist (--dist loadfile) runs this
file's simulations on the other worker, beside test_loop.py's.
"""
import inspect

import numpy as np
import pytest

import test_loop as base
from tdem.loop.simcache import SimCache

LAST_BITS = ("simulation.particle_order=spatial",)

# test_loop.py's tests that read the simulations, collected here once more
globals().update({name: fn for name, fn in vars(base).items()
                  if name.startswith("test_") and "sims" in inspect.signature(fn).parameters})


@pytest.fixture(scope="session")
def sims(tmp_path_factory):
    return base.simulate_draw(tmp_path_factory, LAST_BITS)


def test_the_last_bits_changed_and_the_physics_did_not(sims):
    # one measured packing in the usual order: its curve is not the reordered one bit for bit
    # (else this file tests nothing new), and its peak is the same physics: within the packing
    # seeds' own scatter of the peak (the six measured packings' sd, 3 of them)
    cache = SimCache(sims.cache_dir)
    plain = cache.simulate(base.SCENE, base._measured_sets("none")[:1])[0]
    reordered = cache.simulate(base.SCENE, base._measured_sets("none", sims.last_bits))
    assert not np.array_equal(plain.force_N, reordered[0].force_N)
    peaks = np.array([c.force_N.max() for c in reordered])
    assert abs(plain.force_N.max() - peaks[0]) <= 3 * peaks.std(ddof=1)
