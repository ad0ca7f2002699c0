"""The engine's Verlet pair tables against a brute-force search.

The table must hold every pair within r_i + r_j + skin exactly once, at its owner (the
larger sphere, ties to the lower index), and the reverse table every pair at its partner.
The packing mixes three sizes so that large spheres search several cells and one sphere
has more partners than a search keeps for the fill (neighbours.CANDIDATE_WIDTH), which then
searches again.
"""
from dataclasses import replace

import numpy as np
import pytest

from conftest import particle_scene
from tdem.engine.neighbours import CANDIDATE_WIDTH
from tdem.engine.simulation import Simulation


def packing(seed=3):
    rng = np.random.default_rng(seed)
    # small spheres on a jittered lattice, a few large ones among them, one very large one
    # in the middle that owns every small sphere within its reach
    side = 9
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = (g + rng.uniform(-0.2, 0.2, g.shape)) * 1.0e-3
    r = rng.uniform(0.3e-3, 0.42e-3, len(x))
    big = rng.choice(len(x), 12, replace=False)
    r[big] = 0.6e-3
    centre = np.argmin(np.linalg.norm(x - x.mean(axis=0), axis=1))
    r[centre] = 1.5e-3
    # keep spheres from sitting inside the very large one
    keep = (np.linalg.norm(x - x[centre], axis=1) > 1.2e-3) | (np.arange(len(x)) == centre)
    return x[keep], r[keep]


def brute_force_owned(x, r, skin):
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    near = d < r[:, None] + r[None, :] + skin
    n = len(x)
    idx = np.arange(n)
    owner = (r[:, None] > r[None, :]) | ((r[:, None] == r[None, :]) & (idx[:, None] < idx[None, :]))
    np.fill_diagonal(near, False)
    return {(i, j) for i, j in zip(*np.nonzero(near & owner))}


def tables(sim):
    e = sim.engine
    off, cnt = e.read("own_off"), e.read("own_cnt")
    pair_j = e.read("pair_j")
    owned = [(i, int(pair_j[k])) for i in range(sim.n_particles) for k in range(off[i], off[i] + cnt[i])]
    dn_off, dn_cnt, dn_pair = e.read("dn_off"), e.read("dn_cnt"), e.read("dn_pair")
    owner_of_slot = {k: i for i in range(sim.n_particles) for k in range(off[i], off[i] + cnt[i])}
    reverse = {(owner_of_slot[int(dn_pair[q])], j) for j in range(sim.n_particles)
               for q in range(dn_off[j], dn_off[j] + dn_cnt[j])}
    return owned, reverse, cnt


@pytest.mark.parametrize("serial", [True, False])
def test_pair_tables_hold_every_pair_within_the_skin_once_at_its_owner(serial):
    x, r = packing()
    scene = particle_scene(x, r, skin=0.3)
    scene = replace(scene, simulation=replace(scene.simulation, serial_below_particles=10**9 if serial else 0))
    sim = Simulation(scene)
    assert sim.serial == serial
    skin = float(sim.engine.read("skin")[0])
    owned, reverse, cnt = tables(sim)
    expected = brute_force_owned(sim.positions_m(), r, skin)
    assert len(owned) == len(set(owned)), "a pair is listed twice"
    assert set(owned) == expected
    assert reverse == expected
    # the very large sphere went through the second search, the rest through the kept partners
    assert cnt.max() > CANDIDATE_WIDTH
    assert np.count_nonzero(cnt <= CANDIDATE_WIDTH) > 0.9 * len(cnt)


