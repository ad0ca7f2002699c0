"""Taichi fields of R independent replicas of a scene (structure of arrays).

A single run is R = 1. For a batched ensemble (``tdem doe run --batch``) the
replicas' particles are concatenated: replica r owns particles
``p_lo[r]:p_hi[r]``, the pair-table segment ``q_lo[r]:q_lo[r] + q_cap[r]``,
the hash buckets ``r*H:(r+1)*H`` and the walls ``r*W:(r+1)*W``; bonds join
particles of one replica. Everything that differs between runs of a sweep is
per replica (time step, clock, material tables, walls, damping, rebuild
flag), so a replica evolves exactly as it would alone.

Sizes are fixed at construction: replicas R, particles N (all replicas),
walls W per replica, materials K, pair capacity P (owned contact candidates,
all replicas), bond capacity B (all replicas), hash buckets H per replica. Contact candidates
are stored once per pair, at the pair's *owner* (the larger sphere, ties to
the lower index), in a CSR table ``own_off/pair_j``; every particle also has a
reverse table ``dn_off/dn_pair`` of the pairs it belongs to but does not own,
so forces are gathered per particle with no float atomics.
"""
import taichi as ti

from tdem.engine.bond_law import BOND_CONSTANTS
from tdem.engine.neighbours import CANDIDATE_WIDTH
from tdem.engine.scope import BOND_CHUNK, GEN_STRIDE, MAX_WORKERS, PARTICLE_CHUNK


