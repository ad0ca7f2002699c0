"""The model-vs-data loop: fit, residual, trace, add, report (``tdem loop``).

Steps (docs/loop.md has the full description):

1. **Base fit.** The declared free parameters (scene keys with bounds) are
   fitted to the measured curves on the whole curve, before and after
   rupture, through a surrogate (:mod:`tdem.loop.surrogate`).
2. **Residual.** Measured minus simulated force against displacement, per
   specimen and on the mean curve, and its scalar parts (rupture force,
   deformation at rupture, initial stiffness, post-peak drop) with their
   uncertainty from specimen scatter and packing seeds.
3. **Trace.** Every candidate of the catalogue (:mod:`tdem.loop.catalogue`)
   is fitted together with the base parameters and scored.
4. **Add.** The best candidate that improves significantly is added and
   reported; if none does, nothing is added.

Statistics. The curve is compared on ``n_bins`` displacement bins (bin means
of force). For bin b the residual of the fitting set's mean curve is
standardised by sigma_b^2 = s_b^2 (1 / n_fit + 1 / n_seeds), where s_b^2 is
the pooled variance of the specimens about their mean and of the model's
packing seeds about theirs (the scatter between nominally equal specimens,
which both measure), smoothed over neighbouring bins and floored at 2 % of
the largest mean force. chi^2 = sum of squared standardised residuals. A
candidate with k extra parameters is scored by AIC = chi^2 + 2 (k_base + k).
Its improvement is significant when the likelihood-ratio p-value
P(chi^2_k > chi^2_base - chi^2_cand) is below alpha / (number of candidates)
(Bonferroni), its AIC is lower than the base model's, and its
leave-one-out cross-validated chi^2 (every specimen, held-out ones included,
left out of the fit once and scored; needs three specimens) is lower than
the base model's; with cross-validation off, the held-out specimens' chi^2
must drop instead. Among significant candidates the lowest AIC wins;
candidates within 2 AIC units of it count as equally supported and the
cross-validated (or held-out) chi^2 decides between them. The final fits
use the fitting specimens only, so the held-out errors are out of sample
for the parameters (not for the choice of effect).
"""
from __future__ import annotations

import itertools
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from scipy import optimize, stats

from tdem.errors import DataError
from tdem.loop import catalogue as cat
from tdem.loop.config import CACHE_FOLDER, LoopConfig, default_cache_dir  # noqa: F401  (re-exported)
from tdem.loop.effects import apply_chain, estimate_noise_sd
from tdem.loop.simcache import SimCache
from tdem.loop.surrogate import CurveSurrogate, build_surrogate, curve_on_grid, design_overrides
from tdem.measure.curve import (RUPTURE_DROP_FRACTION, TRIGGER_FRACTION, bin_curve, find_rupture,
                                initial_stiffness, nrmse, first_contact, post_peak_drop, zero_at_contact)


# --------------------------------------------------------------------------- configuration

CENTRE_MOVED = "base parameter (surrogate centre differs from the scene's value)"
AIC_TIE = 2.0   # AIC units within which candidates count as equally supported




def parse_free(text: str) -> cat.FreeParam:
    """``KEY=LO:HI`` or ``KEY=LO:MID:HI`` (plain numbers, SI / scene units of the key)."""
    key, sep, rng = text.partition("=")
    parts = rng.split(":")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if not sep or not key.strip() or len(vals) not in (2, 3) or not vals[0] < vals[-1]:
        raise DataError(f"--free {text!r}: expected KEY=LO:HI or KEY=LO:MID:HI with plain numbers, "
                        f"LO < HI, e.g. bond.normal_stiffness_per_area=3e7:7e7")
    return cat.FreeParam(key.strip(), "scene", vals[0], vals[-1], math.nan, tuple(vals), "base")


def _scene_value(scene_doc: dict, key: str):
    from tdem.scene.load import document_value

    return document_value(scene_doc, key)


def resolve_free(scene_path, free: Sequence[cat.FreeParam], base_overrides=()) -> List[cat.FreeParam]:
    """Give each base parameter its reference (the scene's value, or the bounds' middle) and levels."""
    import tomllib
    from tdem.scene.load import apply_overrides

    doc = apply_overrides(tomllib.loads(Path(scene_path).read_text()), list(base_overrides), str(scene_path))
    out = []
    for p in free:
        raw = _scene_value(doc, p.name)
        ref = None
        if isinstance(raw, (int, float)) and not isinstance(raw, bool):
            ref = float(raw)
        elif isinstance(raw, str):
            try:
                ref = float(raw.split()[0])
            except ValueError:
                ref = None
        if raw is None:
            raise DataError(f"--free {p.name}: {scene_path} has no key '{p.name}' to fit "
                            f"(write it in the scene first)")
        lo, hi = p.lower, p.upper
        moved = False
        if len(p.levels) == 3 and ref != p.levels[1]:
            ref, moved = p.levels[1], True
        elif ref is None or not lo <= ref <= hi:
            ref, moved = 0.5 * (lo + hi), True
        levels = tuple(v for v in (lo, hi) if v != ref)
        unit = raw.split(None, 1)[1] if isinstance(raw, str) and len(raw.split()) > 1 else "scene unit"
        out.append(cat.FreeParam(p.name, unit, lo, hi, ref, levels, CENTRE_MOVED if moved else "base parameter"))
    return out


DEFAULT_FREE = ("bond.normal_stiffness_per_area", "bond.shear_stiffness_per_area",
                "bond.contact_radius_factor")


def default_free_keys(scene_doc: dict) -> tuple:
    """The keys of the scene's ``[calibration] free`` if it has one (the loader checked them);
    else DEFAULT_FREE, with the bonding range as the scene gives it: a scene that sets
    bond.target_bonds_per_particle (the range then follows from the count) frees that."""
    listed = scene_doc.get("calibration", {}).get("free")
    if listed:
        return tuple(listed)
    bond = scene_doc.get("bond", {})
    if "target_bonds_per_particle" in bond and "contact_radius_factor" not in bond:
        return tuple("bond.target_bonds_per_particle" if k == "bond.contact_radius_factor" else k
                     for k in DEFAULT_FREE)
    return DEFAULT_FREE


def scene_calibration_free(scene_path) -> tuple:
    """The scene's ``[calibration] free`` keys, () when it has none."""
    import tomllib

    return tuple(tomllib.loads(Path(scene_path).read_text()).get("calibration", {}).get("free", ()))


