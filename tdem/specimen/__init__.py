"""Turn a scene's bodies into particle arrays (numpy; no Taichi).

``assemble(scene)`` concatenates every body: explicit particles as given,
stalks through the stalk builder. Region codes: 0 free particle, 1 cortex,
2 pith.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from tdem.scene.schema import ParticleBody, Scene, StalkBody

from tdem.regions import REGION_CORTEX, REGION_FREE, REGION_NAMES, REGION_PITH  # noqa: F401  (re-exported)


@dataclass
class Assembly:
    position: np.ndarray            # (N, 3) m
    radius: np.ndarray              # (N,) m
    velocity: np.ndarray            # (N, 3) m/s
    angular_velocity: np.ndarray    # (N, 3) rad/s
    material: np.ndarray            # (N,) index into scene.materials
    region: np.ndarray              # (N,) int8
    bonds: Optional[np.ndarray] = None   # (M, 2) explicit bond list, or None to search
    info: dict = field(default_factory=dict)

    @property
    def n_particles(self) -> int:
        return int(self.radius.shape[0])


def assemble(scene: Scene, cache_dir=None) -> Assembly:
    parts = []
    explicit_bonds = []
    offset = 0
    info: dict = {"bodies": []}
    for body in scene.bodies:
        if isinstance(body, ParticleBody):
            n = len(body.radii_m)
            pos = np.asarray(body.positions_m, float).reshape(n, 3)
            rad = np.asarray(body.radii_m, float).reshape(n)
            vel = (np.asarray(body.velocities_m_per_s, float).reshape(n, 3)
                   if body.velocities_m_per_s is not None else np.zeros((n, 3)))
            ang = (np.asarray(body.angular_velocities_rad_per_s, float).reshape(n, 3)
                   if body.angular_velocities_rad_per_s is not None else np.zeros((n, 3)))
            if body.materials is not None:
                mat = np.array([scene.material_index(m) for m in body.materials], np.int32)
            else:
                mat = np.full(n, scene.material_index(body.material), np.int32)
            reg = np.full(n, REGION_FREE, np.int8)
            if body.bonds is not None:
                explicit_bonds.append(np.asarray(body.bonds, np.int64).reshape(-1, 2) + offset)
            info["bodies"].append({"kind": "particles", "n_particles": n})
        elif isinstance(body, StalkBody):
            from tdem.specimen.stalk import build_stalk

            pack = build_stalk(body, seed=scene.simulation.seed, cache_dir=cache_dir)
            n = pack.radius.shape[0]
            pos, rad, reg = pack.position, pack.radius, pack.region.astype(np.int8)
            vel = np.zeros((n, 3))
            ang = np.zeros((n, 3))
            cortex_mat = scene.material_index(body.cortex_material or body.material)
            pith_mat = scene.material_index(body.pith_material or body.material)
            mat = np.where(reg == REGION_CORTEX, cortex_mat, pith_mat).astype(np.int32)
            info["bodies"].append({"kind": "stalk", **pack.info})
            info.setdefault("stalk", pack.info)
        else:  # pragma: no cover - the loader only makes the two kinds
            raise TypeError(type(body).__name__)
        parts.append((pos, rad, vel, ang, mat, reg))
        offset += n
    position, radius, velocity, angular, material, region = (np.concatenate([p[k] for p in parts])
                                                               for k in range(6))
    bonds = np.concatenate(explicit_bonds) if explicit_bonds else None
    info["n_particles"] = int(radius.shape[0])
    return Assembly(position, radius, velocity, angular, material.astype(np.int32), region.astype(np.int8),
                    bonds, info)


def _morton_codes(cells: np.ndarray) -> np.ndarray:
    """Z-order (Morton) codes of non-negative integer cell coordinates (N, 3), 21 bits per axis."""
    code = np.zeros(cells.shape[0], np.int64)
    c = cells.astype(np.int64)
    for bit in range(21):
        for axis in range(3):
            code |= ((c[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def spatially_ordered(a: Assembly, cell_m: float) -> Assembly:
    """The same particles, each body's renumbered along a Z-order curve of cells ``cell_m`` wide.

    Neighbours in space become neighbours in memory: a CPU thread that steps a range of
    particles then touches few other threads' data, and caches hold whole neighbourhoods.
    Bodies keep their ranges (outputs count particles per body); particles in one cell keep
    their built order; explicit bonds are renumbered with their ends.
    """
    counts = [int(b["n_particles"]) for b in a.info.get("bodies", [])] or [a.n_particles]
    cells = np.floor((a.position - a.position.min(axis=0)) / cell_m).astype(np.int64)
    codes = _morton_codes(cells)
    order = []
    start = 0
    for n in counts:
        idx = np.arange(start, start + n)
        order.append(idx[np.argsort(codes[idx], kind="stable")])
        start += n
    perm = np.concatenate(order)              # new index k holds old particle perm[k]
    new_of_old = np.empty_like(perm)
    new_of_old[perm] = np.arange(perm.size)
    bonds = None if a.bonds is None else new_of_old[a.bonds]
    info = dict(a.info, particle_order="spatial")
    return Assembly(a.position[perm], a.radius[perm], a.velocity[perm], a.angular_velocity[perm],
                    a.material[perm], a.region[perm], bonds, info)
