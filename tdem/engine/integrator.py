"""Velocity Verlet: first half-kick and drift of particles, motion of walls.

The second half-kick is fused into the force gather (forces.py). Forces that
depend on velocity (damping, tangential increments) see the half-step
velocity, as in LIGGGHTS.
"""
import taichi as ti


@ti.func
def kick_drift(s: ti.template(), dt: float):
    half_skin_sq = 0.25 * s.skin[None] * s.skin[None]
    for i in range(s.N):
        if s.kinematic[i] == 0:
            s.v[i] += (0.5 * dt / s.m[i]) * s.f[i]
            s.w[i] += (0.5 * dt / s.inertia[i]) * s.t[i]
        s.x[i] += dt * s.v[i]
        if (s.x[i] - s.x_ref[i]).norm_sqr() > half_skin_sq:
            s.flag_rebuild[None] = 1
    for wi in range(s.n_walls):
        s.wp[wi] += dt * s.wv[wi]
    s.time[None] += dt
