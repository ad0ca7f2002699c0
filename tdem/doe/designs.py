"""Experimental designs in coded units.

Plackett-Burman designs are built from the cyclic generators of Plackett &
Burman (1946), the construction Minitab uses: the generator is the first
column, each further column is the previous one shifted down cyclically by
one row, and a final row of all -1 is appended. (pyDOE's ``pbdesign`` uses a
Sylvester/Paley construction with a different row set, which is why it is not
used here.) With this convention the first 11 columns of the 24-run design
are, up to row order, the matrix of Table 4 of the seed paper.

Central composite designs follow the usual names: circumscribed (axial points
at +-alpha outside the factorial cube), inscribed (the circumscribed design
shrunk so the axial points sit at +-1) and face-centred (alpha = 1).
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import product
from typing import Dict, List, Optional, Sequence

import numpy as np

from tdem.errors import DataError

# Plackett & Burman (1946) cyclic generators, "+" = high level. For N - 1
# prime (8, 12, 20, 24) they are the quadratic-residue sequences; 16 is their
# m-sequence. 28 runs is not cyclic and is not offered.
PB_GENERATORS: Dict[int, str] = {
    8: "+ + + - + - -",
    12: "+ + - + + + - - - + -",
    16: "+ + + + - + - + + - - + - - -",
    20: "+ + - - + + + + - + - + - - - - + + -",
    24: "+ + + + + - + - + + - - + + - - + - + - - - -",
}


def _signs(text: str) -> np.ndarray:
    return np.array([1 if c == "+" else -1 for c in text.split()], dtype=int)


def plackett_burman(n_runs: int, n_factors: Optional[int] = None) -> np.ndarray:
    """Coded (+1/-1) Plackett-Burman matrix, shape (n_runs, n_factors), standard order."""
    if n_runs not in PB_GENERATORS:
        allowed = ", ".join(str(n) for n in sorted(PB_GENERATORS))
        raise DataError(f"Plackett-Burman design with {n_runs} runs is not available; allowed runs: {allowed}")
    g = _signs(PB_GENERATORS[n_runs])
    m = n_runs - 1
    n_factors = m if n_factors is None else int(n_factors)
    if not 1 <= n_factors <= m:
        raise DataError(f"a {n_runs}-run Plackett-Burman design holds 1 to {m} factors, not {n_factors}; "
                        f"choose more runs (allowed: {', '.join(str(n) for n in sorted(PB_GENERATORS))})")
    rows = np.array([[g[(i - j) % m] for j in range(m)] for i in range(m)], dtype=int)
    full = np.vstack([rows, -np.ones((1, m), dtype=int)])
    return full[:, :n_factors].astype(float)


def smallest_pb_runs(n_factors: int) -> int:
    for n in sorted(PB_GENERATORS):
        if n - 1 >= n_factors:
            return n
    raise DataError(f"{n_factors} factors exceed the largest Plackett-Burman design offered "
                    f"({max(PB_GENERATORS)} runs, {max(PB_GENERATORS) - 1} factors)")


def full_factorial_2level(k: int) -> np.ndarray:
    """2^k design in standard (Yates) order: the first factor changes fastest."""
    return np.array([list(reversed(p)) for p in product((-1.0, 1.0), repeat=k)], dtype=float)


def rotatable_alpha(k: int) -> float:
    """alpha = (number of factorial points)^(1/4) for a full 2^k factorial part."""
    return float((2 ** k) ** 0.25)


@dataclass(frozen=True)
class DesignPoint:
    coded: tuple          # coded value per factor
    point_type: str       # "factorial" | "centre" | "axial" | "path"
    replicate: int = 0    # index among identical centre points


def with_centre_points(matrix: np.ndarray, n_centre: int, point_type: str = "factorial") -> List[DesignPoint]:
    pts = [DesignPoint(tuple(float(v) for v in row), point_type) for row in matrix]
    k = matrix.shape[1]
    pts += [DesignPoint(tuple(0.0 for _ in range(k)), "centre", r) for r in range(n_centre)]
    return pts


CCD_KINDS = ("circumscribed", "inscribed", "face_centred")


def axial_distance(k: int, alpha="rotatable", kind: str = "circumscribed") -> float:
    """The axial distance alpha (coded) of a central composite design, before an inscribed one is scaled."""
    if kind not in CCD_KINDS:
        raise DataError(f"central composite kind {kind!r} is unknown; allowed: {', '.join(CCD_KINDS)}")
    if kind == "face_centred" or alpha == "face":
        return 1.0
    if alpha == "rotatable":
        return rotatable_alpha(k)
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise DataError(f"central composite alpha {alpha!r} is not a number, 'rotatable' or 'face'") from None
    if not a > 0:
        raise DataError(f"central composite alpha must be > 0, got {alpha}")
    return a


def outermost_coded(k: int, alpha="rotatable", kind: str = "circumscribed") -> float:
    """How far (coded) a central composite design's outermost points lie from its centre."""
    return 1.0 if kind == "inscribed" else axial_distance(k, alpha, kind)


