"""Hertz-Mindlin contacts against theory and an independent integration.

Theory: Hertz maximum overlap and contact duration for elastic impact;
rigid-body impulse for oblique impact in gross sliding; the stopping distance
of a sphere under constant rolling resistance. Where no closed form exists
(damped and frictional impacts) the same force law is integrated here,
independently of the engine, with scipy or a fine fixed-step scheme.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from conftest import floor, material, particle_scene, reduced_moduli
from tdem.engine.simulation import Simulation

GLASS = material()
STEEL = material("steel", 7850.0, 0.3, 7.94e10)
SQRT_5_6 = math.sqrt(5.0 / 6.0)


def mass(r, rho=2800.0):
    return rho * 4.0 / 3.0 * math.pi * r**3


def beta_of(e):
    return 0.0 if e >= 1 else math.log(e) / math.sqrt(math.log(e) ** 2 + math.pi**2)


def hertz_theory(m_star, r_star, e_star, v):
    delta_max = (15.0 * m_star * v**2 / (16.0 * e_star * math.sqrt(r_star))) ** 0.4
    t_c = 2.868 * (m_star**2 / (r_star * e_star**2 * v)) ** 0.2
    return delta_max, t_c


def run_wall_impact(v_normal, v_tangential=0.0, restitution=1.0, friction=0.0, r=0.01, dt=None, record=False,
                    steps_per_contact=1000):
    e_star, _ = reduced_moduli(GLASS, STEEL)
    m = mass(r)
    _, t_c = hertz_theory(m, r, e_star, v_normal)
    dt = dt or t_c / steps_per_contact
    gap = 0.2 * v_normal * t_c
    scene = particle_scene([[0.0, 0.0, r + gap]], [r], [[v_tangential, 0.0, -v_normal]], walls=[floor()],
                           restitution=restitution, friction=friction, dt=dt)
    sim = Simulation(scene)
    overlaps = []
    in_contact = False
    separated = False
    steps_in_contact = 0
    # after it leaves the wall the sphere flies free, so when only the rebound is
    # needed the run may overshoot the separation by a chunk of steps
    chunk = 1 if record else 50
    # strongly damped contacts last up to ~1.6 t_c
    for _ in range(int((3.0 * t_c + gap / v_normal) / (dt * chunk)) + 10):
        sim.step(chunk)
        z = sim.positions_m()[0, 2]
        delta = r - z
        if record:
            overlaps.append(delta)
        if delta > 0:
            in_contact = True
            steps_in_contact += 1
        elif in_contact:
            separated = True
            break
    assert separated, "the sphere did not leave the wall"
    st = sim.state()
    return st, steps_in_contact * dt, np.array(overlaps), t_c, dt


# The elastic impacts are checks shared with tests/test_vulkan.py (Vulkan, f32, 250 steps per
# contact: lavapipe is slow). Their tolerances are those of the time discretisation (1 % on
# the peak overlap and the duration, which is counted in whole steps: 0.1 % at 1000 steps per
# contact, 0.4 % at 250; 1e-3 on the energy, which velocity Verlet keeps to ~(pi / steps)^2),
# far above f32 round-off, so they are the same in both precisions.
def check_wall_impact(v, steps_per_contact=1000):
    e_star, _ = reduced_moduli(GLASS, STEEL)
    r = 0.01
    m = mass(r)
    st, duration, overlaps, t_c, dt = run_wall_impact(v, r=r, record=True, steps_per_contact=steps_per_contact)
    delta_max, t_c_theory = hertz_theory(m, r, e_star, v)
    assert overlaps.max() == pytest.approx(delta_max, rel=0.01)
    assert duration == pytest.approx(t_c_theory, rel=0.01)
    ke_in = 0.5 * m * v**2
    ke_out = 0.5 * m * float(np.sum(st["velocity"][0] ** 2)) + 0.2 * m * r**2 * float(
        np.sum(st["angular_velocity"][0] ** 2))
    assert ke_out == pytest.approx(ke_in, rel=1e-3)


@pytest.mark.parametrize("v", [0.2, 2.0])
def test_elastic_sphere_wall_matches_hertz(v):
    check_wall_impact(v)


def check_sphere_sphere(steps_per_contact=1000):
    r1, r2 = 0.01, 0.006
    m1, m2 = mass(r1), mass(r2)
    m_star, r_star = m1 * m2 / (m1 + m2), r1 * r2 / (r1 + r2)
    e_star, _ = reduced_moduli(GLASS, GLASS)
    v_rel = 0.5
    delta_max, t_c = hertz_theory(m_star, r_star, e_star, v_rel)
    dt = t_c / steps_per_contact
    gap = 0.1 * v_rel * t_c
    # equal and opposite momenta: the centre of mass stays at rest
    v1 = v_rel * m2 / (m1 + m2)
    v2 = -v_rel * m1 / (m1 + m2)
    scene = particle_scene([[0, 0, 0], [r1 + r2 + gap, 0.0, 0.0]], [r1, r2], [[v1, 0, 0], [v2, 0, 0]],
                           restitution=1.0, dt=dt)
    sim = Simulation(scene)
    overlaps, in_contact = [], False
    for _ in range(5000):
        sim.step(1)
        x = sim.positions_m()
        d = r1 + r2 - np.linalg.norm(x[1] - x[0])
        overlaps.append(d)
        if d > 0:
            in_contact = True
        elif in_contact:
            break
    overlaps = np.array(overlaps)
    assert overlaps.max() == pytest.approx(delta_max, rel=0.01)
    assert np.count_nonzero(overlaps > 0) * dt == pytest.approx(t_c, rel=0.01)
    vel = sim.state()["velocity"]
    ke = 0.5 * m1 * np.sum(vel[0] ** 2) + 0.5 * m2 * np.sum(vel[1] ** 2)
    assert ke == pytest.approx(0.5 * m1 * v1**2 + 0.5 * m2 * v2**2, rel=1e-3)


def test_elastic_sphere_sphere_unequal_radii_matches_hertz():
    check_sphere_sphere()


def independent_normal_rebound(e, v_in, m_star, r_star, e_star):
    """Integrate m* d2(delta)/dt2 = -(F_el + gamma ddelta/dt) with scipy until separation."""
    beta = beta_of(e)

    def rhs(t, y):
        delta, rate = y
        dpos = max(delta, 0.0)
        s_n = 2.0 * e_star * math.sqrt(r_star * dpos)
        f_el = 4.0 / 3.0 * e_star * math.sqrt(r_star) * dpos**1.5
        gamma = -2.0 * SQRT_5_6 * beta * math.sqrt(s_n * m_star)
        return [rate, -(f_el + gamma * rate) / m_star]

    def separated(t, y):
        return y[0]

    separated.terminal = True
    separated.direction = -1
    _, t_c = hertz_theory(m_star, r_star, e_star, v_in)
    sol = solve_ivp(rhs, (0.0, 5 * t_c), [0.0, v_in], events=separated, rtol=1e-10, atol=1e-16,
                    first_step=t_c * 1e-6, max_step=t_c / 500)
    # the event at t=0 (delta starts at 0 going up) is not a separation
    t_ev = [t for t in sol.t_events[0] if t > 1e-3 * t_c]
    assert t_ev, "no separation found"
    rate_out = sol.y_events[0][-1][1]
    return -rate_out / v_in


@pytest.mark.parametrize("v_in", [0.1, 1.0])
@pytest.mark.parametrize("e", [0.1, 0.3, 0.5, 0.7, 0.9])
def test_damped_rebound_ratio_matches_independent_integration(e, v_in):
    r = 0.01
    e_star, _ = reduced_moduli(GLASS, STEEL)
    expected = independent_normal_rebound(e, v_in, mass(r), r, e_star)
    st, *_ = run_wall_impact(v_in, restitution=e, r=r)
    ratio = st["velocity"][0, 2] / v_in
    assert ratio == pytest.approx(expected, rel=5e-3)
    # the damping law is built to reproduce the input restitution
    assert ratio == pytest.approx(e, rel=0.02)


def independent_oblique(v_n, v_t, e, mu, r, m, e_star, g_star, dt):
    """Fine fixed-step integration of Hertz-Mindlin + Coulomb for a sphere on a flat wall.

    Written out in scalar 2-D form (x tangential, z normal, spin about y):
    the slip of the sphere's contact point is u - R w; the wall drags it back.
    """
    beta = beta_of(e)
    inertia = 0.4 * m * r * r
    delta, rate, u, w, xi = 0.0, v_n, v_t, 0.0, 0.0
    started = False
    for _ in range(10_000_000):
        dpos = max(delta, 0.0)
        if dpos > 0:
            started = True
            sq = math.sqrt(r * dpos)
            s_n, s_t = 2 * e_star * sq, 8 * g_star * sq
            # rate = d(delta)/dt > 0 while approaching: damping adds to the repulsion
            f_n = 4.0 / 3.0 * e_star * math.sqrt(r) * dpos**1.5 - 2 * SQRT_5_6 * beta * math.sqrt(s_n * m) * rate
            wall_rel = -(u - r * w)                   # wall contact point relative to the sphere's
            xi += wall_rel * dt
            f_t = s_t * xi - 2 * SQRT_5_6 * beta * math.sqrt(s_t * m) * wall_rel
            limit = mu * max(f_n, 0.0)
            if abs(f_t) > limit:
                f_t = math.copysign(limit, f_t)
                xi = f_t / s_t
        elif started:
            break
        else:
            f_n, f_t = 0.0, 0.0
        # symplectic Euler (the engine uses velocity Verlet)
        rate += -f_n / m * dt
        u += f_t / m * dt
        w += -r * f_t / inertia * dt
        delta += rate * dt
    return u, w, -rate


@pytest.mark.parametrize("angle_deg", [5, 15, 30, 45, 60, 70, 85])
def test_oblique_impact_tangential_rebound_and_spin(angle_deg):
    r, e, mu, speed = 0.01, 0.5, 0.3, 0.5
    m = mass(r)
    e_star, g_star = reduced_moduli(GLASS, STEEL)
    th = math.radians(angle_deg)
    v_n, v_t = speed * math.cos(th), speed * math.sin(th)
    _, t_c = hertz_theory(m, r, e_star, v_n)
    st, *_ = run_wall_impact(v_n, v_t, restitution=e, friction=mu, r=r, dt=t_c / 2000)
    u_eng, w_eng = st["velocity"][0, 0], st["angular_velocity"][0, 1]
    u_ref, w_ref, vn_out = independent_oblique(v_n, v_t, e, mu, r, m, e_star, g_star, t_c / 40000)
    assert abs(u_eng - u_ref) <= 0.02 * v_t
    assert abs(w_eng * r - w_ref * r) <= 0.02 * v_t


@pytest.mark.parametrize("angle_deg", [70, 78, 85])
def test_oblique_gross_sliding_matches_rigid_body_impulse(angle_deg):
    # Elastic normal law: the normal force never pulls, so the friction impulse is
    # exactly mu times the normal impulse, as rigid-body theory assumes. (With
    # damping the unclipped normal force pulls briefly at the end of the impact
    # and transmits no friction then; see tdem/engine/contact.py.)
    r, mu, speed = 0.01, 0.2, 0.5
    m = mass(r)
    e_star, _ = reduced_moduli(GLASS, STEEL)
    th = math.radians(angle_deg)
    v_n, v_t = speed * math.cos(th), speed * math.sin(th)
    assert math.tan(th) > 3.5 * mu * 2.0        # slides all through the impact
    _, t_c = hertz_theory(m, r, e_star, v_n)
    st, *_ = run_wall_impact(v_n, v_t, restitution=1.0, friction=mu, r=r, dt=t_c / 2000)
    impulse_t = mu * 2.0 * v_n                     # per unit mass, e = 1
    assert st["velocity"][0, 0] == pytest.approx(v_t - impulse_t, rel=0.02)
    assert st["angular_velocity"][0, 1] * r == pytest.approx(2.5 * impulse_t, rel=0.02)


def test_rolling_friction_stopping_distance():
    # soft spheres so the time step is large; the theory does not depend on stiffness
    soft = material("rubber", 1200.0, 0.3, 5.0e6)
    wall_mat = material("steel", 7850.0, 0.3, 7.94e10)
    r, v0, mu_r, g = 0.01, 0.2, 0.05, 9.81
    m = mass(r, 1200.0)
    e_star, _ = reduced_moduli(soft, wall_mat)
    delta_static = (3 * m * g / (4 * e_star * math.sqrt(r))) ** (2.0 / 3.0)
    scene = particle_scene([[0.0, 0.0, r - delta_static]], [r], [[v0, 0.0, 0.0]],
                           [[0.0, v0 / (r - delta_static), 0.0]], walls=[floor()], mats=(soft, wall_mat),
                           restitution=0.3, friction=0.8, rolling=mu_r, gravity=(0, 0, -g), dt_fraction=0.1)
    sim = Simulation(scene)
    expected = 7.0 * v0**2 / (10.0 * mu_r * g)
    t_stop = v0 / (5.0 / 7.0 * mu_r * g)
    x_prev = 0.0
    while sim.time_s < 1.5 * t_stop:
        sim.step(50)
        st = sim.state()
        if st["velocity"][0, 0] <= 0.0:
            break
        x_prev = st["position"][0, 0]
    assert sim.time_s < 1.5 * t_stop, "the sphere never stopped"
    assert x_prev == pytest.approx(expected, rel=0.02)


def test_ballistic_pair_is_exact():
    g = np.array([0.0, 0.0, -9.81])
    x0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    v0 = np.array([[0.3, 0.0, 2.0], [-0.1, 0.5, 0.0]])
    scene = particle_scene(x0, [0.01, 0.02], v0, gravity=g, dt=1e-5)
    sim = Simulation(scene)
    sim.step(3000)
    t = sim.time_s
    st = sim.state()
    np.testing.assert_allclose(st["position"], x0 + v0 * t + 0.5 * g * t * t, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(st["velocity"], v0 + g * t, rtol=1e-12, atol=1e-12)


def test_spheres_settle_in_a_box_at_rest_and_inside():
    rng = np.random.default_rng(3)
    soft = material("grain", 2500.0, 0.3, 1.0e7)
    steel = material("steel", 7850.0, 0.3, 7.94e10)
    half, r_mean = 0.02, 0.002
    grid = np.stack(np.meshgrid(np.linspace(-0.016, 0.016, 7), np.linspace(-0.016, 0.016, 7),
                                np.linspace(0.004, 0.05, 7), indexing="ij"), -1).reshape(-1, 3)[:300]
    pos = grid + rng.uniform(-3e-4, 3e-4, grid.shape)
    rad = rng.uniform(0.8, 1.2, len(pos)) * r_mean
    walls = [floor(name="floor"),
             floor(point=(-half, 0, 0), normal=(1, 0, 0), name="x-"), floor(point=(half, 0, 0), normal=(-1, 0, 0), name="x+"),
             floor(point=(0, -half, 0), normal=(0, 1, 0), name="y-"), floor(point=(0, half, 0), normal=(0, -1, 0), name="y+")]
    scene = particle_scene(pos, rad, walls=walls, mats=(soft, steel), restitution=0.3, friction=0.5, rolling=0.05,
                           gravity=(0, 0, -9.81), dt_fraction=0.3)
    sim = Simulation(scene)
    weight = float(np.sum(sim.mass_kg) * 9.81)
    # Read the pile once it is at rest by a stated bound, not at a fixed time: when it comes to
    # rest is a matter of the last bits (another CPU settles the same pour at another moment).
    # At rest: no bead faster than 5 mm/s and 1e-9 J in all (an rms speed of 0.3 mm/s over the
    # pile's 27 g). The damped pile gets there within 1.5 s of simulated time.
    def at_rest():
        speed = np.linalg.norm(sim.state()["velocity"], axis=1)
        return speed.max() < 5e-3 and sim.kinetic_energy_J() < 1e-9

    while sim.time_s < 0.3 or not at_rest():
        assert sim.time_s < 1.5, f"the pile did not come to rest: {sim.kinetic_energy_J():.2e} J at {sim.time_s:.2f} s"
        sim.step(500)
    st = sim.state()
    x, r = st["position"], st["radius"]
    # no sphere inside a wall beyond its elastic overlap under the pile's weight
    gaps = np.stack([x[:, 2], x[:, 0] + half, half - x[:, 0], x[:, 1] + half, half - x[:, 1]], 1) - r[:, None]
    assert gaps.min() > -0.05 * r.min()
    # At rest the walls together carry the pile's weight: exact for the time average (the beads'
    # momentum does not grow), while one sample holds the residual rattle (sd 0.6 % of the weight
    # here). How the weight splits between the floor and the side walls is the friction's
    # history (a pile that rebounded leaves the side walls pulling down, Janssen's the reverse),
    # bounded by Coulomb: the side walls' vertical force is at most mu times their normal force.
    samples = []
    for _ in range(400):
        sim.step(5)
        samples.append(sim.wall_forces_N())
    f = np.mean(samples, axis=0)
    assert -f[:, 2].sum() == pytest.approx(weight, rel=0.01)
    side_normal = np.abs(f[1:3, 0]).sum() + np.abs(f[3:5, 1]).sum()
    assert abs(f[1:, 2].sum()) <= 0.5 * side_normal
    assert -f[0, 2] > 0.5 * weight
