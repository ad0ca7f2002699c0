"""`Simulation`: the small Python API over the Taichi engine.

Build it from a validated Scene, advance it with ``step(n)``, read its state
with ``state()``, ``wall_forces_N()``, ``bonds()``. Nothing here parses files
or writes outputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tdem.errors import SceneError, SimulationAborted
from tdem.engine import timestep
from tdem.engine.runtime import ensure_runtime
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


def _next_pow2(n: int) -> int:
    return 1 << max(4, int(math.ceil(math.log2(max(n, 2)))))


class Simulation:
    """A DEM simulation of one scene."""

    def __init__(self, scene: Scene, assembly=None):
        from tdem.build import assemble

        self.scene = scene
        self.assembly = assembly if assembly is not None else assemble(scene)
        cfg = scene.simulation
        self.arch = ensure_runtime(cfg.backend, cfg.precision, cfg.threads)
        self._fdtype = np.float64 if cfg.precision == "f64" else np.float32

        a = self.assembly
        self.n_particles = n = a.n_particles
        if n == 0:
            raise SceneError(f"{scene.source_path or 'scene'}: the scene has no particles; add a [[bodies]] entry")
        mats = scene.materials
        density = np.array([m.density_kg_m3 for m in mats])[a.material] * cfg.density_scale
        self.mass_kg = density * (4.0 / 3.0) * np.pi * a.radius**3
        self.inertia_kg_m2 = 0.4 * self.mass_kg * a.radius**2

        walls = scene.walls
        self.wall_names = [w.name for w in walls]
        self.n_walls = len(walls)

        # bonds formed now (formation_time 0) or later
        self._bond_pairs = None
        self._bonds_formed = False
        bond_capacity = 0
        if scene.bond is not None:
            if scene.bond.formation_time_s <= 0.0:
                self._bond_pairs = self._find_bond_pairs(a.position)
                bond_capacity = len(self._bond_pairs)
            else:
                bond_capacity = 8 * n

        self.dt_s = self._choose_dt()
        self._alloc(bond_capacity)
        if self._bond_pairs is not None:
            self._upload_bonds(self._bond_pairs)
        self.steps = 0
        self.time_s = 0.0
        # tiny systems on the CPU run many steps per launch, serially
        self.serial = self.arch in ("x64", "arm64") and n < cfg.serial_below_particles
        self._loading = next((k for k, w in enumerate(walls) if w.role == "loading"), None)
        self._end_step = self._last_step()
        from tdem.engine.stepper import initialise

        initialise(self.s)
        self._check_overflow()

    @classmethod
    def from_scene(cls, scene: Scene) -> "Simulation":
        return cls(scene)

    # ------------------------------------------------------------------ setup
    def _find_bond_pairs(self, position):
        from tdem.build.bonds import find_bond_pairs

        if self.assembly.bonds is not None:
            return np.asarray(self.assembly.bonds, np.int64).reshape(-1, 2)
        return find_bond_pairs(position, self.assembly.radius, self.scene.bond.contact_radius_factor)

    def _bond_disk_radius(self, pairs):
        b = self.scene.bond
        r = self.assembly.radius
        if b.disk_radius_m is not None:
            return np.full(len(pairs), b.disk_radius_m)
        return b.disk_radius_scale * np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])

    def _choose_dt(self) -> float:
        cfg = self.scene.simulation
        a = self.assembly
        mats = self.scene.materials
        dens = np.array([m.density_kg_m3 for m in mats])[a.material] * cfg.density_scale
        g = np.array([m.shear_modulus_Pa for m in mats])[a.material]
        nu = np.array([m.poisson for m in mats])[a.material]
        dt_r = timestep.rayleigh_step_s(a.radius, dens, g, nu)
        dt_b = float("inf")
        pairs = self._bond_pairs
        if pairs is not None and len(pairs):
            b = self.scene.bond
            i, j = pairs[:, 0], pairs[:, 1]
            stiffer = max(1.0, b.cortex_stiffness_factor)
            dt_b = timestep.bond_step_s(self.mass_kg[i], self.mass_kg[j], self.inertia_kg_m2[i],
                                        self.inertia_kg_m2[j], stiffer * b.normal_stiffness_per_area_N_per_m3,
                                        stiffer * b.shear_stiffness_per_area_N_per_m3, self._bond_disk_radius(pairs))
        self.rayleigh_dt_s = dt_r
        self.bond_dt_s = dt_b
        critical = min(dt_r, dt_b)
        if cfg.dt_s is not None:
            if cfg.dt_s > critical:
                which = "Rayleigh step of the contacts" if dt_r <= dt_b else "spring limit of the bonds"
                raise SceneError(
                    f"{self.scene.source_path or 'scene'}: simulation.dt = {cfg.dt_s:.3g} s is above the "
                    f"stability limit {critical:.3g} s ({which}); use a smaller dt or remove it to use "
                    f"dt_fraction x {critical:.3g} s"
                )
            return float(cfg.dt_s)
        return float(cfg.dt_fraction * critical)

    def _alloc(self, bond_capacity: int):
        from tdem.engine.state import State

        cfg = self.scene.simulation
        a = self.assembly
        n = self.n_particles
        k = len(self.scene.materials)
        self.s = s = State(n, self.n_walls, k, max(16, cfg.max_neighbours * n), bond_capacity, _next_pow2(2 * n))
        f = self._fdtype
        s.x.from_numpy(a.position.astype(f))
        s.v.from_numpy(a.velocity.astype(f))
        s.w.from_numpy(a.angular_velocity.astype(f))
        s.r.from_numpy(a.radius.astype(f))
        s.m.from_numpy(self.mass_kg.astype(f))
        s.inertia.from_numpy(self.inertia_kg_m2.astype(f))
        s.mat.from_numpy(a.material.astype(np.int32))
        s.gravity[None] = cfg.gravity_m_per_s2
        s.local_damping[None] = cfg.local_damping

        # material-pair tables
        e_star = np.zeros((k, k))
        g_star = np.zeros((k, k))
        beta = np.zeros((k, k))
        mu_s = np.zeros((k, k))
        mu_r = np.zeros((k, k))
        for p, mp in enumerate(self.scene.materials):
            for q, mq in enumerate(self.scene.materials):
                e_star[p, q] = 1.0 / ((1 - mp.poisson**2) / mp.youngs_modulus_Pa
                                      + (1 - mq.poisson**2) / mq.youngs_modulus_Pa)
                g_star[p, q] = 1.0 / ((2 - mp.poisson) / mp.shear_modulus_Pa
                                      + (2 - mq.poisson) / mq.shear_modulus_Pa)
                it = self.scene.interaction_for(mp.name, mq.name)
                if it is not None:
                    e = it.restitution
                    beta[p, q] = 0.0 if e >= 1.0 else math.log(e) / math.sqrt(math.log(e) ** 2 + math.pi**2)
                    mu_s[p, q] = it.static_friction
                    mu_r[p, q] = it.rolling_friction
        for field, arr in ((s.e_star, e_star), (s.g_star, g_star), (s.beta, beta), (s.mu_s, mu_s),
                           (s.mu_r, mu_r)):
            field.from_numpy(arr.astype(f))

        # walls
        for wi, w in enumerate(self.scene.walls):
            s.wp[wi] = w.point_m
            s.wn[wi] = w.normal
            s.wv[wi] = w.velocity_m_per_s
            s.wmat[wi] = self.scene.material_index(w.material)

        # neighbour search geometry
        r = a.radius
        skin = cfg.neighbour_skin_fraction * float(r.min())
        cell = 2.0 * float(np.quantile(r, 0.95)) + skin
        s.skin[None] = skin
        s.cell_size[None] = cell
        s.origin[None] = (a.position.min(axis=0) - 2 * cell).tolist()
        s.reach.from_numpy(np.maximum(1, np.ceil((2 * r + skin) / cell)).astype(np.int32))
        self.skin_m = skin
        s.n_bonds[None] = 0
        s.break_on_separation[None] = int(bool(self.scene.bond and self.scene.bond.break_on_separation))

    def _upload_bonds(self, pairs: np.ndarray):
        s = self.s
        m = len(pairs)
        if m > s.B:
            raise SimulationAborted(f"{m} bonds formed but only {s.B} were reserved; report this as a bug")
        f = self._fdtype
        pos = s.x.to_numpy().astype(float)
        i, j = pairs[:, 0].astype(np.int32), pairs[:, 1].astype(np.int32)

        def padded(arr, dtype):
            out = np.zeros((s.B,) + arr.shape[1:], dtype)
            out[:m] = arr
            return out

        d = pos[j] - pos[i]
        normal = d / np.linalg.norm(d, axis=1, keepdims=True)
        params = self.bond_parameters(pairs)
        s.b_i.from_numpy(padded(i, np.int32))
        s.b_j.from_numpy(padded(j, np.int32))
        s.b_rb.from_numpy(padded(params["disk_radius_m"], f))
        s.b_kn.from_numpy(padded(params["normal_stiffness_per_area_N_per_m3"], f))
        s.b_kt.from_numpy(padded(params["shear_stiffness_per_area_N_per_m3"], f))
        s.b_sigc.from_numpy(padded(params["critical_normal_stress_Pa"], f))
        s.b_tauc.from_numpy(padded(params["critical_shear_stress_Pa"], f))
        s.b_damp.from_numpy(padded(params["damping_ratio"], f))
        s.b_sep.from_numpy(padded(params["separation_distance_m"], f))
        s.b_len0.from_numpy(padded(np.linalg.norm(d, axis=1), f))
        s.b_n.from_numpy(padded(normal, f))
        s.b_state.from_numpy(np.zeros(s.B, np.int32))
        s.b_time.from_numpy(np.full(s.B, np.nan, f))
        # per-particle reverse index: the bond's side is 0 for i, 1 for j
        ends = np.concatenate([i, j])
        refs = np.concatenate([2 * np.arange(m), 2 * np.arange(m) + 1]).astype(np.int32)
        order = np.lexsort((refs, ends))
        counts = np.bincount(ends, minlength=self.n_particles)
        off = np.zeros(self.n_particles + 1, np.int32)
        np.cumsum(counts, out=off[1:])
        s.bond_off.from_numpy(off)
        bond_ref = np.zeros(2 * s.B, np.int32)
        bond_ref[: 2 * m] = refs[order]
        s.bond_ref.from_numpy(bond_ref)
        s.n_bonds[None] = m
        self._bond_pairs = pairs
        self._bonds_formed = True

    def bond_parameters(self, pairs: np.ndarray) -> dict:
        """Per-bond parameters (arrays over the bonds).

        A bond joining two cortex spheres takes the cortex stiffness and strength
        factors; every bond's strength (critical stresses and the separation
        margin ``contact_radius_factor - 1``) is then multiplied by a lognormal
        factor of mean 1 and coefficient of variation ``strength_scatter``,
        drawn from the scene's seed so a run is reproducible.
        """
        b = self.scene.bond
        m = len(pairs)
        r = self.assembly.radius
        region = self.assembly.region
        cortex = (region[pairs[:, 0]] == 1) & (region[pairs[:, 1]] == 1) if m else np.zeros(0, bool)
        stiffness = np.where(cortex, b.cortex_stiffness_factor, 1.0)
        strength = np.where(cortex, b.cortex_strength_factor, 1.0)
        if b.strength_scatter > 0.0 and m:
            rng = np.random.default_rng([int(self.scene.simulation.seed), 0x5EED_B0D])
            s2 = np.log1p(b.strength_scatter**2)
            strength = strength * rng.lognormal(-0.5 * s2, np.sqrt(s2), m)
        margin = (b.contact_radius_factor - 1.0) * strength
        return {
            "disk_radius_m": self._bond_disk_radius(pairs),
            "normal_stiffness_per_area_N_per_m3": b.normal_stiffness_per_area_N_per_m3 * stiffness,
            "shear_stiffness_per_area_N_per_m3": b.shear_stiffness_per_area_N_per_m3 * stiffness,
            "critical_normal_stress_Pa": b.critical_normal_stress_Pa * strength,
            "critical_shear_stress_Pa": b.critical_shear_stress_Pa * strength,
            "separation_distance_m": (1.0 + margin) * (r[pairs[:, 0]] + r[pairs[:, 1]]),
            "damping_ratio": np.full(m, b.damping_ratio),
            "is_cortex": cortex,
        }

    def _check_overflow(self):
        need = int(self.s.overflow[None])
        if need:
            raise SimulationAborted(
                f"{self.scene.source_path or 'scene'}: {need} contact candidates exceed the table of "
                f"{self.s.P} ({self.scene.simulation.max_neighbours} per particle) near step {self.steps}; "
                "raise simulation.max_neighbours, or check for particles collapsing into each other (time step)"
            )

    @property
    def n_rebuilds(self) -> int:
        return int(self.s.n_rebuilds[None])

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
                last = min(last, math.ceil(w.stop_displacement_m / (speed * self.dt_s) - 1e-9))
        return last

    @property
    def finished(self) -> bool:
        return self.steps >= self._end_step

    def step(self, n: int = 1) -> int:
        """Advance up to n steps; stop early when the run is finished. Returns steps done."""
        from tdem.engine.stepper import step_parallel, steps_serial

        s = self.s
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
            if self.serial:
                steps_serial(s, dt, chunk)
            else:
                for _ in range(chunk):
                    step_parallel(s, dt)
            done += chunk
            self.steps += chunk
            self.time_s = self.steps * dt
            self._check_overflow()
            if pending_bonds and self.time_s >= bond.formation_time_s - 1e-12:
                self._upload_bonds(self._find_bond_pairs(s.x.to_numpy().astype(float)))
        return done

    # ------------------------------------------------------------- read-out
    def state(self) -> dict:
        s = self.s
        return {
            "position": s.x.to_numpy().astype(float),
            "velocity": s.v.to_numpy().astype(float),
            "angular_velocity": s.w.to_numpy().astype(float),
            "radius": self.assembly.radius.copy(),
            "material": self.assembly.material.copy(),
            "region": self.assembly.region.copy(),
        }

    def positions_m(self) -> np.ndarray:
        """(N, 3) particle centres; cheaper than state() when only positions are needed."""
        return self.s.x.to_numpy().astype(float)

    def wall_forces_N(self) -> np.ndarray:
        """(n_walls, 3): force exerted on each wall by the particles."""
        if self.n_walls == 0:
            return np.zeros((0, 3))
        fw = self.s.fw.to_numpy().astype(float)[:, : self.n_walls]
        return -fw.sum(axis=0)

    def wall_points_m(self) -> np.ndarray:
        return self.s.wp.to_numpy().astype(float)[: self.n_walls]

    def loading_displacement_m(self) -> float:
        """Travel of the loading wall since it first touched a particle (0 before)."""
        if self._loading is None:
            return 0.0
        k = self._loading
        s = self.s
        if not s.w_touched[k]:
            return 0.0
        v = np.asarray(self.scene.walls[k].velocity_m_per_s, float)
        speed = np.linalg.norm(v)
        if speed == 0.0:
            return 0.0
        delta = self.wall_points_m()[k] - s.w_touch_point.to_numpy()[k]
        return float(np.dot(delta, v / speed))

    def loading_force_N(self) -> float:
        """Reaction on the loading wall along its inward normal (compression positive)."""
        if self._loading is None:
            return 0.0
        n = np.asarray(self.scene.walls[self._loading].normal, float)
        return float(-np.dot(self.wall_forces_N()[self._loading], n))

    def kinetic_energy_J(self) -> float:
        v = self.s.v.to_numpy().astype(float)
        w = self.s.w.to_numpy().astype(float)
        return float(0.5 * np.sum(self.mass_kg * np.sum(v * v, axis=1))
                     + 0.5 * np.sum(self.inertia_kg_m2 * np.sum(w * w, axis=1)))

    @property
    def n_bonds(self) -> int:
        return int(self.s.n_bonds[None])

    def bonds(self) -> BondTable:
        s = self.s
        m = self.n_bonds
        state = s.b_state.to_numpy()[:m]
        return BondTable(
            i=s.b_i.to_numpy()[:m].astype(np.int64),
            j=s.b_j.to_numpy()[:m].astype(np.int64),
            intact=state == 0,
            normal_ratio=s.b_sig_ratio.to_numpy()[:m].astype(float),
            shear_ratio=s.b_tau_ratio.to_numpy()[:m].astype(float),
            break_time_s=s.b_time.to_numpy()[:m].astype(float),
            break_mode=state.astype(np.int8),
            disk_radius_m=s.b_rb.to_numpy()[:m].astype(float),
            separation_ratio=s.b_sep_ratio.to_numpy()[:m].astype(float),
            separation_failure=bool(self.scene.bond is not None and self.scene.bond.break_on_separation),
        )

    def n_intact_bonds(self) -> int:
        m = self.n_bonds
        if m == 0:
            return 0
        if m == 1:
            return int(self.s.b_state[0] == 0)
        return int(np.count_nonzero(self.s.b_state.to_numpy()[:m] == 0))

    def bond_forces(self) -> dict:
        """Raw per-bond state acting on particle j: f_n (tension +), f_t, m_n, m_t."""
        s = self.s
        m = self.n_bonds
        return {
            "f_n": s.b_fn.to_numpy()[:m].astype(float),
            "f_t": s.b_ft.to_numpy()[:m].astype(float),
            "m_n": s.b_mn.to_numpy()[:m].astype(float),
            "m_t": s.b_mt.to_numpy()[:m].astype(float),
        }

    def n_contacts(self) -> int:
        """Pairs that overlap now (particle-particle)."""
        s = self.s
        p = int(s.n_pairs[None])
        pj = s.pair_j.to_numpy()[:p]
        own = np.repeat(np.arange(self.n_particles), s.own_cnt.to_numpy())
        x = s.x.to_numpy().astype(float)
        r = self.assembly.radius
        d = np.linalg.norm(x[pj] - x[own], axis=1)
        return int(np.count_nonzero(d < r[pj] + r[own]))

    # --------------------------------------------------- test and driver hooks
    def set_state(self, position=None, velocity=None, angular_velocity=None):
        f = self._fdtype
        if position is not None:
            self.s.x.from_numpy(np.asarray(position, float).astype(f))
        if velocity is not None:
            self.s.v.from_numpy(np.asarray(velocity, float).astype(f))
        if angular_velocity is not None:
            self.s.w.from_numpy(np.asarray(angular_velocity, float).astype(f))

    def set_kinematic(self, mask):
        """Particles with mask true keep their velocities; forces do not move them."""
        self.s.kinematic.from_numpy(np.asarray(mask, bool).astype(np.int32))

    def set_external_force(self, force_N):
        self.s.f_ext.from_numpy(np.asarray(force_N, float).reshape(self.n_particles, 3).astype(self._fdtype))