def default_free(scene_path, keys: Optional[Sequence[str]] = None, base_overrides=()) -> List[cat.FreeParam]:
    """Base parameters to fit when none are declared: the bond stiffnesses and the bonding
    range (or ``keys``), each about the scene's value.

    Ranges: a stiffness from 0.75 x to 1.33 x its value (a third either way on a log
    scale); the bonding range r (contact_radius_factor, spheres bond within r x their radii)
    from a gap half as wide to twice as wide, 1 + (r - 1) / 2 to 1 + 2 (r - 1); any other key
    0.8 x to 1.25 x. The scene's value is the surrogate centre.
    """
    import tomllib
    from tdem.scene.load import apply_overrides

    doc = apply_overrides(tomllib.loads(Path(scene_path).read_text()), list(base_overrides), str(scene_path))
    out = []
    for key in (keys if keys is not None else default_free_keys(doc)):
        raw = _scene_value(doc, key)
        try:
            ref = float(raw.split()[0]) if isinstance(raw, str) else float(raw)
        except (TypeError, ValueError, AttributeError):
            raise DataError(f"{scene_path}: no numeric value for '{key}' to fit by default; give "
                            f"--free KEY=LO:HI for the parameters to fit") from None
        if isinstance(raw, bool) or not ref > 0:
            raise DataError(f"{scene_path}: '{key}' = {raw!r} cannot be fitted by default (needs a "
                            f"positive number); give --free {key}=LO:HI")
        if key.endswith("contact_radius_factor") and ref > 1:
            lo, hi = 1 + 0.5 * (ref - 1), 1 + 2 * (ref - 1)
        elif "stiffness" in key:
            lo, hi = 0.75 * ref, ref / 0.75
        else:
            lo, hi = 0.8 * ref, 1.25 * ref
        out.append(cat.FreeParam(key, "scene", lo, hi, math.nan, (lo, ref, hi), "base"))
    return out


def _override_value(p: cat.FreeParam, v: float) -> str:
    return repr(float(v)) if p.unit in ("scene unit", "-", "scene") else f"{float(v)!r} {p.unit}"


# --------------------------------------------------------------------------- data on a grid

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


