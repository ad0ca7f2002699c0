"""Parallel bonds against the analytic bond law and beam theory.

Two bonded spheres are driven kinematically (their velocities are prescribed)
so the bond's force and moment can be compared with S A delta, S J theta and
S I theta; breakage is checked against the step where the analytic stress
crosses its critical value; a cantilever of bonded spheres is compared with
Euler-Bernoulli.
"""
import math

import numpy as np
import pytest

from conftest import material, particle_scene
from tdem.engine import bond_law
from tdem.engine.simulation import Simulation
from tdem.scene.schema import BondConfig

R = 1.0e-3
GAP = 1.0e-3 * R          # no Hertz contact between the pair
SOFT = material("stalk", 1000.0, 0.3, 1.0e7)


def bond(kn=1.0e9, kt=2.0e9, sigc=1e30, tauc=1e30, rb=0.8e-3, sep=False, sep_factor=None):
    return BondConfig(kn, kt, sigc, tauc, disk_radius_m=rb, contact_radius_factor=1.1,
                      break_on_separation=sep, separation_factor=sep_factor)


def pair_sim(cfg, dt=1e-7):
    scene = particle_scene([[0, 0, 0], [2 * R + GAP, 0, 0]], [R, R], mats=(SOFT,), bonds=[[0, 1]], bond=cfg,
                           dt=dt)
    sim = Simulation(scene)
    sim.set_kinematic([True, True])
    return sim


def geometry(rb):
    area = math.pi * rb**2
    j = 0.5 * math.pi * rb**4
    return area, j, 0.5 * j


def test_cross_section_is_the_disk_of_radius_rb():
    for rb in (1e-4, 0.8e-3, 2.5e-3):
        np.testing.assert_allclose(bond_law.cross_section(rb), geometry(rb), rtol=1e-15)


def test_bond_time_step_is_the_stiffest_spring_of_the_pair():
    cfg = bond(kn=1.0e9, kt=2.0e9, rb=0.8e-3)
    sim = pair_sim(cfg)
    m = 1000.0 * 4.0 / 3.0 * math.pi * R**3
    area, j, i_bend = geometry(cfg.disk_radius_m)
    # equal spheres: reduced mass m / 2 and reduced inertia (2/5 m R^2) / 2
    translation = math.sqrt(0.5 * m / (max(1.0e9, 2.0e9) * area))
    rotation = math.sqrt(0.5 * 0.4 * m * R**2 / max(2.0e9 * j, 1.0e9 * i_bend))
    assert sim.bond_dt_s == pytest.approx(min(translation, rotation), rel=1e-12)


def test_failure_order_is_tension_shear_separation():
    assert bond_law.reference_mode(2.0, 2.0, 1.0, 1.0, True) == bond_law.MODE_TENSILE
    assert bond_law.reference_mode(0.5, 2.0, 1.0, 1.0, True) == bond_law.MODE_SHEAR
    assert bond_law.reference_mode(0.5, 0.5, 1.0, 1.0, True) == bond_law.MODE_SEPARATION
    assert bond_law.reference_mode(0.5, 0.5, 1.0, 1.0, False) == bond_law.MODE_INTACT
    assert [bond_law.BREAK_MODES[k] for k in range(4)] == ["intact", "tensile", "shear", "separation"]


def test_numpy_reference_gives_the_analytic_stretch_and_twist():
    rb, kn, kt, dt, u, omega = 0.8e-3, 1.0e9, 2.0e9, 1e-7, 1e-3, 2.0
    area, j, _ = geometry(rb)
    n = np.array([1.0, 0.0, 0.0])
    state = (0.0, np.zeros(3), 0.0, np.zeros(3))
    for _ in range(100):
        state = bond_law.reference_update(n, u * n, omega * n, 0.0, *state, kn, kt, rb, dt)
    assert state[0] == pytest.approx(kn * area * u * 100 * dt, rel=1e-12)
    assert state[2] == pytest.approx(-kt * j * omega * 100 * dt, rel=1e-12)
    sigma, tau = bond_law.reference_stresses(*state, rb)
    assert sigma == pytest.approx(kn * u * 100 * dt, rel=1e-12)
    assert tau == pytest.approx(kt * rb * omega * 100 * dt, rel=1e-12)


