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

The three loops that carry nearly all of a step's work (contact pairs, bonds,
the per-particle gather) go through :func:`for_each_particle` and
:func:`for_each_bond`. In WORKER mode they hand out their indices in chunks:
each worker claims its own share's chunks from the front, then the other
workers' from their backs. A worker on a core that something else holds for
a while is then relieved by the others instead of waited for at the next
barrier (on the 2-core container both cores' speed varies by tens of per
cent from one second to the next).

A particle's, pair's or bond's arithmetic is the same in every mode and
whichever worker does it, each reduction is a gather in a fixed order, and
the integer atomics of a rebuild are followed by sorts: all modes compute
the same bits.
"""
import taichi as ti

ALL = 0
SOLO = 1
WORKER = 2

# chunks that WORKER mode's dynamic loops hand out: about 10 us of work each on the coarse stalk
PARTICLE_CHUNK = 64
BOND_CHUNK = 128
# the pair and bond loops run between the same two barriers, so they claim from separate lanes
LANE_PARTICLES = 0
LANE_BONDS = 1
# each worker counts its dynamic loops in its own cache line (16 i32)
MAX_WORKERS = 256
GEN_STRIDE = 16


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


@ti.func
def for_each_particle(s: ti.template(), k: ti.i32, mode: ti.template(), body: ti.template(), arg):
    """body(s, i, arg) for each particle i of the scope (chunked between the workers in WORKER mode)."""
    lo, hi = 0, s.N
    if ti.static(mode == SOLO):
        lo, hi = s.p_lo[k], s.p_hi[k]
    _for_each(s, k, mode, lo, hi, PARTICLE_CHUNK, LANE_PARTICLES, body, arg)


@ti.func
def for_each_bond(s: ti.template(), k: ti.i32, mode: ti.template(), body: ti.template(), arg):
    """body(s, b, arg) for each bond b of the scope (chunked between the workers in WORKER mode)."""
    lo, hi = 0, s.n_bonds[None]
    if ti.static(mode == SOLO):
        lo, hi = s.bond_lo[k], s.bond_hi[k]
    _for_each(s, k, mode, lo, hi, BOND_CHUNK, LANE_BONDS, body, arg)


@ti.func
def _for_each(s: ti.template(), k: ti.i32, mode: ti.template(), lo: ti.i32, hi: ti.i32, chunk: ti.template(),
              lane: ti.template(), body: ti.template(), arg):
    if ti.static(mode != WORKER):
        for i in range(lo, hi):
            body(s, i, arg)
    else:
        # Every worker runs the same dynamic loops in the same order, so their counters agree and
        # each loop has a number of its own: a chunk is claimed by raising its mark to that
        # number, which succeeds for exactly one worker. A worker stops walking a share at its
        # first failed claim: from there on the share's owner (walking up) or a thief (walking
        # down from the end, and only the first thief gets the end) has taken the rest.
        workers = s.workers[None]
        number = s.loop_number[k * GEN_STRIDE] + 1
        s.loop_number[k * GEN_STRIDE] = number
        n_chunks = (hi - lo + chunk - 1) // chunk
        for seg in range(workers):
            owner = (k + seg) % workers
            c_lo, c_hi = share(0, n_chunks, owner, workers)
            walking = 1
            for u in range(c_hi - c_lo):
                if walking == 1:
                    c = c_lo + u
                    if seg > 0:
                        c = c_hi - 1 - u
                    if ti.atomic_max(s.chunk_mark[lane, c], number) < number:
                        for i in range(lo + c * chunk, ti.min(lo + (c + 1) * chunk, hi)):
                            body(s, i, arg)
                    else:
                        walking = 0
