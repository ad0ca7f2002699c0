"""`Simulation`: the small Python API over the Taichi engine.

Build it from a validated Scene, advance it with ``step(n)``, read its state
with ``state()``, ``wall_forces_N()``, ``bonds()``. Nothing here parses files
or writes outputs. Batched runs use :class:`tdem.engine.ensemble.Ensemble`,
whose members are Simulations too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tdem.errors import SimulationAborted
from tdem.scene.schema import Scene

BREAK_MODES = {0: "intact", 1: "tensile", 2: "shear", 3: "separation"}


@dataclass
class BondTable:
    i: np.ndarray
    j: np.ndarray
    intact: np.ndarray          # bool
    normal_ratio: np.ndarray    # sigma / sigma_c (last computed while intact)
    shear_ratio: np.ndarray     # tau / tau_c
    break_time_s: np.ndarray    # nan while intact
    break_mode: np.ndarray      # 0 intact, 1 tensile, 2 shear, 3 separation
    disk_radius_m: np.ndarray
    # stretch since formation over the stretch at which the pair separates (0 at formation, 1 breaks)
    separation_ratio: np.ndarray = None
    separation_failure: bool = False

    @property
    def stress_ratio(self) -> np.ndarray:
        """max(sigma/sigma_c, tau/tau_c)."""
        return np.maximum(self.normal_ratio, self.shear_ratio)

    @property
    def failure_ratio(self) -> np.ndarray:
        """How close each bond is to failing by any active criterion (1 breaks)."""
        ratio = np.maximum(self.stress_ratio, 0.0)
        if self.separation_failure and self.separation_ratio is not None:
            ratio = np.maximum(ratio, self.separation_ratio)
        return ratio

    def __len__(self) -> int:
        return int(self.i.shape[0])


class Simulation:
    """A DEM simulation of one scene: one replica of an :class:`~tdem.engine.engine.Engine`.

    ``Simulation(scene)`` owns an engine of its own. A member of a batched
    :class:`~tdem.engine.ensemble.Ensemble` is a Simulation over the shared
    engine: it reads like any other, but only the ensemble steps it.
    """

    def __init__(self, scene: Scene, assembly=None, *, engine=None, replica: int = 0):
        from tdem.engine.engine import Engine
        from tdem.engine.setup import prepare

        self.scene = scene
        if engine is None:
            engine = Engine([prepare(scene, assembly)])
        self.engine = engine
        self.replica = r = replica
        st = engine.setups[r]
        # the set-up's scene: the same, with the bonding range resolved when a count was asked for
        self.scene = st.scene
        self.assembly = st.assembly
        self.arch = engine.arch
        self._fdtype = engine.fdtype
        self.n_particles = st.n_particles
        self.mass_kg = st.mass_kg
        self.inertia_kg_m2 = st.inertia_kg_m2
        self.wall_names = [w.name for w in scene.walls]
        self.n_walls = len(scene.walls)
        self.dt_s = st.dt_s
        self.rayleigh_dt_s = st.rayleigh_dt_s
        self.bond_dt_s = st.bond_dt_s
        self.skin_m = st.skin_m
        self._lo, self._hi = int(engine.p_lo[r]), int(engine.p_hi[r])
        self._w0 = r * engine.s.W
        self._bonds_formed = st.bond_pairs is not None
        self.steps = 0
        self.time_s = 0.0
        self.serial = engine.serial
        self._loading = next((k for k, w in enumerate(scene.walls) if w.role == "loading"), None)
        self.settle_steps = int(math.ceil(scene.simulation.settle_time_s / self.dt_s - 1e-9))
        self._settled = self.settle_steps == 0
        self._end_step = self._last_step()
        if engine.R == 1:   # an ensemble retires a member that overflows and runs the others
            self._check_overflow()

    @classmethod
    def from_scene(cls, scene: Scene) -> "Simulation":
        return cls(scene)

    @property
    def s(self):
        """The engine's Taichi fields (all replicas; this one is ``replica``)."""
        return self.engine.s

    def bond_parameters(self, pairs: np.ndarray) -> dict:
        """Per-bond parameters (arrays over the bonds); see :func:`tdem.engine.setup.bond_parameters`."""
        from tdem.engine.setup import bond_parameters

        return bond_parameters(self.scene, self.assembly, pairs)

    def _check_overflow(self):
        need = self.engine.overflow(self.replica)
        if need:
            raise SimulationAborted(
                f"{self.scene.source_path or 'scene'}: {need} contact candidates exceed the table of "
                f"{self.engine.setups[self.replica].pair_capacity} ({self.scene.simulation.max_neighbours} per "
                f"particle) near step {self.steps}; raise simulation.max_neighbours, or check for particles "
                "collapsing into each other (time step)"
            )

    @property
    def n_rebuilds(self) -> int:
        return int(self.engine.read("n_rebuilds")[self.replica])

    # ------------------------------------------------------------- stepping
    def _last_step(self) -> float:
        """Step count at which the run is over (duration or the loading wall's stop)."""
        cfg = self.scene.simulation
        last = float("inf")
        if cfg.duration_s is not None:
            last = math.ceil(cfg.duration_s / self.dt_s - 0.5)
        if self._loading is not None:
            w = self.scene.walls[self._loading]
            speed = float(np.linalg.norm(w.velocity_m_per_s))
            if w.stop_displacement_m is not None and speed > 0.0:
                last = min(last, self.settle_steps + math.ceil(w.stop_displacement_m / (speed * self.dt_s) - 1e-9))
        return last

    @property
    def finished(self) -> bool:
        return self.steps >= self._end_step

    def step(self, n: int = 1) -> int:
        """Advance up to n steps; stop early when the run is finished. Returns steps done."""
        if self.engine.R > 1:
            raise RuntimeError("a member of an ensemble is stepped by its Ensemble")
        dt = self.dt_s
        bond = self.scene.bond
        n = int(min(n, self._end_step - self.steps))
        if n <= 0:
            return 0
        done = 0
        while done < n:
            chunk = n - done
            pending_bonds = bond is not None and not self._bonds_formed
            if pending_bonds:
                # stop exactly at the formation step
                chunk = max(1, min(chunk, math.ceil(bond.formation_time_s / dt - 1e-9) - self.steps))
            if not self._settled:
                chunk = max(1, min(chunk, self.settle_steps - self.steps))
            self.engine.advance(chunk)
            done += chunk
            self.steps += chunk
            self.time_s = self.steps * dt
            self._check_overflow()
            if not self._settled and self.steps >= self.settle_steps:
                self.engine.end_settling(self.replica)
                self._settled = True
            if pending_bonds and self.time_s >= bond.formation_time_s - 1e-12:
                from tdem.engine.setup import find_bond_pairs, resolve_bonding_range

                x = self.positions_m()
                self.scene = resolve_bonding_range(self.scene, self.assembly, x)
                self.engine.setups[self.replica].scene = self.scene
                self.engine.upload_bonds([find_bond_pairs(self.scene, self.assembly, x)])
                self._bonds_formed = True
        return done

    # ------------------------------------------------------------- read-out
    def _read(self, name: str) -> np.ndarray:
        return self.engine.read(name)[self._lo:self._hi]

    def _bond_range(self):
        return int(self.engine.b_lo[self.replica]), int(self.engine.b_hi[self.replica])

    def _read_bonds(self, name: str) -> np.ndarray:
        a, b = self._bond_range()
        return self.engine.read(name)[a:b]

    def state(self) -> dict:
        return {
            "position": self._read("x").astype(float),
            "velocity": self._read("v").astype(float),
            "angular_velocity": self._read("w").astype(float),
            "radius": self.assembly.radius.copy(),
            "material": self.assembly.material.copy(),
            "region": self.assembly.region.copy(),
        }

    def positions_m(self) -> np.ndarray:
        """(N, 3) particle centres; cheaper than state() when only positions are needed."""
        return self._read("x").astype(float)

    def wall_forces_N(self) -> np.ndarray:
        """(n_walls, 3): force exerted on each wall by the particles."""
        if self.n_walls == 0:
            return np.zeros((0, 3))
        fw = self._read("fw").astype(float)[:, : self.n_walls]
        return -fw.sum(axis=0)

    def wall_points_m(self) -> np.ndarray:
        return self.engine.read("wp").astype(float)[self._w0:self._w0 + self.n_walls]

    def loading_displacement_m(self) -> float:
        """Travel of the loading wall since it first touched a particle (0 before)."""
        if self._loading is None:
            return 0.0
        g = self._w0 + self._loading
        if not self.engine.read("w_touched")[g]:
            return 0.0
        v = np.asarray(self.scene.walls[self._loading].velocity_m_per_s, float)
        speed = np.linalg.norm(v)
        if speed == 0.0:
            return 0.0
        delta = self.wall_points_m()[self._loading] - self.engine.read("w_touch_point")[g]
        return float(np.dot(delta, v / speed))

    def loading_force_N(self) -> float:
        """Reaction on the loading wall along its inward normal (compression positive)."""
        if self._loading is None:
            return 0.0
        n = np.asarray(self.scene.walls[self._loading].normal, float)
        return float(-np.dot(self.wall_forces_N()[self._loading], n))

    def kinetic_energy_J(self) -> float:
        v = self._read("v").astype(float)
        w = self._read("w").astype(float)
        return float(0.5 * np.sum(self.mass_kg * np.sum(v * v, axis=1))
                     + 0.5 * np.sum(self.inertia_kg_m2 * np.sum(w * w, axis=1)))

    @property
    def n_bonds(self) -> int:
        a, b = self._bond_range()
        return b - a

    def bonds(self) -> BondTable:
        state = self._read_bonds("b_state")
        return BondTable(
            i=self._read_bonds("b_i").astype(np.int64) - self._lo,
            j=self._read_bonds("b_j").astype(np.int64) - self._lo,
            intact=state == 0,
            normal_ratio=self._read_bonds("b_sig_ratio").astype(float),
            shear_ratio=self._read_bonds("b_tau_ratio").astype(float),
            break_time_s=self._read_bonds("b_time").astype(float),
            break_mode=state.astype(np.int8),
            disk_radius_m=self._read_bonds("b_rb").astype(float),
            separation_ratio=self._read_bonds("b_sep_ratio").astype(float),
            separation_failure=bool(self.scene.bond is not None and self.scene.bond.break_on_separation),
        )

    def n_intact_bonds(self) -> int:
        if self.n_bonds == 0:
            return 0
        return int(np.count_nonzero(self._read_bonds("b_state") == 0))

    def bond_forces(self) -> dict:
        """Raw per-bond state acting on particle j: f_n (tension +), f_t, m_n, m_t."""
        return {
            "f_n": self._read_bonds("b_fn").astype(float),
            "f_t": self._read_bonds("b_ft").astype(float),
            "m_n": self._read_bonds("b_mn").astype(float),
            "m_t": self._read_bonds("b_mt").astype(float),
        }

    def n_contacts(self) -> int:
        """Pairs that overlap now (particle-particle)."""
        off = self._read("own_off").astype(np.int64)
        cnt = self._read("own_cnt").astype(np.int64)
        slots = np.concatenate([np.arange(o, o + c) for o, c in zip(off, cnt)]) if cnt.sum() else np.zeros(0, int)
        pj = self.engine.read("pair_j")[slots].astype(np.int64) - self._lo
        own = np.repeat(np.arange(self.n_particles), cnt)
        x = self.positions_m()
        r = self.assembly.radius
        d = np.linalg.norm(x[pj] - x[own], axis=1)
        return int(np.count_nonzero(d < r[pj] + r[own]))

    # --------------------------------------------------- test and driver hooks
    def _write(self, name: str, values, dtype):
        if self.engine.R > 1:
            raise RuntimeError("state hooks are for single simulations, not ensemble members")
        getattr(self.s, name).from_numpy(np.asarray(values).astype(dtype))
        if name == "x":   # a new position owes nothing to earlier rounding
            self.s.x_c.fill(0.0)
        self.engine.touch()

    def set_state(self, position=None, velocity=None, angular_velocity=None):
        f = self._fdtype
        for name, values in (("x", position), ("v", velocity), ("w", angular_velocity)):
            if values is not None:
                self._write(name, np.asarray(values, float), f)

    def set_kinematic(self, mask):
        """Particles with mask true keep their velocities; forces do not move them."""
        self._write("kinematic", np.asarray(mask, bool), np.int32)

    def set_external_force(self, force_N):
        self._write("f_ext", np.asarray(force_N, float).reshape(self.n_particles, 3), self._fdtype)
