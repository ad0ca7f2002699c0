"""`Engine`: one set of Taichi fields holding one or more replicas, and their stepping.

A single run is an Engine of one replica; a batched ensemble puts B
replicas (each a :class:`tdem.engine.model.Model`) side by side. Every
replica keeps its own index range, pair segment, hash buckets, walls, time
step and clock (see :mod:`tdem.engine.state`), so its numbers are the same as
in a run of its own: the CPU runs are bitwise identical (tests/test_ensemble.py).

Host reads go through :meth:`Engine.read`, which copies a whole field once
per step count and lets every replica slice that copy.
"""
from __future__ import annotations

import os
from typing import List, Sequence

import numpy as np

from tdem.engine.bond_law import bond_constants, bond_parameters
from tdem.engine.model import Model
from tdem.engine.runtime import cpu_thread_count, ensure_runtime
from tdem.engine.scope import MAX_WORKERS
from tdem.engine.skin import SkinControl
from tdem.errors import BackendError, SceneError, SimulationAborted

# Measured crossover on 2 CPU threads (docs/benchmarks.md, section 1): the serial
# many-steps kernel beat the parallel one on packings of 4,913 and 10,648 spheres
# (1.6x, 1.2x) and the coarse stalk (2,851: 1.6x); the parallel one won at 19,683
# (packing, 1.1x) and on the paper stalk (27,995: 1.5x).
SERIAL_BELOW_PARTICLES = 12_000

# A single run that has the machine to itself (`tdem run`, `tdem view`, a benchmark's single run:
# claim_machine) is split between the cores when its spheres are numbered along a space-filling
# curve (simulation.particle_order = "spatial", as the shipped stalk scenes set it) and its scene
# leaves simulation.cpu_workers (and serial_below_particles) unset, from this many particles on
# (docs/benchmarks.md, section 0b). Never in sweeps, ensembles or the loop, whose worker processes
# share the cores: a split run's workers meet at spin barriers, which wait whenever another
# process holds one of their cores. The split run computes the serial kernel's bits
# (tests/test_orss_compression.py), so it changes no result.
SPLIT_FROM_PARTICLES = 500
AUTO_SPLIT_ENV = "TDEM_AUTO_SPLIT"   # "0": never split automatically (the test suite's two workers share the cores)
_owns_machine = False


def claim_machine(owns: bool = True) -> None:
    """Say that this process is one run with the machine to itself (the CLI's run and view)."""
    global _owns_machine
    _owns_machine = bool(owns)


def automatic_split_workers(model: Model, particles: int, replicas: int, threads: int) -> int:
    """CPU workers to split a run between when its scene does not say (0: the automatic kernel)."""
    if not _owns_machine or replicas != 1 or threads < 2 or particles < SPLIT_FROM_PARTICLES:
        return 0
    if os.environ.get(AUTO_SPLIT_ENV, "1") == "0":
        return 0
    if model.cpu_workers is not None or model.serial_below_particles is not None:
        return 0
    # the workers split the spheres by index: in the builder's numbering (a cortex ring, then a
    # random pith) each worker's spheres lie all over the stalk, and the split coarse stalk ran
    # 0.81x its one-thread speed; numbered along a space-filling curve, 1.89x (docs/benchmarks.md)
    if model.assembly.info.get("particle_order") != "spatial":
        return 0
    from tdem.engine.runtime import busy_cores

    if busy_cores() >= 0.5:      # another process holds a core: the barriers would wait on it
        return 0
    return min(threads, MAX_WORKERS)


def use_serial_kernel(model: Model, replica_particles: int) -> bool:
    """Whether a CPU run takes the serial many-steps kernel (the two compute the same bits).

    An explicit ``simulation.serial_below_particles`` decides alone. Otherwise a run
    on one thread is always serial (parallel loops there only add a dispatch per
    loop, 2.8x slower on the coarse stalk), and on more threads a replica below
    SERIAL_BELOW_PARTICLES is. The size is a replica's, not the ensemble's: the
    serial kernel's cost per sphere does not depend on how many replicas there are.
    """
    if model.serial_below_particles is not None:
        return replica_particles < model.serial_below_particles
    threads = model.threads or os.cpu_count() or 1
    return threads == 1 or replica_particles < SERIAL_BELOW_PARTICLES


