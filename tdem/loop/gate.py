"""The null, by simulation: the gate a candidate must pass and the parameters' intervals.

Replicates of the fitted model (a bootstrap of the curves, :func:`replicate_objectives`)
calibrate the chi^2 improvement a candidate must beat, test whether a
residual is structured, and give each fitted parameter its interval.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from scipy import stats

from tdem.loop import catalogue as cat
from tdem.loop.curves import bin_means
from tdem.loop.surrogate import curve_on_grid
from tdem.loop.free import widen_suggestion
from tdem.loop.fit import (AIC_TIE, START_GRID, Fit, Model, Objective, adequate, cv_chi2, fit_model,
                           pooled_variance)

if TYPE_CHECKING:
    from tdem.loop.loop import BaseStage, Design

NOT_EXPLAINED = "no catalogue effect explains the residual"
WITHIN_NULL = "the residual is within its null"


def truth_seed_deviations(obj: Objective, truth: Model, truth_fit: Fit) -> np.ndarray:
    """The centre seeds' deviations about their mean as the truth model maps them: each seed's
    curve at the fitted values, through the truth's measuring chain and zeroed at first
    contact, in bins.

    The model mean's error passes through the chain as the seeds' curves do. A seating toe
    maps a simulated s to sqrt(2 d_toe s) on its start, so a packing whose force reaches the
    trigger 0.01 mm later reaches it ~0.03 mm later under a 1 mm toe: the mini stalk's three
    centre packings start that much later than the specimens' six, the toe was fitted
    0.15-0.2 mm large, and replicates drawn with the seeds' unmapped deviations gave
    intervals that did not cover it (docs/loop.md, "The trigger zero and the toe").
    Without a chain (the base model) these are the objective's own seed deviations up to the
    fitted parameters' response.
    """
    if not truth_fit.runs:
        return obj.seed_deviations
    grid = truth.surrogate.grid_mm
    c = bin_means(np.array([curve_on_grid(d, f, grid) for d, f in truth_fit.runs]), obj.n_bins)
    return c - c.mean(0)


def replicate_objectives(obj: Objective, curve: np.ndarray, n_rep: int,
                         rng: np.random.Generator, seed_deviations: Optional[np.ndarray] = None) -> List[Objective]:
    """The objectives the loop would see if ``curve`` were the truth (a bootstrap of the curves).

    A replicate draws as many specimens and centre seeds as there are: each is the truth
    plus one whole observed deviation vector (a specimen's or a centre seed's, about its
    group's mean, from the pooled set: both measure the scatter between nominally equal
    stalks), drawn with replacement. The pool is inflated by sqrt(N / dof), so that a draw's
    variance is the unbiased pooled s_b^2. The replicate's fit-set mean is the truth plus the
    drawn fit specimens' mean deviation minus the drawn seeds' (the model mean's own error,
    which every leave-one-out fold shares), and its sigma_b is recomputed from its own draws,
    as the loop's is from the data.

    Whole vectors, not Gaussian combinations of them: much of the scatter is where a sharp
    rupture drop falls, and a drawn specimen's drop is one that happened. Sigma from the
    draws: the observed chi^2 divides by a variance estimated from a dozen curves; a null
    that treats it as known is too narrow. ``seed_deviations`` replace the objective's
    (:func:`truth_seed_deviations`).
    """
    b = bin_means(np.asarray(curve, float)[None, :], obj.n_bins)[0]
    seed_dev = obj.seed_deviations if seed_deviations is None else seed_deviations
    pool = np.nan_to_num(np.concatenate([obj.specimen_deviations, seed_dev]))
    pool = pool * math.sqrt(pool.shape[0] / obj.dof)
    n_spec, n_seed = obj.specimen_deviations.shape[0], obj.n_seed
    out = []
    for _ in range(n_rep):
        specimens = pool[rng.integers(0, pool.shape[0], n_spec)]
        seeds = pool[rng.integers(0, pool.shape[0], n_seed)]
        y_fit = b + specimens[obj.fit_idx].mean(0) - seeds.mean(0)
        s2 = pooled_variance(specimens - specimens.mean(0), seeds - seeds.mean(0), obj.s2_floor)
        out.append(obj.replicate(y_fit, s2))
    return out


def null_improvements(obj: Objective, truth: Model, truth_fit: Fit, alternatives: Sequence[Model],
                      n_rep: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """Under ``truth`` (fitted as ``truth_fit``): its refitted chi2 and each alternative's
    chi2 improvement over it, for ``n_rep`` replicates: arrays (n_rep,), (n_rep, n_alt)."""
    chi_t = np.empty(n_rep)
    gains = np.empty((n_rep, len(alternatives)))
    seeds = truth_seed_deviations(obj, truth, truth_fit)
    for r, o in enumerate(replicate_objectives(obj, truth_fit.curve, n_rep, rng, seeds)):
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

    Each replicate refits on a surrogate whose parameter responses are drawn
    within their own error (:meth:`CurveSurrogate.perturbed`): a design
    level's response is the mean of two or three packings' reactions, and on
    the mini scene those differ by as much as the effect near the rupture.
    Without that error the cortex factor planted 3 x got 2.12 (1.29-2.84):
    the surrogate rated the planted point chi2 23.6 where its simulation
    scored 2.2 (docs/loop.md).

    The replicates of a specimen effect may go past the last design level (the
    response continued along its last segment, :func:`_past_design_range`, half
    a range further, one or two ranges when their upper quantile reaches that):
    stopped there, a fit near the end had its replicates piled on the bound,
    and 2 x est - q_hi put the lower end at 2 x est - bound (the analytic
    stand-in's cortex x 3 fitted 3.73 got 3.46-4, three of nine such misses).
    An upper end past the last level is left open (``past_range``): no
    simulation bounds the parameter there. A fit at the last level keeps the
    basic lower end (its replicates are no longer piled on the bound), open
    above.

    A parameter fitted at a bound of its range has no basic interval: its
    replicates lie on one side of it, so 2 x est - q collapses onto the
    bound (a toe at its cap got the interval 1.26-1.26 mm). Its interval is
    then the replicates' percentile on the inner side and, at a bound that
    is not where the effect is absent (a cap, or a design range the data
    push against), open on the other: the value is a limit, not a size.
    """
    seeds = truth_seed_deviations(obj, model, fit)
    a = 0.5 * (1.0 - level)
    for fraction in PAST_RANGE_FRACTIONS:
        wide, extended = _past_design_range(model, fraction)
        vals = {p.name: [] for p in model.params}
        for o in replicate_objectives(obj, fit.curve, n_rep, rng, seeds):
            # each replicate refits on a surrogate drawn within its level seeds' error
            f = fit_model(replace(wide, surrogate=wide.surrogate.perturbed(rng)), o, starts=[fit.values],
                          light=True)
            for k, v in f.values.items():
                vals[k].append(v)
        # replicates piled on the extension's end would set the lower end too high: go further
        piled = [k for k, top in extended.items() if np.quantile(vals[k], 1.0 - a) >= top - 1e-6 * abs(top)]
        if not piled:
            break
    out = {}
    for p in model.params:
        v = np.array(vals[p.name])
        est = fit.values[p.name]
        lo, hi = np.quantile(v, [a, 1.0 - a])
        side = p.bound_side(est)
        past = None
        if side is None or (side == "upper" and p.name in extended):
            # replicates that may pass the last level are not piled on it: the basic lower end
            # holds at the last level too (continuous with a fit just inside it)
            top = 2 * est - lo
            if p.name in extended and (side == "upper" or top > p.upper):
                past = "upper"     # past the last simulated level: no simulation bounds it there
            interval = [float(max(p.lower, 2 * est - hi)), None if past else float(min(p.upper, top))]
        else:
            at = p.upper if side == "upper" else p.lower
            edge = float(at) if p.is_absent_at(at) else None
            interval = [float(lo), edge] if side == "upper" else [edge, float(hi)]
        out[p.name] = {"sd": float(v.std(ddof=1)), "bias": float(v.mean() - est),
                       "interval": interval, "at_bound": side, "past_range": past,
                       "level": level, "replicates": int(n_rep)}
    return out