def _zeroed_coarse(d: np.ndarray, f: np.ndarray, trigger_N: float) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`contact_zeroed` for a model curve on the loop's grid (fewer samples than bins,
    so binning leaves it as it is): the same rule, without the checks, as fits call it for
    every residual."""
    if d.size and d[0] > 0 and f[0] >= trigger_N:
        d, f = np.concatenate([[0.0], d]), np.concatenate([[0.0], f])
    if d.size > 200:
        return contact_zeroed(d, f, trigger_N)
    top = int(np.argmax(f))
    below = np.nonzero(f[: top + 1] < trigger_N)[0]
    if below.size == 0:
        return d - d[0], f
    j = int(below[-1])
    if j + 1 >= d.size:
        return d[j:] - d[j], f[j:]
    df = f[j + 1] - f[j]
    w = (trigger_N - f[j]) / df if df > 0 else 1.0
    zero = d[j] + min(max(w, 0.0), 1.0) * (d[j + 1] - d[j])
    return d[j + 1:] - zero, f[j + 1:]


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


def _mean_sd(xs) -> Tuple[Optional[float], Optional[float]]:
    xs = [x for x in xs if x is not None]
    if not xs:
        return None, None
    return float(np.mean(xs)), (float(np.std(xs, ddof=1)) if len(xs) > 1 else None)


# --------------------------------------------------------------------------- the model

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

    def _mapped(self, f: np.ndarray, chain) -> Tuple[np.ndarray, np.ndarray]:
        grid = self.surrogate.grid_mm
        if not chain and self.trigger_N is None:
            return grid, f
        d, f2 = recorded(*apply_chain(grid, f, chain)) if chain else (grid, f)
        if self.trigger_N is not None:
            d, f2 = _zeroed_coarse(d, f2, self.trigger_N)
        keep = d <= grid[-1] + 1e-9
        return d[keep], f2[keep]

    def predict_samples(self, values: Mapping[str, float]) -> Tuple[np.ndarray, np.ndarray]:
        """The mean model curve as (displacement mm, force N) samples within the grid's range:
        the grid, or with a measuring-chain candidate the grid samples mapped through the chain."""
        return self._mapped(self.surrogate.predict(self._specimen_values(values)), self._chain(values))

    def predict_runs(self, values: Mapping[str, float]) -> List[Tuple[np.ndarray, np.ndarray]]:
        """One model curve per packing seed, as samples (see :meth:`predict_samples`).

        The model's scalars (rupture force and deformation, ...) are the
        means of these curves' scalars, as the measured ones are the means
        of the specimens' scalars: a mean curve smears the seeds' peaks, and
        whether it shows the rupture fall, and where, can jump with a small change
        of a parameter. The chain maps the samples themselves: interpolating
        them back onto the grid would cut a peak between two grid points.
        """
        chain = self._chain(values)
        return [self._mapped(f, chain) for f in self.surrogate.predict_runs(self._specimen_values(values))]

    def predict(self, values: Mapping[str, float]) -> np.ndarray:
        """Force of the mean model curve on the grid (what the fit compares)."""
        d, f = self.predict_samples(values)
        if d is self.surrogate.grid_mm:
            return f
        # samples in increasing displacement (grid, recorded chain, zeroed): interpolate
        # directly, as curve_on_grid would, without its sort (this runs for every residual)
        if d.size and d[0] > 0:
            d, f = np.concatenate([[0.0], d]), np.concatenate([[0.0], f])
        if d.size < 2 or np.any(np.diff(d) < 0):
            return curve_on_grid(d, f, self.surrogate.grid_mm)
        return np.interp(self.surrogate.grid_mm, d, f, left=np.nan, right=np.nan)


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


class Objective:
    def __init__(self, data: CurveSet, fit_idx, hold_idx, surrogate: CurveSurrogate, n_bins: int,
                 centre_runs: Optional[np.ndarray] = None):
        self.n_bins = n_bins
        y = bin_means(data.on_grid, n_bins)
        # the centre seeds as the data are compared: zeroed at first contact where the loop does
        c = bin_means(surrogate.centre_runs if centre_runs is None else centre_runs, n_bins)
        self.deviations = np.concatenate([y - y.mean(0), c - c.mean(0)])   # for the null bootstrap
        self.dof = max(1, y.shape[0] - 1 + c.shape[0] - 1)
        n_spec, n_seed = y.shape[0], c.shape[0]
        ss = ((y - y.mean(0)) ** 2).sum(0) + ((c - c.mean(0)) ** 2).sum(0)
        dof = max(1, n_spec - 1 + n_seed - 1)
        s2 = ss / dof
        s2 = np.convolve(np.pad(s2, 1, mode="edge"), np.ones(3) / 3, mode="valid")
        floor = (0.02 * float(np.nanmax(y.mean(0)))) ** 2
        self.s2 = np.maximum(s2, floor)
        self.n_seed = n_seed
        self.fit_idx, self.hold_idx = list(fit_idx), list(hold_idx)
        self.y_fit = y[self.fit_idx].mean(0)
        self.sig_fit = np.sqrt(self.s2 * (1.0 / len(self.fit_idx) + 1.0 / n_seed))
        if self.hold_idx:
            self.y_hold = y[self.hold_idx].mean(0)
            self.sig_hold = np.sqrt(self.s2 * (1.0 / len(self.hold_idx) + 1.0 / n_seed))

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


def fit_model(model: Model, obj: Objective, starts: Optional[Sequence[Mapping[str, float]]] = None,
              light: bool = False) -> Fit:
    """Least-squares fit of ``model``'s parameters; ``starts`` (values) replace the default
    start grid (bootstrap refits start from the observed solution); ``light`` skips the
    held-out score and the per-seed curves."""
    params = model.params
    lo = np.array([p.lower for p in params])
    hi = np.array([p.upper for p in params])
    span = np.where(hi > lo, hi - lo, 1.0)

    def values(u):
        return {p.name: float(lo[i] + u[i] * span[i]) for i, p in enumerate(params)}

    def res(u):
        return obj.residual(model.predict(values(u)))

    k = len(params)
    if starts is not None:
        starts = [tuple(float(np.clip((st[p.name] - lo[i]) / span[i], 0, 1)) for i, p in enumerate(params))
                  for st in starts] or [()]
    else:
        starts = list(itertools.product(*([(0.15, 0.5, 0.85)] * k)))[:27] if k else [()]
        # the "absent" value of a candidate is a natural start too
        ref = tuple(float(np.clip((p.reference - lo[i]) / span[i], 0, 1)) for i, p in enumerate(params))
        starts.append(ref)
    best = None
    for s in starts:
        if k == 0:
            break
        r = optimize.least_squares(res, np.array(s, float), bounds=(0.0, 1.0), diff_step=1e-3,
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
            centre_runs: Optional[np.ndarray] = None) -> float:
    """Leave-one-out chi^2: fit on all of ``idx`` but one, score the one left out, sum over all.

    One held-out specimen is a noisy judge of an effect that is small
    against the packing scatter: a packing whose own reaction to the effect
    differs from the mean reaction (where its first bonds fail, whether it
    recovers) makes the true effect look worse on it than no effect. Every
    specimen held out once averages that away.
    """
    total = 0.0
    for i in idx:
        obj = Objective(data, [j for j in idx if j != i], [i], sur, n_bins, centre_runs)
        total += fit_model(model, obj).holdout_chi2
    return float(total)


# --------------------------------------------------------------------------- the null, by simulation

def replicate_means(obj: Objective, curve: np.ndarray, n_rep: int, rng: np.random.Generator) -> np.ndarray:
    """Fit-set means the loop would see if ``curve`` were the truth (parametric bootstrap).

    A replicate's fit-set mean differs from the model's surrogate mean by the
    specimens' scatter over n_fit specimens *and* the error of the model's
    own mean over n_seed centre packings: both share the scatter between
    nominally equal stalks, estimated from the pooled deviations of the
    specimens about their mean and of the centre seeds about theirs. A
    replicate is ``curve`` (in bins) plus sqrt(1/n_fit + 1/n_seed) x a
    Gaussian draw with the pooled covariance (random combinations of the
    pooled deviation vectors), so it keeps the deviations' correlation
    along the curve. The model-mean term is why the gate sees an error that
    every leave-one-out fold shares.
    """
    b = bin_means(np.asarray(curve, float)[None, :], obj.n_bins)[0]
    dev = np.nan_to_num(obj.deviations)
    scale = math.sqrt(1.0 / len(obj.fit_idx) + 1.0 / obj.n_seed) / math.sqrt(obj.dof)
    z = rng.standard_normal((n_rep, dev.shape[0]))
    return b[None, :] + scale * (z @ dev)


def null_improvements(obj: Objective, truth: Model, truth_fit: Fit, alternatives: Sequence[Model],
                      n_rep: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """Under ``truth`` (fitted as ``truth_fit``): its refitted chi2 and each alternative's
    chi2 improvement over it, for ``n_rep`` replicates: arrays (n_rep,), (n_rep, n_alt)."""
    ys = replicate_means(obj, truth_fit.curve, n_rep, rng)
    chi_t = np.empty(n_rep)
    gains = np.empty((n_rep, len(alternatives)))
    for r in range(n_rep):
        o = with_fit_mean(obj, ys[r])
        ft = fit_model(truth, o, starts=[truth_fit.values], light=True)
        chi_t[r] = ft.chi2
        for j, alt in enumerate(alternatives):
            absent = {p.name: p.reference for c in alt.candidates for p in c.params
                      if p.name not in ft.values}
            fa = fit_model(alt, o, starts=[{**ft.values, **absent}], light=True)
            gains[r, j] = ft.chi2 - fa.chi2
    return chi_t, gains


def bootstrap_parameters(obj: Objective, model: Model, fit: Fit, n_rep: int, rng: np.random.Generator,
                         level: float = 0.95) -> Dict[str, dict]:
    """Sd and basic-bootstrap interval of each fitted parameter, replicates under ``fit``.

    The curvature sd of a least-squares fit sees only the specimens'
    scatter in the bins it fits; the replicates carry the model-mean error
    and the correlation along the curve too. Interval: [2 x est - q_hi,
    2 x est - q_lo] of the refitted values (corrects a bias the replicates
    show), clipped to the bounds.
    """
    ys = replicate_means(obj, fit.curve, n_rep, rng)
    vals = {p.name: [] for p in model.params}
    for r in range(n_rep):
        f = fit_model(model, with_fit_mean(obj, ys[r]), starts=[fit.values], light=True)
        for k, v in f.values.items():
            vals[k].append(v)
    out = {}
    a = 0.5 * (1.0 - level)
    for p in model.params:
        v = np.array(vals[p.name])
        est = fit.values[p.name]
        lo, hi = np.quantile(v, [a, 1.0 - a])
        out[p.name] = {"sd": float(v.std(ddof=1)), "bias": float(v.mean() - est),
                       "interval": [float(max(p.lower, 2 * est - hi)), float(min(p.upper, 2 * est - lo))],
                       "level": level, "replicates": int(n_rep)}
    return out


# --------------------------------------------------------------------------- errors and residuals

def mean_scalars(runs: Sequence[Tuple[np.ndarray, np.ndarray]],
                 drop_fraction: float = RUPTURE_DROP_FRACTION) -> Dict[str, Optional[float]]:
    """Scalars of several curves (packing seeds), averaged as the measured specimens' are."""
    each = [scalars(d, f, drop_fraction) for d, f in runs]
    out = {q: _mean_sd([x[q] for x in each])[0] for q in SCALARS}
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
        m, sd_m = _mean_sd([measured_scalars[i][q] for i in idx])
        s, sd_s = _mean_sd([x[q] for x in seed_scalars])
        if m is None or ps[q] is None:
            out[q] = None
            continue
        n_m = len([1 for i in idx if measured_scalars[i][q] is not None])
        n_s = len([1 for x in seed_scalars if x[q] is not None])
        var = (sd_m or 0.0) ** 2 / max(n_m, 1) + (sd_s or 0.0) ** 2 / max(n_s, 1)
        out[q] = {"measured": m, "measured_sd": sd_m, "simulated": ps[q], "seed_sd": sd_s,
                  "residual": m - ps[q], "uncertainty": math.sqrt(var)}
    return out


# --------------------------------------------------------------------------- the loop

@dataclass
class LoopResult:
    report: dict
    data: CurveSet
    grid_mm: np.ndarray
    base_fit: Fit
    final_fit: Optional[Fit]
    winner: Optional[cat.Candidate]
    fit_idx: List[int]
    hold_idx: List[int]
    verify: Dict[str, list] = field(default_factory=dict)
    surrogate: Optional[CurveSurrogate] = None
    surrogate_sd: Optional[np.ndarray] = None      # packing-seed sd of the model curve (N)
    objective: Optional[Objective] = None
    trigger_N: Optional[float] = None
    rupture_drop_fraction: float = RUPTURE_DROP_FRACTION   # the scene's, for measured and model curves


