"""Bond pair search against brute force and lattice coordination numbers."""
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from tdem.build.bonds import bond_statistics, find_bond_pairs


def brute_force_pairs(x, r, factor):
    d = cdist(x, x)
    reach = factor * (r[:, None] + r[None, :])
    i, j = np.nonzero(np.triu(d <= reach, k=1))
    return set(zip(i.tolist(), j.tolist()))


@pytest.mark.parametrize("factor", [1.0, 1.1, 1.5])
def test_matches_brute_force_on_random_polydisperse_spheres(factor):
    rng = np.random.default_rng(7)
    n = 1500
    # three very different sizes, like pith (0.2, 0.3 mm) beside cortex (0.9 mm)
    r = rng.choice([0.2e-3, 0.3e-3, 0.9e-3], size=n, p=[0.8, 0.15, 0.05])
    r = r * rng.uniform(0.9, 1.1, size=n)
    x = rng.uniform(0.0, 12e-3, size=(n, 3))
    pairs = find_bond_pairs(x, r, factor)
    assert pairs.dtype == np.int64 and pairs.shape[1] == 2
    assert np.all(pairs[:, 0] < pairs[:, 1])
    expected = brute_force_pairs(x, r, factor)
    assert len(expected) > 100
    assert set(map(tuple, pairs.tolist())) == expected
    assert len(pairs) == len(expected)  # no duplicates
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    assert np.array_equal(order, np.arange(len(pairs)))


def test_pair_at_exactly_the_contact_radius_is_bonded():
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    r = np.array([0.5, 0.5, 0.5])
    pairs = find_bond_pairs(x, r, 1.0)
    assert pairs.tolist() == [[0, 1]]


def test_simple_cubic_lattice_has_six_neighbours_inside():
    # spheres touching on a cubic lattice: factor 1.1 reaches the 6 face
    # neighbours (distance 2r) but not the edge ones (2r sqrt 2)
    k = 6
    r0 = 0.25e-3
    g = np.arange(k) * 2.0 * r0
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    r = np.full(len(x), r0)
    pairs = find_bond_pairs(x, r, 1.1)
    assert len(pairs) == 3 * k * k * (k - 1)
    stats = bond_statistics(pairs, len(x))
    assert stats["bonds_per_particle"] == pytest.approx(2 * 3 * k * k * (k - 1) / k**3)
    assert stats["n_isolated"] == 0
    assert stats["max_bonds_on_one_particle"] == 6
    # sqrt 2 < 1.42 < sqrt 3: the edge neighbours join, the body diagonals do not
    assert len(find_bond_pairs(x, r, 1.42)) == 3 * k * k * (k - 1) + 6 * k * (k - 1) ** 2


def test_bond_statistics_counts():
    pairs = np.array([[0, 1], [1, 2]])
    stats = bond_statistics(pairs, 4)
    assert stats["n_bonds"] == 2
    assert stats["bonds_per_particle"] == pytest.approx(1.0)
    assert stats["n_isolated"] == 1
    assert stats["max_bonds_on_one_particle"] == 2


def test_empty_and_single_inputs():
    assert find_bond_pairs(np.zeros((1, 3)), np.ones(1), 1.1).shape == (0, 2)
    far = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    assert find_bond_pairs(far, np.ones(2), 1.1).shape == (0, 2)
