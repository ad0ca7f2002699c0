"""The step kernels: every phase of a time step fused into one launch.

``step_parallel`` runs one step; each phase is a parallel loop. For small
systems on the CPU the launch and thread hand-off cost more than the work,
so ``steps_serial`` runs many steps in one launch with every loop serial.
``steps_per_replica`` runs many steps of an ensemble with each CPU thread
owning whole replicas, each stepped serially (scope.py): an ensemble of small
stalks uses every core with no dispatch per phase. ``steps_workers`` runs
many steps of one run with its ranges split between CPU workers that meet
at barriers between phases. All four call the same phase functions, so they
compute the same bits. Each replica of an ensemble
steps with its own dt; finished replicas are frozen.
"""
import taichi as ti

from tdem.engine.forces import compute_forces
from tdem.engine.integrator import kick_drift
from tdem.engine.neighbours import rebuild_neighbours
from tdem.engine.scope import ALL, SOLO, WORKER


@ti.func
def one_step(s: ti.template(), k: ti.i32, mode: ti.template()):
    kick_drift(s, k, mode)
    rebuild_neighbours(s, k, mode)
    compute_forces(s, k, mode, 1.0)


@ti.kernel
def step_parallel(s: ti.template()):
    one_step(s, 0, ALL)


@ti.kernel
def steps_serial(s: ti.template(), n: ti.i32):
    ti.loop_config(serialize=True)
    for _ in range(n):
        one_step(s, 0, ALL)


# Taichi's CPU backend cuts a parallel range-for into one static chunk per thread, each at
# least 512 iterations long (its make_cpu_multithreaded_range_for pass), so a loop over a
# few replicas would all land on the first thread. The loop below runs over `workers`
# chunks of that length; the first iteration of each chunk is a worker, which takes
# replicas from a shared counter until none is left (a thread that finishes early takes the
# next one). Which thread steps a replica does not change its bits.
WORKER_STRIDE = 512


@ti.kernel
def steps_per_replica(s: ti.template(), n: ti.i32, workers: ti.i32):
    s.next_replica[None] = 0
    for slot in range(workers * WORKER_STRIDE):
        if slot % WORKER_STRIDE == 0:
            r = ti.atomic_add(s.next_replica[None], 1)
            while r < s.R:
                for _ in range(n):
                    one_step(s, r, SOLO)
                r = ti.atomic_add(s.next_replica[None], 1)


@ti.kernel
def steps_workers(s: ti.template(), n: ti.i32, workers: ti.i32):
    """n steps of one run split between `workers` CPU threads, with barriers between phases.

    One launch and about three barriers per step, against a thread-pool dispatch per loop
    (19 per step) in step_parallel. Each worker must have a thread of its own (the barrier
    waits for all of them): the engine asks for no more workers than the pool has threads.
    """
    s.workers[None] = workers
    s.barrier_count[None] = 0
    for slot in range(workers * WORKER_STRIDE):
        if slot % WORKER_STRIDE == 0:
            w = slot // WORKER_STRIDE
            for _ in range(n):
                one_step(s, w, WORKER)


@ti.kernel
def initialise(s: ti.template()):
    """First neighbour build and the forces at t = 0 (no history increment, no kick)."""
    for r in range(s.R):
        s.flag_rebuild[r] = 1
    s.any_rebuild[None] = 1
    rebuild_neighbours(s, 0, ALL)
    compute_forces(s, 0, ALL, 0.0)
