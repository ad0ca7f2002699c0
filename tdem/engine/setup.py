"""Everything a replica needs before it reaches Taichi fields (numpy only).

:func:`prepare` turns a validated Scene and its Assembly into a
:class:`ReplicaSetup`: masses, the time step, the bond pairs and their
per-bond parameters, the material-pair tables, walls and the neighbour-search
geometry. The engine (:mod:`tdem.engine.engine`) uploads one or many of them
into one set of fields; nothing here depends on the others.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from tdem.engine import timestep
from tdem.errors import SceneError
from tdem.scene.schema import Scene


@dataclass
class ReplicaSetup:
    scene: Scene
    assembly: object
    n_particles: int
    mass_kg: np.ndarray
    inertia_kg_m2: np.ndarray
    dt_s: float
    rayleigh_dt_s: float
    bond_dt_s: float
    bond_pairs: Optional[np.ndarray]      # None: bonds form later (formation_time > 0)
    bond_capacity: int
    material_tables: dict                 # e_star, g_star, beta, mu_s, mu_r: (K, K)
    skin_m: float
    cell_size_m: float
    origin_m: np.ndarray
    reach: np.ndarray
    pair_capacity: int
    hash_size: int

    @property
    def n_walls(self) -> int:
        return len(self.scene.walls)


def next_pow2(n: int) -> int:
    return 1 << max(4, int(math.ceil(math.log2(max(n, 2)))))


def prepare(scene: Scene, assembly=None) -> ReplicaSetup:
    from tdem.build import assemble

    a = assembly if assembly is not None else assemble(scene)
    cfg = scene.simulation
    n = a.n_particles
    if n == 0:
        raise SceneError(f"{scene.source_path or 'scene'}: the scene has no particles; add a [[bodies]] entry")
    density = np.array([m.density_kg_m3 for m in scene.materials])[a.material] * cfg.density_scale
    mass = density * (4.0 / 3.0) * np.pi * a.radius**3
    inertia = 0.4 * mass * a.radius**2

    pairs = None
    bond_capacity = 0
    if scene.bond is not None:
        if scene.bond.formation_time_s <= 0.0:
            scene = resolve_bonding_range(scene, a, a.position)
            pairs = find_bond_pairs(scene, a, a.position)
            bond_capacity = len(pairs)
        else:
            bond_capacity = 8 * n
    dt, dt_r, dt_b = choose_dt(scene, a, mass, inertia, pairs)

    r = a.radius
    skin = cfg.neighbour_skin_fraction * float(r.min())
    cell = 2.0 * float(np.quantile(r, 0.95)) + skin
    return ReplicaSetup(
        scene=scene, assembly=a, n_particles=n, mass_kg=mass, inertia_kg_m2=inertia,
        dt_s=dt, rayleigh_dt_s=dt_r, bond_dt_s=dt_b, bond_pairs=pairs, bond_capacity=bond_capacity,
        material_tables=material_tables(scene), skin_m=skin, cell_size_m=cell,
        origin_m=a.position.min(axis=0) - 2 * cell,
        reach=np.maximum(1, np.ceil((2 * r + skin) / cell)).astype(np.int32),
        pair_capacity=max(16, cfg.max_neighbours * n), hash_size=next_pow2(2 * n))


def resolve_bonding_range(scene: Scene, assembly, position) -> Scene:
    """The scene with ``bond.contact_radius_factor`` chosen for ``target_bonds_per_particle``.

    Unchanged when no target is given or the bonds are listed explicitly.
    The factor is chosen on the positions at formation, so the target holds
    for the packing that is bonded.
    """
    import dataclasses

    from tdem.build.bonds import contact_radius_factor_for

    b = scene.bond
    if b is None or b.target_bonds_per_particle is None or assembly.bonds is not None:
        return scene
    try:
        factor = contact_radius_factor_for(position, assembly.radius, b.target_bonds_per_particle)
    except ValueError as err:
        raise SceneError(f"{scene.source_path or 'scene'}: bond.target_bonds_per_particle = "
                         f"{b.target_bonds_per_particle:g} cannot be reached ({err}); lower it or give "
                         f"contact_radius_factor instead") from None
    return dataclasses.replace(scene, bond=dataclasses.replace(b, contact_radius_factor=factor))


def find_bond_pairs(scene: Scene, assembly, position) -> np.ndarray:
    from tdem.build.bonds import find_bond_pairs as find

    if assembly.bonds is not None:
        return np.asarray(assembly.bonds, np.int64).reshape(-1, 2)
    return find(position, assembly.radius, scene.bond.contact_radius_factor)


def bond_disk_radius(scene: Scene, assembly, pairs) -> np.ndarray:
    b = scene.bond
    r = assembly.radius
    if b.disk_radius_m is not None:
        return np.full(len(pairs), b.disk_radius_m)
    return b.disk_radius_scale * np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])


def choose_dt(scene: Scene, a, mass, inertia, pairs):
    """(dt used, Rayleigh step, bond spring limit) in seconds."""
    cfg = scene.simulation
    mats = scene.materials
    dens = np.array([m.density_kg_m3 for m in mats])[a.material] * cfg.density_scale
    g = np.array([m.shear_modulus_Pa for m in mats])[a.material]
    nu = np.array([m.poisson for m in mats])[a.material]
    dt_r = timestep.rayleigh_step_s(a.radius, dens, g, nu)
    dt_b = float("inf")
    if pairs is not None and len(pairs):
        b = scene.bond
        i, j = pairs[:, 0], pairs[:, 1]
        stiffer = max(1.0, b.cortex_stiffness_factor)
        dt_b = timestep.bond_step_s(mass[i], mass[j], inertia[i], inertia[j],
                                    stiffer * b.normal_stiffness_per_area_N_per_m3,
                                    stiffer * b.shear_stiffness_per_area_N_per_m3, bond_disk_radius(scene, a, pairs))
    critical = min(dt_r, dt_b)
    if cfg.dt_s is not None:
        if cfg.dt_s > critical:
            which = "Rayleigh step of the contacts" if dt_r <= dt_b else "spring limit of the bonds"
            raise SceneError(
                f"{scene.source_path or 'scene'}: simulation.dt = {cfg.dt_s:.3g} s is above the "
                f"stability limit {critical:.3g} s ({which}); use a smaller dt or remove it to use "
                f"dt_fraction x {critical:.3g} s"
            )
        return float(cfg.dt_s), dt_r, dt_b
    return float(cfg.dt_fraction * critical), dt_r, dt_b


def material_tables(scene: Scene) -> dict:
    """Effective moduli, damping ratio and friction of every material pair."""
    mats = scene.materials
    k = len(mats)
    t = {name: np.zeros((k, k)) for name in ("e_star", "g_star", "beta", "mu_s", "mu_r")}
    for p, mp in enumerate(mats):
        for q, mq in enumerate(mats):
            t["e_star"][p, q] = 1.0 / ((1 - mp.poisson**2) / mp.youngs_modulus_Pa
                                       + (1 - mq.poisson**2) / mq.youngs_modulus_Pa)
            t["g_star"][p, q] = 1.0 / ((2 - mp.poisson) / mp.shear_modulus_Pa
                                       + (2 - mq.poisson) / mq.shear_modulus_Pa)
            it = scene.interaction_for(mp.name, mq.name)
            if it is not None:
                e = it.restitution
                t["beta"][p, q] = 0.0 if e >= 1.0 else math.log(e) / math.sqrt(math.log(e) ** 2 + math.pi**2)
                t["mu_s"][p, q] = it.static_friction
                t["mu_r"][p, q] = it.rolling_friction
    return t


def bond_parameters(scene: Scene, assembly, pairs: np.ndarray) -> dict:
    """Per-bond parameters (arrays over the bonds).

    A bond joining two cortex spheres takes the cortex stiffness and strength
    factors; every bond's strength (critical stresses and the separation
    margin ``separation_factor - 1``, by default ``contact_radius_factor - 1``)
    is then multiplied by a lognormal
    factor of mean 1 and coefficient of variation ``strength_scatter``,
    drawn from the scene's seed so a run is reproducible.
    """
    b = scene.bond
    m = len(pairs)
    r = assembly.radius
    region = assembly.region
    cortex = (region[pairs[:, 0]] == 1) & (region[pairs[:, 1]] == 1) if m else np.zeros(0, bool)
    stiffness = np.where(cortex, b.cortex_stiffness_factor, 1.0)
    strength = np.where(cortex, b.cortex_strength_factor, 1.0)
    if b.strength_scatter > 0.0 and m:
        rng = np.random.default_rng([int(scene.simulation.seed), 0x5EED_B0D])
        s2 = np.log1p(b.strength_scatter**2)
        strength = strength * rng.lognormal(-0.5 * s2, np.sqrt(s2), m)
    separation = b.contact_radius_factor if b.separation_factor is None else b.separation_factor
    margin = (separation - 1.0) * strength
    return {
        "disk_radius_m": bond_disk_radius(scene, assembly, pairs),
        "normal_stiffness_per_area_N_per_m3": b.normal_stiffness_per_area_N_per_m3 * stiffness,
        "shear_stiffness_per_area_N_per_m3": b.shear_stiffness_per_area_N_per_m3 * stiffness,
        "critical_normal_stress_Pa": b.critical_normal_stress_Pa * strength,
        "critical_shear_stress_Pa": b.critical_shear_stress_Pa * strength,
        "separation_distance_m": (1.0 + margin) * (r[pairs[:, 0]] + r[pairs[:, 1]]),
        "damping_ratio": np.full(m, b.damping_ratio),
        "is_cortex": cortex,
    }


def initial_contact_state(scene: Scene, assembly) -> dict:
    """Overlaps and pith pressure of the packing as built, before any step.

    A dense pith is bonded pre-compressed: its Hertz contacts carry load from
    the start. The pressure is the virial of those normal forces, sum(F d) /
    (3 V), over the contacts that touch a pith sphere, with V the cylinder
    that the cortex centres enclose.
    """
    r = assembly.radius
    x = assembly.position
    from tdem.build.bonds import pairs_within

    pairs = pairs_within(x, r, 1.0, 0.0, sort=False)
    out = {"n_overlapping_pairs": 0, "mean_initial_overlap_m": 0.0, "max_initial_overlap_m": 0.0,
           "mean_initial_overlap_ratio": 0.0, "pith_pressure_Pa": None}
    if not len(pairs):
        return out
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(x[j] - x[i], axis=1)
    delta = r[i] + r[j] - d
    keep = delta > 0.0
    i, j, d, delta = i[keep], j[keep], d[keep], delta[keep]
    if not len(i):
        return out
    out.update(n_overlapping_pairs=int(len(i)), mean_initial_overlap_m=float(delta.mean()),
               max_initial_overlap_m=float(delta.max()),
               mean_initial_overlap_ratio=float(np.mean(delta / np.minimum(r[i], r[j]))))
    stalk = assembly.info.get("stalk")
    if stalk and stalk.get("pith_semi_axes_m"):
        e_star = material_tables(scene)["e_star"][assembly.material[i], assembly.material[j]]
        r_star = r[i] * r[j] / (r[i] + r[j])
        force = (4.0 / 3.0) * e_star * np.sqrt(r_star) * delta**1.5
        pith = (assembly.region[i] == 2) | (assembly.region[j] == 2)
        (a, b), r3 = stalk["pith_semi_axes_m"], stalk["cortex_radius_m"]
        volume = math.pi * (a + r3) * (b + r3) * stalk["length_m"] if "length_m" in stalk else None
        if volume:
            out["pith_pressure_Pa"] = float(np.sum(force[pith] * d[pith]) / (3.0 * volume))
    return out