def loop_scene(scene_path, base_overrides) -> Tuple[float, cat.SceneGeometry, float]:
    """Stop displacement (mm), geometry and rupture drop fraction of the scene the loop simulates.

    The drop fraction is the scene's ``output.rupture_drop_fraction``: the
    loop finds the rupture of measured and simulated curves by the rule
    that sets the rupture in the simulations' summary.json.
    """
    from tdem.scene import load_scene

    scene = load_scene(scene_path, list(base_overrides))
    geo = cat.scene_geometry(scene)
    w = scene.walls[geo.loading_wall]
    if w.stop_displacement_m is None:
        raise DataError(f"{scene_path}: the loading wall has no stop_displacement; the loop needs "
                        f"curves of known length (set walls.{geo.loading_wall}.stop_displacement)")
    return 1e3 * w.stop_displacement_m, geo, scene.output.rupture_drop_fraction


def loading_stop_mm(scene_path, base_overrides):
    stop_mm, geo, _ = loop_scene(scene_path, base_overrides)
    return stop_mm, geo


def select_candidates(cfg: LoopConfig, geo, rupture_displacement_mm: float,
                      rupture_force_N: float) -> List[cat.Candidate]:
    """The candidates to score, with design levels from ``cfg.levels`` applied."""
    full = cat.build_catalogue(geo, rupture_displacement_mm, rupture_force_N)
    names_c = cfg.candidates if cfg.candidates is not None else [
        c for c, v in full.items() if v.kind != cat.KIND_NOISE]
    unknown = [c for c in names_c if c not in full]
    if unknown:
        raise DataError(f"unknown effect(s) {', '.join(unknown)}; tdem loop --list-effects lists them")
    cands = []
    for c in names_c:
        cand = full[c]
        if cand.kind == cat.KIND_NOISE:
            continue
        if cand.kind == cat.KIND_SPECIMEN:
            ps = tuple(p.with_levels(cfg.levels[p.name]) if p.name in cfg.levels else p for p in cand.params)
            cand = cat.Candidate(cand.name, cand.kind, cand.summary, cand.signature, ps,
                                 cand.chain, cand.overrides)
        cands.append(cand)
    return cands


def design(cfg: LoopConfig, cands: Sequence[cat.Candidate]):
    """Base parameters, surrogate rows and the override set of every design run."""
    base = resolve_free(cfg.scene_path, cfg.free, cfg.base_overrides)
    # every run sits at the centre of the base parameters that the scene does not hold already
    common = list(cfg.base_overrides) + [f"{p.name}={_override_value(p, p.reference)}"
                                         for p in base if p.description == CENTRE_MOVED]
    rows = [(p.name, p.reference, p.levels, (lambda v, p=p: [f"{p.name}={_override_value(p, v)}"]))
            for p in base]
    for c in cands:
        if c.kind == cat.KIND_SPECIMEN:
            for p in c.params:
                rows.append((p.name, p.reference, p.levels,
                             (lambda v, c=c, p=p: c.scene_overrides({**{q.name: q.reference for q in c.params},
                                                                    p.name: v}))))
    return base, rows, design_overrides(common, cfg.seeds, rows, cfg.level_seeds)


def design_runs(cfg: LoopConfig) -> List[List[str]]:
    """Override sets the loop will simulate for ``cfg`` (to warm a cache in one parallel batch)."""
    _, geo = loading_stop_mm(cfg.scene_path, cfg.base_overrides)
    return design(cfg, select_candidates(cfg, geo, 1.0, 1.0))[2]


def simulate_design(cfg: LoopConfig, geo, grid, rupture_displacement_mm: float, rupture_force_N: float, log):
    """Pick the candidates, run (or load) the surrogate's design simulations and build the surrogate."""
    cands = select_candidates(cfg, geo, rupture_displacement_mm, rupture_force_N)
    base, rows, sets = design(cfg, cands)
    cache = SimCache(cfg.cache_dir or default_cache_dir(), workers=cfg.workers, log=log)
    log(f"surrogate: {len(sets)} design runs ({len(cfg.seeds)} seeds at the centre)")
    t_sim = time.perf_counter()
    sims = cache.simulate(cfg.scene_path, sets)
    sim_seconds = time.perf_counter() - t_sim
    sur = build_surrogate(grid, [(s.displacement_mm, s.force_N) for s in sims], len(cfg.seeds), rows,
                          cfg.level_seeds)
    return cands, base, cache, sur, sim_seconds, len(sets)


STROKE_SHARE = 0.84   # share of the model's stroke compared (room for chain effects that shorten it)


def _fall_displacement(d, f, rupture, drop_fraction: float) -> float:
    """Where the force first lies ``drop_fraction`` x the peak below the rupture peak."""
    after = np.nonzero(f[rupture.index:] <= (1.0 - drop_fraction) * rupture.force_N)[0]
    return float(d[rupture.index + after[0]]) if after.size else float(d[-1])


def _check_rupture_in_range(curves, meas_sc, d_end_mm: float, stop_mm: float, cfg: LoopConfig, geo,
                            drop_fraction: float) -> None:
    """Refuse a comparison window that the model's stroke cuts before a measured rupture.

    Without the rupture in the window the fit sees only the loading branch,
    where a stiffer specimen behind a softer machine looks the same as the
    reverse: stiffness and frame compliance (or toe) trade off and neither
    is recovered. A rupture is in the window when the peak *and* the fall
    that makes it a rupture (``drop_fraction`` x the peak) lie inside it. A
    rule on the peak alone (say, peak below 90 % of the window) refuses a
    late peak whose fall the window holds and accepts a peak whose fall it
    cuts. The fix is a longer stroke, so say which.
    """
    if d_end_mm < STROKE_SHARE * stop_mm - 1e-9:
        return   # the measured curves end first: their own ruptures lie inside them
    worst = None
    for (d, f), sc in zip(curves, meas_sc):
        if not sc["rupture_found"]:
            continue
        d, f = bin_curve(d, f)     # as scalars() found the rupture
        r = find_rupture(d, f, drop_fraction=drop_fraction)
        d_fall = _fall_displacement(d, f, r, drop_fraction)
        if d_fall > d_end_mm + 1e-9 and (worst is None or d_fall > worst[1]):
            worst = (r.displacement_mm, d_fall)
    if worst is not None:
        need = math.ceil(2.0 * worst[1] / STROKE_SHARE) / 2.0
        raise DataError(
            f"{cfg.scene_path}: a measured rupture at {worst[0]:.3g} mm falls by "
            f"{100 * drop_fraction:.0f} % only at {worst[1]:.3g} mm, but the model's stroke "
            f"(walls.{geo.loading_wall}.stop_displacement = {stop_mm:.3g} mm) lets the loop compare only up "
            f"to {d_end_mm:.3g} mm; set walls.{geo.loading_wall}.stop_displacement to at least {need:g} mm "
            f"(--set) so the fit sees the rupture")