# how far past its last level a replicate may take an effect, in ranges: the next is tried when
# the replicates' upper quantile reaches the end (a fit at the end of a range the data hardly bound)
PAST_RANGE_FRACTIONS = (0.5, 1.0, 2.0)


def _past_design_range(model: Model, fraction: float) -> Tuple[Model, Dict[str, float]]:
    """``model`` with each specimen effect whose range ends at a design level (not where the
    effect is absent) allowed ``fraction`` of its range further, its response continued
    linearly, and {parameter: its new upper bound}."""
    uppers, cands = {}, []
    for c in model.candidates:
        if c.kind == cat.KIND_SPECIMEN:
            ps = []
            for p in c.params:
                r = model.surrogate.responses.get(p.name)
                if (r is not None and not p.is_absent_at(p.upper)
                        and math.isclose(p.upper, float(r.values[-1]), rel_tol=1e-9)):
                    uppers[p.name] = p.upper + fraction * (p.upper - p.lower)
                    p = replace(p, upper=uppers[p.name])
                ps.append(p)
            c = replace(c, params=tuple(ps))
        cands.append(c)
    if not uppers:
        return model, uppers
    cand = cands[0] if not isinstance(model.candidate, (tuple, list)) else tuple(cands)
    return replace(model, candidate=cand, surrogate=model.surrogate.extended(uppers)), uppers


