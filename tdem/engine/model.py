"""`Model`: everything the engine needs to run one replica, as arrays and scalars.

:func:`tdem.prepare.prepare` makes one from a validated Scene and its
Assembly; that is the one place that reads the scene. The engine
(:mod:`tdem.engine.engine`, :mod:`tdem.engine.simulation`) only reads a
Model, so it can be fed by anything that fills one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from tdem.engine.bond_law import BondLaw


@dataclass(frozen=True, eq=False)
class Walls:
    """The replica's plane walls, one row each."""
    names: Tuple[str, ...]
    point_m: np.ndarray                   # (W, 3)
    normal: np.ndarray                    # (W, 3) unit, into the domain
    velocity_m_per_s: np.ndarray          # (W, 3) during the test (still while settling)
    material: np.ndarray                  # (W,) material index
    loading: Optional[int]                # the platen whose travel and force make the curve
    stop_displacement_m: Optional[float]  # the loading wall's travel that ends the run

    def __len__(self) -> int:
        return len(self.names)


@dataclass(frozen=True, eq=False)
class Model:
    source: str                           # the scene's path, or a name, for messages
    assembly: object                      # tdem.specimen.Assembly: positions, radii, velocities, material, region
    mass_kg: np.ndarray
    inertia_kg_m2: np.ndarray
    dt_s: float
    rayleigh_dt_s: float
    bond_dt_s: float
    duration_s: Optional[float]
    settle_time_s: float
    bond: Optional[BondLaw]               # None: no bonds
    bond_pairs: Optional[np.ndarray]      # None: bonds form later (bond.formation_time_s > 0)
    bond_capacity: int
    material_tables: dict                 # e_star, g_star, beta, mu_s, mu_r: (K, K)
    walls: Walls
    gravity_m_per_s2: Tuple[float, float, float]
    local_damping: float                  # during the test
    settle_local_damping: float           # while settling
    backend: str
    precision: str
    threads: Optional[int]
    serial_below_particles: Optional[int]
    cpu_workers: Optional[int]            # split one run between this many CPU threads (stepper.steps_workers)
    max_neighbours: int
    skin_m: float
    adaptive_skin: bool
    cell_size_m: float
    origin_m: np.ndarray
    reach: np.ndarray
    pair_capacity: int
    hash_size: int

    @property
    def n_particles(self) -> int:
        return int(self.assembly.radius.shape[0])

    @property
    def n_walls(self) -> int:
        return len(self.walls)

    @property
    def n_materials(self) -> int:
        return int(self.material_tables["e_star"].shape[0])

    @property
    def break_on_separation(self) -> bool:
        return bool(self.bond is not None and self.bond.break_on_separation)