def test_kernel_law_matches_the_numpy_reference_under_combined_motion():
    """Stretch, shear, twist, bending and spin at once: the kernels and the numpy reference agree."""
    cfg = bond(kn=1.0e9, kt=2.0e9, rb=0.8e-3)
    dt, steps = 1e-7, 300
    sim = pair_sim(cfg, dt=dt)
    r = np.array([R, R])
    v = np.array([[1e-4, -2e-4, 0.5e-4], [6e-4, 3e-4, -2e-4]])
    w = np.array([[3.0, -1.0, 2.0], [-1.5, 4.0, 0.5]])
    sim.set_state(velocity=v, angular_velocity=w)
    x = sim.state()["position"]
    state = (0.0, np.zeros(3), 0.0, np.zeros(3))
    for _ in range(steps):
        x = x + dt * v                       # kinematic spheres drift at their prescribed velocities
        d = x[1] - x[0]
        dist = np.linalg.norm(d)
        n = d / dist
        ci, cj = n * (dist * r[0] / r.sum()), -n * (dist * r[1] / r.sum())
        v_rel = v[1] + np.cross(w[1], cj) - v[0] - np.cross(w[0], ci)
        state = bond_law.reference_update(n, v_rel, w[1] - w[0], 0.5 * np.dot(w[0] + w[1], n), *state,
                                          cfg.normal_stiffness_per_area_N_per_m3,
                                          cfg.shear_stiffness_per_area_N_per_m3, cfg.disk_radius_m, dt)
    sim.step(steps)
    bf = sim.bond_forces()
    f_n, f_t, m_n, m_t = state
    assert bf["f_n"][0] == pytest.approx(f_n, rel=1e-10)
    np.testing.assert_allclose(bf["f_t"][0], f_t, rtol=1e-10, atol=1e-10 * np.linalg.norm(f_t))
    assert bf["m_n"][0] == pytest.approx(m_n, rel=1e-10)
    np.testing.assert_allclose(bf["m_t"][0], m_t, rtol=1e-10, atol=1e-10 * np.linalg.norm(m_t))
    sigma, tau = bond_law.reference_stresses(*state, cfg.disk_radius_m)
    b = sim.bonds()
    assert b.normal_ratio[0] == pytest.approx(sigma / cfg.critical_normal_stress_Pa, rel=1e-10)
    assert b.shear_ratio[0] == pytest.approx(tau / cfg.critical_shear_stress_Pa, rel=1e-10)


# The four load cases are checks with tolerances, shared with tests/test_vulkan.py, which runs
# them on Vulkan in f32 (with fewer steps: lavapipe is slow). Defaults are the CPU f64 ones.
# ``rel``: the bond state is a sum of ``steps`` increments, each exact but for a few
# roundings, so f64 gives it to 1e-9 (f32: steps x a few 2^-24). ``zero``: components that vanish in exact arithmetic, relative to the
# load, are round-off of single operations (f64 1e-12, f32 a few 1e-7), or in the shear case
# the second-order turn of the axis (1e-5, whatever the precision); ``gather_zero``: the same
# for the summed particle forces, exactly zero on the CPU in f64.
def check_stretch(steps=400, rel=1e-9, zero=1e-12, gather_zero=0.0):
    cfg = bond()
    sim = pair_sim(cfg)
    u = 1e-3
    sim.set_state(velocity=[[0, 0, 0], [u, 0, 0]])
    sim.step(steps)
    area, _, _ = geometry(cfg.disk_radius_m)
    delta = u * sim.time_s
    bf = sim.bond_forces()
    assert bf["f_n"][0] == pytest.approx(cfg.normal_stiffness_per_area_N_per_m3 * area * delta, rel=rel)
    assert np.linalg.norm(bf["f_t"][0]) < zero * bf["f_n"][0]
    # the gather puts the pull on both particles, opposite
    f = sim.s.f.to_numpy()
    np.testing.assert_allclose(f[1], [-bf["f_n"][0], 0, 0], rtol=zero, atol=gather_zero * bf["f_n"][0])
    np.testing.assert_allclose(f[0], [bf["f_n"][0], 0, 0], rtol=zero, atol=gather_zero * bf["f_n"][0])