def _with_chain_caps_moved(model: Model, compute: Callable[[Model], Optional[dict]],
                           stopped_at_cap: Callable[[dict, cat.Candidate], bool],
                           rounds: int = 3) -> Tuple[Optional[dict], Dict[str, float]]:
    """``compute(model)``, done again with the cap of the model's last effect doubled (up to
    its limit) while that effect is a measuring-chain one and ``stopped_at_cap(result,
    effect)``. A chain cap scales with the data (:func:`tdem.loop.loop.widen_capped_chain_effects`
    moves it when the fit reaches it); it is a guard, not knowledge. Returns the result and
    {parameter: cap used} of the caps moved."""
    out = compute(model)
    moved: Dict[str, float] = {}
    for _ in range(rounds):
        if out is None or not model.candidates:
            break
        *first, last = model.candidates
        if last.kind != cat.KIND_CHAIN or not stopped_at_cap(out, last):
            break
        last, step = cat.widened(last)
        model = replace(model, candidate=(*first, last) if first else last)
        moved.update({k: new for k, (_, new) in step.items()})
        out = compute(model)
    return out, moved


def _intervals_inside_caps(obj: Objective, model: Model, fit: Fit, n_rep: int, rng: np.random.Generator,
                           rounds: int = 3) -> Dict[str, dict]:
    """:func:`bootstrap_parameters`, with a measuring-chain cap that clips an interval moved.

    A fit just inside the cap can still have its replicates stopped there: on fresh
    packings a planted 1.2 mm toe was fitted 1.16 mm with the interval 1.09-1.225 mm, the
    cap. The fit stays; the replicates get the doubled range (``widened_to`` records it)."""
    def reached(out: dict, c: cat.Candidate) -> bool:
        return any(p.can_widen() and out[p.name]["interval"][1] is not None
                   and out[p.name]["interval"][1] >= p.upper - 1e-3 * (p.upper - p.lower) for p in c.params)

    out, moved = _with_chain_caps_moved(model, lambda m: bootstrap_parameters(obj, m, fit, n_rep, rng),
                                        reached, rounds)
    for k, new in moved.items():
        out[k]["widened_to"] = new
    return out


def _p_value(null: np.ndarray, observed: float) -> float:
    """Share of the null at or above ``observed``, counting the observation itself."""
    return float((1 + np.sum(null >= observed)) / (1 + null.size))


def null_threshold(null: np.ndarray, alpha: float) -> float:
    """The improvement to beat at level alpha: a larger one has :func:`_p_value` <= alpha
    (the Monte Carlo test, exact for any number of replicates). The (1 - alpha) quantile
    let alpha x n replicates lie above a passing gain, a p-value up to alpha + 1/n (0.066 at
    alpha 0.05 with 60 replicates). With fewer than 1 / alpha - 1 replicates nothing passes."""
    allowed = math.floor(alpha * (null.size + 1) + 1e-9) - 1     # null values a passing gain may not reach
    return float(np.sort(null)[::-1][allowed]) if allowed >= 0 else math.inf


def interval_to_take(kind: str, bootstrap: Optional[dict], allowed: Optional[dict], alpha: float) -> Optional[dict]:
    """The interval a report states for an added effect's size, with its source and level.

    An effect inside the specimen gets its bootstrap interval; a measuring-chain effect the
    sizes the data allow (:func:`size_range`, the profile within the null gate's threshold: a
    test inversion at level 1 - alpha). Measured on the analytic stand-in, independent
    datasets with a model each (docs/loop.md, "Coverage of the intervals"): the bootstrap held
    a planted cortex factor in 26 of 27 datasets but a planted frame compliance in only 24 of
    29, its replicates spreading less than the fits do over repeats, while the allowed sizes
    held the frame compliance in 28 of 30 (and 10 of 10 at 0.15 mm/N)."""
    if kind == cat.KIND_CHAIN and allowed is not None:
        lo, hi = allowed["range"]
        return {"range": [None if allowed["open_below"] else lo, None if allowed["open_above"] else hi],
                "source": "allowed sizes", "level": 1.0 - alpha}
    if bootstrap and bootstrap.get("interval"):
        return {"range": list(bootstrap["interval"]), "source": "bootstrap", "level": bootstrap.get("level", 0.95)}
    return None


