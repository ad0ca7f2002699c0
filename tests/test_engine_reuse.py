"""An engine built after another of the same sizes reuses its Taichi fields (no recompilation).

The reused fields are zeroed first, so a run on them computes bitwise what it computes on new
fields, whatever the run before left in them: contact history against walls and between
spheres, bonds (intact and broken), pair tables, clocks and counters.
"""
import numpy as np

from conftest import floor, material, particle_scene
from tdem.engine import engine as eng
from tdem.engine.simulation import Simulation
from tdem.scene.schema import BondConfig

SOFT = material("stalk", 1000.0, 0.3, 1.0e7)
STEEL = material("steel", 7850.0, 0.3, 7.94e10)


def _scene(v, friction, bonded):
    # three spheres: a bonded (or only touching) pair hit by a third, all on a frictional floor
    r = 1e-3
    bond = BondConfig(1.0e9, 2.0e9, 2.0e5, 2.0e5, disk_radius_m=0.5e-3) if bonded else None
    return particle_scene([[0, 0, 0.99 * r], [1.99 * r, 0, 0.99 * r], [4 * r, 0, 0.99 * r]], [r, r, r],
                          [[0.1 * v, 0, 0], [0, 0.1 * v, 0], [-v, 0.3 * v, 0]], walls=[floor()], mats=(SOFT, STEEL), friction=friction,
                          restitution=0.5, gravity=(0, 0, -9.81), bond=bond,
                          bonds=[[0, 1]] if bonded else None)


def _fields(sim):
    return {name: f.to_numpy() for name, f in vars(sim.s).items() if hasattr(f, "to_numpy")}


def _run(scene, steps=4000):
    sim = Simulation(scene)
    start = _fields(sim)
    sim.step(steps)
    return start, _fields(sim), id(sim.s)


def _differing(a, b):
    return sorted(k for k in a if not np.array_equal(a[k], b[k], equal_nan=True))


def test_reused_fields_give_the_bits_of_new_ones(monkeypatch):
    a = _scene(2.0, 0.5, True)
    b = _scene(3.0, 0.9, True)
    monkeypatch.setenv(eng.REUSE_ENV, "0")
    fresh_start, fresh_end, id_fresh = _run(a)
    monkeypatch.setenv(eng.REUSE_ENV, "1")
    _, b_end, id_b = _run(b)          # leaves positions, history, bond state and a clock in its fields
    start, end, id_again = _run(a)
    assert id_again == id_b != id_fresh          # the fields were reused
    assert len(_differing(b_end, fresh_start)) > 10   # what b left differs from a's start in many fields
    assert _differing(start, fresh_start) == []       # every field as on new fields, bit for bit
    assert _differing(end, fresh_end) == []
    assert _differing(end, start) != []               # and the run did move


def test_fields_in_use_are_not_shared():
    a = _scene(2.0, 0.5, False)
    s1 = Simulation(a)
    s2 = Simulation(a)
    assert s1.s is not s2.s


def test_a_model_runs_as_its_scene_does():
    """The engine needs only the Model: built from it, a run gives the bits of the run built from the scene."""
    from tdem.prepare import set_up

    scene = _scene(2.0, 0.5, True)
    model = set_up(scene)
    with_scene = Simulation(scene)
    with_scene.step(500)
    x_scene = with_scene.positions_m()
    del with_scene
    alone = Simulation(model)
    alone.step(500)
    assert alone.scene is None and alone.loading_wall is None and alone.settled
    assert np.array_equal(alone.positions_m(), x_scene)