@ti.data_oriented
class State:
    def __init__(self, n_replicas: int, n_particles: int, n_walls: int, n_materials: int, pair_capacity: int,
                 bond_capacity: int, hash_size: int, compensated_drift: bool = False):
        """Every field, allocated once at these sizes (the groups below, in this order)."""
        R = n_replicas
        # f32: per-step displacements of a quasi-static test are a few ulps of an absolute
        # position, so the drift of particles and walls is Kahan-compensated (docs/benchmarks.md)
        self.compensated_drift = bool(compensated_drift)
        N, W, K, P, B, H = n_particles, max(n_walls, 1), n_materials, pair_capacity, max(bond_capacity, 1), hash_size
        self.R, self.N, self.W, self.n_walls, self.K, self.P, self.B, self.H = R, N, W, n_walls, K, P, B, H
        self._replica_fields()
        self._particle_fields()
        self._wall_and_material_fields()
        self._neighbour_fields()
        self._bond_fields()
        self._option_fields()

    def _replica_fields(self):
        """Index ranges and everything that may differ between runs."""
        R, N = self.R, self.N
        self.rep = ti.field(ti.i32, N)                 # replica of each particle
        self.p_lo = ti.field(ti.i32, R)
        self.p_hi = ti.field(ti.i32, R)
        self.q_lo = ti.field(ti.i32, R)                # first slot of the replica's pair segment
        self.q_cap = ti.field(ti.i32, R)
        self.active = ti.field(ti.i32, R)              # 0: finished or aborted, frozen
        self.dt = ti.field(float, R)
        self.time = ti.field(float, R)

    def _particle_fields(self):
        """Per particle: kinematics, loads, size, mass, material."""
        N = self.N
        self.x = ti.Vector.field(3, float, N)
        self.v = ti.Vector.field(3, float, N)
        self.w = ti.Vector.field(3, float, N)
        self.f = ti.Vector.field(3, float, N)
        self.t = ti.Vector.field(3, float, N)
        self.f_ext = ti.Vector.field(3, float, N)
        self.r = ti.field(float, N)
        self.m = ti.field(float, N)
        self.inertia = ti.field(float, N)
        self.mat = ti.field(ti.i32, N)
        self.kinematic = ti.field(ti.i32, N)   # 1: velocity prescribed, forces ignored
        self.x_ref = ti.Vector.field(3, float, N)  # positions at the last neighbour build
        self.x_c = ti.Vector.field(3, float, N)    # rounding carried by the compensated drift
        self.x_prev = ti.Vector.field(3, float, N)  # position before the drift (forms the carry)

    def _wall_and_material_fields(self):
        """Material-pair tables per replica; walls (infinite planes with prescribed velocity)."""
        R, N, W, K = self.R, self.N, self.W, self.K
        # material-pair tables, per replica
        self.e_star = ti.field(float, (R, K, K))
        self.g_star = ti.field(float, (R, K, K))
        self.beta = ti.field(float, (R, K, K))
        self.mu_s = ti.field(float, (R, K, K))
        self.mu_r = ti.field(float, (R, K, K))

        # walls (infinite planes with prescribed velocity): wall w of replica r is r * W + w
        self.wp = ti.Vector.field(3, float, R * W)
        self.wn = ti.Vector.field(3, float, R * W)
        self.wv = ti.Vector.field(3, float, R * W)
        self.wp_c = ti.Vector.field(3, float, R * W)   # rounding carried by the compensated drift
        self.wp_prev = ti.Vector.field(3, float, R * W)  # wall point before the drift (forms the carry)
        self.wmat = ti.field(ti.i32, R * W)
        self.w_touched = ti.field(ti.i32, R * W)
        self.w_touch_point = ti.Vector.field(3, float, R * W)
        self.fw = ti.Vector.field(3, float, (N, W))    # force on particle i from its replica's wall w
        self.hw = ti.Vector.field(3, float, (N, W))    # tangential history against each wall

    def _neighbour_fields(self):
        """Cell hash and the pair tables: owned pairs (CSR) with their state, and the reverse table."""
        R, N, P, H = self.R, self.N, self.P, self.H
        self.cell_of = ti.Vector.field(3, ti.i32, N)
        self.reach = ti.field(ti.i32, N)               # cells searched in each direction
        self.cell_count = ti.field(ti.i32, R * H)
        self.cell_start = ti.field(ti.i32, R * H + 1)
        self.cell_fill = ti.field(ti.i32, R * H)
        self.cell_items = ti.field(ti.i32, N)
        # the first partners each search found (neighbours.count_pairs)
        self.found_j = ti.field(ti.i32, (N, CANDIDATE_WIDTH))

        # owned pairs (CSR) and their state
        self.own_cnt = ti.field(ti.i32, N)
        self.own_off = ti.field(ti.i32, N + 1)
        self.pair_j = ti.field(ti.i32, P)
        self.q_rep = ti.field(ti.i32, P)               # replica of each pair slot
        self.hist = ti.Vector.field(3, float, P)
        self.pair_f = ti.Vector.field(3, float, P)     # force on the owner
        self.pair_ti = ti.Vector.field(3, float, P)    # torque on the owner
        self.pair_tj = ti.Vector.field(3, float, P)    # torque on the partner
        self.old_cnt = ti.field(ti.i32, N)
        self.old_off = ti.field(ti.i32, N + 1)
        self.old_j = ti.field(ti.i32, P)
        self.old_hist = ti.Vector.field(3, float, P)
        # reverse table: pairs a particle belongs to without owning them
        self.dn_cnt = ti.field(ti.i32, N)
        self.dn_off = ti.field(ti.i32, N + 1)
        self.dn_fill = ti.field(ti.i32, N)
        self.dn_pair = ti.field(ti.i32, P)

    def _bond_fields(self):
        """Bonds: ends, per-bond parameters, state, failure record, and the per-particle index."""
        N, B = self.N, self.B
        self.n_bonds = ti.field(ti.i32, ())
        self.bond_lo = ti.field(ti.i32, self.R)        # each replica's bonds are bond_lo:bond_hi
        self.bond_hi = ti.field(ti.i32, self.R)
        self.b_i = ti.field(ti.i32, B)
        self.b_j = ti.field(ti.i32, B)
        # the per-bond constants of the law, bond_law.BOND_CONSTANTS, side by side
        self.b_const = ti.Vector.field(len(BOND_CONSTANTS), float, B)
        self.b_sep_ratio = ti.field(float, B)          # (distance - len0) / (separation distance - len0)
        self.b_fn = ti.field(float, B)
        self.b_ft = ti.Vector.field(3, float, B)
        self.b_mn = ti.field(float, B)
        self.b_mt = ti.Vector.field(3, float, B)
        self.b_state = ti.field(ti.i32, B)
        self.b_time = ti.field(float, B)
        self.b_sig_ratio = ti.field(float, B)
        self.b_tau_ratio = ti.field(float, B)
        self.b_f = ti.Vector.field(3, float, B)        # force on i
        self.b_ti = ti.Vector.field(3, float, B)
        self.b_tj = ti.Vector.field(3, float, B)
        self.bond_off = ti.field(ti.i32, N + 1)
        self.bond_ref = ti.field(ti.i32, 2 * B)        # 2 * bond + side (0: particle is i)

    def _option_fields(self):
        """Per replica: neighbour search, counters, body forces, options."""
        R = self.R
        self.flag_rebuild = ti.field(ti.i32, R)
        self.any_rebuild = ti.field(ti.i32, ())        # some replica rebuilds this step
        self.next_replica = ti.field(ti.i32, ())       # the next replica a CPU worker takes (stepper.py)
        self.workers = ti.field(ti.i32, ())            # CPU workers of steps_workers, and their barrier
        self.barrier_count = ti.field(ti.i32, ())
        self.barrier_generation = ti.field(ti.i32, ())
        self.barrier_spin = ti.field(ti.i32, ())
        # the chunks the workers' dynamic loops claim (scope.for_each_particle / for_each_bond)
        chunks = max(-(-self.N // PARTICLE_CHUNK), -(-self.B // BOND_CHUNK), 1)
        self.chunk_mark = ti.field(ti.i32, (2, chunks))
        self.loop_number = ti.field(ti.i32, MAX_WORKERS * GEN_STRIDE)
        self.overflow = ti.field(ti.i32, R)            # pairs needed when the segment overflowed
        self.n_rebuilds = ti.field(ti.i32, R)
        self.n_pairs = ti.field(ti.i32, R)
        self.gravity = ti.Vector.field(3, float, R)
        self.cell_size = ti.field(float, R)
        self.origin = ti.Vector.field(3, float, R)
        self.skin = ti.field(float, R)
        self.local_damping = ti.field(float, R)
        self.break_on_separation = ti.field(ti.i32, R)

def _fields(s):
    return [v for v in vars(s).values() if isinstance(v, ti.Field)]


@ti.kernel
def _zero_fields(s: ti.template()):
    for f in ti.static(s._all_fields):
        for I in ti.grouped(f):
            f[I] = ti.zero(f[I])


def zero_state(s: State):
    """Every field back to zero, as a newly allocated State (which the engine then fills)."""
    import warnings

    if not hasattr(s, "_all_fields"):
        s._all_fields = _fields(s)
    with warnings.catch_warnings():
        # one unrolled loop per field: compiled once per State, a few seconds
        warnings.simplefilter("ignore", SyntaxWarning)
        _zero_fields(s)