# --------------------------------------------------------------------------- the sizes the data allow

SIZE_GRID_POINTS = 17     # profile points across a candidate's range
SIZE_BISECTIONS = 4       # refinements of each end of the allowed range (1/16 of a grid step)
TRADE_SHARE = 0.1         # a base parameter moving this share of its range along the allowed sizes trades against the effect


def size_range(obj: Objective, model: Model, fit: Fit, threshold: float,
               n_grid: int = SIZE_GRID_POINTS, bisections: int = SIZE_BISECTIONS) -> Optional[dict]:
    """The sizes of a one-parameter candidate that the data do not reject, with the base refitted
    (and a first effect, when ``model`` adds this one beside it: its last candidate is the one profiled).

    A profile: the effect held at each size of its range, the base parameters fitted
    (:func:`fit_model` with ``fixed``); a size is allowed when its chi^2 is within
    ``threshold`` (the null gate's) of the best. At the absent size this is the gate
    itself (the base model is rejected exactly when the candidate passes), so a candidate
    the gate turns down still gets the sizes it cannot exclude: an upper limit where the
    data are clean, and where a base parameter can stand in for the effect (a stiffer
    cortex and a stiffer stalk leave the same diametral curve) a wide range, with the
    base values that trade against it at its two ends. The gate's threshold is the largest
    gain of any candidate on the null, larger than one parameter's own. On the analytic
    stand-in a planted frame compliance lies in its range in 28 of 30 independent datasets
    (24 of 30 while the model's mean was the chain applied to the seeds' mean curve;
    docs/loop.md, "The sizes the data allow").
    """
    *first, last = model.candidates
    if len(last.params) != 1:
        return None         # a profile of one size; every catalogue effect has one parameter
    (p,) = last.params
    # the base, and a first effect beside which this one is the second (leftovers)
    others = list(model.base) + [q for c in first for q in c.params]
    best_theta = fit.values[p.name]
    profile: Dict[float, Fit] = {}

    def at(theta: float, start: Mapping[str, float]) -> Fit:
        if theta not in profile:
            profile[theta] = fit_model(model, obj, starts=[start], light=True, fixed={p.name: theta})
        return profile[theta]

    grid = np.unique(np.concatenate([np.linspace(p.lower, p.upper, n_grid), [best_theta, p.reference]]))
    k0 = int(np.searchsorted(grid, best_theta))
    # march outwards from the best size, each fit starting where its neighbour ended
    for order in (range(k0, grid.size), range(k0, -1, -1)):
        start = fit.values
        for k in order:
            start = at(float(grid[k]), start).values
    best = min([fit.chi2] + [f.chi2 for f in profile.values()])

    def inside(theta: float) -> bool:
        return profile[theta].chi2 - best <= threshold

    ins = [k for k, t in enumerate(grid) if inside(float(t))] or [k0]
    ends = []
    for k_in, k_out in ((ins[0], ins[0] - 1), (ins[-1], ins[-1] + 1)):
        if k_out < 0 or k_out >= grid.size:
            ends.append(float(grid[k_in]))
            continue
        t_in, t_out = float(grid[k_in]), float(grid[k_out])
        for _ in range(bisections):
            mid = 0.5 * (t_in + t_out)
            at(mid, profile[t_in].values)
            t_in, t_out = (mid, t_out) if inside(mid) else (t_in, mid)
        ends.append(t_in)
    lo, hi = ends
    return {
        "parameter": p.name, "unit": p.unit, "range": [lo, hi], "threshold": float(threshold),
        "includes_absent": bool(inside(float(p.reference))),
        # allowed up to an end of the range that is not where the effect is absent: a limit
        # of the range searched (a design level, a cap), not of the data
        "open_above": bool(hi >= p.upper and not p.is_absent_at(p.upper)),
        "open_below": bool(lo <= p.lower and not p.is_absent_at(p.lower)),
        "others_at_ends": {q.name: [_snapped(q, profile[lo].values[q.name]), _snapped(q, profile[hi].values[q.name])]
                           for q in others},
        # a refitted parameter that moves by a tenth of its range or more along the allowed
        # sizes: the curves fix a combination of it and the effect
        "trades_with": [q.name for q in others if abs(profile[hi].values[q.name] - profile[lo].values[q.name])
                        >= TRADE_SHARE * (q.upper - q.lower)],
        "others_at_bound": sorted({q.name for t in (lo, hi) for q in others
                                 if q.bound_side(profile[t].values[q.name]) is not None}),
        "profile": [[float(t), float(profile[float(t)].chi2)] for t in sorted(profile)],
    }


