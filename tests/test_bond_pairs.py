"""Bond pair search against brute force and lattice coordination numbers."""
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from tdem.specimen.bonds import bond_statistics, find_bond_pairs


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
    # B / N counts each bond once; 2 B / N is the mean number of bonds at a sphere
    assert stats["bonds_per_particle"] == pytest.approx(3 * k * k * (k - 1) / k**3)
    assert stats["coordination_number"] == pytest.approx(2 * 3 * k * k * (k - 1) / k**3)
    assert stats["n_isolated"] == 0
    assert stats["max_bonds_on_one_particle"] == 6
    # sqrt 2 < 1.42 < sqrt 3: the edge neighbours join, the body diagonals do not
    assert len(find_bond_pairs(x, r, 1.42)) == 3 * k * k * (k - 1) + 6 * k * (k - 1) ** 2


def test_bond_statistics_counts():
    # a hand-built list: 0-1, 1-2 on four spheres; sphere 3 has no bond
    pairs = np.array([[0, 1], [1, 2]])
    stats = bond_statistics(pairs, 4)
    assert stats["n_bonds"] == 2
    assert stats["bonds_per_particle"] == pytest.approx(2 / 4)   # B / N
    assert stats["coordination_number"] == pytest.approx(4 / 4)  # 2 B / N = mean degree (1 + 2 + 1 + 0) / 4
    assert stats["n_isolated"] == 1
    assert stats["max_bonds_on_one_particle"] == 2


def test_bond_statistics_by_region():
    # spheres 0, 1 cortex; 2, 3, 4 pith
    region = np.array([1, 1, 2, 2, 2])
    pairs = np.array([[0, 1], [1, 2], [0, 3], [2, 3], [3, 4], [2, 4]])
    stats = bond_statistics(pairs, 5, region)
    assert (stats["n_bonds_cortex_cortex"], stats["n_bonds_cortex_pith"], stats["n_bonds_pith_pith"]) == (1, 2, 3)
    assert stats["bonds_per_particle"] == pytest.approx(6 / 5)
    assert stats["coordination_number"] == pytest.approx(12 / 5)


def test_paper_counts_are_bonds_over_particles():
    # the paper: 156,638 bonds on 34,054 spheres, "4.60"
    pairs = np.zeros((156_638, 2), np.int64)
    stats = bond_statistics(pairs, 34_054)
    assert round(stats["bonds_per_particle"], 2) == 4.60
    assert round(stats["coordination_number"], 2) == 9.20


def test_contact_radius_factor_for_a_target_count():
    from tdem.specimen.bonds import contact_radius_factor_for

    rng = np.random.default_rng(3)
    x = rng.random((600, 3)) * 6e-3
    r = rng.uniform(0.2e-3, 0.35e-3, 600)
    for target in (1.5, 3.0, 4.6):
        f = contact_radius_factor_for(x, r, target)
        got = len(find_bond_pairs(x, r, f)) / len(r)
        assert target <= got < target + 0.05
        # brute force: the factor sits midway between the k-th and the next pair's d / (r_i + r_j),
        # so the last pair bonded has a margin to the separation limit
        from scipy.spatial.distance import pdist
        ratio = np.sort(pdist(x) / pdist(r[:, None], lambda a, b: a[0] + b[0]))
        k = int(np.ceil(target * len(r)))
        assert ratio[k - 1] < f < ratio[k]
        assert f == pytest.approx(0.5 * (ratio[k - 1] + ratio[k]), rel=1e-12)
    with pytest.raises(ValueError, match="bonds per particle"):
        contact_radius_factor_for(x, r, 1000.0)


def test_empty_and_single_inputs():
    assert find_bond_pairs(np.zeros((1, 3)), np.ones(1), 1.1).shape == (0, 2)
    far = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    assert find_bond_pairs(far, np.ones(2), 1.1).shape == (0, 2)


def test_target_count_mode_on_the_mini_packing():
    from pathlib import Path

    from tdem.specimen import assemble
    from tdem.prepare import prepare
    from tdem.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "scenes" / "orss_mini.toml")
    assert scene.bond.target_bonds_per_particle == pytest.approx(4.60)
    a = assemble(scene)
    model = prepare(scene, a)
    pairs = model.bond_pairs
    assert len(pairs) / a.n_particles == pytest.approx(4.60, abs=0.05)
    # the chosen factor is reported in the model's bond law, and bonds exactly the pairs within it
    factor = model.bond.contact_radius_factor
    assert factor > 1.0
    d = np.linalg.norm(a.position[:, None, :] - a.position[None, :, :], axis=2)
    within = d <= factor * (a.radius[:, None] + a.radius[None, :])
    np.fill_diagonal(within, False)
    assert int(within.sum()) // 2 == len(pairs)


def test_count_and_range_are_mutually_exclusive(tmp_path):
    from pathlib import Path

    from tdem.errors import SceneError
    from tdem.scene import load_scene

    text = (Path(__file__).resolve().parents[1] / "scenes" / "orss_mini.toml").read_text()
    bad = tmp_path / "both.toml"
    bad.write_text(text.replace("target_bonds_per_particle = 4.60", "target_bonds_per_particle = 4.60\n"
                                "contact_radius_factor = 1.2"))
    with pytest.raises(SceneError, match="contact_radius_factor .* or target_bonds_per_particle") as err:
        load_scene(bad)
    assert "\n" not in str(err.value) and "both.toml" in str(err.value)
