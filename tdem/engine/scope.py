"""Which part of the fields a step phase works on, and who works on it.

Every phase of a step (kick/drift, neighbour rebuild, forces) loops over index
ranges: particles, pair slots, hash buckets, walls, bonds, replicas. A phase
takes a compile-time ``mode`` and an index ``k``:

* ``ALL`` (k unused): every replica; at the top of a kernel each loop is one
  parallel loop (or, in the serial kernel, one serial loop).
* ``SOLO`` (k = a replica): only that replica's ranges, as serial loops inside
  the CPU worker that owns the replica (an ensemble, one thread per replica).
* ``WORKER`` (k = a worker): one run split between the CPU workers of a
  persistent kernel; worker k takes the k-th share of each range, loops
  whose work is serial by nature (prefix sums, clocks) go to worker 0, and
  ``sync`` is a barrier between loops that read what another worker wrote.

A particle's, pair's or bond's arithmetic is the same in every mode, each
reduction is a gather in a fixed order, and the integer atomics of a rebuild
are followed by sorts: all modes compute the same bits.
"""
import taichi as ti

ALL = 0
SOLO = 1
WORKER = 2


@ti.func
def share(lo: ti.i32, hi: ti.i32, k: ti.i32, workers: ti.i32):
    """Worker k's contiguous part of lo:hi (every index in exactly one part)."""
    n = hi - lo
    return lo + n * k // workers, lo + n * (k + 1) // workers


@ti.func
def _split(s: ti.template(), lo: ti.i32, hi: ti.i32, k: ti.i32, mode: ti.template()):
    a, b = lo, hi
    if ti.static(mode == WORKER):
        a, b = share(lo, hi, k, s.workers[None])
    return a, b


@ti.func
def replica_span(s: ti.template(), k: ti.i32, mode: ti.template()):
    """Replicas the scope steps one by one (clocks, prefix sums): a serial loop in WORKER mode."""
    lo, hi = 0, s.R
    if ti.static(mode == SOLO):
        lo, hi = k, k + 1
    if ti.static(mode == WORKER):
        if k != 0:
            hi = 0
    return lo, hi


@ti.func
def particle_span(s: ti.template(), k: ti.i32, mode: ti.template()):
    lo, hi = 0, s.N
    if ti.static(mode == SOLO):
        lo, hi = s.p_lo[k], s.p_hi[k]
    return _split(s, lo, hi, k, mode)


@ti.func
def slot_span(s: ti.template(), k: ti.i32, mode: ti.template()):
    """Pair-table slots: the whole table, or replica k's segment."""
    lo, hi = 0, s.P
    if ti.static(mode == SOLO):
        lo, hi = s.q_lo[k], s.q_lo[k] + s.q_cap[k]
    return _split(s, lo, hi, k, mode)


@ti.func
def _block_span(s: ti.template(), k: ti.i32, mode: ti.template(), block: ti.template()):
    """Indices laid out as R blocks of ``block`` each, one per replica (hash buckets, walls)."""
    lo, hi = 0, s.R * block
    if ti.static(mode == SOLO):
        lo, hi = k * block, (k + 1) * block
    return _split(s, lo, hi, k, mode)


@ti.func
def bucket_span(s: ti.template(), k: ti.i32, mode: ti.template()):
    return _block_span(s, k, mode, s.H)


@ti.func
def wall_span(s: ti.template(), k: ti.i32, mode: ti.template()):
    return _block_span(s, k, mode, s.W)


@ti.func
def bond_span(s: ti.template(), k: ti.i32, mode: ti.template()):
    lo, hi = 0, s.n_bonds[None]
    if ti.static(mode == SOLO):
        lo, hi = s.bond_lo[k], s.bond_hi[k]
    return _split(s, lo, hi, k, mode)


@ti.func
def rebuild_gate(s: ti.template(), k: ti.i32, mode: ti.template()) -> ti.i32:
    """1 when the scope has a replica that rebuilds its tables this step, else 0.

    The rebuild loops run (hi - lo) x gate times, so a step without a rebuild
    costs one empty launch per loop, and no host round trip decides it. In
    WORKER mode every worker reads the same value: it is read after a barrier
    and cleared only after the next one.
    """
    gate = 0
    if ti.static(mode == SOLO):
        gate = s.flag_rebuild[k]
    else:
        gate = s.any_rebuild[None]
    return gate


@ti.func
def flag_rebuild(s: ti.template(), r: ti.i32, mode: ti.template()):
    """Replica r asks for a rebuild (outside SOLO mode it also raises the shared gate)."""
    s.flag_rebuild[r] = 1
    if ti.static(mode != SOLO):
        s.any_rebuild[None] = 1


@ti.func
def clear_gate(s: ti.template(), k: ti.i32, mode: ti.template()):
    if ti.static(mode == ALL):
        s.any_rebuild[None] = 0
    if ti.static(mode == WORKER):
        if k == 0:
            s.any_rebuild[None] = 0


@ti.func
def sync(s: ti.template(), mode: ti.template()):
    """WORKER mode: wait until every worker has arrived (a no-op in the other modes).

    A counting barrier on two integers: the last worker to arrive resets the
    count and advances the generation the others spin on. Taichi's atomics are
    sequentially consistent read-modify-writes, so the plain stores of a phase
    are visible to every worker once it has passed the barrier; the spin reads
    the generation with an atomic add of 0, which no compiler can hoist out of
    the loop.
    """
    if ti.static(mode == WORKER):
        generation = ti.atomic_add(s.barrier_generation[None], 0)
        if ti.atomic_add(s.barrier_count[None], 1) == s.workers[None] - 1:
            ti.atomic_sub(s.barrier_count[None], s.workers[None])
            ti.atomic_add(s.barrier_generation[None], 1)
        else:
            while ti.atomic_add(s.barrier_generation[None], 0) == generation:
                # back off between the locked reads, which would otherwise keep the line busy
                spin = 0
                for _ in range(64):
                    spin = spin * 3 + 1
                s.barrier_spin[None] = spin


@ti.func
def sync_if(s: ti.template(), mode: ti.template(), gate: ti.i32):
    """sync when gate is 1 (the same value in every worker: see rebuild_gate)."""
    if ti.static(mode == WORKER):
        if gate == 1:
            sync(s, mode)
