"""Curves on the loop's grid and their scalars: first contact, binning, rupture point, errors.

Measured and simulated curves pass the same functions, so both count
displacement from the same trigger force and find the rupture by the same
rule (the scene's ``output.rupture_drop_fraction``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tdem.loop.surrogate import curve_on_grid
from tdem.measure.curve import (BIN_COUNT, RUPTURE_DROP_FRACTION, bin_curve, find_rupture, first_contact,
                                initial_stiffness, nrmse, post_peak_drop, trigger_crossing, zero_at_contact)


@dataclass
class CurveSet:
    names: List[str]
    curves: List[Tuple[np.ndarray, np.ndarray]]     # raw (displacement mm, force N)
    grid_mm: np.ndarray
    on_grid: np.ndarray                              # (n, n_grid): cell means of the raw samples


def cell_means(d, f, grid) -> np.ndarray:
    """Mean force of the samples within half a grid step of each grid point (noise-robust)."""
    d, f = np.asarray(d, float), np.asarray(f, float)
    h = 0.5 * (grid[1] - grid[0])
    out = curve_on_grid(d, f, grid)
    idx = np.round((d - grid[0]) / (2 * h)).astype(int)
    ok = (idx >= 0) & (idx < grid.size) & (np.abs(d - grid[np.clip(idx, 0, grid.size - 1)]) <= h)
    sums = np.bincount(idx[ok], weights=f[ok], minlength=grid.size)
    counts = np.bincount(idx[ok], minlength=grid.size)
    has = counts > 0
    out[has] = sums[has] / counts[has]
    return out


def recorded(d, f) -> Tuple[np.ndarray, np.ndarray]:
    """What a displacement-driven machine records: the platen never moves back.

    With compliance in series a snap-through makes s + F/k fall; the
    crosshead holds its position and the force drops at that displacement,
    so only samples at a new running maximum of displacement are kept.
    """
    d, f = np.asarray(d, float), np.asarray(f, float)
    keep = d >= np.maximum.accumulate(d) - 1e-12
    return d[keep], f[keep]


def contact_zeroed(d, f, trigger_N: float, zero_only: bool = False):
    """A curve from first contact on by the trigger rule (tdem.measure.curve.first_contact).

    The loop applies it with one absolute trigger force to the measured and
    the simulated curves alike, so both count displacement from the same
    event. A simulated curve starts at the platen's first position with no
    force; sampled curves that begin later are extended by that origin so
    that the crossing is found between it and the first sample.
    """
    d, f = np.asarray(d, float), np.asarray(f, float)
    ok = np.isfinite(f)
    d, f = d[ok], f[ok]
    if d.size and d[0] > 0 and f[0] >= trigger_N:
        d, f = np.concatenate([[0.0], d]), np.concatenate([[0.0], f])
    if zero_only:   # where first contact lies on the curve as given (mm)
        return first_contact(d, f, trigger_N)[1]
    return zero_at_contact(d, f, trigger_N)


_BIN_MATRICES: Dict[Tuple[int, int], np.ndarray] = {}


def zeroed_coarse(d: np.ndarray, f: np.ndarray, trigger_N: float) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`contact_zeroed` for a model curve on the loop's grid (fewer samples than bins,
    so binning leaves it as it is): the same rule, without the checks, as fits call it for
    every residual."""
    if d.size and d[0] > 0 and f[0] >= trigger_N:
        d, f = np.concatenate([[0.0], d]), np.concatenate([[0.0], f])
    if d.size > BIN_COUNT:   # bin_curve bins it: the full rule
        return contact_zeroed(d, f, trigger_N)
    j, zero = trigger_crossing(d, f, trigger_N)
    if j == 0:
        return d - d[0], f
    return d[j:] - zero, f[j:]


def bin_means(values: np.ndarray, n_bins: int) -> np.ndarray:
    """Means over ``n_bins`` consecutive equal blocks of the last axis (NaNs skipped; an
    all-NaN block, a curve shorter than the grid, stays NaN).

    A matrix product with the 0/1 block membership: the fits call this for every
    residual, thousands of times per loop.
    """
    values = np.asarray(values, float)
    n = values.shape[-1]
    w = _BIN_MATRICES.get((n, n_bins))
    if w is None:
        edges = np.linspace(0, n, n_bins + 1).round().astype(int)
        w = np.zeros((n, n_bins))
        for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            w[lo:hi, j] = 1.0
        _BIN_MATRICES[(n, n_bins)] = w
    ok = np.isfinite(values)
    counts = ok.astype(float) @ w
    sums = np.where(ok, values, 0.0) @ w
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.where(counts > 0, counts, 1.0), np.nan)


# --------------------------------------------------------------------------- scalars

SCALARS = ("rupture_force_N", "rupture_displacement_mm", "initial_stiffness_N_per_mm", "post_peak_drop_N")


