"""Elastic and shear modulus from three-point bending tests (paper eqs 4-6).

For a simply supported beam loaded at mid-span, the mid-span deflection is
delta = F l^3 / (48 E I), so

    E = F l^3 / (48 delta I)          (eq 4)
    I = pi d^4 / 64                   (eq 5, solid circular section)
    G = E / (2 (1 + nu))              (eq 6, isotropic)

The paper reads F at delta = 8 mm on a linear fit over 0-8 mm, span 75 mm
(Table 1) and uses nu = 0.4, giving G = 4.56e6 Pa from the mean E of
12.76 MPa (Table 2).

Input is either a **table** (one row per specimen: a loading force, a second
moment of area or a diameter, and optionally deflection, span and a name or
number; the header names a second-moment or diameter column) or **curves**
(any file :func:`tdem.measure.measured.read_measured` reads). A curve's
bending stiffness F/delta is the least-squares slope through the origin of
the rows up to ``fit_to`` displacement (default 8 mm) and before the peak
force. Values missing from the table come from the options (span,
deflection, diameter or second moment); everything is SI inside.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from tdem.errors import DataError
from tdem.measure import measured as _m

AREA_MOMENT_UNITS_M4 = {"mm4": 1e-12, "mm^4": 1e-12, "cm4": 1e-8, "cm^4": 1e-8,
                        "m4": 1.0, "m^4": 1.0}
MODULUS_UNITS_PA = {"pa": 1.0, "kpa": 1e3, "mpa": 1e6, "gpa": 1e9, "n/mm2": 1e6,
                    "n/mm^2": 1e6, "n/m2": 1.0, "n/m^2": 1.0}

_ROLES = (  # (role, words in the column name); first match wins
    ("second_moment", ("second moment", "second_moment", "moment of area", "inertia")),
    ("modulus", ("modulus", "elastic")),
    ("diameter", ("diameter",)),
    ("span", ("span", "support")),
    ("deflection", ("deflection", "displacement", "delta")),
    ("force", ("force", "load")),
    ("name", ("no", "name", "specimen", "sample", "id", "number")),
)


def second_moment_circle_m4(diameter_m: float) -> float:
    """Second moment of area of a solid circle, eq 5."""
    return math.pi * diameter_m ** 4 / 64.0


def bending_modulus_Pa(force_N: float, deflection_m: float, span_m: float, second_moment_m4: float) -> float:
    """Eq 4: E = F l^3 / (48 delta I)."""
    return force_N * span_m ** 3 / (48.0 * deflection_m * second_moment_m4)


def shear_modulus_Pa(youngs_Pa: float, poisson: float) -> float:
    """Eq 6: G = E / (2 (1 + nu))."""
    return youngs_Pa / (2.0 * (1.0 + poisson))


@dataclass(frozen=True)
class BendingSpecimen:
    name: str
    force_N: float
    deflection_m: float
    span_m: float
    second_moment_m4: float
    diameter_m: Optional[float] = None
    table_modulus_Pa: Optional[float] = None   # a modulus column in the input, for comparison

    def modulus_Pa(self) -> float:
        return bending_modulus_Pa(self.force_N, self.deflection_m, self.span_m, self.second_moment_m4)


def parse_length_m(text, where: str) -> float:
    m = re.match(r"^\s*([+-]?[\d.]+(?:[eE][+-]?\d+)?)\s*([A-Za-zµμ]+)\s*$", str(text))
    if not m:
        raise DataError(f"{where}: cannot read '{text}'; write a length with its unit, e.g. '75 mm'")
    value = float(m.group(1)) * _m.unit_factor(m.group(2), "distance", where) * 1e-3
    if not value > 0:
        raise DataError(f"{where}: must be positive, got '{text}'")
    return value


def parse_area_moment_m4(text, where: str) -> float:
    m = re.match(r"^\s*([+-]?[\d.]+(?:[eE][+-]?\d+)?)\s*(\S+)\s*$", str(text))
    unit = m.group(2).lower() if m else None
    if not m or unit not in AREA_MOMENT_UNITS_M4:
        raise DataError(f"{where}: cannot read '{text}'; write a second moment with its unit, "
                        f"e.g. '2714.59 mm^4' (units: mm^4, cm^4, m^4)")
    value = float(m.group(1)) * AREA_MOMENT_UNITS_M4[unit]
    if not value > 0:
        raise DataError(f"{where}: must be positive, got '{text}'")
    return value


def _column_role(name: str) -> Optional[str]:
    low = name.lower().replace("_", " ")
    words = set(re.findall(r"[a-z]+", low))
    for role, keys in _ROLES:
        for k in keys:
            k = k.replace("_", " ")
            if (" " in k and k in low) or k in words:
                return role
    return None


def _factor(role: str, unit: Optional[str], where: str) -> float:
    if unit is None:
        raise DataError(f"{where}: no unit in the column name; write e.g. 'loading_force_N', "
                        f"'second_moment_mm4', 'diameter_mm', 'deflection_mm'")
    u = unit.replace(" ", "").lower()
    if role == "force":
        return _m.unit_factor(unit, "force", where)
    if role in ("deflection", "span", "diameter"):
        return _m.unit_factor(unit, "distance", where) * 1e-3
    if role == "second_moment":
        if u not in AREA_MOMENT_UNITS_M4:
            raise DataError(f"{where}: unknown second-moment unit '{unit}' (allowed: mm4, cm4, m4)")
        return AREA_MOMENT_UNITS_M4[u]
    if role == "modulus":
        if u not in MODULUS_UNITS_PA:
            raise DataError(f"{where}: unknown modulus unit '{unit}' (allowed: Pa, kPa, MPa, GPa)")
        return MODULUS_UNITS_PA[u]
    return 1.0


def is_bending_table(path) -> bool:
    """True when the header names a second-moment or diameter column."""
    lines = [ln for ln in _m._read_lines(Path(path)) if ln.strip() and not ln.lstrip().startswith("#")]
    head = lines[0] if lines else ""
    delim = _m._guess_delimiter(lines)
    cells = _m._split([head], delim)[0] if head else []
    return any(_column_role(_m.split_name_unit(c)[0]) in ("second_moment", "diameter") for c in cells)


def read_bending_table(path, span_m: Optional[float] = None,
                       deflection_m: Optional[float] = None) -> List[BendingSpecimen]:
    """Read a per-specimen bending table (first line that is not blank or a ``#`` comment:
    column names with units, e.g. ``no,second_moment_mm4,loading_force_N``)."""
    path = Path(path)
    lines = _m._read_lines(path)
    numbered = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if len(numbered) < 2:
        raise DataError(f"{path}: a bending table needs a header row and at least one specimen row")
    delim = _m._guess_delimiter([ln for _, ln in numbered])
    rows = _m._split([ln for _, ln in numbered], delim)
    header_line = numbered[0][0]
    cols = {}
    for j, cell in enumerate(rows[0]):
        name, unit = _m.split_name_unit(cell)
        role = _column_role(name)
        if role is None or role in cols:
            continue
        where = f"{path}, line {header_line}, column '{cell}'"
        cols[role] = (j, 1.0 if role == "name" else _factor(role, unit, where))
    if "force" not in cols:
        raise DataError(f"{path}, line {header_line}: no loading-force column (e.g. 'loading_force_N')")
    if "second_moment" not in cols and "diameter" not in cols:
        raise DataError(f"{path}, line {header_line}: needs a 'second_moment_mm4' or 'diameter_mm' column")
    if "span" not in cols and span_m is None:
        raise DataError(f"{path}: no span column; give the support distance with --span, e.g. --span '75 mm'")
    if "deflection" not in cols and deflection_m is None:
        raise DataError(f"{path}: no deflection column; give the deflection at which the loading "
                        f"force was read with --deflection, e.g. --deflection '8 mm'")
    out = []
    for (line, _), row in zip(numbered[1:], rows[1:]):
        def get(role):
            if role not in cols:
                return None
            j, fac = cols[role]
            cell = row[j].strip() if j < len(row) else ""
            if role == "name":
                return cell or None
            try:
                v = float(cell.replace(",", ".") if delim != "," else cell)
            except ValueError:
                raise DataError(f"{path}, line {line}: non-numeric {role.replace('_', ' ')} "
                                f"'{cell}' (column {j + 1})") from None
            if role != "modulus" and not v > 0:
                raise DataError(f"{path}, line {line}: {role.replace('_', ' ')} must be positive, got {cell}")
            return v * fac

        d = get("diameter")
        i2 = get("second_moment")
        if i2 is None:
            i2 = second_moment_circle_m4(d)
        out.append(BendingSpecimen(
            name=get("name") or f"{path.stem}#{len(out) + 1}",
            force_N=get("force"),
            deflection_m=get("deflection") or deflection_m,
            span_m=get("span") or span_m,
            second_moment_m4=i2,
            diameter_m=d,
            table_modulus_Pa=get("modulus"),
        ))
    return out


def curve_bending_stiffness_N_per_m(displacement_mm, force_N, fit_to_mm: float = 8.0) -> float:
    """Least-squares slope F/delta through the origin over 0..fit_to_mm (before the peak), N/m."""
    d = np.asarray(displacement_mm, dtype=float)
    f = np.asarray(force_N, dtype=float)
    top = int(np.argmax(f))
    sel = (d <= fit_to_mm) & (np.arange(d.size) <= top)
    if np.count_nonzero(sel) < 2 or not np.any(d[sel] > 0):
        return float("nan")
    x, y = d[sel], f[sel]
    return float(np.dot(x, y) / np.dot(x, x)) * 1e3


def bending_from_curves(paths, span_m: float, second_moment_m4: float, fit_to_mm: float = 8.0,
                        diameter_m: Optional[float] = None) -> List[BendingSpecimen]:
    """One :class:`BendingSpecimen` per measured curve; F is the fitted force at ``fit_to_mm``."""
    out = []
    for s in _m.read_measured(paths):
        # The record starts at first contact (the trigger force F_t, displacement 0 there). On
        # a linear branch F = k (d + F_t / k), so F - F_t through the origin has the slope k.
        # The fit window 0..fit_to counts deflection from zero force, where that line starts:
        # F_t / k before first contact (one refit with the window moved by it).
        f_t = s.cut["trigger_force_N"] if s.cut else 0.0
        k = curve_bending_stiffness_N_per_m(s.displacement_mm, s.force_N - f_t, fit_to_mm)
        if f_t > 0 and np.isfinite(k) and k > 0:
            k = curve_bending_stiffness_N_per_m(s.displacement_mm, s.force_N - f_t,
                                                fit_to_mm - f_t / k * 1e3)
        if not np.isfinite(k):
            raise DataError(f"{s.source_file}: specimen '{s.name}' has fewer than two rows "
                            f"between 0 and {fit_to_mm:g} mm before its peak")
        out.append(BendingSpecimen(name=s.name, force_N=k * fit_to_mm * 1e-3,
                                   deflection_m=fit_to_mm * 1e-3, span_m=span_m,
                                   second_moment_m4=second_moment_m4, diameter_m=diameter_m))
    return out


def summarise(specimens: List[BendingSpecimen], poisson: float) -> dict:
    """JSON-ready per-specimen E and G plus their means (G of the mean E, as Table 2)."""
    if not 0.0 <= poisson < 0.5:
        raise DataError(f"--poisson must lie in [0, 0.5) for an isotropic solid, got {poisson}")
    rows = []
    for s in specimens:
        e = s.modulus_Pa()
        rows.append({
            "name": s.name,
            "loading_force_N": s.force_N,
            "deflection_mm": s.deflection_m * 1e3,
            "span_mm": s.span_m * 1e3,
            "second_moment_mm4": s.second_moment_m4 * 1e12,
            "diameter_mm": None if s.diameter_m is None else s.diameter_m * 1e3,
            "elastic_modulus_Pa": e,
            "shear_modulus_Pa": shear_modulus_Pa(e, poisson),
            "table_elastic_modulus_Pa": s.table_modulus_Pa,
        })
    e = np.array([r["elastic_modulus_Pa"] for r in rows])
    return {
        "poisson": poisson,
        "specimens": rows,
        "overall": {
            "n": len(rows),
            "elastic_modulus_Pa": {"mean": float(e.mean()),
                                   "sd": float(e.std(ddof=1)) if e.size > 1 else None},
            "shear_modulus_Pa": shear_modulus_Pa(float(e.mean()), poisson),
        },
    }
