"""The set-up layer: a validated Scene and its packing -> the engine's :class:`~tdem.engine.model.Model`.

:func:`set_up` is what callers use: it builds the packing
(:func:`tdem.specimen.assemble`, which caches it) when none is given, then
:func:`prepare` reads the scene, once, into the arrays and scalars the
engine runs on: masses, the time step, the bond law and the bonds formed at
the start, the material-pair tables, the walls and the neighbour-search
geometry. The engine never sees the Scene, and never builds a packing.

It lives beside ``tdem.scene`` and ``tdem.specimen`` rather than in
``tdem/engine/`` because it is the one module that imports both: the engine
package then imports neither.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from tdem.engine import bond_law, timestep
from tdem.engine.model import Model, Walls
from tdem.engine.skin import cell_size_m as skin_cell_size_m
from tdem.engine.skin import reach_of
from tdem.errors import SceneError
from tdem.regions import REGION_PITH
from tdem.scene.schema import Scene


def next_pow2(n: int) -> int:
    return 1 << max(4, int(math.ceil(math.log2(max(n, 2)))))


def source_of(scene: Scene) -> str:
    return str(scene.source_path) if scene.source_path else "scene"


def set_up(scene: Scene, assembly=None) -> Model:
    """The Model of a scene, built from ``assembly`` or, when None, from the packing the scene describes."""
    if assembly is None:
        from tdem.specimen import assemble

        assembly = assemble(scene)
    return prepare(scene, assembly)


def prepare(scene: Scene, assembly) -> Model:
    """The Model of a scene and its packing (arrays of :class:`tdem.specimen.Assembly`)."""
    a = assembly
    cfg = scene.simulation
    n = a.n_particles
    if n == 0:
        raise SceneError(f"{source_of(scene)}: the scene has no particles; add a [[bodies]] entry")
    if cfg.particle_order == "spatial":
        from tdem.specimen import spatially_ordered

        a = spatially_ordered(a, cell_size_m(scene, a.radius))
    density = np.array([m.density_kg_m3 for m in scene.materials])[a.material] * cfg.density_scale
    mass = density * (4.0 / 3.0) * np.pi * a.radius**3
    inertia = 0.4 * mass * a.radius**2

    law = bond_law_of(scene)
    pairs = None
    bond_capacity = 0
    if law is not None:
        if law.formation_time_s <= 0.0:
            law, pairs = bond_law.formed_bonds(law, a, a.position, source_of(scene))
            bond_capacity = len(pairs)
        else:
            bond_capacity = 8 * n
    dt, dt_r, dt_b = choose_dt(scene, law, a, mass, inertia, pairs)

    r = a.radius
    skin = skin_m(scene, r)
    cell = cell_size_m(scene, r)
    return Model(
        source=source_of(scene), assembly=a, mass_kg=mass, inertia_kg_m2=inertia,
        dt_s=dt, rayleigh_dt_s=dt_r, bond_dt_s=dt_b, duration_s=cfg.duration_s, settle_time_s=cfg.settle_time_s,
        bond=law, bond_pairs=pairs, bond_capacity=bond_capacity, material_tables=material_tables(scene),
        walls=walls_of(scene), gravity_m_per_s2=tuple(cfg.gravity_m_per_s2), local_damping=cfg.local_damping,
        settle_local_damping=cfg.settle_local_damping, backend=cfg.backend, precision=cfg.precision,
        threads=cfg.threads, serial_below_particles=cfg.serial_below_particles, cpu_workers=cfg.cpu_workers,
        max_neighbours=cfg.max_neighbours,
        skin_m=skin, adaptive_skin=cfg.adaptive_skin, cell_size_m=cell, origin_m=a.position.min(axis=0) - 2 * cell,
        reach=reach_of(r, skin, cell),
        pair_capacity=max(16, cfg.max_neighbours * n), hash_size=next_pow2(2 * n))


def skin_m(scene: Scene, radius_m: np.ndarray) -> float:
    """Verlet skin of the neighbour tables: a fraction of the smallest radius."""
    return scene.simulation.neighbour_skin_fraction * float(radius_m.min())


def cell_size_m(scene: Scene, radius_m: np.ndarray) -> float:
    """Hash cells for the scene's skin (tdem.engine.skin.cell_size_m)."""
    return skin_cell_size_m(radius_m, skin_m(scene, radius_m))


def bond_law_of(scene: Scene):
    """The scene's [bond] table as a :class:`~tdem.engine.bond_law.BondLaw` (None without bonds)."""
    b = scene.bond
    if b is None:
        return None
    return bond_law.BondLaw(
        kn_per_area_N_per_m3=b.normal_stiffness_per_area_N_per_m3,
        kt_per_area_N_per_m3=b.shear_stiffness_per_area_N_per_m3,
        sigma_c_Pa=b.critical_normal_stress_Pa, tau_c_Pa=b.critical_shear_stress_Pa, disk_radius_m=b.disk_radius_m,
        disk_radius_scale=b.disk_radius_scale, contact_radius_factor=b.contact_radius_factor,
        target_bonds_per_particle=b.target_bonds_per_particle, formation_time_s=b.formation_time_s,
        break_on_separation=bool(b.break_on_separation), separation_factor=b.separation_factor,
        damping_ratio=b.damping_ratio, cortex_stiffness_factor=b.cortex_stiffness_factor,
        cortex_strength_factor=b.cortex_strength_factor, strength_scatter=b.strength_scatter,
        seed=int(scene.simulation.seed))