def check_shear(steps=400, rel=1e-9, zero=1e-5):
    cfg = bond()
    sim = pair_sim(cfg)
    u = 1e-4                                 # total shear 4e-9 m: the axis turns by 2e-6 rad
    sim.set_state(velocity=[[0, 0, 0], [0, u, 0]])
    sim.step(steps)
    area, _, _ = geometry(cfg.disk_radius_m)
    delta = u * sim.time_s
    bf = sim.bond_forces()
    expected = cfg.shear_stiffness_per_area_N_per_m3 * area * delta
    assert np.linalg.norm(bf["f_t"][0]) == pytest.approx(expected, rel=rel)
    assert bf["f_t"][0][1] < 0                # resists the motion of j
    assert abs(bf["f_n"][0]) < zero * expected


def check_twist(steps=400, rel=1e-9, zero=1e-12):
    cfg = bond()
    sim = pair_sim(cfg)
    omega = 2.0
    sim.set_state(angular_velocity=[[0, 0, 0], [omega, 0, 0]])
    sim.step(steps)
    _, j, _ = geometry(cfg.disk_radius_m)
    bf = sim.bond_forces()
    assert bf["m_n"][0] == pytest.approx(-cfg.shear_stiffness_per_area_N_per_m3 * j * omega * sim.time_s, rel=rel)
    assert np.linalg.norm(bf["f_t"][0]) < zero * abs(bf["m_n"][0]) / R


def check_bend(steps=400, rel=1e-9, zero=1e-9):
    cfg = bond()
    sim = pair_sim(cfg)
    omega = 2.0
    # opposite spins of equal spheres: the contact point does not slide
    sim.set_state(angular_velocity=[[0, 0, -omega / 2], [0, 0, omega / 2]])
    sim.step(steps)
    _, _, i_bend = geometry(cfg.disk_radius_m)
    bf = sim.bond_forces()
    expected = -cfg.normal_stiffness_per_area_N_per_m3 * i_bend * omega * sim.time_s
    np.testing.assert_allclose(bf["m_t"][0], [0, 0, expected], rtol=rel, atol=rel * abs(expected))
    assert np.linalg.norm(bf["f_t"][0]) < zero * abs(expected) / R


def test_stretch_gives_kn_area_delta():
    check_stretch()


def test_shear_gives_kt_area_delta():
    check_shear()


def test_twist_gives_kt_polar_theta():
    check_twist()


def test_bend_gives_kn_inertia_theta():
    check_bend()


def test_rigid_rotation_builds_no_bond_load():
    cfg = bond()
    dt = 1e-6
    sim = pair_sim(cfg, dt=dt)
    omega = np.array([0.3, -0.5, 2.0])
    centre = np.array([R + GAP / 2, 0, 0])
    x0 = sim.state()["position"] - centre
    for k in range(1, 300):
        theta = np.linalg.norm(omega) * k * dt
        axis = omega / np.linalg.norm(omega)
        # Rodrigues rotation of the initial configuration
        xt = (x0 * math.cos(theta) + np.cross(axis, x0) * math.sin(theta)
              + np.outer(x0 @ axis, axis) * (1 - math.cos(theta)))
        v = np.cross(omega, xt)
        # the drift inside the step lands the pair exactly on the rotated configuration
        sim.set_state(position=xt + centre - v * dt, velocity=v, angular_velocity=[omega, omega])
        sim.step(1)
    area, j, i_bend = geometry(cfg.disk_radius_m)
    bf = sim.bond_forces()
    scale_f = cfg.normal_stiffness_per_area_N_per_m3 * area * 2 * R
    scale_m = cfg.normal_stiffness_per_area_N_per_m3 * i_bend
    assert abs(bf["f_n"][0]) < 1e-9 * scale_f
    assert np.linalg.norm(bf["f_t"][0]) < 1e-9 * scale_f
    assert abs(bf["m_n"][0]) < 1e-9 * scale_m
    assert np.linalg.norm(bf["m_t"][0]) < 1e-9 * scale_m


