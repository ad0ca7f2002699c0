"""The shipped scenes load, and the paper-size stalk builds and steps on the CPU."""
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENES = sorted((ROOT / "scenes").glob("*.toml"))


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_scene_loads(path):
    from tdem.scene import load_scene

    scene = load_scene(path)
    assert scene.bodies


def test_orss_scenes_share_the_papers_physics():
    from tdem.scene import load_scene

    paper, coarse, mini = (load_scene(ROOT / "scenes" / f"orss_{n}.toml") for n in ("paper", "coarse", "mini"))
    for s in (paper, coarse, mini):
        assert s.materials[0].shear_modulus_Pa == 4.56e6 and s.materials[0].poisson == 0.4
        assert s.bond.disk_radius_m == pytest.approx(0.78e-3)
        assert s.bond.normal_stiffness_per_area_N_per_m3 == pytest.approx(4.61e7)
        assert s.bond.shear_stiffness_per_area_N_per_m3 == pytest.approx(5.21e7)
        assert s.interactions[0].static_friction == pytest.approx(0.47)
        assert s.bond.break_on_separation
    # 500 mm/min is the paper's platen; the coarse and mini scenes speed it up
    assert paper.loading_wall.velocity_m_per_s[2] == pytest.approx(-500e-3 / 60)
    assert paper.bodies[0].length_m == pytest.approx(19.8e-3)
    assert paper.simulation.density_scale == 1.0


def test_paper_packing_ships_with_the_scene():
    # building it takes about 25 minutes on one core, so it ships in scenes/packings/;
    # a builder change that moves the key must ship the new packing too
    from tdem.specimen.cache import SHIPPED_DIR
    from tdem.specimen.stalk import packing_key
    from tdem.scene import load_scene

    scene = load_scene(ROOT / "scenes" / "orss_paper.toml")
    assert scene.bodies[0].release_to_rest
    grown = load_scene(ROOT / "scenes" / "orss_paper.toml", ["bodies.0.pith.release_to_rest=false"])
    # the released packing, and the grown one it starts from (for a run without the release)
    for body in (scene.bodies[0], grown.bodies[0]):
        key = packing_key(body, scene.simulation.seed)
        assert (SHIPPED_DIR / f"{key}.npz").is_file() and (SHIPPED_DIR / f"{key}.json").is_file(), (
            "scenes/packings/ lacks the paper packing for this builder: run "
            "python benchmarks/prepare_packings.py --seeds 1 --ship")


@pytest.mark.slow
def test_paper_stalk_has_the_papers_counts_and_steps_on_cpu():
    from tdem.specimen.bonds import bond_statistics
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    scene = load_scene(ROOT / "scenes" / "orss_paper.toml")
    sim = Simulation(scene)
    info = sim.assembly.info["stalk"]
    # the paper: 264 cortex + 30,272 small + 3,518 large = 34,054 spheres, 156,638 bonds, 43.3 % filling rate
    assert (info["n_cortex"], info["n_pith_small"], info["n_pith_large"]) == (264, 30_272, 3_518)
    r, pith = sim.assembly.radius, sim.assembly.region == 2
    rate = np.sum(4.0 / 3.0 * np.pi * r[pith] ** 3) / (np.pi * 7.5e-3**2 * 19.8e-3)
    # grown to 43.3 %, past jamming, then released to rest and scaled back to 15 mm: the
    # radii shrink by the release scale, and the spheres are the paper's 0.4 / 0.6 mm again
    assert info["grown_filling_rate"] == pytest.approx(0.433, abs=1e-3)
    assert rate == pytest.approx(0.433 * info["release_scale"] ** 3, abs=2e-3)
    from tdem.specimen.stalk import MODE_LARGE, MODE_SMALL, build_stalk

    packing = build_stalk(scene.bodies[0], scene.simulation.seed)   # the shipped one: its size modes
    # the scene numbers its spheres along a space-filling curve (particle_order = "spatial"): the
    # same spheres as the builder's, in another order
    np.testing.assert_array_equal(np.sort(packing.radius), np.sort(r))
    assert 2 * np.mean(packing.radius[packing.mode == MODE_SMALL]) == pytest.approx(0.4e-3, rel=0.01)
    assert 2 * np.mean(packing.radius[packing.mode == MODE_LARGE]) == pytest.approx(0.6e-3, rel=0.01)
    assert info["max_initial_overlap_ratio"] < 1e-4        # at rest: nothing presses when the bonds form
    b = sim.bonds()
    counts = bond_statistics(np.stack([b.i, b.j], axis=1), sim.n_particles, sim.assembly.region)
    assert counts["bonds_per_particle"] == pytest.approx(4.60, abs=0.05)
    # the pith fills up to and between the cortex spheres: every cortex sphere is bonded to it
    reg = sim.assembly.region
    cortex_pith = (reg[b.i] == 1) & (reg[b.j] == 2) | (reg[b.i] == 2) & (reg[b.j] == 1)
    assert counts["n_bonds_cortex_pith"] == int(np.count_nonzero(cortex_pith))
    ends = np.concatenate([b.i[cortex_pith], b.j[cortex_pith]])
    assert np.all(np.isin(np.flatnonzero(reg == 1), ends))
    # every bonded pair lies within the chosen contact radius, brute force on the bond list
    x = sim.positions_m()
    d = np.linalg.norm(x[b.i] - x[b.j], axis=1)
    assert np.all(d <= sim.scene.bond.contact_radius_factor * (r[b.i] + r[b.j]) * (1 + 1e-12))
    sim.step(3)
    assert sim.steps == 3 and np.all(np.isfinite(sim.positions_m()))
