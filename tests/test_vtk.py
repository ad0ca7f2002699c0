"""VTK export: files written with meshio read back with meshio carry the engine's arrays."""
from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np
import pytest

from tdem.output.vtk import PVD_NAME, VtkSeriesWriter, read_pvd, walls_from_sim, write_pvd, write_vtu_snapshot

REPO = Path(__file__).resolve().parents[1]
MINI_SCENE = REPO / "scenes" / "orss_mini.toml"


@pytest.fixture(scope="module")
def mini_sim():
    import tdem

    if not MINI_SCENE.exists():
        pytest.skip(f"{MINI_SCENE} is not there yet")
    return tdem.Simulation.from_scene(tdem.load_scene(MINI_SCENE))


def test_series_of_a_real_run_reads_back(mini_sim, tmp_path):
    sim = mini_sim
    out = tmp_path / "vtk"
    writer = VtkSeriesWriter(out)
    expected = []
    for k in range(2):
        if k:
            sim.step(30)
        expected.append((sim.time_s, sim.state(), sim.bonds(), walls_from_sim(sim)))
        writer.write(sim)
    pvd = writer.close()
    assert pvd == out / PVD_NAME

    listed = read_pvd(pvd)
    n_walls = len(sim.scene.walls)
    has_bonds = len(expected[0][2]) > 0
    per_snapshot = 1 + int(has_bonds) + int(n_walls > 0)
    assert len(listed) == 2 * per_snapshot
    assert [t for t, _, _ in listed] == [e[0] for e in expected for _ in range(per_snapshot)]
    for _, part, name in listed:
        assert (out / name).is_file()
        assert part == ("particles", "bonds", "walls").index(name.split("_")[0])

    for k, (t, st, b, walls) in enumerate(expected):
        p = meshio.read(out / f"particles_{k:05d}.vtu")
        assert np.allclose(p.points, st["position"], rtol=0, atol=0)       # f64, lossless
        assert p.cells[0].type == "vertex" and len(p.cells[0].data) == sim.n_particles
        assert np.array_equal(p.point_data["radius_m"], st["radius"])
        assert np.array_equal(p.point_data["velocity_m_per_s"], st["velocity"])
        assert np.allclose(p.point_data["speed_m_per_s"], np.sqrt((st["velocity"] ** 2).sum(axis=1)))
        assert np.array_equal(p.point_data["region"], st["region"])

        if has_bonds:
            bm = meshio.read(out / f"bonds_{k:05d}.vtu")
            lines = bm.cells_dict["line"]
            assert np.array_equal(lines[:, 0], b.i) and np.array_equal(lines[:, 1], b.j)
            assert np.array_equal(bm.cell_data["broken"][0], (~b.intact).astype(int))
            assert np.array_equal(bm.cell_data["normal_ratio"][0], b.normal_ratio)
            assert np.array_equal(bm.cell_data["shear_ratio"][0], b.shear_ratio)
            ratio = np.maximum(np.maximum(b.normal_ratio, np.abs(b.shear_ratio)), 0.0)
            assert np.array_equal(bm.cell_data["stress_ratio"][0], ratio)
            assert np.array_equal(bm.cell_data["break_mode"][0], b.break_mode)
            # a bond's line joins the two particle centres of this snapshot
            seg = bm.points[lines]
            assert np.allclose(seg[:, 0], st["position"][b.i]) and np.allclose(seg[:, 1], st["position"][b.j])

        if n_walls:
            wm = meshio.read(out / f"walls_{k:05d}.vtu")
            quads = wm.points[wm.cells_dict["quad"]]
            assert quads.shape == (n_walls, 4, 3)
            for w, (wall, q) in enumerate(zip(sim.scene.walls, quads)):
                assert np.allclose(q.mean(axis=0), walls["points_m"][w])
                area_vec = 0.5 * sum(np.cross(q[c], q[(c + 1) % 4]) for c in range(4))
                n = np.asarray(wall.normal, float) / np.linalg.norm(wall.normal)
                assert np.allclose(area_vec, wall.size_m[0] * wall.size_m[1] * n)
            assert np.array_equal(wm.cell_data["force_N"][0], walls["forces_N"])


def test_hand_made_snapshot_and_collection(tmp_path):
    state = {
        "position": np.array([[0.0, 0, 0], [1e-3, 0, 0], [0, 2e-3, 0]]),
        "velocity": np.array([[3e-3, 4e-3, 0], [0, 0, 0], [0, 0, -1e-3]]),
        "radius": np.array([5e-4, 5e-4, 4e-4]),
        "region": np.array([1, 2, 2]),
    }
    bonds = {"i": [0, 1], "j": [1, 2], "intact": [True, False], "normal_ratio": [0.3, 1.2],
             "shear_ratio": [-0.6, 0.1]}
    entry = write_vtu_snapshot(tmp_path, 7, 0.25, state, bonds, walls=None)
    assert entry == (0.25, ["particles_00007.vtu", "bonds_00007.vtu"])
    p = meshio.read(tmp_path / "particles_00007.vtu")
    assert np.allclose(p.point_data["speed_m_per_s"], [5e-3, 0.0, 1e-3])
    bm = meshio.read(tmp_path / "bonds_00007.vtu")
    assert np.allclose(bm.cell_data["stress_ratio"][0], [0.6, 1.2])
    assert np.array_equal(bm.cell_data["broken"][0], [0, 1])
    assert np.isnan(bm.cell_data["break_time_s"][0]).all()
    # no bonds at all: no bonds file, and the collection still lists the particles
    entry2 = write_vtu_snapshot(tmp_path, 8, 0.5, state, {"i": [], "j": [], "intact": [],
                                                          "normal_ratio": [], "shear_ratio": []})
    assert entry2 == (0.5, ["particles_00008.vtu"])
    write_pvd(tmp_path, [entry, entry2])
    assert read_pvd(tmp_path / PVD_NAME) == [
        (0.25, 0, "particles_00007.vtu"), (0.25, 1, "bonds_00007.vtu"), (0.5, 0, "particles_00008.vtu")]
    assert not list(tmp_path.glob(".*.tmp")) and not list(tmp_path.glob(".*vtu"))   # atomic: no leftovers
