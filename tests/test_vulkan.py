"""The GPU code path on every machine: Taichi's Vulkan backend on a software Vulkan device.

Vulkan compiles the kernels through a GPU code generator (SPIR-V) and runs
every top-level loop as a massively parallel launch, like CUDA; on a machine
without a GPU, Mesa's lavapipe (``apt-get install mesa-vulkan-drivers``,
.ci/install-vulkan.sh) provides the device. It is ~100x slower than the CPU
kernel, so the checks are short. Taichi allows one ti.init per process, so
the Vulkan checks run in one subprocess (and the CPU references of the mini
scene in two more, f32 and f64, at the same time); each test reads its result.

Checks (docs/gpu.md): the analytic bonded pair and the Hertz impacts (the
CPU tests' own checks, with f32 tolerances where round-off matters), the
compensated f32 drift, a short run of the mini stalk against the CPU, and
whether Vulkan repeats its own bits.

Select them with ``pytest -m vulkan``; they skip where no Vulkan device exists.
"""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.vulkan

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
MINI_STEPS = 300          # the platen has pressed the stalk for ~240 steps (~0.08 mm)

# lavapipe costs tens of ms per step whatever the size (launch overhead), so the checks take
# fewer steps than on the CPU: 100 per bond load case, 250 per Hertz contact
BOND_STEPS = 100
STEPS_PER_CONTACT = 250
# f32 tolerances of the bond checks (see tests/test_parallel_bond.py): BOND_STEPS increments of
# a few roundings of 2^-24 each (rel), single-operation round-off for vanishing terms (zero)
F32_REL = BOND_STEPS * 4 * 2.0**-24
F32_ZERO = 8 * 2.0**-24

COMMON = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, {tests!r})
    import numpy as np
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    def mini(backend, precision, steps):
        # no settling: the few hundred steps compared are the platen pressing the stalk
        scene = load_scene({mini!r}, [f'simulation.backend="{{backend}}"', f'simulation.precision="{{precision}}"',
                                      'simulation.settle_time=0'])
        sim = Simulation(scene)
        sim.step(steps)
        return sim, dict(arch=sim.arch, steps=sim.steps, force_N=sim.loading_force_N(),
                         intact_bonds=sim.n_intact_bonds(), kinetic_energy_J=sim.kinetic_energy_J())

    def rebuild_pair():
        # Two spheres pressed together (external forces at the Hertz overlap they hold) that
        # slide on each other at 1 mm/s while both fly at 10 m/s: the flight triggers neighbour
        # rebuilds while the contact holds a tangential history, which must carry over
        from conftest import particle_scene
        r, press = 1e-3, 0.05
        e_star = 1.0 / (2 * (1 - 0.2**2) / (2 * 2.0e10 * 1.2))
        delta = (3 * press / (4 * e_star * (r / 2) ** 0.5)) ** (2.0 / 3.0)
        scene = particle_scene([[0, 0, 0], [0, 0, 2 * r - delta]], [r, r], [[10.0, 0, 0], [10.0, 1e-3, 0]],
                               friction=10.0)
        sim = Simulation(scene)
        sim.set_external_force([[0, 0, press], [0, 0, -press]])
        sim.step(200)
        return dict(arch=sim.arch, rebuilds=sim.n_rebuilds, hist=sim.s.hist.to_numpy()[0].tolist(),
                    force_on_0_N=sim.s.f.to_numpy()[0].tolist())
""")

CPU_SCRIPT = COMMON + textwrap.dedent("""
    sim, out = mini("cpu", sys.argv[1], {steps})
    out["rebuild_pair"] = rebuild_pair()
    print(json.dumps(out))
