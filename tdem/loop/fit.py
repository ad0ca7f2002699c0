"""The model the loop fits and how it fits it: surrogate prediction, chi^2 objective, fits.

:class:`Model` predicts a curve from base parameters, specimen effects and a
measuring chain; :class:`Objective` standardises the binned residual of the
fitting set's mean curve (see :mod:`tdem.loop.loop` for the statistics);
:func:`fit_model` fits by least squares on curves, :func:`grid_search_fit`
on summary statistics.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from scipy import optimize, stats

from tdem.loop import catalogue as cat
from tdem.loop.curves import CurveSet, bin_means, recorded, zeroed_coarse
from tdem.loop.effects import apply_chain
from tdem.loop.surrogate import CurveSurrogate, curve_on_grid
from tdem.measure.curve import BIN_COUNT

AIC_TIE = 2.0   # AIC units within which candidates count as equally supported


@dataclass
class Model:
    """Surrogate prediction with base parameters, specimen effects and a measuring chain."""

    surrogate: CurveSurrogate
    base: List[cat.FreeParam]
    candidate: Optional[cat.Candidate] = None
    trigger_N: Optional[float] = None     # zero the model's curves at first contact, as the data's

    @property
    def candidates(self) -> Tuple[cat.Candidate, ...]:
        """The effects added (none, one, or a best effect and a second one)."""
        c = self.candidate
        return () if c is None else tuple(c) if isinstance(c, (tuple, list)) else (c,)

    @property
    def params(self) -> List[cat.FreeParam]:
        return list(self.base) + [p for c in self.candidates for p in c.params]

    def reference_values(self) -> Dict[str, float]:
        """Every parameter at its reference: the base at the scene's values, every effect absent
        (a natural start of a fit)."""
        return {p.name: p.reference for p in self.params}

    def _chain(self, values: Mapping[str, float]):
        chain = []
        for c in self.candidates:
            if c.kind == cat.KIND_CHAIN:
                chain += c.chain({p.name: values[p.name] for p in c.params})
        return chain

    def _specimen_values(self, values: Mapping[str, float]) -> Dict[str, float]:
        spec = {p.name: values[p.name] for p in self.base}
        for c in self.candidates:
            if c.kind == cat.KIND_SPECIMEN:
                spec.update({p.name: values[p.name] for p in c.params})
        return spec

    def predict_runs(self, values: Mapping[str, float]) -> List[Tuple[np.ndarray, np.ndarray]]:
        """One model curve per packing seed, as samples (:func:`mapped_row`).

        The model's scalars (rupture force and deformation, ...) are the
        means of these curves' scalars, as the measured ones are the means
        of the specimens' scalars: a mean curve smears the seeds' peaks, and
        whether it shows the rupture fall, and where, can jump with a small change
        of a parameter. The chain maps the samples themselves: interpolating
        them back onto the grid would cut a peak between two grid points.
        """
        chain = self._chain(values)
        grid = self.surrogate.grid_mm
        return [mapped_row(grid, f, chain, self.trigger_N)
                for f in self.surrogate.predict_runs(self._specimen_values(values))]

    def predict(self, values: Mapping[str, float]) -> np.ndarray:
        """Force of the mean model curve on the grid (what the fit compares): the mean over the
        packing seeds of each seed's curve mapped through the chain and zeroed at the trigger,
        as the data's mean is the mean of specimens each recorded through the chain and zeroed.

        Not the chain applied to the seeds' mean curve: a frame compliance c moves each seed's
        rupture drop by c times its own peak force, so the mean of the mapped curves smears the
        drops differently from the map of the mean. On the analytic stand-in, with the chain
        applied to the mean, a planted 0.3 mm/N was fitted high (0.474 and 0.425 mm/N on two
        datasets, 0.421 and 0.400 with this) and the sizes the data allow missed it
        (docs/loop.md, "Coverage of the intervals").
        """
        spec = self._specimen_values(values)
        chain = self._chain(values)
        if not chain and self.trigger_N is None:
            return self.surrogate.predict(spec)
        return mapped_mean(self.surrogate.grid_mm, self.surrogate.predict_runs(spec), chain, self.trigger_N)


def _on_grid(d: np.ndarray, f: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Samples in increasing displacement (grid, recorded chain, zeroed) on the grid, NaN
    outside them: np.interp directly, as curve_on_grid would without its sort (the rows of
    :func:`mapped_mean` that take the rule itself)."""
    if d.size and d[0] > 0:
        d, f = np.concatenate([[0.0], d]), np.concatenate([[0.0], f])
    if d.size < 2 or np.any(np.diff(d) < 0):
        return curve_on_grid(d, f, grid)
    return np.interp(grid, d, f, left=np.nan, right=np.nan)


