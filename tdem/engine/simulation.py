"""`Simulation`: the small Python API over the Taichi engine.

Build it from a :class:`~tdem.engine.model.Model` (or, for convenience, a
validated Scene, which :func:`tdem.prepare.set_up` turns into one), advance
it with ``step(n)``, read its state with ``state()``, ``wall_forces_N()``,
``bonds()``. Nothing here parses files, reads the scene or writes outputs.
Batched runs use :class:`tdem.engine.ensemble.Ensemble`, whose members are
Simulations too.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from tdem.engine import bond_law
from tdem.engine.model import Model
from tdem.errors import SimulationAborted


@dataclass
class BondTable:
    i: np.ndarray
    j: np.ndarray
    intact: np.ndarray          # bool
    normal_ratio: np.ndarray    # sigma / sigma_c (last computed while intact)
    shear_ratio: np.ndarray     # tau / tau_c
    break_time_s: np.ndarray    # nan while intact
    break_mode: np.ndarray      # tdem.engine.bond_law.BREAK_MODES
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
        sep = self.separation_ratio if self.separation_failure else None
        return bond_law.failure_ratio(self.normal_ratio, self.shear_ratio, sep)

    def __len__(self) -> int:
        return int(self.i.shape[0])


class Simulation:
    """A DEM simulation of one model: one replica of an :class:`~tdem.engine.engine.Engine`.

    ``Simulation(model)`` owns an engine of its own; ``Simulation(scene,
    assembly=None)`` sets the scene up first (building its packing when no
    assembly is given) and keeps it as :attr:`scene`. A member of a batched
    :class:`~tdem.engine.ensemble.Ensemble` is a Simulation over the shared
    engine: it reads like any other, but only the ensemble steps it.
    """

    def __init__(self, model, assembly=None, *, engine=None, replica: int = 0):
        from tdem.engine.engine import Engine

        # the scene, when given one, only to hand back through .scene; nothing here reads it
        self._scene = None
        if not isinstance(model, Model):
            from tdem.prepare import set_up

            self._scene = model
            model = engine.models[replica] if engine is not None else set_up(model, assembly)
        if engine is None:
            engine = Engine([model])
        self.engine = engine
        self.replica = r = replica
        self.model: Model = model
        self.assembly = model.assembly
        self.arch = engine.arch
        self._fdtype = engine.fdtype
        self.n_particles = model.n_particles
        self.mass_kg = model.mass_kg
        self.inertia_kg_m2 = model.inertia_kg_m2
        self.wall_names = list(model.walls.names)
        self.n_walls = model.n_walls
        self.dt_s = model.dt_s
        self.rayleigh_dt_s = model.rayleigh_dt_s
        self.bond_dt_s = model.bond_dt_s
        self.skin_m = model.skin_m
        self._lo, self._hi = int(engine.p_lo[r]), int(engine.p_hi[r])
        self._w0 = r * engine.s.W
        self._bonds_formed = model.bond_pairs is not None
        self.steps = 0
        self.time_s = 0.0
        self.serial = engine.serial
        self.settle_steps = int(math.ceil(model.settle_time_s / self.dt_s - 1e-9))
        self._settled = self.settle_steps == 0
        self._end_step = self._last_step()
        if engine.R == 1:   # an ensemble retires a member that overflows and runs the others
            self.check_overflow()

    @classmethod
    def from_scene(cls, scene, assembly=None) -> "Simulation":
        return cls(scene, assembly)

    @property
    def scene(self):
        """The scene this simulation was set up from, with the bonding range it resolved (None for a Model)."""
        if self._scene is None:
            return None
        from tdem.prepare import resolved_scene

        return resolved_scene(self._scene, self.model)

    @property
    def s(self):
        """The engine's Taichi fields (all replicas; this one is ``replica``)."""
        return self.engine.s

    @property
    def end_step(self) -> float:
        """Step count at which the run is over (duration or the loading wall's stop); inf when nothing ends it."""
        return self._end_step

    @property
    def loading_wall(self) -> Optional[int]:
        """Index of the loading wall (role = "loading"), whose travel and force make the curve; None without one."""
        return self.model.walls.loading

    @property
    def settled(self) -> bool:
        """Whether the settling (walls still, settling damping) is over; True when there is none."""
        return self._settled

    def bond_parameters(self, pairs: np.ndarray) -> dict:
        """Per-bond parameters (arrays over the bonds); see :func:`tdem.engine.bond_law.bond_parameters`."""
        return bond_law.bond_parameters(self.model.bond, self.assembly.radius, self.assembly.region, pairs)

    def check_overflow(self):
        """Raise SimulationAborted when this replica's contact candidates overflowed its pair table."""
        need = self.engine.overflow(self.replica)
        if need:
            raise SimulationAborted(
                f"{self.model.source}: {need} contact candidates exceed the table of "
                f"{self.model.pair_capacity} ({self.model.max_neighbours} per "
                f"particle) near step {self.steps}; raise simulation.max_neighbours, or check for particles "
                "collapsing into each other (time step)"
            )

    @property
    def n_rebuilds(self) -> int:
        return int(self.engine.read("n_rebuilds")[self.replica])

    # ------------------------------------------------------------- stepping
    def _last_step(self) -> float:
        m = self.model
        last = float("inf")
        if m.duration_s is not None:
            last = math.ceil(m.duration_s / self.dt_s - 0.5)
        if m.walls.loading is not None:
            speed = float(np.linalg.norm(m.walls.velocity_m_per_s[m.walls.loading]))
            stop = m.walls.stop_displacement_m
            if stop is not None and speed > 0.0:
                last = min(last, self.settle_steps + math.ceil(stop / (speed * self.dt_s) - 1e-9))
        return last

    @property
    def finished(self) -> bool:
        return self.steps >= self._end_step

    def end_now(self) -> None:
        """End the run at the current step (the host decided it has seen enough, e.g. the rupture)."""
        self._end_step = min(self._end_step, self.steps)

    def advanced(self, n: int):
        """Account for n steps the engine has just done: the clock, and the end of settling when reached."""
        self.steps += n
        self.time_s = self.steps * self.dt_s
        if not self._settled and self.steps >= self.settle_steps:
            self.engine.end_settling(self.replica)
            self._settled = True

    def steps_left(self) -> int:
        """Steps the engine may do at most before this replica needs the host: its end, or the end of settling."""
        left = self._end_step - self.steps
        if not self._settled:
            left = min(left, self.settle_steps - self.steps)
        return left

    def step(self, n: int = 1) -> int:
        """Advance up to n steps; stop early when the run is finished. Returns steps done."""
        if self.engine.R > 1:
            raise RuntimeError("a member of an ensemble is stepped by its Ensemble")
        dt = self.dt_s
        law = self.model.bond
        n = int(min(n, self._end_step - self.steps))
        if n <= 0:
            return 0
        done = 0
        while done < n:
            chunk = n - done
            pending_bonds = law is not None and not self._bonds_formed
            if pending_bonds:
                # stop exactly at the formation step
                chunk = max(1, min(chunk, math.ceil(law.formation_time_s / dt - 1e-9) - self.steps))
            if not self._settled:
                chunk = max(1, min(chunk, self.settle_steps - self.steps))
            self.engine.advance(chunk)
            done += chunk
            self.advanced(chunk)
            self.check_overflow()
            if pending_bonds and self.time_s >= law.formation_time_s - 1e-12:
                self._form_bonds()
        return done

    def _form_bonds(self):
        """Bond the packing as it is now (bond.formation_time_s > 0)."""
        law, pairs = bond_law.formed_bonds(self.model.bond, self.assembly, self.positions_m(), self.model.source)
        self.model = dataclasses.replace(self.model, bond=law, bond_pairs=pairs)
        self.engine.models[self.replica] = self.model
        self.engine.upload_bonds([pairs])
        self._bonds_formed = True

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
        k = self.loading_wall
        if k is None:
            return 0.0
        g = self._w0 + k
        if not self.engine.read("w_touched")[g]:
            return 0.0
        v = self.model.walls.velocity_m_per_s[k]
        speed = np.linalg.norm(v)
        if speed == 0.0:
            return 0.0
        delta = self.wall_points_m()[k] - self.engine.read("w_touch_point")[g]
        return float(np.dot(delta, v / speed))

    def loading_force_N(self) -> float:
        """Reaction on the loading wall along its inward normal (compression positive)."""
        k = self.loading_wall
        if k is None:
            return 0.0
        return float(-np.dot(self.wall_forces_N()[k], self.model.walls.normal[k]))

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
            intact=state == bond_law.MODE_INTACT,
            normal_ratio=self._read_bonds("b_sig_ratio").astype(float),
            shear_ratio=self._read_bonds("b_tau_ratio").astype(float),
            break_time_s=self._read_bonds("b_time").astype(float),
            break_mode=state.astype(np.int8),
            disk_radius_m=self._read_bonds("b_const")[:, bond_law.BC["disk_radius_m"]].astype(float),
            separation_ratio=self._read_bonds("b_sep_ratio").astype(float),
            separation_failure=self.model.break_on_separation,
        )

    def n_intact_bonds(self) -> int:
        if self.n_bonds == 0:
            return 0
        return int(np.count_nonzero(self._read_bonds("b_state") == bond_law.MODE_INTACT))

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