""")

VULKAN_SCRIPT = COMMON + textwrap.dedent("""
    import dataclasses
    import test_hertz_mindlin as hm
    import test_parallel_bond as pb
    from conftest import floor, particle_scene

    results = {{}}

    def check(name, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            fn(*args, **kwargs)
            results[name] = dict(ok=True)
        except AssertionError as err:
            results[name] = dict(ok=False, error=str(err)[:2000])
        results[name]["seconds"] = round(time.perf_counter() - t0, 1)

    def drift():
        # tests/test_precision.py, shortened to 300 steps of 1e-11 m, 0.01 ulp of the position
        # each: the plain f32 update does not move at all (3.2 ulp short), the compensated one
        # must land within 1 ulp
        wall = floor(point=(0.0, 0.0, -0.01), velocity=(0.0, 0.0, 1e-4), name="moving")
        scene = particle_scene([[0.0, 0.0, 0.01]], [1e-3], [[0.0, 0.0, 1e-4]], walls=(wall,), dt=1e-7,
                               duration=0.02)
        sim = Simulation(scene)
        assert sim.arch == "vulkan", sim.arch
        sim.step(300)
        t = sim.steps * 1e-7
        ulp = float(np.spacing(np.float32(0.01)))
        z, wz = float(sim.positions_m()[0, 2]), float(sim.wall_points_m()[0, 2])
        assert abs(z - (0.01 + 1e-4 * t)) <= ulp, (z, 0.01 + 1e-4 * t)
        assert abs(wz - (-0.01 + 1e-4 * t)) <= ulp, (wz, -0.01 + 1e-4 * t)

    check("drift", drift)
    check("bond_stretch", pb.check_stretch, steps={bsteps}, rel={rel}, zero={zero}, gather_zero={zero})
    check("bond_shear", pb.check_shear, steps={bsteps}, rel={rel})
    check("bond_twist", pb.check_twist, steps={bsteps}, rel={rel}, zero={zero})
    check("bond_bend", pb.check_bend, steps={bsteps}, rel={rel}, zero={zero})
    check("hertz_wall_0.2", hm.check_wall_impact, 0.2, steps_per_contact={spc})
    check("hertz_wall_2.0", hm.check_wall_impact, 2.0, steps_per_contact={spc})
    check("hertz_sphere_sphere", hm.check_sphere_sphere, steps_per_contact={spc})
    t0 = time.perf_counter()
    results["rebuild_pair"] = rebuild_pair()
    results["rebuild_pair"]["seconds"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    sim_a, results["mini"] = mini("vulkan", "f32", {steps})
    sim_b, again = mini("vulkan", "f32", {steps})
    results["mini"]["seconds"] = round(time.perf_counter() - t0, 1)
    results["repeat"] = dict(same_bits=bool(np.array_equal(sim_a.positions_m(), sim_b.positions_m())
                                            and np.array_equal(sim_a.state()["velocity"], sim_b.state()["velocity"])
                                            and sim_a.loading_force_N() == sim_b.loading_force_N()),
                             max_position_diff_m=float(np.abs(sim_a.positions_m() - sim_b.positions_m()).max()))
    print(json.dumps(results))
""")


def _python(script, *args, env=None):
    return subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT, env=env)


def _result(proc, what, timeout):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"{what} failed:\n{err[-3000:]}"
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def vulkan_device():
    probe = subprocess.run([sys.executable, "-c", "from tdem.engine.runtime import available; "
                            "print(available('vulkan'))"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    if probe.returncode != 0 or probe.stdout.strip().splitlines()[-1:] != ["True"]:
        pytest.skip("no Vulkan device: install one (bash .ci/install-vulkan.sh installs Mesa's lavapipe)")
    from tdem.engine.devices import describe

    return describe("vulkan")


@pytest.fixture(scope="module")
def runs(vulkan_device):
    fmt = dict(tests=str(TESTS), mini=str(ROOT / "scenes" / "orss_mini.toml"), steps=MINI_STEPS,
               rel=repr(F32_REL), zero=repr(F32_ZERO), bsteps=BOND_STEPS, spc=STEPS_PER_CONTACT)
    env = dict(os.environ, TDEM_TEST_BACKEND="vulkan", TDEM_TEST_PRECISION="f32")
    vk = _python(VULKAN_SCRIPT.format(**fmt), env=env)
    cpu32 = _python(CPU_SCRIPT.format(**fmt), "f32", env=dict(os.environ, TDEM_TEST_PRECISION="f32"))
    cpu64 = _python(CPU_SCRIPT.format(**fmt), "f64", env=dict(os.environ, TDEM_TEST_PRECISION="f64"))
    out = {"cpu_f32": _result(cpu32, "CPU f32 run", 600), "cpu_f64": _result(cpu64, "CPU f64 run", 600),
           "vulkan": _result(vk, "Vulkan run", 900), "device": vulkan_device}
    # seconds per Vulkan check (shown with pytest -s)
    print("\nVulkan checks (s):", {k: v["seconds"] for k, v in out["vulkan"].items() if "seconds" in v})
    return out


@pytest.mark.parametrize("name", ["drift", "bond_stretch", "bond_shear", "bond_twist", "bond_bend",
                                  "hertz_wall_0.2", "hertz_wall_2.0", "hertz_sphere_sphere"])
def test_vulkan_matches_theory(runs, name):
    res = runs["vulkan"][name]
    assert res["ok"], f"{name} on Vulkan ({runs['device']}): {res.get('error')}"


def test_vulkan_mini_stalk_agrees_with_cpu(runs):
    """Platen force, intact bonds and kinetic energy after MINI_STEPS steps, Vulkan f32 against CPU f32.

    The specimen amplifies round-off (moving one sphere by one ulp changes the force at 0.5 mm by
    3 %, docs/gpu.md), so no fixed bound fits: the allowance is twice what f32 rounding itself does
    to the CPU run (CPU f32 against CPU f64), at least 1e-5 relative. Before the fixes of issue 14
    Vulkan was 27 % off in force at 200 steps.
    """
    vk, c32, c64 = runs["vulkan"]["mini"], runs["cpu_f32"], runs["cpu_f64"]
    assert vk["arch"] == "vulkan" and c32["arch"] == "x64"
    assert vk["steps"] == c32["steps"] == MINI_STEPS
    for key in ("force_N", "kinetic_energy_J"):
        spread = max(abs(c64[key] - c32[key]), 1e-5 * abs(c32[key]))
        assert abs(vk[key] - c32[key]) <= 2 * spread, (key, vk[key], c32[key], c64[key])
    assert abs(vk["intact_bonds"] - c32["intact_bonds"]) <= abs(c64["intact_bonds"] - c32["intact_bonds"]) + 1
    assert c32["force_N"] > 0.01                    # the platen does press the stalk


def test_vulkan_carries_contact_history_across_rebuilds(runs):
    """A sliding contact whose pair flies through neighbour rebuilds: same history as on the CPU.

    The tangential spring oscillates with a period of ~90 steps and the pair rebuilds every
    ~50: a history dropped or mixed up at a rebuild would change it by its whole size, while
    f32 rounding moves it by 0.3 % (CPU f32 against f64); Vulkan must stay within twice that.
    """
    vk, c32, c64 = (runs[k]["rebuild_pair"] for k in ("vulkan", "cpu_f32", "cpu_f64"))
    assert vk["arch"] == "vulkan"
    assert vk["rebuilds"] == c32["rebuilds"] == c64["rebuilds"] >= 3
    for key, pick in (("hist", slice(None)), ("force_on_0_N", 1)):   # the tangential force is along y
        a, b, c = (np.atleast_1d(np.array(x[key])[pick]) for x in (vk, c32, c64))
        assert np.linalg.norm(b) > 0
        spread = max(np.linalg.norm(c - b), 1e-5 * np.linalg.norm(b))
        assert np.linalg.norm(a - b) <= 2 * spread, (key, a, b, c)


def test_vulkan_repeats_its_own_bits(runs):
    """Measured: two Vulkan runs of the mini scene in one process give the same bits.

    Atomics decide only the order of items in hash buckets and reverse pair tables, and both are
    sorted; every float sum runs in a fixed order. (The CPU kernels are bitwise reproducible for
    the same reason: tests/test_orss_compression.py.)
    """
    rep = runs["vulkan"]["repeat"]
    assert rep["same_bits"], rep