def mapped_mean(grid: np.ndarray, runs: np.ndarray, chain, trigger_N: Optional[float]) -> np.ndarray:
    """The mean over the rows of ``runs`` (n_seeds, n_grid: forces on ``grid``) of each row
    mapped through ``chain``, recorded, zeroed at ``trigger_N`` (None: not zeroed) and put back
    on the grid, NaN where a row does not reach: :func:`mapped_row` (all its samples) and
    :func:`_on_grid` for every row at once (a fit calls this for every residual).

    The refinement is a matrix and the chain's effects act elementwise. A sample that the
    recording drops (behind the running maximum of displacement) becomes a copy of the last
    one kept, a segment of zero length, so the rows keep one length. The trigger crossing is
    read off the raw forces where that is what the trigger rule's isotonic fit gives: the
    forces rise up to the first at or above the trigger, and none after it up to the peak is
    lower (no later pooling can then reach back). Rows where that fails, or that cross at the
    first sample or never, take :func:`mapped_row` itself. Rows are interpolated in one call,
    each shifted along the displacement axis clear of the others.

    The samples past the grid's end are kept for the interpolation: cut there, the last grid
    points of a stretched curve were NaN, its last bin's mean was taken over fewer points than
    the data's, and which points dropped out jumped with the chain's size.
    """
    runs = np.atleast_2d(np.asarray(runs, float))
    n_rows, n_grid = runs.shape
    if chain:
        d0, refine = refine_matrix(grid)
        k = refine.shape[1]                              # the refined start; the rest as it is
        d, f = apply_chain(d0, np.concatenate([runs[:, :k] @ refine.T, runs[:, k:]], axis=1), chain)
    else:
        d, f = grid, runs
    n_cols = f.shape[1]
    flat = np.arange(n_rows)[:, None] * n_cols           # each row's offset in the flattened arrays
    scalar = np.zeros(n_rows, bool)
    if d.ndim == 1:                                      # moved by displacement alone
        scalar[:] = bool(np.any(np.diff(d) < 0))         # (every catalogue effect keeps the order)
        d = np.broadcast_to(d, f.shape)
    elif chain:
        behind = d < np.maximum.accumulate(d, axis=1) - 1e-12
        if behind.any():
            last = np.maximum.accumulate(np.where(behind, 0, np.arange(n_cols)), axis=1) + flat
            d, f = d.ravel()[last], f.ravel()[last]
    cols = np.arange(n_cols)
    if trigger_N is None:
        scalar |= d[:, 0] != 0.0                         # mapped_row would prepend the origin
    else:
        j = np.argmax(f >= trigger_N, axis=1)            # 0 also where no force reaches it
        past = cols > j[:, None]
        fj = f.ravel()[j + flat[:, 0]]
        # every row keeps the rule's own isotonic crossing or takes mapped_row (docstring)
        upto = int(j.max()) + 1                          # the forces up to every row's crossing
        scalar |= ((j == 0) | (fj < trigger_N)
                   | ~np.all(past[:, 1:upto] | (np.diff(f[:, :upto], axis=1) >= 0), axis=1)
                   | (np.where(past & (cols <= np.argmax(f, axis=1)[:, None]), f, np.inf).min(axis=1) < fj))
        if n_cols > BIN_COUNT:
            scalar[:] = True
        i0 = np.maximum(j - 1, 0) + flat[:, 0]
        d_lo, f_lo, d_hi = d.ravel()[i0], f.ravel()[i0], d.ravel()[i0 + 1]
        df = fj - f_lo
        w = np.where(df > 0, (trigger_N - f_lo) / np.where(df > 0, df, 1.0), 1.0)
        zero = d_lo + np.clip(w, 0.0, 1.0) * (d_hi - d_lo)
        before = ~past
        before[np.arange(n_rows), j] = False             # cut before contact: the origin stands for them
        d = np.where(before, 0.0, d - zero[:, None])
        f = np.where(before, 0.0, f)
    reach = d[:, -1]                                     # rows never go back (recorded)
    span = max(float(d.max()), float(grid[-1])) - min(float(d.min()), 0.0) + 1.0
    shift = np.arange(n_rows)[:, None] * span
    out = np.interp((grid + shift).ravel(), (d + shift).ravel(), f.ravel()).reshape(n_rows, n_grid)
    out[grid > reach[:, None]] = np.nan
    for s in np.nonzero(scalar)[0]:
        out[s] = _on_grid(*mapped_row(grid, runs[s], chain, trigger_N, within_grid=False), grid)
    return out.sum(axis=0) / n_rows


