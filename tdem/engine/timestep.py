"""Critical time steps (pure numpy; no Taichi).

Rayleigh step of the Hertz contacts, and the spring limit of the parallel
bonds (translational and rotational); the run uses a fraction of the smaller.
"""
from __future__ import annotations

import numpy as np


def rayleigh_step_s(radius_m, density_kg_m3, shear_modulus_Pa, poisson) -> float:
    """min over particles of pi R sqrt(rho/G) / (0.1631 nu + 0.8766)."""
    r = np.asarray(radius_m, float)
    rho = np.asarray(density_kg_m3, float)
    g = np.asarray(shear_modulus_Pa, float)
    nu = np.asarray(poisson, float)
    return float(np.min(np.pi * r * np.sqrt(rho / g) / (0.1631 * nu + 0.8766)))


def bond_step_s(mass_i, mass_j, inertia_i, inertia_j, kn_per_area, kt_per_area, disk_radius_m) -> float:
    """Smallest sqrt(m/k) of the bonds' normal, shear, twist and bending springs.

    m is the reduced mass (inertia) of the pair, k the bond spring in each mode.
    Returns inf when there are no bonds.
    """
    rb = np.asarray(disk_radius_m, float)
    if rb.size == 0:
        return float("inf")
    area = np.pi * rb**2
    j_polar = 0.5 * np.pi * rb**4
    i_bend = 0.5 * j_polar
    m_red = mass_i * mass_j / (mass_i + mass_j)
    i_red = inertia_i * inertia_j / (inertia_i + inertia_j)
    k_trans = np.maximum(kn_per_area, kt_per_area) * area
    k_rot = np.maximum(kt_per_area * j_polar, kn_per_area * i_bend)
    return float(min(np.min(np.sqrt(m_red / k_trans)), np.min(np.sqrt(i_red / k_rot))))
