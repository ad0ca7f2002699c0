"""Hertz-Mindlin (no slip) contact law with Coulomb friction and rolling friction.

Pure Taichi functions: they take the geometry and kinematics of one contact
and return forces; the bookkeeping (which pairs, where history lives) is in
``forces.py``. Conventions (see shared physics reference):

- ``n`` is the unit vector from particle i to its partner j (or to the wall);
- ``delta_n > 0`` is the overlap;
- ``v_rel`` is the velocity of j's contact point relative to i's, with branch
  vectors of the full radii (``R_i n`` and ``-R_j n``); LIGGGHTS uses the same;
- ``hist`` is the tangential displacement of j relative to i accumulated
  since the contact began. Each step it is first turned into the current
  tangent plane (keeping its length, so the spring neither gains nor loses
  energy when the pair rotates), then incremented by ``v_t dt``;
- the normal force used by the Coulomb and rolling limits is the total normal
  force clipped at zero: a contact that pulls (damping at the very end of an
  impact) transmits no friction.

Damping follows EDEM/LIGGGHTS: gamma = -2 sqrt(5/6) beta sqrt(S m*), with
beta = ln(e) / sqrt(ln(e)^2 + pi^2), from the restitution e.
"""
import taichi as ti

SQRT_5_6 = 0.9128709291752769


@ti.func
def rotate_into_plane(vec, n):
    """Project vec onto the plane normal to n, keeping its length."""
    length = vec.norm()
    proj = vec - vec.dot(n) * n
    plen = proj.norm()
    out = ti.Vector([0.0, 0.0, 0.0])
    if plen > 1e-30 * (1.0 + length):
        out = proj * (length / plen)
    return out


@ti.func
def hertz_mindlin(n, delta_n: float, v_rel, hist, e_star: float, g_star: float, r_star: float,
                  m_star: float, beta: float, mu_s: float, dt: float):
    """Return (force on i, updated tangential history, normal force >= 0 for the limits)."""
    sqrt_rd = ti.sqrt(r_star * delta_n)
    s_n = 2.0 * e_star * sqrt_rd
    s_t = 8.0 * g_star * sqrt_rd
    f_elastic = (2.0 / 3.0) * s_n * delta_n          # = 4/3 E* sqrt(R*) delta^1.5
    gamma_n = -2.0 * SQRT_5_6 * beta * ti.sqrt(s_n * m_star)
    gamma_t = -2.0 * SQRT_5_6 * beta * ti.sqrt(s_t * m_star)
    v_n = v_rel.dot(n)
    f_normal = f_elastic - gamma_n * v_n              # repulsive magnitude, not clipped
    v_t = v_rel - v_n * n
    h = rotate_into_plane(hist, n) + v_t * dt
    f_t = s_t * h + gamma_t * v_t                      # drags i along with j
    f_limit = mu_s * ti.max(f_normal, 0.0)
    f_t_mag = f_t.norm()
    if f_t_mag > f_limit:
        scale = 0.0
        if f_t_mag > 0.0:
            scale = f_limit / f_t_mag
        f_t = f_t * scale
        # the spring alone now sits on the Coulomb limit
        h = f_t / s_t
    return -f_normal * n + f_t, h, ti.max(f_normal, 0.0)


@ti.func
def rolling_torque(mu_r: float, f_normal: float, radius: float, omega):
    """Constant directional torque (EDEM type A), on the particle's own spin."""
    t = ti.Vector([0.0, 0.0, 0.0])
    w = omega.norm()
    if w > 1e-12 and mu_r > 0.0:
        t = -(mu_r * f_normal * radius / w) * omega
    return t