def size_range_inside_caps(obj: Objective, model: Model, fit: Fit, threshold: float,
                           rounds: int = 3) -> Optional[dict]:
    """:func:`size_range`, with a measuring-chain cap that stops the allowed sizes moved.

    A fit inside the cap can still have sizes up to it allowed: on the mini scene a planted
    1.2 mm toe was fitted 1.34 mm and allowed from 1.12 mm up to the cap, 1.42 mm, a range
    open above. The range is searched with the cap doubled until the allowed sizes end inside
    it, as the bootstrap's replicates are drawn (:func:`_intervals_inside_caps`);
    ``widened_to`` records the cap used."""
    sr, moved = _with_chain_caps_moved(
        model, lambda m: size_range(obj, m, fit, threshold),
        lambda sr, c: sr["open_above"] and any(p.can_widen() for p in c.params), rounds)
    if sr is not None and moved:
        sr["widened_to"] = moved[sr["parameter"]]
    return sr


def _snapped(q: cat.FreeParam, v: float) -> float:
    """A fitted value within round-off of a bound of its range, as that bound (0, not 1e-17)."""
    tol = 1e-9 * (q.upper - q.lower)
    return float(q.lower if abs(v - q.lower) <= tol else q.upper if abs(v - q.upper) <= tol else v)


def size_range_span(sr: dict, spec: str = ".3g", with_unit: bool = True) -> str:
    """'LO to HI' of :func:`size_range`'s result, an end at the range searched said so; the
    unit after each number unless a table column holds it."""
    unit = "" if not with_unit or sr["unit"] in ("", "-") else f" {sr['unit']}"
    lo, hi = sr["range"]
    return (f"{lo:{spec}}{unit}{' or less (the lower end searched)' if sr['open_below'] else ''}"
            f" to {hi:{spec}}{unit}{' or more (the upper end searched)' if sr['open_above'] else ''}")


def size_range_text(sr: dict) -> str:
    """One line of :func:`size_range`'s result, every number with its unit."""
    txt = f"{sr['parameter']} {size_range_span(sr)}"
    txt += "; no effect: allowed" if sr["includes_absent"] else "; no effect: rejected"
    moved = [f"{k} {a:.3g} to {b:.3g}" for k, (a, b) in sr["others_at_ends"].items() if k in sr["trades_with"]]
    if moved:
        txt += "; refitted along it, " + ", ".join(moved) + " (at the two ends): the curves fix a combination"
    if sr["others_at_bound"]:
        txt += "; " + ", ".join(sr["others_at_bound"]) + " at a bound at an end: the range may be cut short by it"
    return txt


# --------------------------------------------------------------------------- the gate

@dataclass
class NullGate:
    """Stage 5's output: the improvement a candidate must beat, from replicates of the base fit."""

    threshold: float            # the improvement to beat: null p <= alpha against the best improvement on the null
    null_max: np.ndarray        # per replicate, the largest improvement any candidate finds
    p_structured: float         # is the base fit's residual structured against its own null?


def null_gate(obj: Objective, base_model: Model, base_fit: Fit, alternatives: Sequence[Model],
              n_rep: int, alpha: float, rng: np.random.Generator, log) -> NullGate:
    """The gate, calibrated on the null: the best candidate's chi2 improvement against the
    largest improvement any candidate finds on replicates of the fitted base model (with the
    model mean's own error in them). This counts every candidate tried (no Bonferroni) and
    the error that all folds share."""
    null_chi, null_gains = null_improvements(obj, base_model, base_fit, alternatives, n_rep, rng)
    null_max = null_gains.max(axis=1) if alternatives else np.zeros(n_rep)
    threshold = null_threshold(null_max, alpha) if alternatives else math.inf
    p_structured = _p_value(null_chi, base_fit.chi2)
    log(f"null gate: {n_rep} replicates of the fitted base model; a candidate must improve "
        f"chi2 by more than {threshold:.2f} (null p <= {alpha:g} against the best improvement "
        f"on the null); base residual structure p = {p_structured:.3g}")
    return NullGate(threshold, null_max, p_structured)