def walls_of(scene: Scene) -> Walls:
    ws = scene.walls
    loading = next((k for k, w in enumerate(ws) if w.role == "loading"), None)
    return Walls(names=tuple(w.name for w in ws), point_m=np.array([w.point_m for w in ws], float).reshape(-1, 3),
                 normal=np.array([w.normal for w in ws], float).reshape(-1, 3),
                 velocity_m_per_s=np.array([w.velocity_m_per_s for w in ws], float).reshape(-1, 3),
                 material=np.array([scene.material_index(w.material) for w in ws], np.int32),
                 loading=loading, stop_displacement_m=None if loading is None else ws[loading].stop_displacement_m)


def resolved_scene(scene: Scene, model: Model) -> Scene:
    """The scene with the bonding range the model resolved (a count of bonds per particle picks it)."""
    if scene.bond is None or model.bond is None or scene.bond.contact_radius_factor == model.bond.contact_radius_factor:
        return scene
    return dataclasses.replace(scene, bond=dataclasses.replace(scene.bond,
                                                               contact_radius_factor=model.bond.contact_radius_factor))


def choose_dt(scene: Scene, law, a, mass, inertia, pairs):
    """(dt used, Rayleigh step, bond spring limit) in seconds."""
    cfg = scene.simulation
    mats = scene.materials
    dens = np.array([m.density_kg_m3 for m in mats])[a.material] * cfg.density_scale
    g = np.array([m.shear_modulus_Pa for m in mats])[a.material]
    nu = np.array([m.poisson for m in mats])[a.material]
    dt_r = timestep.rayleigh_step_s(a.radius, dens, g, nu)
    dt_b = float("inf")
    if pairs is not None and len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        stiffer = max(1.0, law.cortex_stiffness_factor)
        dt_b = bond_law.critical_step_s(mass[i], mass[j], inertia[i], inertia[j],
                                        stiffer * law.kn_per_area_N_per_m3, stiffer * law.kt_per_area_N_per_m3,
                                        bond_law.disk_radius_m(law, a.radius, pairs))
    critical = min(dt_r, dt_b)
    if cfg.dt_s is not None:
        if cfg.dt_s > critical:
            which = "Rayleigh step of the contacts" if dt_r <= dt_b else "spring limit of the bonds"
            raise SceneError(
                f"{source_of(scene)}: simulation.dt = {cfg.dt_s:.3g} s is above the "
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


def _wall_overlaps(scene: Scene, x: np.ndarray, r: np.ndarray) -> dict:
    """Largest overlap of a sphere with a wall, in m and over its radius (0 when none touches)."""
    deepest_m, deepest_ratio = 0.0, 0.0
    for w in scene.walls:
        n = np.asarray(w.normal, dtype=float)
        overlap = r - (x - np.asarray(w.point_m)) @ (n / np.linalg.norm(n))
        if len(overlap) and float(overlap.max()) > 0.0:
            deepest_m = max(deepest_m, float(overlap.max()))
            deepest_ratio = max(deepest_ratio, float(np.max(overlap / r)))
    return {"max_initial_wall_overlap_m": deepest_m, "max_initial_wall_overlap_ratio": deepest_ratio}


def initial_contact_state(scene: Scene, assembly) -> dict:
    """Overlaps and pith pressure of the packing as built, before any step.

    A dense pith is bonded pre-compressed: its Hertz contacts carry load from
    the start. The pressure is the virial of those normal forces, sum(F d) /
    (3 V), over the contacts that touch a pith sphere, with V the cylinder
    that the cortex centres enclose.
    """
    r = assembly.radius
    x = assembly.position
    from tdem.specimen.bonds import pairs_within

    pairs = pairs_within(x, r, 1.0, 0.0, sort=False)
    out = {"n_overlapping_pairs": 0, "mean_initial_overlap_m": 0.0, "max_initial_overlap_m": 0.0,
           "mean_initial_overlap_ratio": 0.0, "max_initial_overlap_ratio": 0.0, "pith_pressure_Pa": None,
           **_wall_overlaps(scene, x, r)}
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
               mean_initial_overlap_ratio=float(np.mean(delta / np.minimum(r[i], r[j]))),
               max_initial_overlap_ratio=float(np.max(delta / np.minimum(r[i], r[j]))))
    stalk = assembly.info.get("stalk")
    if stalk and stalk.get("pith_semi_axes_m"):
        e_star = material_tables(scene)["e_star"][assembly.material[i], assembly.material[j]]
        r_star = r[i] * r[j] / (r[i] + r[j])
        force = (4.0 / 3.0) * e_star * np.sqrt(r_star) * delta**1.5
        pith = (assembly.region[i] == REGION_PITH) | (assembly.region[j] == REGION_PITH)
        (a, b), r3 = stalk["pith_semi_axes_m"], stalk["cortex_radius_m"]
        volume = math.pi * (a + r3) * (b + r3) * stalk["length_m"] if "length_m" in stalk else None
        if volume:
            out["pith_pressure_Pa"] = float(np.sum(force[pith] * d[pith]) / (3.0 * volume))
    return out
