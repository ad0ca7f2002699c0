"""The parallel-bond law as pure Taichi functions (the law itself: :mod:`tdem.engine.bond_law`).

The contact point splits the centre distance in proportion to the radii, so
the branch vectors add up to the centre line: a rigidly rotating pair then has
zero relative contact-point velocity.
"""
import taichi as ti

from tdem.engine import runtime
from tdem.engine.bond_law import MODE_INTACT, MODE_SEPARATION, MODE_SHEAR, MODE_TENSILE
from tdem.engine.contact import rotate_into_plane


@ti.func
def cayley_cos_sin(angle: float):
    """(cos, sin) of a small angle without trigonometry.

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
    return (1.0 - t2) * inv, 2.0 * t * inv


@ti.func
def spin_cos_sin(angle: float):
    """(cos, sin) of the spin angle: trigonometry wherever the backend has it in the working
    precision, so CPU and CUDA keep the original form; the Cayley form only on Vulkan in f64
    (tdem.engine.runtime.trig_free_spin)."""
    c, s = 1.0, 0.0
    if ti.static(runtime.trig_free_spin()):
        c, s = cayley_cos_sin(angle)
    else:
        c, s = ti.cos(angle), ti.sin(angle)
    return c, s


@ti.func
def bond_update(n, v_rel, w_rel, w_mean_n: float, f_n: float, f_t, m_n: float, m_t, k_normal: float,
                k_shear: float, k_twist: float, k_bend: float, dt: float):
    """Advance one bond by dt; return the new (f_n, f_t, m_n, m_t).

    The stiffnesses are the bond's, S_n A, S_t A, S_t J and S_n I (bond_law.bond_constants).
    """
    c, s = spin_cos_sin(w_mean_n * dt)
    f_t_in = rotate_into_plane(f_t, n)
    m_t_in = rotate_into_plane(m_t, n)
    f_t_rot = f_t_in * c + n.cross(f_t_in) * s
    m_t_rot = m_t_in * c + n.cross(m_t_in) * s
    v_n = v_rel.dot(n)
    v_t = v_rel - v_n * n
    w_n = w_rel.dot(n)
    w_t = w_rel - w_n * n
    f_n_new = f_n + v_n * k_normal * dt
    f_t_new = f_t_rot - v_t * (k_shear * dt)
    m_n_new = m_n - w_n * k_twist * dt
    m_t_new = m_t_rot - w_t * (k_bend * dt)
    return f_n_new, f_t_new, m_n_new, m_t_new


@ti.func
def bond_stresses(f_n: float, f_t, m_n: float, m_t, inverse_area: float, radius_over_polar: float,
                  radius_over_bend: float):
    """Maximum tensile and shear stress on the bond's cross-section (Pa)."""
    sigma = f_n * inverse_area + m_t.norm() * radius_over_bend
    tau = f_t.norm() * inverse_area + ti.abs(m_n) * radius_over_polar
    return sigma, tau


@ti.func
def failure_mode(sigma: float, tau: float, sigma_c: float, tau_c: float, separated: ti.i32) -> ti.i32:
    """Tension first, then shear, then separation (when it is a failure mode): MODE_* or MODE_INTACT."""
    mode = MODE_INTACT
    if sigma > sigma_c:
        mode = MODE_TENSILE
    elif tau > tau_c:
        mode = MODE_SHEAR
    elif separated == 1:
        mode = MODE_SEPARATION
    return mode


@ti.func
def damping_force(v_rel, n, c_normal: float, c_shear: float):
    """Viscous force of the bond springs on j, 2 zeta sqrt(k A m*) per direction (zero when zeta = 0)."""
    f_damp = ti.Vector([0.0, 0.0, 0.0])
    if c_normal > 0.0 or c_shear > 0.0:
        vn = v_rel.dot(n)
        f_damp = -c_normal * vn * n - c_shear * (v_rel - vn * n)
    return f_damp
