"""Velocity Verlet: first half-kick and drift of particles, motion of walls.

The second half-kick is fused into the force gather (forces.py). Forces that
depend on velocity (damping, tangential increments) see the half-step
velocity, as in LIGGGHTS. In f32 the drift is Kahan-compensated: a
quasi-static step moves a sphere by a few ulps of its absolute position, and
plain rounding would make positions stray from the integral of the velocity
(benchmarks/f32_check.py measures it).

The compensation is split over two parallel loops. Kahan's carry
``(t - x) - y`` with ``t = x + y`` is zero in exact algebra, and a GPU shader
compiler may fold it to zero: Mesa's SPIR-V path does (measured on lavapipe,
tests/test_vulkan.py), which silently turned the f32 drift into the plain
one and lost every sub-ulp step. So the first loop stores the new position,
the old one (``x_prev``) and the corrected increment ``y`` (in the carry's
slot), and a second loop, a separate launch on GPUs, reads them back from
memory to form the carry: no compiler can see that the three loads cancel.
The operations and their order are those of the one-loop form, so the CPU
computes the same bits as before.
"""
import taichi as ti

from tdem.engine.scope import flag_rebuild, particle_span, replica_span, sync, wall_span


@ti.func
def compensated_add(x, dx, carry):
    """Kahan summation, first half: (x + y, y) with y = dx - carry; the carry is formed by carry_of."""
    y = dx - carry
    return x + y, y


@ti.func
def carry_of(t, x, y):
    """Kahan summation, second half: the rounding of t = x + y (needs IEEE, no fast-math)."""
    return (t - x) - y


@ti.func
def kick_drift(s: ti.template(), r0: ti.i32, mode: ti.template()):
    """First half-kick and drift of the scope's particles and walls, and its clocks (scope.py)."""
    p_lo, p_hi = particle_span(s, r0, mode)
    g_lo, g_hi = wall_span(s, r0, mode)
    rep_lo, rep_hi = replica_span(s, r0, mode)
    for i in range(p_lo, p_hi):
        r = s.rep[i]
        if s.active[r] == 0:
            continue
        dt = s.dt[r]
        if s.kinematic[i] == 0:
            s.v[i] += (0.5 * dt / s.m[i]) * s.f[i]
            s.w[i] += (0.5 * dt / s.inertia[i]) * s.t[i]
        if ti.static(s.compensated_drift):
            s.x_prev[i] = s.x[i]
            s.x[i], s.x_c[i] = compensated_add(s.x[i], dt * s.v[i], s.x_c[i])
        else:
            s.x[i] += dt * s.v[i]
        if (s.x[i] - s.x_ref[i]).norm_sqr() > 0.25 * s.skin[r] * s.skin[r]:
            flag_rebuild(s, r, mode)
    for g in range(g_lo, g_hi):
        r = g // s.W
        if s.active[r] == 1 and g % s.W < s.n_walls:
            if ti.static(s.compensated_drift):
                s.wp_prev[g] = s.wp[g]
                s.wp[g], s.wp_c[g] = compensated_add(s.wp[g], s.dt[r] * s.wv[g], s.wp_c[g])
            else:
                s.wp[g] += s.dt[r] * s.wv[g]
    if ti.static(s.compensated_drift):
        # separate loops (separate launches on a GPU): see the module docstring
        for i in range(p_lo, p_hi):
            if s.active[s.rep[i]] == 1:
                s.x_c[i] = carry_of(s.x[i], s.x_prev[i], s.x_c[i])
        for g in range(g_lo, g_hi):
            r = g // s.W
            if s.active[r] == 1 and g % s.W < s.n_walls:
                s.wp_c[g] = carry_of(s.wp[g], s.wp_prev[g], s.wp_c[g])
    for r in range(rep_lo, rep_hi):
        if s.active[r] == 1:
            s.time[r] += s.dt[r]
    sync(s, mode)