def mapped_row(grid: np.ndarray, f: np.ndarray, chain, trigger_N: Optional[float],
               within_grid: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """One model curve (forces on ``grid``) as the data's are formed: mapped through the chain,
    recorded, zeroed at the trigger, as (displacement mm, force N) samples, those past the
    grid's end dropped unless ``within_grid`` is False."""
    if not chain and trigger_N is None:
        return grid, f
    d, f2 = recorded(*apply_chain(*refined_start(grid, f), chain)) if chain else (grid, f)
    if trigger_N is not None:
        d, f2 = zeroed_coarse(d, f2, trigger_N)
    if not within_grid:
        return d, f2
    keep = d <= grid[-1] + 1e-9
    return d[keep], f2[keep]


_REFINE_MATRICES: Dict[bytes, Tuple[np.ndarray, np.ndarray]] = {}


def refine_matrix(grid: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(displacements, R): ``refined_start(grid, f)`` is (displacements, the refined start
    R @ f[:k] followed by f[k:]), k = R's columns: the refinement is linear in the forces,
    so every seed's is one matrix product."""
    key = grid.tobytes()
    got = _REFINE_MATRICES.get(key)
    if got is None:
        d0 = refined_start(grid, np.zeros(grid.size))[0]
        k = min(CHAIN_REFINE_INTERVALS, grid.size - 1) + 1
        n_fine = d0.size - (grid.size - k)
        cols = [refined_start(grid, e)[1][:n_fine] for e in np.eye(grid.size)[:k]]
        got = _REFINE_MATRICES[key] = (d0, np.array(cols).T)
    return got


CHAIN_REFINE_INTERVALS = 12   # grid intervals from the origin resampled before a chain maps them
CHAIN_REFINE_FACTOR = 8       # samples per such interval


def refined_start(grid: np.ndarray, f: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The model curve from the origin (0 mm, 0 N) with its first CHAIN_REFINE_INTERVALS grid
    intervals resampled CHAIN_REFINE_FACTOR times finer (linear in the simulated displacement),
    for a measuring chain to map.

    A seating toe maps simulated displacement s to sqrt(2 d_toe s) below d_toe / 2: on the
    grid's own samples (0.084 mm apart on the mini scene) a 0.6 mm toe's quadratic start is
    three chords, the first from 0 to 0.32 mm, and the trigger zero interpolated on that
    chord lies early. The model's toe curve then sat right of the same toe applied to the
    measured samples, and the fit made up for it with a smaller toe (model packings as their
    own specimens with a 0.6 mm toe, no scatter or noise: 0.48 mm fitted with 6 centre seeds,
    0.53 mm with 3). The samples stay fewer than the binning threshold of the trigger rule.
    """
    k = min(CHAIN_REFINE_INTERVALS, grid.size - 1)
    fine = np.linspace(0.0, grid[k], k * CHAIN_REFINE_FACTOR + 1)
    f0 = np.interp(fine, np.concatenate([[0.0], grid[:k + 1]]), np.concatenate([[0.0], f[:k + 1]]))
    return np.concatenate([fine, grid[k + 1:]]), np.concatenate([f0, f[k + 1:]])


@dataclass
class Fit:
    values: Dict[str, float]
    sd: Dict[str, float]
    chi2: float
    n_params: int
    curve: np.ndarray                  # predicted force on the grid
    holdout_chi2: Optional[float] = None
    runs: Optional[List[Tuple[np.ndarray, np.ndarray]]] = None   # per-seed model curves (scalars)
    at_bound: List[str] = field(default_factory=list)            # parameters fitted to a bound


def pooled_variance(specimen_dev: np.ndarray, seed_dev: np.ndarray, floor: float) -> np.ndarray:
    """s_b^2 per bin: the pooled variance of the specimens about their mean and of the centre
    seeds about theirs (both measure the scatter between nominally equal stalks), smoothed
    over neighbouring bins and floored. Rows are deviation vectors in bins."""
    ss = (specimen_dev ** 2).sum(0) + (seed_dev ** 2).sum(0)
    s2 = ss / max(1, specimen_dev.shape[0] - 1 + seed_dev.shape[0] - 1)
    s2 = np.convolve(np.pad(s2, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    return np.maximum(s2, floor)


class Objective:
    def __init__(self, data: CurveSet, fit_idx, hold_idx, surrogate: CurveSurrogate, n_bins: int,
                 centre_runs: Optional[np.ndarray] = None):
        self.n_bins = n_bins
        y = bin_means(data.on_grid, n_bins)
        # the centre seeds as the data are compared: zeroed at first contact where the loop does
        c = bin_means(surrogate.centre_runs if centre_runs is None else centre_runs, n_bins)
        # each specimen's and centre seed's deviation from its group's mean: the scatter, and
        # what the null's replicates are drawn from (tdem.loop.gate.replicate_objectives)
        self.specimen_deviations = y - y.mean(0)
        self.seed_deviations = c - c.mean(0)
        self.dof = max(1, y.shape[0] - 1 + c.shape[0] - 1)
        self.s2_floor = (0.02 * float(np.nanmax(y.mean(0)))) ** 2
        self.n_seed = c.shape[0]
        self.fit_idx, self.hold_idx = list(fit_idx), list(hold_idx)
        self.y_fit = y[self.fit_idx].mean(0)
        if self.hold_idx:
            self.y_hold = y[self.hold_idx].mean(0)
        self._set_scatter(pooled_variance(self.specimen_deviations, self.seed_deviations, self.s2_floor))

    def _set_scatter(self, s2: np.ndarray):
        self.s2 = s2
        self.sig_fit = np.sqrt(s2 * (1.0 / len(self.fit_idx) + 1.0 / self.n_seed))
        if self.hold_idx:
            self.sig_hold = np.sqrt(s2 * (1.0 / len(self.hold_idx) + 1.0 / self.n_seed))

    def replicate(self, y_fit: np.ndarray, s2: np.ndarray) -> "Objective":
        """A copy that compares with another fit-set mean, standardised by another scatter
        s_b^2 (a bootstrap replicate's, tdem.loop.gate.replicate_objectives)."""
        o = with_fit_mean(self, y_fit)
        o._set_scatter(np.asarray(s2, float))
        return o

    def residual(self, curve, holdout=False) -> np.ndarray:
        b = bin_means(curve[None, :], self.n_bins)[0]
        if holdout:
            r = (b - self.y_hold) / self.sig_hold
        else:
            r = (b - self.y_fit) / self.sig_fit
        return np.where(np.isfinite(r), r, 10.0)


def with_fit_mean(obj: Objective, y_fit: np.ndarray) -> Objective:
    """A copy of ``obj`` that compares with another fit-set mean (bootstrap replicates)."""
    import copy

    o = copy.copy(obj)
    o.y_fit = np.asarray(y_fit, float)
    return o


START_GRID = (0.15, 0.5, 0.85)   # fit_model's default starts along each parameter, as shares of its range

FD_STEP = 1e-3   # finite-difference step of the fits' Jacobian, a fraction of each parameter's range


def _with_unit_box_jacobian(res):
    """``res`` and its forward-difference Jacobian on the unit box, with an absolute step of
    FD_STEP of the range (inward at the upper bound), for ``least_squares(fun, jac=jac)``.

    scipy's ``diff_step`` is a step *relative to |u|*: at u = 0, where a candidate such as
    frame compliance or a seating toe is absent, its step is ~1e-13 of the range, the curve
    does not change, the column is zero and the fit never leaves the bound. The null gate's
    refits start there, so their frame-compliance and toe gains were always 0.
    """
    last = {}                        # the latest residual: least_squares asks for jac(u) after fun(u)

    def fun(u):
        last.clear()
        last[u.tobytes()] = r = res(u)
        return r

    def jac(u):
        r0 = last.get(u.tobytes())
        r0 = res(u) if r0 is None else r0
        J = np.empty((r0.size, u.size))
        for i in range(u.size):
            h = FD_STEP if u[i] + FD_STEP <= 1.0 else -FD_STEP
            v = u.copy()
            v[i] += h
            J[:, i] = (res(v) - r0) / h
        return J

    return fun, jac


def fit_model(model: Model, obj: Objective, starts: Optional[Sequence[Mapping[str, float]]] = None,
              light: bool = False, fixed: Optional[Mapping[str, float]] = None) -> Fit:
    """Least-squares fit of ``model``'s parameters; ``starts`` (values) replace the default
    start grid (bootstrap refits start from the observed solution); ``light`` skips the
    held-out score and the per-seed curves; ``fixed`` holds parameters at given values
    (a profile, :func:`tdem.loop.gate.size_range`): the others are fitted."""
    fixed = dict(fixed or {})
    params = [p for p in model.params if p.name not in fixed]
    lo = np.array([p.lower for p in params])
    hi = np.array([p.upper for p in params])
    span = np.where(hi > lo, hi - lo, 1.0)

    def values(u):
        return {**fixed, **{p.name: float(lo[i] + u[i] * span[i]) for i, p in enumerate(params)}}

    def res(u):
        return obj.residual(model.predict(values(u)))

    k = len(params)
    if starts is not None:
        starts = [tuple(float(np.clip((st[p.name] - lo[i]) / span[i], 0, 1)) for i, p in enumerate(params))
                  for st in starts] or [()]
    else:
        starts = list(itertools.product(*([START_GRID] * k)))[:27] if k else [()]
        # the "absent" value of a candidate is a natural start too
        ref = tuple(float(np.clip((p.reference - lo[i]) / span[i], 0, 1)) for i, p in enumerate(params))
        starts.append(ref)
    best = None
    for s in starts:
        if k == 0:
            break
        fun, jac = _with_unit_box_jacobian(res)
        r = optimize.least_squares(fun, np.array(s, float), jac=jac, bounds=(0.0, 1.0),
                                   x_scale=1.0, max_nfev=60 if light else 200)
        if best is None or r.cost < best.cost:
            best = r
    u = best.x if k else np.zeros(0)
    rvec = res(u)
    chi2 = float(np.sum(rvec ** 2))
    sd = {}
    if k:
        J = best.jac
        dof = max(1, obj.n_bins - k)
        try:
            cov = np.linalg.pinv(J.T @ J) * max(1.0, chi2 / dof)
            for i, p in enumerate(params):
                at_bound = best.active_mask[i] != 0 or u[i] <= 1e-6 or u[i] >= 1 - 1e-6
                # at a bound the local curvature says nothing about the uncertainty
                sd[p.name] = None if at_bound else float(np.sqrt(max(cov[i, i], 0.0)) * span[i])
        except np.linalg.LinAlgError:
            sd = {p.name: None for p in params}
    vals = values(u)
    curve = model.predict(vals)
    if light:
        return Fit(vals, sd, chi2, k, curve)
    hold = float(np.sum(obj.residual(curve, holdout=True) ** 2)) if obj.hold_idx else None
    fit = Fit(vals, sd, chi2, k, curve, hold, model.predict_runs(vals))
    fit.at_bound = [p.name for i, p in enumerate(params) if u[i] <= 1e-3 or u[i] >= 1 - 1e-3]
    return fit


def cv_chi2(model: Model, data: CurveSet, sur: CurveSurrogate, n_bins: int, idx: Sequence[int],
            centre_runs: Optional[np.ndarray] = None, start: Optional[Mapping[str, float]] = None) -> float:
    """Leave-one-out chi^2: fit on all of ``idx`` but one, score the one left out, sum over all.

    One held-out specimen is a noisy judge of an effect that is small
    against the packing scatter: a packing whose own reaction to the effect
    differs from the mean reaction (where its first bonds fail, whether it
    recovers) makes the true effect look worse on it than no effect. Every
    specimen held out once averages that away.

    ``start`` (the model's fit on the fitting set) starts every fold, beside the values
    where the effects are absent, instead of the whole start grid: a fold lacks one
    specimen of the set, so its fit lies next to the set's, and the grid cost each fold
    10-28 descents instead of 2.
    """
    starts = None if start is None else [dict(start), model.reference_values()]
    total = 0.0
    for i in idx:
        obj = Objective(data, [j for j in idx if j != i], [i], sur, n_bins, centre_runs)
        total += fit_model(model, obj, starts=starts).holdout_chi2
    return float(total)


def grid_search_fit(model: Model, resid, n_per_dim: int = 17) -> Tuple[Dict[str, float], float]:
    """Global grid search then Nelder-Mead: the rupture point of a surrogate curve jumps
    between samples, so gradient steps are unreliable on summary statistics."""
    params = model.params
    lo = np.array([p.lower for p in params])
    hi = np.array([p.upper for p in params])

    def vals(u):
        u = np.clip(u, 0, 1)
        return {p.name: float(lo[i] + u[i] * (hi[i] - lo[i])) for i, p in enumerate(params)}

    def cost(u):
        return float(np.sum(resid(model.predict_runs(vals(u))) ** 2))

    axes = [np.linspace(0, 1, n_per_dim)] * len(params)
    best_u, best_c = None, math.inf
    for u in itertools.product(*axes):
        c = cost(np.array(u))
        if c < best_c:
            best_u, best_c = np.array(u), c
    r = optimize.minimize(cost, best_u, method="Nelder-Mead",
                          options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 400})
    u = np.clip(r.x, 0, 1) if r.fun < best_c else best_u
    return vals(u), min(best_c, float(r.fun))


def adequate(chi2: float, n_data: int, n_params: int, level: float = 0.01) -> bool:
    """chi^2 within its upper 1 % point (at least one degree of freedom)."""
    return bool(chi2 <= stats.chi2.ppf(1.0 - level, max(1, n_data - n_params)))
