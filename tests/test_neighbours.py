"""The engine's Verlet pair tables against a brute-force search.

The table must hold every pair within r_i + r_j + skin exactly once, at its owner (the
larger sphere, ties to the lower index), and the reverse table every pair at its partner.
The packing mixes three sizes so that large spheres search several cells and one sphere
has more partners than a search keeps for the fill (scope.CANDIDATE_WIDTH), which then
searches again.
"""
from dataclasses import replace

import numpy as np
import pytest

from conftest import particle_scene
from tdem.engine.scope import CANDIDATE_WIDTH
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