def run_loop(cfg: LoopConfig, specimens, log=print) -> LoopResult:
    """The whole loop on measured curves (``specimens``: objects with name, displacement_mm, force_N)."""
    t0 = time.perf_counter()
    if len(specimens) < 2:
        raise DataError(f"the loop needs at least two measured specimens, got {len(specimens)}")
    if cfg.holdout < 0 or len(specimens) - cfg.holdout < 2:
        raise DataError(f"--holdout {cfg.holdout} leaves fewer than two of {len(specimens)} "
                        f"specimens for fitting")
    stop_mm, geo, drop = loop_scene(cfg.scene_path, cfg.base_overrides)
    names = [s.name for s in specimens]
    curves = [(np.asarray(s.displacement_mm, float), np.asarray(s.force_N, float)) for s in specimens]
    # Measured diameters are used, not fitted: each curve goes to the model's diameter by
    # geometric similarity (displacement and force x D_model / D, equal length), and the
    # diameter_scaling candidate is not tried.
    given = [getattr(s, "geometry", None) or {} for s in specimens]
    measured_diameter = all("diameter_mm" in g for g in given)
    if any("diameter_mm" in g for g in given) and not measured_diameter:
        missing = [nm for nm, g in zip(names, given) if "diameter_mm" not in g]
        raise DataError(f"measured diameters given for some specimens but not for "
                        f"{', '.join(missing)}; give every specimen's diameter or none")
    if measured_diameter:
        ratio = [geo.diameter_mm / g["diameter_mm"] for g in given]
        curves = [(d * r, f * r) for (d, f), r in zip(curves, ratio)]
        log("measured diameters used: " + ", ".join(f"{nm} {g['diameter_mm']:.4g} mm"
                                                    for nm, g in zip(names, given))
            + f"; curves scaled to the model's {geo.diameter_mm:.4g} mm")
    # One zero for model and measurement: every curve, measured or simulated, counts
    # displacement from the same trigger force (2 % of the mean measured peak unless given).
    f_t = cfg.trigger_N if cfg.trigger_N is not None else TRIGGER_FRACTION * float(
        np.mean([bin_curve(d, f)[1].max() for d, f in curves]))
    zeros = [contact_zeroed(d, f, f_t, zero_only=True) for d, f in curves]
    curves = [contact_zeroed(d, f, f_t) for d, f in curves]
    for nm, (d, f) in zip(names, curves):
        if d.size < 3:
            raise DataError(f"specimen '{nm}': fewer than three rows above the trigger force "
                            f"{f_t:.4g} N; is it a compression curve?")
    meas_sc = [scalars(d, f, drop) for d, f in curves]
    if not any(s["rupture_found"] for s in meas_sc):
        raise DataError(f"no measured specimen shows a rupture (a fall of {100 * drop:g} % after a peak, "
                        f"the scene's output.rupture_drop_fraction = {drop:g}); the loop needs curves "
                        f"that go past rupture")
    d_end = min(min(float(d.max()) for d, _ in curves), STROKE_SHARE * stop_mm)
    _check_rupture_in_range(curves, meas_sc, d_end, stop_mm, cfg, geo, drop)
    grid = np.linspace(d_end / cfg.n_grid, d_end, cfg.n_grid)
    data = CurveSet(names, curves, grid, np.array([cell_means(d, f, grid) for d, f in curves]))
    n = len(specimens)
    fit_idx, hold_idx = list(range(n - cfg.holdout)), list(range(n - cfg.holdout, n))

    f_r = float(np.mean([s["rupture_force_N"] for s in meas_sc if s["rupture_force_N"] is not None]))
    d_r = float(np.mean([s["rupture_displacement_mm"] for s in meas_sc
                         if s["rupture_displacement_mm"] is not None]))
    cands, base, cache, sur, sim_seconds, n_design_runs = simulate_design(cfg, geo, grid, d_r, f_r, log)
    if measured_diameter:
        cands = [c for c in cands if c.name != "diameter_scaling"]
    zeroed_centre = np.array([curve_on_grid(*contact_zeroed(grid, c, f_t), grid) for c in sur.centre_runs])
    obj = Objective(data, fit_idx, hold_idx, sur, cfg.n_bins, zeroed_centre)
    base_model = Model(sur, base, trigger_N=f_t)
    base_fit = fit_model(base_model, obj)
    k_base = len(base)
    aic_base = base_fit.chi2 + 2 * k_base
    log(f"base fit: chi2 = {base_fit.chi2:.2f} on {cfg.n_bins} bins, "
        + ", ".join(f"{k} = {v:.4g}" for k, v in base_fit.values.items()))
    n_fit = len(fit_idx)
    log(f"model mean from {sur.n_seeds} centre packings, data mean from {n_fit} specimens: the model "
        f"mean's error is {math.sqrt(n_fit / sur.n_seeds):.2f} x the data mean's"
        + ("" if sur.n_seeds >= n_fit else f" (give at least {n_fit} --seeds to know it better)"))
    stuck = list(base_fit.at_bound)
    for name in stuck:
        log(f"base parameter {name} is at a bound of its range: widen --free {name}=LO:HI; "
            f"no effect is attributed until it is inside")

    rng = np.random.default_rng(cfg.null_seed)
    models = {c.name: Model(sur, base, c, trigger_N=f_t) for c in cands}
    fits: Dict[str, Fit] = {c.name: fit_model(models[c.name], obj) for c in cands}
    # The gate, calibrated on the null: the best candidate's chi2 improvement against the
    # largest improvement any candidate finds on replicates of the fitted base model (with the
    # model mean's own error in them). This counts every candidate tried (no Bonferroni) and
    # the error that all folds share.
    null_chi, null_gains = null_improvements(obj, base_model, base_fit, [models[c.name] for c in cands],
                                             cfg.null_replicates, rng)
    null_max = null_gains.max(axis=1) if cands else np.zeros(cfg.null_replicates)
    threshold = float(np.quantile(null_max, 1.0 - cfg.alpha)) if cands else math.inf
    p_structured = float((1 + np.sum(null_chi >= base_fit.chi2)) / (1 + null_chi.size))
    log(f"null gate: {cfg.null_replicates} replicates of the fitted base model; a candidate must improve "
        f"chi2 by more than {threshold:.2f} (the {100 * (1 - cfg.alpha):.0f} % point of the best "
        f"improvement on the null); base residual structure p = {p_structured:.3g}")

    results = []
    every = list(range(n))
    use_cv = cfg.cross_validate and n >= 3
    cv_base = None
    for j, c in enumerate(cands):
        fit = fits[c.name]
        k = len(c.params)
        gain = base_fit.chi2 - fit.chi2
        p = float(stats.chi2.sf(max(gain, 0.0), k))
        p_null = float((1 + np.sum(null_max >= gain)) / (1 + null_max.size))
        aic = fit.chi2 + 2 * (k_base + k)
        cv = None
        passes = gain > threshold and aic < aic_base
        if use_cv:
            # only where the other tests pass: each costs n fits
            if passes:
                if cv_base is None:
                    cv_base = cv_chi2(base_model, data, sur, cfg.n_bins, every, zeroed_centre)
                cv = cv_chi2(models[c.name], data, sur, cfg.n_bins, every, zeroed_centre)
            hold_ok = cv is not None and cv < cv_base
            hold_why = "cross-validated chi2 not lower"
        else:
            hold_ok = fit.holdout_chi2 is None or fit.holdout_chi2 < base_fit.holdout_chi2
            hold_why = "held-out chi2 not lower"
        sig = passes and hold_ok
        why = ("significant" if sig else
               "improvement within the null" if gain <= threshold else
               "AIC not lower" if aic >= aic_base else hold_why)
        results.append({
            "name": c.name, "kind": c.kind, "n_params": k,
            "parameters": {q.name: {"value": fit.values[q.name], "sd": fit.sd.get(q.name),
                                    "unit": q.unit, "absent_at": q.reference,
                                    "bounds": [q.lower, q.upper]} for q in c.params},
            "base_parameters": {q.name: fit.values[q.name] for q in base},
            "chi2": fit.chi2, "delta_chi2": gain, "aic": aic, "delta_aic": aic_base - aic,
            "lr_p_value": p, "null_p_value": p_null, "holdout_chi2": fit.holdout_chi2, "cv_chi2": cv,
            "at_bound": list(fit.at_bound),
            "significant": bool(sig), "verdict": why,
            "adequate": _adequate(fit.chi2, cfg.n_bins, k_base + k)})
        log(f"  {c.name:<20} chi2 {fit.chi2:8.2f}  gain {gain:+8.2f}  null p {p_null:.2g}"
            + ("" if fit.holdout_chi2 is None else f"  held-out chi2 {fit.holdout_chi2:.2f}")
            + ("" if cv is None else f"  cross-validated chi2 {cv:.2f} (base {cv_base:.2f})")
            + f"  {why}")
    sig = [r for r in results if r["significant"]]
    winner, tied, withheld = None, [], None
    if sig:
        best = min(sig, key=lambda r: r["aic"])
        # Candidates within 2 AIC units have comparable support (Burnham & Anderson); among
        # those the held-out specimens decide (cross-validated where it ran), and the report
        # names the others.
        tied = [r for r in sig if r["aic"] - best["aic"] < AIC_TIE]
        judge = "cv_chi2" if use_cv else "holdout_chi2"
        if len(tied) > 1 and all(r[judge] is not None for r in tied):
            best = min(tied, key=lambda r: r[judge])
        winner = next(c for c in cands if c.name == best["name"])
        tied = [r["name"] for r in tied if r["name"] != best["name"]]
        # A base fit pinned to a bound is what a missing effect does (a toe softens it); the
        # effect explains it when its refit brings the base parameters inside their range.
        # If the refit is pinned too, the effect may stand in for the missing range instead.
        base_stuck = [q for q in fits[winner.name].at_bound if any(q == b.name for b in base)]
        if base_stuck:
            withheld = (f"{winner.name} passes the gate, but with it base parameter(s) "
                        f"{', '.join(base_stuck)} still sit at a bound of their range: the effect may "
                        f"stand in for the missing range; widen --free and run again")
            log(f"not added: {withheld}")
            winner = None
        elif stuck:
            log(f"with {winner.name} the base parameter(s) {', '.join(stuck)} come inside their range")
    final = fits[winner.name] if winner else None
    intervals = None
    second = None
    leftover = None
    if winner is not None:
        intervals = bootstrap_parameters(obj, models[winner.name], final, cfg.null_replicates, rng)
        # Honest leftovers: is the residual of the improved model still structured against
        # its own null? If so, try a second catalogue effect under the same gate.
        rest = [c for c in cands if c.name != winner.name]
        alt = [Model(sur, base, (winner, c), trigger_N=f_t) for c in rest]
        chi_w, gains_w = null_improvements(obj, models[winner.name], final, alt, cfg.null_replicates, rng)
        p_left = float((1 + np.sum(chi_w >= final.chi2)) / (1 + chi_w.size))
        leftover = {"chi2": final.chi2, "null_p_value": p_left, "structured": bool(p_left < cfg.alpha)}
        if leftover["structured"] and rest:
            thr2 = float(np.quantile(gains_w.max(axis=1), 1.0 - cfg.alpha))
            tries = []
            for m2, c in zip(alt, rest):
                f2 = fit_model(m2, obj)
                tries.append((final.chi2 - f2.chi2, c, f2))
            g2, c2, f2 = max(tries, key=lambda t: t[0])
            leftover.update({"second_threshold": thr2, "best_second": c2.name, "best_second_gain": g2})
            if g2 > thr2 and f2.chi2 + 2 * len(f2.values) < final.chi2 + 2 * len(final.values):
                second = {"name": c2.name,
                          "parameters": {q.name: {"value": f2.values[q.name], "sd": f2.sd.get(q.name),
                                                  "unit": q.unit} for q in c2.params},
                          "chi2": f2.chi2, "delta_chi2": g2}
                leftover["verdict"] = f"second effect {c2.name} explains part of the residual"
            else:
                leftover["verdict"] = "no catalogue effect explains the residual"
        else:
            leftover["verdict"] = ("the residual is within its null" if not leftover["structured"]
                                   else "no catalogue effect explains the residual")
        log(f"residual after {winner.name}: null p = {p_left:.3g}; {leftover['verdict']}")
    elif p_structured < cfg.alpha:
        leftover = {"chi2": base_fit.chi2, "null_p_value": p_structured, "structured": True,
                    "verdict": "no catalogue effect explains the residual"}
    else:
        leftover = {"chi2": base_fit.chi2, "null_p_value": p_structured, "structured": False,
                    "verdict": "the residual is within its null"}

    before = {"fit": errors(base_fit.curve, data, fit_idx, meas_sc, base_fit.runs, drop),
              "holdout": errors(base_fit.curve, data, hold_idx, meas_sc, base_fit.runs, drop)}
    after = ({"fit": errors(final.curve, data, fit_idx, meas_sc, final.runs, drop),
              "holdout": errors(final.curve, data, hold_idx, meas_sc, final.runs, drop)} if final else None)
    noise = [estimate_noise_sd(f) for _, f in curves]
    report = {
        "scene": str(cfg.scene_path),
        "base_overrides": list(cfg.base_overrides),
        "specimens": {"fit": [names[i] for i in fit_idx], "holdout": [names[i] for i in hold_idx]},
        "grid_mm": [float(grid[0]), float(grid[-1]), int(grid.size)],
        "n_bins": cfg.n_bins,
        "seeds": list(cfg.seeds),
        "alpha": cfg.alpha,
        "trigger_force_N": f_t,
        "rupture_drop_fraction": drop,
        "contact_zero_mm": {nm: float(z) for nm, z in zip(names, zeros)},
        "measured_diameters_mm": ({nm: g["diameter_mm"] for nm, g in zip(names, given)}
                                  if measured_diameter else None),
        "null_gate": {"replicates": cfg.null_replicates, "threshold_delta_chi2": threshold,
                      "centre_seeds": sur.n_seeds, "fit_specimens": n_fit,
                      "model_mean_error_over_data_mean_error": math.sqrt(n_fit / sur.n_seeds),
                      "base_residual_p_value": p_structured},
        "at_bound": stuck,
        "at_bound_with_effect": (list(fits[winner.name].at_bound) if winner else None),
        "withheld": withheld,
        "leftover": leftover,
        "second_effect": second,
        "base": {"parameters": {p.name: {"value": base_fit.values[p.name], "sd": base_fit.sd.get(p.name),
                                         "unit": p.unit, "bounds": [p.lower, p.upper],
                                         "scene_value": p.reference,
                                         "at_bound": p.name in stuck} for p in base},
                 "chi2": base_fit.chi2, "aic": aic_base, "holdout_chi2": base_fit.holdout_chi2,
                 "cv_chi2": cv_base,
                 "adequate": _adequate(base_fit.chi2, cfg.n_bins, k_base)},
        "residual": {
            "scalars_fit": scalar_residuals(base_fit.runs, fit_idx, meas_sc, drop),
            "scalars_holdout": scalar_residuals(base_fit.runs, hold_idx, meas_sc, drop)
            if hold_idx else None,
            "mean_curve_N": (data.on_grid[fit_idx].mean(0) - base_fit.curve).tolist(),
            "per_specimen_rms_N": {names[i]: float(np.sqrt(np.nanmean((data.on_grid[i] - base_fit.curve) ** 2)))
                                   for i in range(n)},
        },
        "measured_scalars": {names[i]: meas_sc[i] for i in range(n)},
        "force_noise_sd_N": {names[i]: noise[i] for i in range(n)},
        "effect": winner.name if winner else None,
        "effect_signature": winner.signature if winner else None,
        "comparable_candidates": tied,
        "parameters": ({k: {**v, "bootstrap": intervals.get(k)} for k, v in
                        next(r for r in results if r["name"] == winner.name)["parameters"].items()}
                       if winner else {}),
        "refit_base_parameters": {p.name: final.values[p.name] for p in base} if final else None,
        "error_before": before,
        "error_after": after,
        "candidates": results,
        "timing": {"simulations": n_design_runs, "simulations_run": cache.runs_done,
                   "simulation_wall_s": sim_seconds, "total_wall_s": None},
    }
    res = LoopResult(report, data, grid, base_fit, final, winner, fit_idx, hold_idx)
    res.surrogate_sd = sur.seed_sd
    res.surrogate = sur
    res.objective = obj
    res.trigger_N = f_t
    res.rupture_drop_fraction = drop
    if cfg.verify_runs > 0:
        _verify(cfg, res, base, cache, log)
    report["timing"]["total_wall_s"] = time.perf_counter() - t0
    report["timing"]["simulations_run"] = cache.runs_done
    return res