class CandidateJudge:
    """Stage 6: each candidate's score against the base fit and the null gate.

    The leave-one-out chi^2 of the base model is computed once, the first
    time a candidate passes the other tests (each costs n fits), and kept in
    :attr:`cv_base` for the report.
    """

    def __init__(self, cfg, data, surrogate, base: "BaseStage", null: NullGate):
        self.cfg, self.data, self.surrogate, self.base, self.null = cfg, data, surrogate, base, null
        self.every = list(range(len(data.names)))
        self.use_cv = cfg.cross_validate and len(self.every) >= 3
        self.cv_base: Optional[float] = None

    def cv(self, model: Model, fit: Fit) -> float:
        """The leave-one-out chi2 of ``model`` over every specimen, each fold started from ``fit``."""
        return cv_chi2(model, self.data, self.surrogate, self.cfg.n_bins, self.every, self.base.centre_runs,
                       start=fit.values)

    def _holdout(self, model: Model, fit: Fit, passes: bool):
        """Whether the held-out judge prefers the candidate, why not, and its cross-validated chi2."""
        if not self.use_cv:
            base_fit = self.base.fit
            ok = fit.holdout_chi2 is None or fit.holdout_chi2 < base_fit.holdout_chi2
            return ok, "held-out chi2 not lower", None
        cv = None
        if passes:   # only where the other tests pass: each costs n fits
            if self.cv_base is None:
                self.cv_base = self.cv(self.base.model, self.base.fit)
            cv = self.cv(model, fit)
        return cv is not None and cv < self.cv_base, "cross-validated chi2 not lower", cv

    def prefers_second(self, pair: Model, pair_fit: Fit, single: Model, single_fit: Fit):
        """Whether the held-out specimens prefer winner + second over the winner alone: the
        same held-out test the first effect passed. Returns (ok, chi2 of the pair, of the single)."""
        if not self.use_cv:
            ok = pair_fit.holdout_chi2 is None or pair_fit.holdout_chi2 < single_fit.holdout_chi2
            return ok, pair_fit.holdout_chi2, single_fit.holdout_chi2
        cv_pair, cv_single = self.cv(pair, pair_fit), self.cv(single, single_fit)
        return cv_pair < cv_single, cv_pair, cv_single

    def score(self, c: cat.Candidate, model: Model, fit: Fit, log) -> dict:
        """The candidate's row of the report: its fit, its tests and the verdict."""
        base_fit, k_base, k = self.base.fit, len(self.base.model.base), len(c.params)
        gain = base_fit.chi2 - fit.chi2
        p = float(stats.chi2.sf(max(gain, 0.0), k))
        p_null = _p_value(self.null.null_max, gain)
        aic = fit.chi2 + 2 * (k_base + k)
        passes = gain > self.null.threshold and aic < self.base.aic
        hold_ok, hold_why, cv = self._holdout(model, fit, passes)
        sig = passes and hold_ok
        why = ("significant" if sig else
               "improvement within the null" if gain <= self.null.threshold else
               "AIC not lower" if aic >= self.base.aic else hold_why)
        log(f"  {c.name:<20} chi2 {fit.chi2:8.2f}  gain {gain:+8.2f}  null p {p_null:.2g}"
            + ("" if fit.holdout_chi2 is None else f"  held-out chi2 {fit.holdout_chi2:.2f}")
            + ("" if cv is None else f"  cross-validated chi2 {cv:.2f} (base {self.cv_base:.2f})")
            + f"  {why}")
        allowed = size_range_inside_caps(self.base.objective, model, fit, self.null.threshold)
        if allowed is not None:
            log(f"  {'':<20} sizes allowed: {size_range_text(allowed)}")
        return {
            "name": c.name, "kind": c.kind, "n_params": k,
            "parameters": {q.name: {"value": fit.values[q.name], "sd": fit.sd.get(q.name),
                                    "unit": q.unit, "absent_at": q.reference,
                                    "bounds": [q.lower, q.upper],
                                    "at_bound": q.bound_side(fit.values[q.name])} for q in c.params},
            "base_parameters": {q.name: fit.values[q.name] for q in self.base.model.base},
            "chi2": fit.chi2, "delta_chi2": gain, "aic": aic, "delta_aic": self.base.aic - aic,
            "lr_p_value": p, "null_p_value": p_null, "holdout_chi2": fit.holdout_chi2, "cv_chi2": cv,
            "at_bound": list(fit.at_bound),
            "significant": bool(sig), "verdict": why, "size_range": allowed,
            "adequate": adequate(fit.chi2, self.cfg.n_bins, k_base + k)}


