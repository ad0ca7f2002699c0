"""Rayleigh critical step of the Hertz contacts (pure numpy; no Taichi).

The run uses a fraction of the smaller of this and the bonds' spring limit
(:func:`tdem.engine.bond_law.critical_step_s`).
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