def break_step(sim, max_steps):
    for _ in range(max_steps):
        sim.step(1)
        if sim.n_intact_bonds() == 0:
            return sim.steps
    return None


def test_tensile_break_at_the_analytic_step():
    cfg = bond(kn=1.0e12, sigc=7.3137e5)
    dt, u = 1e-7, 1e-2
    sim = pair_sim(cfg, dt=dt)
    sim.set_state(velocity=[[0, 0, 0], [u, 0, 0]])
    # sigma = kn delta crosses sigma_c after sigma_c / (kn u dt) steps
    expected = math.floor(cfg.critical_normal_stress_Pa / (cfg.normal_stiffness_per_area_N_per_m3 * u * dt)) + 1
    assert break_step(sim, 2 * expected) == expected
    b = sim.bonds()
    assert b.break_mode[0] == 1
    assert b.break_time_s[0] == pytest.approx(expected * dt, rel=1e-12)
    assert np.allclose(sim.s.f.to_numpy(), 0.0)   # a broken bond pulls no more


def test_shear_break_at_the_analytic_step():
    cfg = bond(kt=1.0e12, tauc=4.4321e5)
    dt, u = 1e-7, 1e-3
    sim = pair_sim(cfg, dt=dt)
    sim.set_state(velocity=[[0, 0, 0], [0, 0, u]])
    expected = math.floor(cfg.critical_shear_stress_Pa / (cfg.shear_stiffness_per_area_N_per_m3 * u * dt)) + 1
    assert break_step(sim, 2 * expected) == expected
    assert sim.bonds().break_mode[0] == 2


def test_pure_bending_breaks_in_tension_at_the_analytic_step():
    rb = 0.8e-3
    cfg = bond(kn=1.0e12, sigc=6.1234e5, rb=rb)
    dt, omega = 1e-7, 2.0
    sim = pair_sim(cfg, dt=dt)
    sim.set_state(angular_velocity=[[0, -omega / 2, 0], [0, omega / 2, 0]])
    # sigma = |M_t| R_B / I = kn R_B theta
    expected = math.floor(cfg.critical_normal_stress_Pa / (cfg.normal_stiffness_per_area_N_per_m3 * rb * omega * dt)) + 1
    assert break_step(sim, 2 * expected) == expected
    assert sim.bonds().break_mode[0] == 1


def test_twist_breaks_in_shear_at_the_analytic_step():
    rb = 0.8e-3
    cfg = bond(kt=1.0e12, tauc=3.3333e5, rb=rb)
    dt, omega = 1e-7, 2.0
    sim = pair_sim(cfg, dt=dt)
    sim.set_state(angular_velocity=[[0, 0, 0], [omega, 0, 0]])
    # tau = |M_n| R_B / J = kt R_B theta
    expected = math.floor(cfg.critical_shear_stress_Pa / (cfg.shear_stiffness_per_area_N_per_m3 * rb * omega * dt)) + 1
    assert break_step(sim, 2 * expected) == expected
    assert sim.bonds().break_mode[0] == 2


@pytest.mark.parametrize("sep_factor, limit_factor", [(None, 1.1), (1.04, 1.04)])
def test_separation_failure_when_contact_spheres_part(sep_factor, limit_factor):
    cfg = bond(kn=1.0, sep=True, sep_factor=sep_factor)
    dt, u = 1e-7, 1.0
    sim = pair_sim(cfg, dt=dt)
    sim.set_state(velocity=[[0, 0, 0], [u, 0, 0]])
    # the bond ends when the centre distance exceeds separation_factor (r_i + r_j),
    # by default the bonding range contact_radius_factor = 1.1
    limit = limit_factor * 2 * R
    expected = math.floor((limit - (2 * R + GAP)) / (u * dt)) + 1
    got = break_step(sim, 2 * expected)
    assert abs(got - expected) <= 1            # the crossing may round either way
    assert sim.bonds().break_mode[0] == 3


