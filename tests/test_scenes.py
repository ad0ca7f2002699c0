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


@pytest.mark.slow
def test_paper_stalk_builds_and_steps_on_cpu():
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    scene = load_scene(ROOT / "scenes" / "orss_paper.toml")
    sim = Simulation(scene)
    info = sim.assembly.info["stalk"]
    assert info["n_cortex"] == 11 * 24
    assert sim.n_particles > 25_000
    assert info["pith_solid_fraction"] >= 0.55
    assert sim.n_bonds > 3 * sim.n_particles
    x0 = sim.positions_m()
    sim.step(3)
    assert sim.steps == 3 and np.all(np.isfinite(sim.positions_m()))
    assert sim.n_intact_bonds() == sim.n_bonds
    assert np.abs(sim.positions_m() - x0).max() < 1e-6
