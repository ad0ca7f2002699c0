"""Velocity Verlet: first half-kick and drift of particles, motion of walls.

The second half-kick is fused into the force gather (forces.py). Forces that
depend on velocity (damping, tangential increments) see the half-step
velocity, as in LIGGGHTS. In f32 the drift is Kahan-compensated: a
quasi-static step moves a sphere by a few ulps of its absolute position, and
plain rounding would make positions stray from the integral of the velocity
(benchmarks/f32_check.py measures it).
"""
import taichi as ti


@ti.func
def compensated_add(x, dx, carry):
    """Kahan summation: x + dx with the rounding of earlier additions fed back (needs IEEE, no fast-math)."""
    y = dx - carry
    t = x + y
    return t, (t - x) - y


@ti.func
def kick_drift(s: ti.template()):
    for i in range(s.N):
        r = s.rep[i]
        if s.active[r] == 0:
            continue
        dt = s.dt[r]
        if s.kinematic[i] == 0:
            s.v[i] += (0.5 * dt / s.m[i]) * s.f[i]
            s.w[i] += (0.5 * dt / s.inertia[i]) * s.t[i]
        if ti.static(s.compensated_drift):
            s.x[i], s.x_c[i] = compensated_add(s.x[i], dt * s.v[i], s.x_c[i])
        else:
            s.x[i] += dt * s.v[i]
        if (s.x[i] - s.x_ref[i]).norm_sqr() > 0.25 * s.skin[r] * s.skin[r]:
            s.flag_rebuild[r] = 1
            s.any_rebuild[None] = 1
    for g in range(s.R * s.W):
        r = g // s.W
        if s.active[r] == 1 and g % s.W < s.n_walls:
            if ti.static(s.compensated_drift):
                s.wp[g], s.wp_c[g] = compensated_add(s.wp[g], s.dt[r] * s.wv[g], s.wp_c[g])
            else:
                s.wp[g] += s.dt[r] * s.wv[g]
    for r in range(s.R):
        if s.active[r] == 1:
            s.time[r] += s.dt[r]