@dataclass
class Choice:
    """Stage 7's output: the effect added (or None), those as well supported, and why one was held back."""

    winner: Optional[cat.Candidate]
    tied: List[str]
    withheld: Optional[str]
    trading: List[str] = field(default_factory=list)   # effects inside the specimen that explain the same curves


def choose_winner(results: Sequence[dict], cands: Sequence[cat.Candidate], fits: Mapping[str, Fit],
                  base: Sequence[cat.FreeParam], stuck: Sequence[str], use_cv: bool, log) -> Choice:
    """Among significant candidates the lowest AIC wins. Candidates within 2 AIC units have
    comparable support (Burnham & Anderson); among those the held-out specimens decide
    (cross-validated where it ran), and the report names the others."""
    sig = [r for r in results if r["significant"]]
    if not sig:
        return Choice(None, [], None)
    best = min(sig, key=lambda r: r["aic"])
    tied = [r for r in sig if r["aic"] - best["aic"] < AIC_TIE]
    judge = "cv_chi2" if use_cv else "holdout_chi2"
    if len(tied) > 1 and all(r[judge] is not None for r in tied):
        best = min(tied, key=lambda r: r[judge])
    winner = next(c for c in cands if c.name == best["name"])
    tied = [r["name"] for r in tied if r["name"] != best["name"]]
    # Two effects inside the specimen with comparable support explain the same curves: which
    # is in the specimens these curves cannot say (a 3x stiffer cortex was named cortex_strength
    # 3.0 on data made outside the project, issue 33), so neither is named; each keeps its
    # allowed sizes, and a test that loads the specimen otherwise (bending) can separate them.
    # A measuring-chain effect tied with one inside the specimen is left to the held-out
    # specimens as before: the rig can be measured on its own.
    kind = {c.name: c.kind for c in cands}
    trading = [n for n in tied if kind.get(n) == cat.KIND_SPECIMEN]
    if winner.kind == cat.KIND_SPECIMEN and trading:
        withheld = (f"{winner.name} and {', '.join(trading)} explain the same curves (within {AIC_TIE:g} AIC "
                    f"units, both inside the specimen): they trade, and these curves cannot tell which is in the "
                    f"specimens; see the sizes each allows (a second loading test, such as three-point bending, "
                    f"loads them differently)")
        log(f"not added: {withheld}")
        return Choice(None, tied, withheld, trading=[winner.name, *trading])
    # A base fit pinned to a bound is what a missing effect does (a toe softens it); the
    # effect explains it when its refit brings the base parameters inside their range.
    # If the refit is pinned too, the effect may stand in for the missing range instead.
    values = fits[winner.name].values
    base_stuck = [b for b in base if b.name in fits[winner.name].at_bound]
    if base_stuck:
        withheld = (f"{winner.name} passes the gate, but with it base parameter(s) "
                    f"{', '.join(b.name for b in base_stuck)} still sit at a bound of their range: the effect may "
                    f"stand in for the missing range; widen --free and run again (e.g. "
                    + ", ".join(f"--free {widen_suggestion(b, values[b.name])}" for b in base_stuck) + ")")
        log(f"not added: {withheld}")
        return Choice(None, tied, withheld)
    if stuck:
        log(f"with {winner.name} the base parameter(s) {', '.join(stuck)} come inside their range")
    return Choice(winner, tied, None)


# --------------------------------------------------------------------------- leftovers

def base_leftover(chi2: float, p_structured: float, alpha: float) -> dict:
    """The leftover of a model without an added effect: its residual against its own null."""
    structured = p_structured < alpha
    return {"chi2": chi2, "null_p_value": p_structured, "structured": structured,
            "verdict": NOT_EXPLAINED if structured else WITHIN_NULL}


@dataclass
class Leftovers:
    """Stage 8's output: what the added effect leaves, a second effect, the parameters' intervals."""

    leftover: dict
    second: Optional[dict] = None
    intervals: Optional[Dict[str, dict]] = None


