"""The step kernels: every phase of a time step fused into one launch.

``step_parallel`` runs one step; each phase is a parallel loop. For small
systems on the CPU the launch and thread hand-off cost more than the work,
so ``steps_serial`` runs many steps in one launch with every loop serial.
Both call the same phase functions, so they compute the same thing. Each
replica of an ensemble steps with its own dt; finished replicas are frozen.
"""
import taichi as ti

from tdem.engine.forces import compute_forces
from tdem.engine.integrator import kick_drift
from tdem.engine.neighbours import rebuild_neighbours


@ti.kernel
def step_parallel(s: ti.template()):
    kick_drift(s)
    rebuild_neighbours(s)
    compute_forces(s, 1.0)


@ti.kernel
def steps_serial(s: ti.template(), n: ti.i32):
    ti.loop_config(serialize=True)
    for _ in range(n):
        kick_drift(s)
        rebuild_neighbours(s)
        compute_forces(s, 1.0)


@ti.kernel
def initialise(s: ti.template()):
    """First neighbour build and the forces at t = 0 (no history increment, no kick)."""
    for r in range(s.R):
        s.flag_rebuild[r] = 1
    s.any_rebuild[None] = 1
    rebuild_neighbours(s)
    compute_forces(s, 0.0)
