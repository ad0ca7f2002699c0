"""The parallel-bond law (EDEM Bonding; Potyondy & Cundall 2004): parameters and numpy half.

A bond is a disk of radius R_B glued between two spheres. Its state, acting
on particle j (i gets the opposite), is the tensile normal force ``f_n``
(tension positive), the shear force vector ``f_t``, the twisting moment
``m_n`` about the bond axis and the bending moment vector ``m_t``. They start
at zero at formation and grow from the relative velocities:

    d f_n = +v_n S_n A dt      (v_n > 0 when the pair separates)
    d f_t = -v_t S_t A dt
    d m_n = -w_n S_t J dt
    d m_t = -w_t S_n I dt      A = pi R_B^2, J = pi R_B^4 / 2, I = J / 2

Before each increment the stored shear force and bending moment are turned
with the bond axis and spun about it by the pair's mean spin, so a rigid
rotation of the pair builds nothing. The bond then fails, checked in this
order, in tension (sigma = f_n / A + |m_t| R_B / I above sigma_c), in shear
(tau = |f_t| / A + |m_n| R_B / J above tau_c) or, when the scene asks for it,
by separation (centre distance above ``separation_distance_m``).

This module holds everything about the law that is not a Taichi kernel: the
mode codes, the cross-section (one formula, which :mod:`tdem.engine.bond`
compiles into the kernels), the per-bond parameters, the bond critical time
step, the failure ratio the viewer colours bonds by, and a numpy reference
of one bond step that tests hold the kernels to. No Taichi here, so the
viewer and the set-up import it freely.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from tdem.errors import SceneError
from tdem.regions import REGION_CORTEX

# float literal rather than np.pi: Taichi folds a module-level Python float into the kernels
PI = 3.141592653589793

MODE_INTACT = 0
MODE_TENSILE = 1
MODE_SHEAR = 2
MODE_SEPARATION = 3
BREAK_MODES = {MODE_INTACT: "intact", MODE_TENSILE: "tensile", MODE_SHEAR: "shear", MODE_SEPARATION: "separation"}


@dataclass(frozen=True)
class BondLaw:
    """The bond law of one replica, in SI; tdem.prepare fills it from the scene's [bond] table."""
    kn_per_area_N_per_m3: float
    kt_per_area_N_per_m3: float
    sigma_c_Pa: float
    tau_c_Pa: float
    disk_radius_m: Optional[float]        # fixed R_B, or None: disk_radius_scale x the smaller radius
    disk_radius_scale: Optional[float]
    contact_radius_factor: float          # bonding range; resolved when a count is the target
    target_bonds_per_particle: Optional[float]
    formation_time_s: float
    break_on_separation: bool
    separation_factor: Optional[float]    # None: contact_radius_factor
    damping_ratio: float
    cortex_stiffness_factor: float
    cortex_strength_factor: float
    strength_scatter: float
    seed: int                             # draws the strength scatter


def cross_section(rb):
    """(A, J, I) of a bond disk of radius rb: area, polar and bending second moments.

    The kernels never form it: they read its products with the stiffnesses and
    its quotients from :func:`bond_constants`, made from this function.
    """
    area = PI * rb * rb
    j_polar = 0.5 * area * rb * rb
    i_bend = 0.5 * j_polar
    return area, j_polar, i_bend


