"""Shared helpers: small scenes built directly from the typed dataclasses.

Engine tests construct Scene objects in code so they test the physics, not
the TOML loader (which has its own tests).
"""
import os

import numpy as np
import pytest

from tdem.scene.schema import (Interaction, Material, ParticleBody, Scene, SimulationConfig,
                               Wall)

os.environ.setdefault("TDEM_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".tdem-cache"))
# A `tdem run` the tests start would split itself between the cores when they look idle, and its
# workers' barriers would then wait whenever the other pytest worker takes a core: the suite runs
# without the automatic split (tests/test_machine_split.py checks it with the variable unset)
os.environ.setdefault("TDEM_AUTO_SPLIT", "0")

# Backend and precision of the scenes built here: the CPU in f64, unless a test process for
# another runtime (tests/test_vulkan.py runs these checks on Vulkan in f32) sets them
BACKEND_ENV, PRECISION_ENV = "TDEM_TEST_BACKEND", "TDEM_TEST_PRECISION"


def scene_runtime() -> dict:
    return {"backend": os.environ.get(BACKEND_ENV, "cpu"), "precision": os.environ.get(PRECISION_ENV, "f64")}


def material(name="glass", density=2800.0, poisson=0.2, shear_modulus=2.0e10):
    return Material(name, density, poisson, shear_modulus)


def particle_scene(positions, radii, velocities=None, angular_velocities=None, *, walls=(), mats=None,
                   interactions=None, restitution=1.0, friction=0.0, rolling=0.0, dt=None, duration=None,
                   gravity=(0.0, 0.0, 0.0), bond=None, bonds=None, materials=None, dt_fraction=0.2,
                   local_damping=0.0, skin=0.3):
    mats = mats or (material(), material("steel", 7850.0, 0.3, 7.94e10))
    names = [m.name for m in mats]
    if interactions is None:
        interactions = tuple(Interaction((a, b), restitution, friction, rolling)
                             for k, a in enumerate(names) for b in names[k:])
    body = ParticleBody(
        "particles", names[0], tuple(map(tuple, np.asarray(positions, float))),
        tuple(np.asarray(radii, float).tolist()),
        None if velocities is None else tuple(map(tuple, np.asarray(velocities, float))),
        None if angular_velocities is None else tuple(map(tuple, np.asarray(angular_velocities, float))),
        materials=materials,
        bonds=None if bonds is None else tuple(map(tuple, np.asarray(bonds, int))),
    )
    return Scene(
        simulation=SimulationConfig(dt_s=dt, duration_s=duration, gravity_m_per_s2=tuple(gravity),
                                    dt_fraction=dt_fraction, local_damping=local_damping,
                                    neighbour_skin_fraction=skin, **scene_runtime()),
        materials=tuple(mats), interactions=tuple(interactions), bodies=(body,), walls=tuple(walls),
        bond=bond,
    )


def floor(material="steel", point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), name="floor", velocity=(0.0, 0.0, 0.0)):
    return Wall(name, "plane", tuple(point), tuple(normal), material, tuple(velocity))


def reduced_moduli(m1: Material, m2: Material):
    e_star = 1.0 / ((1 - m1.poisson**2) / m1.youngs_modulus_Pa + (1 - m2.poisson**2) / m2.youngs_modulus_Pa)
    g_star = 1.0 / ((2 - m1.poisson) / m1.shear_modulus_Pa + (2 - m2.poisson) / m2.shear_modulus_Pa)
    return e_star, g_star


@pytest.fixture(scope="session")
def taichi_cpu():
    from tdem.engine.runtime import ensure_runtime

    return ensure_runtime("cpu", "f64")


# The suite runs on two processes (pytest -n 2 --dist loadfile --no-loadscope-reorder, README):
# each file stays on one worker, so a module fixture that runs simulations runs once, and files
# are handed out in this order, the longest first, so that no long file starts last while the
# other worker idles. CPU seconds per file: docs/testing.md. Files not listed follow in the
# usual order.
LONGEST_FIRST = ["test_loop.py", "test_loop_last_bits.py", "test_vulkan.py", "test_ensemble.py",
                 "test_parallel_bond.py", "test_orss_compression.py", "test_viewer.py", "test_hertz_mindlin.py",
                 "test_loop_analytic.py", "test_benchmarks_smoke.py", "test_scenes.py", "test_reliability.py",
                 "test_backends.py", "test_precision.py"]


# Files whose fixtures or tests step whole specimens (the mini or coarse stalk) or sweeps of
# runs: marked `simulation`, left out of the quick default run (pyproject.toml addopts)
SIMULATION_FILES = {"test_loop.py", "test_loop_last_bits.py", "test_vulkan.py", "test_ensemble.py",
                    "test_orss_compression.py", "test_viewer.py", "test_benchmarks_smoke.py",
                    "test_engine_reuse.py", "test_scenes.py", "test_reliability.py"}


def pytest_collection_modifyitems(session, config, items):
    for item in items:
        if item.path.name in SIMULATION_FILES:
            item.add_marker(pytest.mark.simulation)
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))   # stable: order within a file kept