def compile_failure(source: str, precision: str, arch: str, exc: BaseException) -> str:
    """One line for a kernel the backend could not compile: backend, precision, Taichi's reason, the fix."""
    from tdem.engine.runtime import backend_of_arch

    backend = backend_of_arch(arch)
    reason = " ".join(str(exc).split())[:300] or type(exc).__name__
    if precision == "f64" and backend != "cpu":
        fix = 'use precision = "f32" or backend = "cpu"'
    else:
        fix = 'use backend = "cpu"'
    return f"{source}: the {backend} backend ({arch}) cannot compile the kernels in {precision} ({reason}); {fix}"


# Fields of engines that are gone, kept for the next engine of the same sizes. Taichi compiles
# every kernel per State object (its sizes are compile-time constants) and never frees fields,
# so a process that runs many same-sized simulations one after another (the test suite, a
# sweep worker) would otherwise pay the compilation (seconds) and the memory each time. A State
# is handed out again only once the engine that held it has been garbage-collected, and then
# zeroed, field by field, to what a new State holds. TDEM_REUSE_FIELDS=0 turns this off.
REUSE_ENV = "TDEM_REUSE_FIELDS"
_POOL_SIZE = 8
_pool: list = []     # [key, State, weak reference to the Engine using it], most recently used last


def _acquire_state(owner, *args, **kwargs):
    import gc
    import weakref

    from tdem.engine.state import State, zero_state

    key = (args, tuple(sorted(kwargs.items())))
    if os.environ.get(REUSE_ENV, "1") == "0":
        return State(*args, **kwargs)
    for attempt in range(2):
        for k, entry in enumerate(_pool):
            if entry[0] == key and entry[2]() is None:
                state = entry[1]
                zero_state(state)
                del _pool[k]
                _pool.append([key, state, weakref.ref(owner)])
                return state
        # an engine in a reference cycle lives until the collector runs
        if attempt == 0 and any(entry[0] == key for entry in _pool):
            gc.collect()
        else:
            break
    state = State(*args, **kwargs)
    _pool.append([key, state, weakref.ref(owner)])
    # forget the least recently used free States beyond the pool size (Taichi keeps their memory)
    free = [e for e in _pool if e[2]() is None]
    for e in free[: max(0, len(_pool) - _POOL_SIZE)]:
        _pool.remove(e)
    return state