def mini_positions(overrides, steps=1500, every=500):
    from tdem.scene import load_scene

    sim = Simulation(load_scene("scenes/orss_mini.toml", overrides))
    out = []
    for _ in range(steps // every):
        sim.step(every)
        out.append(sim.positions_m().copy())
    return out, sim


def test_the_skin_does_not_change_a_runs_bits():
    # a wider skin lists more candidates, rebuilds at other times and from other cells: the
    # forces are summed in partner order all the same
    narrow, a = mini_positions(["simulation.neighbour_skin_fraction=0.3", "simulation.adaptive_skin=false"])
    wide, b = mini_positions(["simulation.neighbour_skin_fraction=0.9", "simulation.adaptive_skin=false"])
    assert a.n_rebuilds > b.n_rebuilds
    assert int(b.engine.read("n_pairs")[0]) > int(a.engine.read("n_pairs")[0])
    for x, y in zip(narrow, wide):
        assert np.array_equal(x, y)


def gas(adaptive, steps=3000):
    """Spheres flying at about 3 m/s in all directions, some colliding: a table lasts a few steps."""
    rng = np.random.default_rng(7)
    n = 120
    x = rng.uniform(0.0, 0.012, (n, 3))
    keep = [0]
    for i in range(1, n):
        if np.min(np.linalg.norm(x[keep] - x[i], axis=1)) > 2.4e-3:
            keep.append(i)
    x = x[keep]
    v = rng.normal(0.0, 3.0, x.shape)
    scene = particle_scene(x, np.full(len(x), 1.0e-3), v, restitution=0.8, friction=0.3, dt=1.0e-6, skin=0.05)
    scene = replace(scene, simulation=replace(scene.simulation, adaptive_skin=adaptive))
    sim = Simulation(scene)
    sim.step(steps)
    return sim, v


def test_a_table_rebuilt_every_few_steps_gets_a_wider_skin_and_the_same_bits():
    from tdem.engine import skin

    (fixed, v0), (adapted, _) = gas(False), gas(True)
    # spheres collided (with friction: the tangential history is carried between tables)
    assert np.count_nonzero(np.linalg.norm(fixed.state()["velocity"] - v0, axis=1) > 0.1) > 10
    assert np.array_equal(fixed.positions_m(), adapted.positions_m())
    assert np.array_equal(fixed.state()["angular_velocity"], adapted.state()["angular_velocity"])
    scene_skin = fixed.model.skin_m
    assert fixed.engine.largest_skin_m(0) == scene_skin
    assert adapted.engine.largest_skin_m(0) == pytest.approx(skin.MAX_FACTOR * scene_skin)
    assert adapted.n_rebuilds < 0.5 * fixed.n_rebuilds


class _Model:
    def __init__(self, radius, skin_m, capacity):
        from types import SimpleNamespace

        self.skin_m, self.pair_capacity = skin_m, capacity
        self.assembly = SimpleNamespace(radius=np.asarray(radius))


def test_skin_control_grows_to_its_cap_stops_at_the_pair_table_and_shrinks_back():
    from tdem.engine import skin

    r = np.full(100, 1.0e-3)
    ctl = skin.SkinControl([_Model(r, 1.0e-4, 10_000), _Model(r, 1.0e-4, 300)])
    often = skin.WINDOW_STEPS // skin.GROW_BELOW_STEPS + 1
    rebuilds, active = np.zeros(2, int), np.ones(2, int)
    grown = []
    for _ in range(8):
        rebuilds += often
        grown.append(ctl.changes(rebuilds, np.array([200, 200]), active))
    widths = [c[0].skin_m for c in grown if c]
    assert widths[0] == pytest.approx(skin.GROWTH * 1.0e-4) and grown[0][0].rebuild_now
    assert max(widths) == pytest.approx(skin.MAX_FACTOR * 1.0e-4)
    # the second replica's table of 300 would pass half full: it keeps the scene's skin
    assert all(c.replica == 0 for changes in grown for c in changes)
    # a wider cell keeps the 27-cell search for a sphere of the bulk
    assert grown[0][0].cell_m == pytest.approx(2.0e-3 + skin.GROWTH * 1.0e-4)
    assert set(grown[0][0].reach) == {1}
    # rare rebuilds: back to the scene's skin, no rebuild needed for a narrower one
    narrower = [ctl.changes(rebuilds, np.array([200, 200]), active) for _ in range(8)]
    assert not any(c.rebuild_now for changes in narrower for c in changes)
    assert ctl.replicas[0].skin_m == pytest.approx(1.0e-4)