def scene_overrides_for(base: Sequence[cat.FreeParam], values: Mapping[str, float],
                        winner: Optional[cat.Candidate]) -> List[str]:
    ov = [f"{p.name}={_override_value(p, values[p.name])}" for p in base]
    if winner is not None and winner.kind == cat.KIND_SPECIMEN:
        ov += winner.scene_overrides({p.name: values[p.name] for p in winner.params})
    return ov


def _verify(cfg: LoopConfig, res: LoopResult, base, cache: SimCache, log) -> None:
    """Simulate the fitted base model and the improved model; errors from real curves.

    The simulated curves are zeroed at first contact like the data. When an
    effect was added, its simulated check must agree with the surrogate:
    the simulated improved model (same packing seeds as the simulated base
    model, so the packings cancel) must fit the fit set's mean curve better
    than the simulated base model, on the loop's own chi2. Otherwise the
    effect is withdrawn and the report says why.
    """
    seeds = list(cfg.seeds[: cfg.verify_runs])
    todo = [("base", res.base_fit, None)]
    if res.final_fit is not None:
        todo.append(("improved", res.final_fit, res.winner))
    chi = {}
    for label, fit, win in todo:
        ov = list(cfg.base_overrides) + scene_overrides_for(base, fit.values, win)
        sims = cache.simulate(cfg.scene_path, [ov + [f"simulation.seed={s}"] for s in seeds])
        grids, runs = [], []
        for s in sims:
            d, f = s.displacement_mm, s.force_N
            if win is not None and win.kind == cat.KIND_CHAIN:
                chain = win.chain({p.name: fit.values[p.name] for p in win.params})
                if chain:
                    d, f = recorded(*apply_chain(d, f, chain))
            if res.trigger_N is not None:
                d, f = contact_zeroed(d, f, res.trigger_N)
            grids.append(curve_on_grid(d, f, res.grid_mm))
            keep = d <= res.grid_mm[-1] + 1e-9
            runs.append((d[keep], f[keep]))
        mean = np.nanmean(np.array(grids), axis=0)
        res.verify[label] = grids
        meas = [res.report["measured_scalars"][n] for n in res.data.names]
        entry = {
            "seeds": seeds,
            "fit": errors(mean, res.data, res.fit_idx, meas, runs, res.rupture_drop_fraction),
            "holdout": errors(mean, res.data, res.hold_idx, meas, runs, res.rupture_drop_fraction),
        }
        if res.objective is not None:
            chi[label] = float(np.sum(res.objective.residual(mean) ** 2))
            entry["chi2"] = chi[label]
            # the surrogate's prediction for the same packings (each seed's centre run plus the
            # parameters' response): what the simulation is checked against, seed for seed
            m = Model(res.surrogate, list(base), win, trigger_N=res.trigger_N)
            runs_s = m.predict_runs(fit.values)[: len(seeds)]
            with warnings.catch_warnings():   # grid points past a curve's end stay NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                pred = np.nanmean(np.array([curve_on_grid(d, f, res.grid_mm) for d, f in runs_s]), axis=0)
            chi["surrogate " + label] = float(np.sum(res.objective.residual(pred) ** 2))
            entry["surrogate_chi2_same_seeds"] = chi["surrogate " + label]
            if res.hold_idx:
                entry["holdout_chi2"] = float(np.sum(res.objective.residual(mean, holdout=True) ** 2))
        res.report.setdefault("verified", {})[label] = entry
        log(f"verified {label} model with {len(seeds)} simulation(s)"
            + (f": chi2 {chi[label]:.2f}" if label in chi else ""))
    # Agreement: on the same packings the surrogate says the effect improves the fit; the
    # simulation must say so too. (Where the surrogate itself predicts no gain on those
    # packings, their own rupture positions dominate and the check cannot judge.)
    sur_gain = chi.get("surrogate base", 0.0) - chi.get("surrogate improved", 0.0)
    if "improved" in chi:
        res.report["verified_gain"] = {"simulated": chi["base"] - chi["improved"], "surrogate_same_seeds": sur_gain}
    if cfg.verify_gate and "improved" in chi and sur_gain > 0 and not chi["improved"] < chi["base"]:
        why = (f"the simulated check disagrees with the surrogate: simulated with seeds {seeds}, the "
               f"improved model ({res.winner.name}) fits the fit set worse than the base model "
               f"(chi2 {chi['improved']:.2f} against {chi['base']:.2f}), where the surrogate predicts "
               f"for the same packings {chi['surrogate improved']:.2f} against {chi['surrogate base']:.2f}, "
               f"so it is not added")
        log(f"not added: {why}")
        rep = res.report
        rep["withheld"] = why
        rep["withheld_effect"] = rep["effect"]
        rep["effect"] = None
        rep["effect_signature"] = None
        rep["parameters"] = {}
        rep["refit_base_parameters"] = None
        rep["error_after"] = None
        rep["second_effect"] = None
        # the model stays the base model: its residual, tested against its own null, is left
        p_base = rep["null_gate"]["base_residual_p_value"]
        rep["leftover"] = {"chi2": res.base_fit.chi2, "null_p_value": p_base, "structured": p_base < cfg.alpha,
                           "verdict": ("no catalogue effect explains the residual" if p_base < cfg.alpha
                                       else "the residual is within its null")}
        res.winner = None
        res.final_fit = None