def leftovers(cfg, bs: "BaseStage", null: NullGate, winner: Optional[cat.Candidate],
              models: Mapping[str, Model], fits: Mapping[str, Fit], des: "Design", trigger_N,
              judge: CandidateJudge, rng: np.random.Generator, log) -> Leftovers:
    """Honest leftovers: is the residual of the improved model still structured against its
    own null? If so, try a second catalogue effect under the tests the first one passed."""
    if winner is None:
        return Leftovers(base_leftover(bs.fit.chi2, null.p_structured, cfg.alpha))
    final, obj = fits[winner.name], bs.objective
    intervals = _intervals_inside_caps(obj, models[winner.name], final, cfg.null_replicates, rng)
    rest = [c for c in des.candidates if c.name != winner.name]
    alt = [Model(des.surrogate, des.base, (winner, c), trigger_N=trigger_N) for c in rest]
    chi_w, gains_w = null_improvements(obj, models[winner.name], final, alt, cfg.null_replicates, rng)
    p_left = _p_value(chi_w, final.chi2)
    leftover = {"chi2": final.chi2, "null_p_value": p_left, "structured": bool(p_left < cfg.alpha)}
    second = None
    thr2 = null_threshold(gains_w.max(axis=1), cfg.alpha) if rest else math.inf
    pair_fits = [fit_model(m2, obj, starts=pair_starts(m2, final)) for m2 in alt]
    # beside the winner, the sizes of each other effect the data allow: what a second effect
    # too small to pass its gate may still be (a frame compliance beside a toe)
    ranges = {c.name: size_range_inside_caps(obj, m2, f2, thr2) for m2, c, f2 in zip(alt, rest, pair_fits)}
    leftover["second_size_ranges"] = {k: v for k, v in ranges.items() if v is not None}
    if leftover["structured"] and rest:
        second = _second_effect(cfg, (models[winner.name], final), alt, rest, pair_fits, thr2, judge, leftover)
    else:
        leftover["verdict"] = WITHIN_NULL if not leftover["structured"] else NOT_EXPLAINED
    log(f"residual after {winner.name}: null p = {p_left:.3g}; {leftover['verdict']}")
    return Leftovers(leftover, second, intervals)


def pair_starts(pair: Model, single: Fit) -> List[Dict[str, float]]:
    """Starts of the fit of ``pair`` (the winner and a second effect beside it): the winner's
    fit (``single``) with the second effect absent and at the start grid's three points of
    its range, and every parameter where the effects are absent (the reference start of
    :func:`fit_model`). The pair's fit lies along the winner's, moved where the two trade (a
    toe shrinks as a frame compliance takes its share); the whole grid of three parameters
    cost 28 descents instead of 5."""
    (p,) = pair.candidates[-1].params
    sizes = [p.reference] + [p.lower + q * (p.upper - p.lower) for q in START_GRID]
    return ([{**single.values, p.name: float(v)} for v in sizes]
            + [pair.reference_values()])


def _second_effect(cfg, single: Tuple[Model, Fit], alt: Sequence[Model], rest: Sequence[cat.Candidate],
                   pair_fits: Sequence[Fit], thr2: float, judge: CandidateJudge,
                   leftover: dict) -> Optional[dict]:
    """The best second effect beside the winner (``alt``: the pair models, ``pair_fits``
    their fits), if it passes the tests the winner passed: the winner's null gate (``thr2``,
    the best second gain on replicates of the winner's fit), AIC, and the held-out specimens
    (cross-validated where the first was). ``leftover`` gets the try and the verdict."""
    model, final = single
    tries = [(final.chi2 - f2.chi2, c, f2, m2) for m2, c, f2 in zip(alt, rest, pair_fits)]
    g2, c2, f2, m2 = max(tries, key=lambda t: t[0])
    leftover.update({"second_threshold": thr2, "best_second": c2.name, "best_second_gain": g2})
    leftover["verdict"] = NOT_EXPLAINED
    if not (g2 > thr2 and f2.chi2 + 2 * len(f2.values) < final.chi2 + 2 * len(final.values)):
        return None
    ok, held_pair, held_single = judge.prefers_second(m2, f2, model, final)
    leftover.update({"second_held_out_chi2": held_pair, "single_held_out_chi2": held_single})
    if not ok:
        # the null gate cannot see an error the fit set shares; the held-out specimens can
        leftover["second_rejected"] = (f"{c2.name} passes the null gate and AIC but the held-out specimens "
                                       f"do not prefer it (chi2 {held_pair:.2f} against {held_single:.2f} "
                                       "with the first effect alone)")
        return None
    leftover["verdict"] = f"second effect {c2.name} explains part of the residual"
    return {"name": c2.name,
            "parameters": {q.name: {"value": f2.values[q.name], "sd": f2.sd.get(q.name),
                                    "unit": q.unit} for q in c2.params},
            "chi2": f2.chi2, "delta_chi2": g2, "held_out_chi2": held_pair}