def test_cantilever_tip_deflection_matches_euler_bernoulli():
    n = 9                                       # 8 bonds, L / R_B = 20
    spacing = 2 * R * (1 + 1e-4)
    pos = np.stack([np.arange(n) * spacing, np.zeros(n), np.zeros(n)], 1)
    kn, kt, rb = 1.0e9, 1.0e9, R
    cfg = BondConfig(kn, kt, 1e30, 1e30, disk_radius_m=rb)
    scene = particle_scene(pos, [R] * n, mats=(SOFT,), bonds=[[k, k + 1] for k in range(n - 1)], bond=cfg,
                           local_damping=0.7, dt_fraction=0.5)
    sim = Simulation(scene)
    sim.set_kinematic([k == 0 for k in range(n)])      # clamped root sphere
    i_b = math.pi * rb**4 / 4
    length = (n - 1) * spacing
    ei = kn * i_b * spacing                            # bending stiffness of the chain, N m^2
    load = 1e-3 * 3 * ei / length**2                   # tip deflection of 0.1 % of the length
    f_ext = np.zeros((n, 3))
    f_ext[-1, 2] = -load
    sim.set_external_force(f_ext)
    expected = load * length**3 / (3 * ei)
    # the shear deflection of the bonds adds L P / (kt A L_b) (Timoshenko)
    expected += load * length / (kt * math.pi * rb**2 * spacing)
    prev = None
    for _ in range(400):
        sim.step(500)
        tip = -sim.state()["position"][-1, 2]
        if prev is not None and abs(tip - prev) < 1e-6 * expected:
            break
        prev = tip
    assert tip == pytest.approx(expected, rel=0.05)


def test_separation_ratio_tracks_stretch_towards_separation():
    cfg = bond(kn=1.0, sep=True)
    dt, u = 1e-7, 1.0
    sim = pair_sim(cfg, dt=dt)
    sim.set_state(velocity=[[0, 0, 0], [u, 0, 0]])
    d0 = 2 * R + GAP
    margin = 1.1 * 2 * R - d0
    sim.step(int(round(0.5 * margin / (u * dt))))
    b = sim.bonds()
    stretch = sim.positions_m()[1, 0] - sim.positions_m()[0, 0] - d0
    assert b.separation_ratio[0] == pytest.approx(stretch / margin, rel=1e-9)
    assert b.failure_ratio[0] == pytest.approx(0.5, abs=0.01)


def test_trig_free_spin_matches_cos_sin(taichi_cpu):
    """The Cayley form that Vulkan f64 uses (no f64 sin/cos in SPIR-V) against cos/sin, in f64."""
    import taichi as ti

    from tdem.engine.bond import cayley_cos_sin

    angles = np.concatenate([[0.0], np.geomspace(1e-12, 2e-2, 60)])
    angles = np.concatenate([angles, -angles[1:]])
    out = ti.Vector.field(3, ti.f64, (len(angles), 2))
    ang = ti.field(ti.f64, len(angles))
    ang.from_numpy(angles)
    n = np.array([0.36, -0.48, 0.8])                       # unit axis
    vec = np.cross(n, [1.0, 2.0, 3.0])                      # in the plane normal to it

    @ti.kernel
    def spin(nx: ti.f64, ny: ti.f64, nz: ti.f64, vx: ti.f64, vy: ti.f64, vz: ti.f64):
        for k in range(ang.shape[0]):
            axis = ti.Vector([nx, ny, nz])
            v = ti.Vector([vx, vy, vz])
            c, s = cayley_cos_sin(ang[k])
            out[k, 0] = v * c + axis.cross(v) * s
            out[k, 1] = v * ti.cos(ang[k]) + axis.cross(v) * ti.sin(ang[k])

    spin(*n, *vec)
    got = out.to_numpy()
    size = np.linalg.norm(vec)
    ulp = np.spacing(size)
    # same rotation to within a few ulps of the vector's length, at every angle a step can take
    assert np.abs(got[:, 0] - got[:, 1]).max() <= 4 * ulp
    # and the length is kept (the Cayley form is orthogonal for any angle)
    assert np.abs(np.linalg.norm(got[:, 0], axis=1) - size).max() <= 4 * ulp