# --------------------------------------------------------------------------- summary statistics

SUMMARY_TARGETS = ("rupture_force_N", "rupture_displacement_mm", "initial_stiffness_N_per_mm")


def _grid_search_fit(model: Model, resid, n_per_dim: int = 17) -> Tuple[Dict[str, float], float]:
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


def _adequate(chi2: float, n_data: int, n_params: int, level: float = 0.01) -> bool:
    """chi^2 within its upper 1 % point (at least one degree of freedom)."""
    return bool(chi2 <= stats.chi2.ppf(1.0 - level, max(1, n_data - n_params)))


def run_summary_loop(cfg: LoopConfig, summary, log=print) -> dict:
    """The loop on summary statistics only (mean +- sd of rupture force, deformation, ...).

    With no curves the residual has only its scalar parts. Each target q is
    standardised by sqrt(sd_q^2 / n + seed_sd_q^2 / n_seeds); the fits,
    AIC and likelihood-ratio test are as for curves, without held-out
    specimens, plus one more condition: a candidate must *explain* the
    statistics (its chi^2 within the upper 1 % point of chi^2 with
    max(1, n_targets - n_params) degrees of freedom), since beating a base
    model that misses the data by far is no evidence for the candidate.
    With two targets and two fitted parameters a fit is exact, so
    several candidates may explain the data equally: the report lists every
    significant one and names the best only when it stands clear by 2 AIC
    units.
    """
    t0 = time.perf_counter()
    stop_mm, geo, drop = loop_scene(cfg.scene_path, cfg.base_overrides)
    targets = {}
    for q in SUMMARY_TARGETS:
        st = summary.quantities.get(q)
        if st is not None:
            if st.sd is None:
                raise DataError(f"{summary.source}: {q} needs a standard deviation (MEAN +- SD)")
            n = st.n or summary.n
            if not n:
                raise DataError(f"{summary.source}: the number of specimens is unknown; give --n N")
            targets[q] = (st.mean, st.sd, int(n))
    if "rupture_force_N" not in targets:
        raise DataError(f"{summary.source}: the summary loop needs at least the rupture force")
    grid = np.linspace(0.95 * stop_mm / cfg.n_grid, 0.95 * stop_mm, cfg.n_grid)
    f_r = targets["rupture_force_N"][0]
    d_r = targets.get("rupture_displacement_mm", (0.5 * stop_mm,))[0]
    cands, base, cache, sur, sim_seconds, n_design_runs = simulate_design(cfg, geo, grid, d_r, f_r, log)
    seed_sc = [scalars(grid, c, drop) for c in sur.centre_runs]
    sig = {}
    for q, (m, sd, n) in targets.items():
        _, sd_s = _mean_sd([x[q] for x in seed_sc])
        sig[q] = math.sqrt(sd ** 2 / n + (sd_s or 0.0) ** 2 / sur.n_seeds)

    def resid(runs):
        sc = mean_scalars(runs, drop)
        return np.array([(sc[q] - targets[q][0]) / sig[q] if sc[q] is not None else 10.0 for q in targets])

    def describe_fit(model, values, chi2):
        sc = mean_scalars(model.predict_runs(values), drop)
        return {"predicted": {q: sc[q] for q in targets}, "chi2": chi2}

    base_model = Model(sur, base)
    bvals, bchi2 = _grid_search_fit(base_model, resid)
    k_base = len(base)
    aic_base = bchi2 + 2 * k_base
    log(f"base fit: chi2 = {bchi2:.2f} on {len(targets)} targets, "
        + ", ".join(f"{k} = {v:.4g}" for k, v in bvals.items()))
    results = []
    m_tests = max(1, len(cands))
    for c in cands:
        model = Model(sur, base, c)
        vals, chi2 = _grid_search_fit(model, resid, n_per_dim=17 if len(model.params) <= 2 else 7)
        k = len(c.params)
        gain = bchi2 - chi2
        p = float(stats.chi2.sf(max(gain, 0.0), k))
        aic = chi2 + 2 * (k_base + k)
        adequate = _adequate(chi2, len(targets), k_base + k)
        ok = p < cfg.alpha / m_tests and aic < aic_base and adequate
        results.append({"name": c.name, "kind": c.kind, "n_params": k, "adequate": adequate,
                        "parameters": {q.name: {"value": vals[q.name], "sd": None, "unit": q.unit,
                                                "absent_at": q.reference, "bounds": [q.lower, q.upper]}
                                       for q in c.params},
                        "base_parameters": {q.name: vals[q.name] for q in base},
                        "chi2": chi2, "delta_chi2": gain, "aic": aic, "delta_aic": aic_base - aic,
                        "lr_p_value": p, "holdout_chi2": None, "cv_chi2": None, "significant": bool(ok),
                        "verdict": "significant" if ok else ("p >= alpha / m" if p >= cfg.alpha / m_tests
                                                             else "AIC not lower" if aic >= aic_base
                                                             else "still misses the statistics"),
                        **describe_fit(model, vals, chi2)})
        log(f"  {c.name:<20} chi2 {chi2:8.2f}  dAIC {aic_base - aic:+8.2f}  p {p:.2g}  "
            f"{results[-1]['verdict']}")
    signif = sorted([r for r in results if r["significant"]], key=lambda r: r["aic"])
    winner = None
    if signif and (len(signif) == 1 or signif[1]["aic"] - signif[0]["aic"] >= AIC_TIE):
        winner = signif[0]["name"]
    base_pred = describe_fit(base_model, bvals, bchi2)["predicted"]
    return {
        "mode": "summary statistics",
        "source": summary.source,
        "scene": str(cfg.scene_path),
        "rupture_drop_fraction": drop,
        "base_overrides": list(cfg.base_overrides),
        "targets": {q: {"mean": m, "sd": sd, "n": n, "sigma_of_mean_and_seeds": sig[q]}
                    for q, (m, sd, n) in targets.items()},
        "base": {"parameters": {p.name: {"value": bvals[p.name], "unit": p.unit, "bounds": [p.lower, p.upper],
                                         "scene_value": p.reference} for p in base},
                 "chi2": bchi2, "aic": aic_base, "predicted": base_pred,
                 "adequate": _adequate(bchi2, len(targets), k_base)},
        "residual": {q: targets[q][0] - base_pred[q] if base_pred[q] is not None else None for q in targets},
        "effect": winner,
        "explaining_candidates": [r["name"] for r in signif],
        "parameters": next((r["parameters"] for r in results if r["name"] == winner), {}),
        "error_before": {q: (base_pred[q] - targets[q][0]) if base_pred[q] is not None else None
                         for q in targets},
        "error_after": ({q: (r["predicted"][q] - targets[q][0]) if r["predicted"][q] is not None else None
                         for q in targets} if (r := next((r for r in results if r["name"] == winner), None))
                        else None),
        "candidates": results,
        "seed_scalars": seed_sc,
        "timing": {"simulations": n_design_runs, "simulations_run": cache.runs_done,
                   "simulation_wall_s": sim_seconds, "total_wall_s": time.perf_counter() - t0},
    }