class Engine:
    def __init__(self, models: Sequence[Model]):
        from tdem.engine.stepper import initialise

        self.models: List[Model] = list(models)
        first = self.models[0]
        for model in self.models[1:]:
            if (model.backend, model.precision) != (first.backend, first.precision):
                raise SceneError(f"{model.source}: replicas of one batch must share the backend "
                                 f"and precision ({first.backend}/{first.precision}); run this one separately")
            if model.n_walls != first.n_walls or model.n_materials != first.n_materials:
                raise SceneError(f"{model.source}: replicas of one batch need the same number "
                                 "of walls and materials; run this one separately")
        self.arch = ensure_runtime(first.backend, first.precision, first.threads)
        self.fdtype = np.float64 if first.precision == "f64" else np.float32
        self.R = len(self.models)
        n = np.array([model.n_particles for model in self.models])
        q = np.array([model.pair_capacity for model in self.models])
        self.p_lo = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
        self.p_hi = self.p_lo + n
        self.q_lo = np.concatenate([[0], np.cumsum(q)[:-1]]).astype(np.int64)
        self.b_lo = np.zeros(self.R, np.int64)    # set when bonds are uploaded
        self.b_hi = np.zeros(self.R, np.int64)
        self.n_walls = first.n_walls
        self.s = s = _acquire_state(self, self.R, int(n.sum()), self.n_walls, first.n_materials, int(q.sum()),
                                    sum(model.bond_capacity for model in self.models),
                                    max(model.hash_size for model in self.models),
                                    compensated_drift=first.precision == "f32")
        self.version = 0
        self._cache = {}
        self._upload(n, q)
        if all(model.bond_pairs is not None for model in self.models):
            self.upload_bonds([model.bond_pairs for model in self.models])
        on_cpu = self.arch in ("x64", "arm64")
        self.serial = on_cpu and use_serial_kernel(first, int(n.max()))
        self.threads = cpu_thread_count() if on_cpu else 1
        # an ensemble of serial-sized replicas on several threads: each thread steps whole
        # replicas, serially (the same bits as the shared serial kernel, tests/test_ensemble.py)
        self.per_replica = self.serial and self.R > 1 and self.threads > 1
        # one run split between CPU workers that meet at barriers: asked for, never automatic (a
        # spin barrier needs its cores to itself, which a sweep's worker processes would not leave)
        self.split_workers = 0
        if first.cpu_workers and first.cpu_workers > 1 and self.R == 1:
            if not on_cpu:
                raise SceneError(f"{first.source}: simulation.cpu_workers is for the CPU backend; remove it "
                                 f"or use backend = \"cpu\"")
            if first.cpu_workers > self.threads:
                raise SceneError(f"{first.source}: simulation.cpu_workers = {first.cpu_workers} but Taichi runs "
                                 f"{self.threads} CPU thread(s) in this process; use at most {self.threads} "
                                 f"(or set simulation.threads)")
            if first.cpu_workers > MAX_WORKERS:
                raise SceneError(f"{first.source}: simulation.cpu_workers = {first.cpu_workers} is more than the "
                                 f"{MAX_WORKERS} workers one run can be split between; use at most {MAX_WORKERS}")
            self.split_workers = int(first.cpu_workers)
        elif on_cpu:
            self.split_workers = automatic_split_workers(first, int(n.max()), self.R, self.threads)
        self.skin = SkinControl(self.models, enabled=all(model.adaptive_skin for model in self.models))
        self._launch(initialise, s)

    # ------------------------------------------------------------------ set-up
    def _upload(self, n, q):
        s, f = self.s, self.fdtype
        cat = np.concatenate
        models = self.models
        asm = [model.assembly for model in models]
        s.rep.from_numpy(np.repeat(np.arange(self.R), n).astype(np.int32))
        s.p_lo.from_numpy(self.p_lo.astype(np.int32))
        s.p_hi.from_numpy(self.p_hi.astype(np.int32))
        s.q_lo.from_numpy(self.q_lo.astype(np.int32))
        s.q_cap.from_numpy(q.astype(np.int32))
        s.q_rep.from_numpy(np.repeat(np.arange(self.R), q).astype(np.int32))
        s.active.from_numpy(np.ones(self.R, np.int32))
        s.dt.from_numpy(np.array([model.dt_s for model in models], f))
        s.x.from_numpy(cat([a.position for a in asm]).astype(f))
        s.v.from_numpy(cat([a.velocity for a in asm]).astype(f))
        s.w.from_numpy(cat([a.angular_velocity for a in asm]).astype(f))
        s.r.from_numpy(cat([a.radius for a in asm]).astype(f))
        s.m.from_numpy(cat([model.mass_kg for model in models]).astype(f))
        s.inertia.from_numpy(cat([model.inertia_kg_m2 for model in models]).astype(f))
        s.mat.from_numpy(cat([a.material for a in asm]).astype(np.int32))
        s.reach.from_numpy(cat([model.reach for model in models]).astype(np.int32))
        for name in ("e_star", "g_star", "beta", "mu_s", "mu_r"):
            getattr(s, name).from_numpy(np.stack([model.material_tables[name] for model in models]).astype(f))
        s.gravity.from_numpy(np.array([model.gravity_m_per_s2 for model in models], f).reshape(self.R, 3))
        s.local_damping.from_numpy(np.array([model.settle_local_damping if model.settle_time_s > 0.0
                                             else model.local_damping for model in models], f))
        s.skin.from_numpy(np.array([model.skin_m for model in models], f))
        s.cell_size.from_numpy(np.array([model.cell_size_m for model in models], f))
        s.origin.from_numpy(np.array([model.origin_m for model in models], f).reshape(self.R, 3))
        s.break_on_separation.from_numpy(np.array([int(model.break_on_separation) for model in models], np.int32))
        W = s.W
        wp = np.zeros((self.R * W, 3))
        wn = np.zeros((self.R * W, 3))
        wv = np.zeros((self.R * W, 3))
        wmat = np.zeros(self.R * W, np.int32)
        for r, model in enumerate(models):
            k = len(model.walls)
            wp[r * W:r * W + k], wn[r * W:r * W + k] = model.walls.point_m, model.walls.normal
            # settling walls stand still
            wv[r * W:r * W + k] = 0.0 if model.settle_time_s > 0.0 else model.walls.velocity_m_per_s
            wmat[r * W:r * W + k] = model.walls.material
        s.wp.from_numpy(wp.astype(f))
        s.wn.from_numpy(wn.astype(f))
        s.wv.from_numpy(wv.astype(f))
        s.wmat.from_numpy(wmat)
        s.n_bonds[None] = 0

    def end_settling(self, replica: int):
        """The replica's walls take their velocities and its local damping its test value."""
        s, f = self.s, self.fdtype
        model = self.models[replica]
        wv = s.wv.to_numpy()
        wv[replica * s.W:replica * s.W + model.n_walls] = model.walls.velocity_m_per_s
        s.wv.from_numpy(wv.astype(f))
        damping = s.local_damping.to_numpy()
        damping[replica] = model.local_damping
        s.local_damping.from_numpy(damping.astype(f))

    def upload_bonds(self, pairs_per_replica: Sequence[np.ndarray]):
        """Form the bonds of every replica (pairs in each replica's own particle numbering)."""
        s, f = self.s, self.fdtype
        counts = np.array([len(p) for p in pairs_per_replica], np.int64)
        m = int(counts.sum())
        if m > s.B:
            raise SimulationAborted(f"{m} bonds formed but only {s.B} were reserved; report this as a bug")
        pos = self.read("x").astype(float)
        glob = [np.asarray(p, np.int64).reshape(-1, 2) + self.p_lo[r] for r, p in enumerate(pairs_per_replica)]
        pairs = np.concatenate(glob) if m else np.zeros((0, 2), np.int64)
        params = [bond_parameters(model.bond, model.assembly.radius, model.assembly.region,
                                  np.asarray(p, np.int64).reshape(-1, 2))
                  for model, p in zip(self.models, pairs_per_replica)]

        def column(key):
            return np.concatenate([p[key] for p in params]) if m else np.zeros(0)

        def padded(arr, dtype):
            out = np.zeros((s.B,) + arr.shape[1:], dtype)
            out[:m] = arr
            return out

        i, j = pairs[:, 0].astype(np.int32), pairs[:, 1].astype(np.int32)
        d = pos[j] - pos[i]
        s.b_i.from_numpy(padded(i, np.int32))
        s.b_j.from_numpy(padded(j, np.int32))
        radius, mass = self.read("r").astype(float), self.read("m").astype(float)
        constants = bond_constants({key: column(key) for key in params[0]}, np.linalg.norm(d, axis=1),
                                   radius[i], radius[j], mass[i], mass[j])
        s.b_const.from_numpy(padded(constants, f))
        s.b_state.from_numpy(np.zeros(s.B, np.int32))
        s.b_time.from_numpy(np.full(s.B, np.nan, f))
        # per-particle reverse index: the bond's side is 0 for i, 1 for j
        ends = np.concatenate([i, j])
        refs = np.concatenate([2 * np.arange(m), 2 * np.arange(m) + 1]).astype(np.int32)
        order = np.lexsort((refs, ends))
        off = np.zeros(s.N + 1, np.int32)
        np.cumsum(np.bincount(ends, minlength=s.N), out=off[1:])
        s.bond_off.from_numpy(off)
        bond_ref = np.zeros(2 * s.B, np.int32)
        bond_ref[: 2 * m] = refs[order]
        s.bond_ref.from_numpy(bond_ref)
        s.n_bonds[None] = m
        self.b_lo = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.b_hi = self.b_lo + counts
        s.bond_lo.from_numpy(self.b_lo.astype(np.int32))
        s.bond_hi.from_numpy(self.b_hi.astype(np.int32))
        self.touch()

    # ------------------------------------------------------------------ stepping
    def advance(self, n: int):
        """n steps of every active replica, in pieces that end where the skin control looks (skin.py)."""
        n = int(n)
        while n > 0:
            piece = min(n, self.skin.steps_to_window_end())
            self._steps(piece)
            n -= piece
            self.skin.steps += piece
            if self.skin.at_window_end():
                self._adapt_skin()
        self.touch()

    def _steps(self, n: int):
        from tdem.engine.stepper import step_parallel, steps_per_replica, steps_serial, steps_workers

        kernel = self.kernel
        if kernel == "workers":
            self._launch(steps_workers, self.s, n, self.split_workers)
        elif kernel == "per_replica":
            self._launch(steps_per_replica, self.s, n, min(self.R, self.threads))
        elif kernel == "serial":
            self._launch(steps_serial, self.s, n)
        elif n > 0:
            self._launch(step_parallel, self.s)       # the first call compiles
            for _ in range(n - 1):
                step_parallel(self.s)

    def _adapt_skin(self):
        s, f = self.s, self.fdtype
        changes = self.skin.changes(s.n_rebuilds.to_numpy(), s.n_pairs.to_numpy(), s.active.to_numpy())
        if not changes:
            return
        skin, cell, reach = s.skin.to_numpy(), s.cell_size.to_numpy(), s.reach.to_numpy()
        for c in changes:
            skin[c.replica], cell[c.replica] = c.skin_m, c.cell_m
            reach[self.p_lo[c.replica]:self.p_hi[c.replica]] = c.reach
            if c.rebuild_now:
                s.flag_rebuild[c.replica] = 1
                s.any_rebuild[None] = 1
        s.skin.from_numpy(skin.astype(f))
        s.cell_size.from_numpy(cell.astype(f))
        s.reach.from_numpy(reach.astype(np.int32))

    def largest_skin_m(self, replica: int) -> float:
        """The widest skin the replica's tables have had (the scene's unless skin.py widened it)."""
        return float(self.skin.replicas[replica].largest_skin_m)

    @property
    def kernel(self) -> str:
        """The step kernel this engine runs: "workers", "per_replica", "serial" or "parallel" (stepper.py)."""
        if self.split_workers > 1:
            return "workers"
        if self.per_replica:
            return "per_replica"
        return "serial" if self.serial else "parallel"

    def _launch(self, kernel, *args):
        """Call a kernel; a kernel the backend cannot compile is a one-line error, not a traceback."""
        try:
            return kernel(*args)
        except Exception as exc:   # Taichi's codegen raises RuntimeError or TaichiCompilationError
            first = self.models[0]
            raise BackendError(compile_failure(first.source, first.precision, self.arch, exc)) from exc

    def set_active(self, r: int, active: bool):
        self.s.active[r] = int(bool(active))

    def overflow(self, r: int) -> int:
        return int(self.s.overflow[r]) if self.R > 1 else int(self.s.overflow[0])

    # ------------------------------------------------------------------ reading
    def touch(self):
        """Something changed on the device: cached copies are stale."""
        self.version += 1
        self._cache.clear()

    def read(self, name: str) -> np.ndarray:
        """A field as a numpy array, copied from the device once per change (read-only: do not modify)."""
        arr = self._cache.get(name)
        if arr is None:
            arr = getattr(self.s, name).to_numpy()
            arr.flags.writeable = False
            self._cache[name] = arr
        return arr