def central_composite(k: int, alpha="rotatable", kind: str = "circumscribed", n_centre: int = 3) -> List[DesignPoint]:
    """Central composite design in standard order: 2^k factorial, 2k axial, centre points.

    ``alpha``: a number, "rotatable" ((2^k)^(1/4)) or "face" (1). ``kind``:
    "circumscribed", "inscribed" (factorial at +-1/alpha, axial at +-1) or
    "face_centred" (alpha = 1).
    """
    if k < 1:
        raise DataError(f"a central composite design needs at least 1 factor, got {k}")
    a = axial_distance(k, alpha, kind)
    fact = full_factorial_2level(k)
    axial = np.zeros((2 * k, k))
    for i in range(k):
        axial[2 * i, i] = -a
        axial[2 * i + 1, i] = a
    if kind == "inscribed":
        fact = fact / a
        axial = axial / a
    pts = [DesignPoint(tuple(map(float, r)), "factorial") for r in fact]
    pts += [DesignPoint(tuple(map(float, r)), "axial") for r in axial]
    pts += [DesignPoint(tuple(0.0 for _ in range(k)), "centre", r) for r in range(n_centre)]
    return pts


def steepest_ascent_steps(coefficients_coded: Sequence[float], key_index: int, key_step_coded: float,
                          sign: int = 1) -> np.ndarray:
    """Step per factor in coded units along the path of steepest ascent (sign=+1) or descent.

    The key factor (usually the one with the largest |coefficient|) moves by
    ``key_step_coded`` per step; every other factor moves in proportion to
    its coefficient: dx_j = b_j / |b_key| * key_step (Montgomery, Design and
    Analysis of Experiments, section 11.2).
    """
    b = np.asarray(coefficients_coded, dtype=float)
    if b[key_index] == 0:
        raise DataError("the key factor of the steepest-ascent path has a zero effect; pick another key factor")
    return sign * b / abs(b[key_index]) * float(key_step_coded)


def path_points(base: Sequence[float], step: Sequence[float], n_steps: int) -> np.ndarray:
    """Rows base + i*step for i = 0..n_steps (row 0 is the base point)."""
    base = np.asarray(base, dtype=float)
    step = np.asarray(step, dtype=float)
    return np.array([base + i * step for i in range(n_steps + 1)])


def relative_error_pct(simulated, target: float) -> np.ndarray:
    """Seed paper eq. (7): R_E = |F_SC - F_C| / F_C x 100 %."""
    return np.abs(np.asarray(simulated, dtype=float) - target) / abs(target) * 100.0


def best_path_step(responses: Sequence[Optional[float]], target: float) -> int:
    """Index of the path step whose response has the smallest relative error (eq. 7); NaN ignored."""
    re = relative_error_pct([np.nan if r is None else r for r in responses], target)
    if np.all(np.isnan(re)):
        raise DataError("no path step has a response; cannot pick the best step")
    return int(np.nanargmin(re))
