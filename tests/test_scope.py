"""The chunked loops of one run split between CPU workers (tdem/engine/scope.py).

The bitwise checks of a whole split run are in test_orss_compression.py; this file
checks the hand-out itself, where a worker is made slow on purpose so that the
other one must take over part of its share.
"""
import json
import subprocess
import sys

import numpy as np

# Runs in its own process: the thread pool's size is fixed by the first ti.init of a process.
PROGRAM = r"""
import json, sys
import numpy as np
import taichi as ti
ti.init(arch=ti.cpu, cpu_max_num_threads=2, default_fp=ti.f64, log_level=ti.WARN)
from tdem.engine import scope
from tdem.engine.stepper import WORKER_STRIDE

N, LOOPS, SLOW = 1000, 5, int(sys.argv[1])

@ti.data_oriented
class Fields:
    def __init__(self):
        self.N, self.B = N, 1
        self.n_bonds = ti.field(ti.i32, ())
        self.workers = ti.field(ti.i32, ())
        self.barrier_count = ti.field(ti.i32, ())
        self.barrier_generation = ti.field(ti.i32, ())
        self.barrier_spin = ti.field(ti.i32, ())
        self.p_lo = ti.field(ti.i32, 1)
        self.p_hi = ti.field(ti.i32, 1)
        chunks = -(-N // scope.PARTICLE_CHUNK)
        self.chunk_mark = ti.field(ti.i32, (2, chunks))
        self.loop_number = ti.field(ti.i32, scope.MAX_WORKERS * scope.GEN_STRIDE)
        self.visits = ti.field(ti.i32, (LOOPS, N))
        self.by = ti.field(ti.i32, (LOOPS, N))
        self.loop = ti.field(ti.i32, 2)
        self.sink = ti.field(ti.f64, N)

s = Fields()

@ti.func
def body(s: ti.template(), i: ti.i32, worker: ti.i32):
    loop = s.loop[worker]
    ti.atomic_add(s.visits[loop, i], 1)
    s.by[loop, i] = worker
    if worker == 0 and i < SLOW:
        # worker 0 is slow on the first particles of its share (the chunk it claims first), as if
        # its core were taken by another job: about 0.1 s per loop
        x = 1.0 + i
        for _ in range(500000):
            x = x * 0.999999 + 1e-6
        s.sink[i] = x

@ti.kernel
def run(s: ti.template(), workers: ti.i32):
    s.workers[None] = workers
    for slot in range(workers * WORKER_STRIDE):
        if slot % WORKER_STRIDE == 0:
            w = slot // WORKER_STRIDE
            for loop in range(LOOPS):
                s.loop[w] = loop
                scope.for_each_particle(s, w, scope.WORKER, body, w)
                scope.sync(s, scope.WORKER)

run(s, 2)
print(json.dumps({"visits": s.visits.to_numpy().tolist(), "by": s.by.to_numpy().tolist()}))
"""


def _hand_out(tmp_path, slow: int):
    # from a file: Taichi reads the kernels' source
    program = tmp_path / "hand_out.py"
    program.write_text(PROGRAM)
    out = subprocess.run([sys.executable, str(program), str(slow)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    return np.array(got["visits"]), np.array(got["by"])


def _runs_per_share(row, cut):
    """For each worker's share of one loop: the worker of each contiguous run of indices."""
    out = []
    for part in (row[:cut], row[cut:]):
        starts = np.concatenate([[0], np.flatnonzero(np.diff(part)) + 1])
        out.append(part[starts].tolist())
    return out


# chunks of the particle loops: 16 for 1,000 particles, worker 0's share is chunks 0-7
CUT = 8 * 64


def _assert_each_index_once_and_shares_split_once(visits, by):
    # every particle of every loop is visited exactly once, whoever visits it
    assert (visits == 1).all()
    for row in by:
        # each share is its owner's from the front and at most one thief's from the back
        own, other = _runs_per_share(row, CUT)
        assert own in ([0], [0, 1], [1]) and other in ([1], [1, 0], [0])


def test_every_index_once_and_a_slow_share_is_taken_over(tmp_path):
    visits, by = _hand_out(tmp_path, slow=64)
    _assert_each_index_once_and_shares_split_once(visits, by)
    # while worker 0 is held on its first chunk, worker 1 goes through its own share and then
    # takes worker 0's chunks from the back (in the loops where both threads got a core: on a
    # loaded machine a loop may be over before the other thread runs at all)
    assert sum(bool((row[:CUT] == 1).any()) for row in by) >= 2


def test_without_a_slow_worker_each_share_is_split_at_most_once(tmp_path):
    visits, by = _hand_out(tmp_path, slow=0)
    _assert_each_index_once_and_shares_split_once(visits, by)