def scalars(d, f, drop_fraction: float = RUPTURE_DROP_FRACTION) -> Dict[str, Optional[float]]:
    """Rupture point, stiffness and post-peak drop of one curve, found on its binned curve
    (:func:`tdem.measure.curve.bin_curve`: the rule of ``tdem measured``; the model's curves
    are coarser than the bins and stay as they are). ``drop_fraction``: the scene's
    ``output.rupture_drop_fraction``, so the loop finds the rupture its summary.json reports."""
    d, f = np.asarray(d, float), np.asarray(f, float)
    ok = np.isfinite(f)
    d, f = bin_curve(d[ok], f[ok])
    if d.size < 3:
        return {q: None for q in SCALARS} | {"rupture_found": False}
    r = find_rupture(d, f, drop_fraction=drop_fraction)
    k = initial_stiffness(d, f, drop_fraction=drop_fraction)
    p = post_peak_drop(d, f, rupture=r) if r is not None else None
    if r is None:  # no such fall within the stroke: the peak stands in for the rupture point
        top = int(np.argmax(f))
        fr, dr = float(f[top]), float(d[top])
    else:
        fr, dr = r.force_N, r.displacement_mm
    return {"rupture_force_N": fr, "rupture_displacement_mm": dr,
            "initial_stiffness_N_per_mm": None if not np.isfinite(k) else float(k),
            "post_peak_drop_N": 0.0 if p is None else p.drop_N, "rupture_found": r is not None}


def mean_sd(xs) -> Tuple[Optional[float], Optional[float]]:
    xs = [x for x in xs if x is not None]
    if not xs:
        return None, None
    return float(np.mean(xs)), (float(np.std(xs, ddof=1)) if len(xs) > 1 else None)


def mean_scalars(runs: Sequence[Tuple[np.ndarray, np.ndarray]],
                 drop_fraction: float = RUPTURE_DROP_FRACTION) -> Dict[str, Optional[float]]:
    """Scalars of several curves (packing seeds), averaged as the measured specimens' are."""
    each = [scalars(d, f, drop_fraction) for d, f in runs]
    out = {q: mean_sd([x[q] for x in each])[0] for q in SCALARS}
    out["rupture_found"] = any(x["rupture_found"] for x in each)
    return out


def errors(curve_grid: np.ndarray, data: CurveSet, idx: Sequence[int],
           measured_scalars: Sequence[dict], runs=None,
           drop_fraction: float = RUPTURE_DROP_FRACTION) -> Optional[dict]:
    """Model - measured errors. Model scalars: the mean over ``runs`` (per-seed model curves)
    where given, else those of ``curve_grid``; the curve NRMSE is that of ``curve_grid``."""
    if not idx:
        return None
    ps = mean_scalars(runs, drop_fraction) if runs else scalars(data.grid_mm, curve_grid, drop_fraction)
    out: Dict[str, Optional[float]] = {}
    for key, unit in (("rupture_force", "N"), ("rupture_displacement", "mm")):
        q = f"{key}_{unit}"
        meas = [measured_scalars[i][q] for i in idx if measured_scalars[i][q] is not None]
        if ps[q] is None or not meas:
            out[f"{key}_error_{unit}"] = None
            out[f"{key}_abs_rel_error"] = None
            continue
        out[f"{key}_error_{unit}"] = float(ps[q] - np.mean(meas))
        out[f"{key}_abs_rel_error"] = float(np.mean([abs(ps[q] - m) / abs(m) for m in meas]))
    out["curve_nrmse"] = float(np.mean([nrmse(curve_grid, data.on_grid[i]) for i in idx]))
    out["n_specimens"] = len(idx)
    return out


def scalar_residuals(runs, idx, measured_scalars, drop_fraction: float = RUPTURE_DROP_FRACTION) -> dict:
    """Measured - simulated scalar parts on the mean, with 1-sd uncertainty.

    ``runs``: the fitted model's per-seed curves; the simulated value is the
    mean of their scalars and their spread the seed sd.
    """
    seed_scalars = [scalars(d, f, drop_fraction) for d, f in runs]
    ps = mean_scalars(runs, drop_fraction)
    out = {}
    for q in SCALARS:
        m, sd_m = mean_sd([measured_scalars[i][q] for i in idx])
        s, sd_s = mean_sd([x[q] for x in seed_scalars])
        if m is None or ps[q] is None:
            out[q] = None
            continue
        n_m = len([1 for i in idx if measured_scalars[i][q] is not None])
        n_s = len([1 for x in seed_scalars if x[q] is not None])
        var = (sd_m or 0.0) ** 2 / max(n_m, 1) + (sd_s or 0.0) ** 2 / max(n_s, 1)
        out[q] = {"measured": m, "measured_sd": sd_m, "simulated": ps[q], "seed_sd": sd_s,
                  "residual": m - ps[q], "uncertainty": math.sqrt(var)}
    return out
