"""Parallel bond (EDEM Bonding; Potyondy & Cundall 2004) as pure Taichi functions.

State per bond, all acting on particle j (i gets the opposite):
``f_n`` tensile normal force (tension positive), ``f_t`` shear force vector,
``m_n`` twisting moment about the bond axis, ``m_t`` bending moment vector.
They start at zero at formation and grow from the relative velocities:

    d f_n = +v_n S_n A dt      (v_n > 0 when the pair separates)
    d f_t = -v_t S_t A dt
    d m_n = -w_n S_t J dt
    d m_t = -w_t S_n I dt      (I = J / 2)

Before each increment the stored shear force and bending moment are turned
with the bond axis (projected into the new tangent plane, keeping their
length) and spun about it by the pair's mean spin, so a rigid rotation of the
pair leaves them unchanged and builds nothing new.

The contact point splits the centre distance in proportion to the radii, so
the branch vectors add up to the centre line: a rigidly rotating pair then has
zero relative contact-point velocity.
"""
import taichi as ti

from tdem.engine import runtime
from tdem.engine.contact import rotate_into_plane

MODE_INTACT = 0
MODE_TENSILE = 1
MODE_SHEAR = 2
MODE_SEPARATION = 3


@ti.func
def spin_trig_free(vec, n, angle: float):
    """Rotate a vector lying in the plane normal to n by angle about n, without trigonometry.

    SPIR-V (Vulkan) has no f64 sin or cos, so there the rotation takes the
    Cayley (rational) form in t = tan(angle / 2): cos = (1 - t^2) / (1 + t^2),
    sin = 2 t / (1 + t^2), a rotation that keeps the length exactly for any t.
    t comes from the Taylor series of tan to the x^7 term: the first term left
    out, 62 x^9 / 2835, is below f64 round-off of t for |angle| < 2e-2 rad, and
    a stable step spins a bond by far less (|w| dt ~ 1e-4 rad on the mini
    stalk). So this is cos/sin within round-off (tests/test_parallel_bond.py).
    """
    x = 0.5 * angle
    x2 = x * x
    t = x * (1.0 + x2 * (1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (17.0 / 315.0))))
    t2 = t * t
    inv = 1.0 / (1.0 + t2)
    return vec * ((1.0 - t2) * inv) + n.cross(vec) * (2.0 * t * inv)


@ti.func
def spin_about(vec, n, angle: float):
    """Rotate a vector lying in the plane normal to n by angle about n.

    cos/sin wherever the backend has them in the working precision, so CPU
    and CUDA results stay those of the original form; the trig-free form only
    on Vulkan in f64 (tdem.engine.runtime.trig_free_spin).
    """
    out = vec
    if ti.static(runtime.trig_free_spin()):
        out = spin_trig_free(vec, n, angle)
    else:
        out = vec * ti.cos(angle) + n.cross(vec) * ti.sin(angle)
    return out


@ti.func
def bond_update(n_old, n, v_rel, w_rel, w_mean_n: float, f_n: float, f_t, m_n: float, m_t,
                kn: float, kt: float, rb: float, dt: float):
    """Advance one bond by dt; return the new (f_n, f_t, m_n, m_t)."""
    area = 3.141592653589793 * rb * rb
    j_polar = 0.5 * area * rb * rb
    i_bend = 0.5 * j_polar
    angle = w_mean_n * dt
    f_t_rot = spin_about(rotate_into_plane(f_t, n), n, angle)
    m_t_rot = spin_about(rotate_into_plane(m_t, n), n, angle)
    v_n = v_rel.dot(n)
    v_t = v_rel - v_n * n
    w_n = w_rel.dot(n)
    w_t = w_rel - w_n * n
    f_n_new = f_n + v_n * kn * area * dt
    f_t_new = f_t_rot - v_t * (kt * area * dt)
    m_n_new = m_n - w_n * kt * j_polar * dt
    m_t_new = m_t_rot - w_t * (kn * i_bend * dt)
    return f_n_new, f_t_new, m_n_new, m_t_new


@ti.func
def bond_stresses(f_n: float, f_t, m_n: float, m_t, rb: float):
    """Maximum tensile and shear stress on the bond's cross-section (Pa)."""
    area = 3.141592653589793 * rb * rb
    j_polar = 0.5 * area * rb * rb
    i_bend = 0.5 * j_polar
    sigma = f_n / area + m_t.norm() * rb / i_bend
    tau = f_t.norm() / area + ti.abs(m_n) * rb / j_polar
    return sigma, tau