def disk_radius_m(law: BondLaw, radius: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    if law.disk_radius_m is not None:
        return np.full(len(pairs), law.disk_radius_m)
    return law.disk_radius_scale * np.minimum(radius[pairs[:, 0]], radius[pairs[:, 1]])


def bond_parameters(law: BondLaw, radius: np.ndarray, region: np.ndarray, pairs: np.ndarray) -> dict:
    """Per-bond parameters (arrays over the bonds).

    A bond joining two cortex spheres (region 1) takes the cortex stiffness and
    strength factors; every bond's strength (critical stresses and the
    separation margin ``separation_factor - 1``, by default
    ``contact_radius_factor - 1``) is then multiplied by a lognormal factor of
    mean 1 and coefficient of variation ``strength_scatter``, drawn from the
    seed so a run is reproducible.
    """
    m = len(pairs)
    cortex = (region[pairs[:, 0]] == REGION_CORTEX) & (region[pairs[:, 1]] == REGION_CORTEX) if m else np.zeros(0, bool)
    stiffness = np.where(cortex, law.cortex_stiffness_factor, 1.0)
    strength = np.where(cortex, law.cortex_strength_factor, 1.0)
    if law.strength_scatter > 0.0 and m:
        rng = np.random.default_rng([int(law.seed), 0x5EED_B0D])
        s2 = np.log1p(law.strength_scatter**2)
        strength = strength * rng.lognormal(-0.5 * s2, np.sqrt(s2), m)
    separation = law.contact_radius_factor if law.separation_factor is None else law.separation_factor
    margin = (separation - 1.0) * strength
    return {
        "disk_radius_m": disk_radius_m(law, radius, pairs),
        "normal_stiffness_per_area_N_per_m3": law.kn_per_area_N_per_m3 * stiffness,
        "shear_stiffness_per_area_N_per_m3": law.kt_per_area_N_per_m3 * stiffness,
        "critical_normal_stress_Pa": law.sigma_c_Pa * strength,
        "critical_shear_stress_Pa": law.tau_c_Pa * strength,
        "separation_distance_m": (1.0 + margin) * (radius[pairs[:, 0]] + radius[pairs[:, 1]]),
        "damping_ratio": np.full(m, law.damping_ratio),
        "is_cortex": cortex,
    }


# The constants the bond kernel reads every step, one row per bond, side by side in one field:
# one memory stream per bond instead of one per quantity, and every product and quotient of
# them that the law needs is formed once here, in float64, instead of at every step.
# On the coarse stalk the step went 1.09x faster on one thread (docs/benchmarks.md section 3).
BOND_CONSTANTS = (
    "normal_stiffness_N_per_m",        # S_n A
    "shear_stiffness_N_per_m",         # S_t A
    "twist_stiffness_N_m",             # S_t J
    "bend_stiffness_N_m",              # S_n I
    "inverse_area_per_m2",             # 1 / A
    "radius_over_polar_per_m3",        # R_B / J
    "radius_over_bend_per_m3",         # R_B / I
    "critical_normal_stress_Pa",
    "critical_shear_stress_Pa",
    "separation_distance_m",
    "length_at_formation_m",
    "inverse_separation_span_per_m",   # 1 / (separation distance - length at formation)
    "normal_damping_N_s_per_m",        # 2 zeta sqrt(S_n A m*)
    "shear_damping_N_s_per_m",         # 2 zeta sqrt(S_t A m*)
    "branch_share_i",                  # r_i / (r_i + r_j): i's share of the centre line
    "branch_share_j",
    "disk_radius_m",                   # R_B (the bond table reads it; the kernels use the products)
)
BC = {name: k for k, name in enumerate(BOND_CONSTANTS)}


def bond_constants(params: dict, length_m: np.ndarray, radius_i: np.ndarray, radius_j: np.ndarray,
                   mass_i: np.ndarray, mass_j: np.ndarray) -> np.ndarray:
    """(bonds, len(BOND_CONSTANTS)) float64: the per-bond constants of the kernels, from bond_parameters."""
    rb = np.asarray(params["disk_radius_m"], float)
    kn = np.asarray(params["normal_stiffness_per_area_N_per_m3"], float)
    kt = np.asarray(params["shear_stiffness_per_area_N_per_m3"], float)
    area, j_polar, i_bend = cross_section(rb)
    m_red = mass_i * mass_j / (mass_i + mass_j)
    zeta = np.asarray(params["damping_ratio"], float)
    sep = np.asarray(params["separation_distance_m"], float)
    with np.errstate(divide="ignore"):
        # a separation distance equal to the formation length gives an infinite ratio, as before
        inverse_span = 1.0 / (sep - length_m)
    columns = {
        "normal_stiffness_N_per_m": kn * area,
        "shear_stiffness_N_per_m": kt * area,
        "twist_stiffness_N_m": kt * j_polar,
        "bend_stiffness_N_m": kn * i_bend,
        "inverse_area_per_m2": 1.0 / area,
        "radius_over_polar_per_m3": rb / j_polar,
        "radius_over_bend_per_m3": rb / i_bend,
        "critical_normal_stress_Pa": params["critical_normal_stress_Pa"],
        "critical_shear_stress_Pa": params["critical_shear_stress_Pa"],
        "separation_distance_m": sep,
        "length_at_formation_m": length_m,
        "inverse_separation_span_per_m": inverse_span,
        "normal_damping_N_s_per_m": 2.0 * zeta * np.sqrt(kn * area * m_red),
        "shear_damping_N_s_per_m": 2.0 * zeta * np.sqrt(kt * area * m_red),
        "branch_share_i": radius_i / (radius_i + radius_j),
        "branch_share_j": radius_j / (radius_i + radius_j),
        "disk_radius_m": rb,
    }
    return np.stack([np.asarray(columns[name], float) for name in BOND_CONSTANTS], axis=1).reshape(-1, len(BOND_CONSTANTS))


def formed_bonds(law: BondLaw, assembly, position: np.ndarray, source: str):
    """(law with the bonding range resolved, bond pairs) for a packing at ``position``.

    Explicit bonds of the assembly are taken as they are. Otherwise, when a
    count of bonds per particle is the target, the contact radius factor is
    chosen on these positions (those at formation), so the target holds for
    the packing that is bonded; then every pair within the range bonds.
    """
    import dataclasses

    from tdem.specimen.bonds import contact_radius_factor_for, find_bond_pairs

    if assembly.bonds is not None:
        return law, np.asarray(assembly.bonds, np.int64).reshape(-1, 2)
    if law.target_bonds_per_particle is not None:
        try:
            factor = contact_radius_factor_for(position, assembly.radius, law.target_bonds_per_particle)
        except ValueError as err:
            raise SceneError(f"{source}: bond.target_bonds_per_particle = {law.target_bonds_per_particle:g} "
                             f"cannot be reached ({err}); lower it or give contact_radius_factor instead") from None
        law = dataclasses.replace(law, contact_radius_factor=factor)
    return law, find_bond_pairs(position, assembly.radius, law.contact_radius_factor)


def critical_step_s(mass_i, mass_j, inertia_i, inertia_j, kn_per_area, kt_per_area, rb) -> float:
    """Smallest sqrt(m/k) of the bonds' normal, shear, twist and bending springs.

    m is the reduced mass (inertia) of the pair, k the bond spring in each mode.
    Returns inf when there are no bonds.
    """
    rb = np.asarray(rb, float)
    if rb.size == 0:
        return float("inf")
    # the bits of dt, and so of every curve, depend on this exact evaluation order
    area = np.pi * rb**2
    j_polar = 0.5 * np.pi * rb**4
    i_bend = 0.5 * j_polar
    m_red = mass_i * mass_j / (mass_i + mass_j)
    i_red = inertia_i * inertia_j / (inertia_i + inertia_j)
    k_trans = np.maximum(kn_per_area, kt_per_area) * area
    k_rot = np.maximum(kt_per_area * j_polar, kn_per_area * i_bend)
    return float(min(np.min(np.sqrt(m_red / k_trans)), np.min(np.sqrt(i_red / k_rot))))


def failure_ratio(normal_ratio, shear_ratio, separation_ratio=None) -> np.ndarray:
    """How close each bond is to failing: max(sigma/sigma_c, tau/tau_c[, separation ratio]), never below 0.

    Compression does not break a bond, so a negative normal ratio counts as 0.
    Pass the separation ratio only where separation is a failure mode; 1 breaks.
    """
    ratio = np.maximum(np.maximum(np.asarray(normal_ratio, float), np.abs(np.asarray(shear_ratio, float))), 0.0)
    if separation_ratio is not None:
        ratio = np.maximum(ratio, np.asarray(separation_ratio, float))
    return ratio


# ------------------------------------------------------------------ numpy reference of one step
def _rotate_into_plane(vec, n):
    """The vector projected onto the plane normal to n, keeping its length (tdem.engine.contact)."""
    length = np.linalg.norm(vec)
    proj = vec - np.dot(vec, n) * n
    size = np.linalg.norm(proj)
    return proj * (length / size) if size > 1e-30 * (1.0 + length) else np.zeros(3)


def _spin(vec, n, angle):
    return vec * np.cos(angle) + np.cross(n, vec) * np.sin(angle)


def reference_update(n, v_rel, w_rel, w_mean_n, f_n, f_t, m_n, m_t, kn, kt, rb, dt):
    """One increment of the law for one bond in float64: the new (f_n, f_t, m_n, m_t).

    Written from the equations in the module docstring, apart from the
    kernels, so tests can hold :func:`tdem.engine.bond.bond_update` to it.
    """
    area, j_polar, i_bend = cross_section(rb)
    angle = w_mean_n * dt
    f_t = _spin(_rotate_into_plane(np.asarray(f_t, float), n), n, angle)
    m_t = _spin(_rotate_into_plane(np.asarray(m_t, float), n), n, angle)
    v_n = np.dot(v_rel, n)
    w_n = np.dot(w_rel, n)
    return (f_n + v_n * kn * area * dt, f_t - (v_rel - v_n * n) * kt * area * dt,
            m_n - w_n * kt * j_polar * dt, m_t - (w_rel - w_n * n) * kn * i_bend * dt)


def reference_stresses(f_n, f_t, m_n, m_t, rb):
    """(sigma, tau) on the bond's cross-section, Pa."""
    area, j_polar, i_bend = cross_section(rb)
    return (f_n / area + np.linalg.norm(m_t) * rb / i_bend,
            np.linalg.norm(f_t) / area + abs(m_n) * rb / j_polar)


def reference_mode(sigma, tau, sigma_c, tau_c, separated: bool) -> int:
    """The failure mode of a bond under these stresses, in the kernels' order: tension, shear, separation."""
    if sigma > sigma_c:
        return MODE_TENSILE
    if tau > tau_c:
        return MODE_SHEAR
    if separated:
        return MODE_SEPARATION
    return MODE_INTACT
