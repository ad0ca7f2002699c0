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
5. **What is not excluded.** Every candidate, added or not, and every second
   effect beside the one added, gets the sizes the data allow: its profile
   with the base refitted, within the null gate's threshold
   (:func:`tdem.loop.gate.size_range`). Where "no effect" is allowed the upper
   end is what the curves exclude; where a base parameter moves along the
   range the curves fix only a combination of the two.

Statistics. The curve is compared on ``n_bins`` displacement bins (bin means
of force). For bin b the residual of the fitting set's mean curve is
standardised by sigma_b^2 = s_b^2 (1 / n_fit + 1 / n_seeds), where s_b^2 is
the pooled variance of the specimens about their mean and of the model's
packing seeds about theirs, smoothed over neighbouring bins and floored at
2 % of the largest mean force; chi^2 is the sum of squared standardised
residuals. A candidate is significant when its chi^2 gain over the base fit
has a p-value of at most alpha against the best gain any candidate finds on
bootstrap replicates of the fitted base model (the null gate,
:mod:`tdem.loop.gate`: the replicates carry the model mean's own error, which
every leave-one-out fold shares), its AIC = chi^2 + 2 (k_base + k) is lower
than the base model's, and its leave-one-out cross-validated chi^2 is lower
than the base model's (with cross-validation off, the held-out specimens'
chi^2 must drop instead). Among significant candidates the lowest AIC wins;
candidates within 2 AIC units of it count as equally supported and the
cross-validated (or held-out) chi^2 decides between them. The winner is then
simulated (``--verify-runs``) and withdrawn if the simulation disagrees with
the surrogate. The final fits use the fitting specimens only, so the held-out
errors are out of sample for the parameters (not for the choice of effect).

Modules, by stage: base parameters :mod:`tdem.loop.free`; curves, first
contact and scalars :mod:`tdem.loop.curves`; the model and its fits
:mod:`tdem.loop.fit`; the null gate, the candidates' scores and the
leftovers :mod:`tdem.loop.gate`; the simulated check :mod:`tdem.loop.verify`;
the loop on summary statistics :mod:`tdem.loop.summary`. This module runs
the stages in order: :func:`prepare_measured`, :func:`simulate_design`,
:func:`fit_base`, the candidates' fits, :func:`tdem.loop.gate.null_gate`,
:class:`tdem.loop.gate.CandidateJudge`, :func:`tdem.loop.gate.choose_winner`,
:func:`tdem.loop.gate.leftovers`, the report and :func:`tdem.loop.verify.verify`.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tdem.errors import DataError
from tdem.loop import catalogue as cat
from tdem.loop import gate as gt
from tdem.loop import summary as sm
from tdem.loop.config import MIN_CENTRE_SEEDS, LoopConfig, centre_seeds, default_cache_dir
from tdem.loop.curves import CurveSet, cell_means, contact_zeroed, errors, scalar_residuals, scalars
from tdem.loop.effects import estimate_noise_sd
from tdem.loop.fit import Fit, Model, Objective, adequate, fit_model
from tdem.loop.free import CENTRE_MOVED, override_value, resolve_free, widen_suggestion
from tdem.loop.simcache import SimCache
from tdem.loop.surrogate import CurveSurrogate, build_surrogate, curve_on_grid, design_overrides
from tdem.loop.verify import verify
from tdem.measure.curve import RUPTURE_DROP_FRACTION, TRIGGER_FRACTION, bin_curve, find_rupture

# the loop's API as tdem.loop.cli, the tests and docs/loop_cases reach it, from the stages' modules
from tdem.loop.config import CACHE_FOLDER  # noqa: F401
from tdem.loop.curves import recorded, zeroed_coarse as _zeroed_coarse  # noqa: F401
from tdem.loop.free import (DEFAULT_FREE, default_free, default_free_keys, parse_free,  # noqa: F401
                            scene_calibration_free)


# --------------------------------------------------------------------------- the loop's scene and design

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
    geometry_overrides: List[str] = field(default_factory=list)   # the measured section, for the simulated check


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
            cand = dataclasses.replace(cand, params=ps)
        cands.append(cand)
    return cands


def design(cfg: LoopConfig, cands: Sequence[cat.Candidate]):
    """Base parameters, surrogate rows and the override set of every design run."""
    base = resolve_free(cfg.scene_path, cfg.free, cfg.base_overrides)
    # every run sits at the centre of the base parameters that the scene does not hold already
    common = list(cfg.base_overrides) + [f"{p.name}={override_value(p, p.reference)}"
                                         for p in base if p.description == CENTRE_MOVED]
    rows = [(p.name, p.reference, p.levels, (lambda v, p=p: [f"{p.name}={override_value(p, v)}"]))
            for p in base]
    for c in cands:
        if c.kind == cat.KIND_SPECIMEN:
            for p in c.params:
                rows.append((p.name, p.reference, p.levels,
                             (lambda v, c=c, p=p: c.scene_overrides({**{q.name: q.reference for q in c.params},
                                                                    p.name: v}))))
    return base, rows, design_overrides(common, cfg.seeds, rows, cfg.level_seeds)


def with_centre_seeds(cfg: LoopConfig, n_fit: int, log) -> LoopConfig:
    """``cfg`` with its centre seeds: as given, or twice the fit specimens (:func:`centre_seeds`)."""
    if cfg.seeds is not None:
        return cfg
    seeds = centre_seeds(n_fit)
    if cfg.level_seeds > len(seeds):
        raise DataError(f"level_seeds = {cfg.level_seeds}: more than the {len(seeds)} centre seeds; "
                        f"give --seeds or fewer --level-seeds")
    log(f"centre seeds 1-{len(seeds)}: twice the {n_fit} fit specimens (at least {MIN_CENTRE_SEEDS}), so the "
        f"model mean is known better than the data mean; --seeds sets them")
    return dataclasses.replace(cfg, seeds=seeds)


def design_runs(cfg: LoopConfig) -> List[List[str]]:
    """Override sets the loop will simulate for ``cfg`` (to warm a cache in one parallel batch;
    ``cfg.seeds`` must be given)."""
    if cfg.seeds is None:
        raise ValueError("design_runs needs cfg.seeds (the default follows the specimens)")
    _, geo = loading_stop_mm(cfg.scene_path, cfg.base_overrides)
    return design(cfg, select_candidates(cfg, geo, 1.0, 1.0))[2]


@dataclass
class Design:
    """The design stage's output: what the loop tries, and the surrogate of its simulations."""

    candidates: List[cat.Candidate]
    base: List[cat.FreeParam]
    cache: SimCache
    surrogate: CurveSurrogate
    sim_seconds: float
    n_runs: int
    geometry_overrides: List[str] = field(default_factory=list)   # the measured mean section, simulated


ASPECT = "section_aspect"          # elliptical_section's parameter: loaded axis / transverse axis


def simulate_design(cfg: LoopConfig, geo, grid, rupture_displacement_mm: float, rupture_force_N: float,
                    log, aspects: Optional[Sequence[float]] = None) -> Design:
    """Pick the candidates, run (or load) the surrogate's design simulations and build the surrogate.

    With measured section aspects the elliptical section is simulated whether or not it is a
    candidate, and enters the model as a known quantity (:func:`_with_measured_aspects`)."""
    cands = select_candidates(cfg, geo, rupture_displacement_mm, rupture_force_N)
    simulated = list(cands)
    geometry = []
    if aspects is not None:
        cands = [c for c in cands if c.name != "elliptical_section"]
        section = cat.build_catalogue(geo, rupture_displacement_mm, rupture_force_N)["elliptical_section"]
        simulated = cands + [section]
        geometry = section.scene_overrides({ASPECT: float(np.mean(aspects))})
    base, rows, sets = design(cfg, simulated)
    cache = SimCache(cfg.cache_dir or default_cache_dir(), workers=cfg.workers, log=log, runner=cfg.runner)
    log(f"surrogate: {len(sets)} design runs ({len(cfg.seeds)} seeds at the centre)")
    t_sim = time.perf_counter()
    sims = cache.simulate(cfg.scene_path, sets)
    sim_seconds = time.perf_counter() - t_sim
    sur = build_surrogate(grid, [(s.displacement_mm, s.force_N) for s in sims], len(cfg.seeds), rows,
                          cfg.level_seeds)
    if aspects is not None:
        sur = _with_measured_aspects(sur, aspects, log)
    return Design(cands, base, cache, sur, sim_seconds, len(sets), geometry)


def _with_measured_aspects(sur: CurveSurrogate, aspects: Sequence[float], log) -> CurveSurrogate:
    """The surrogate of the measured specimens' sections: used, not fitted.

    The surrogate is additive, so the fit set's mean curve at the specimens' own aspects is
    the centre plus the mean of the aspect's responses at each specimen's aspect; that mean
    goes into every centre run, and the aspect leaves the free parameters."""
    resp = sur.responses[ASPECT]
    lo, hi = float(resp.values[0]), float(resp.values[-1])
    outside = [r for r in aspects if not lo - 1e-9 <= r <= hi + 1e-9]
    if outside:
        raise DataError(f"measured section aspect(s) {', '.join(f'{r:.3g}' for r in outside)} (loaded axis / "
                        f"transverse axis) lie outside the elliptical section's simulated {lo:g}-{hi:g}; the "
                        "loop does not extrapolate: check the axes' order (loaded axis first) or model the "
                        "section in the scene")
    offset = np.mean([resp.delta(r) for r in aspects], axis=0)
    log(f"measured section aspects used, not fitted: mean {np.mean(aspects):.4g} "
        f"(range {min(aspects):.4g}-{max(aspects):.4g}); their mean response moves the model's force by "
        f"up to {np.abs(offset).max():.3g} N")
    return CurveSurrogate(sur.grid_mm, sur.centre_runs + offset[None, :],
                          {k: v for k, v in sur.responses.items() if k != ASPECT})


# --------------------------------------------------------------------------- measured curves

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


@dataclass
class MeasuredSet:
    """The measured curves as the loop compares them: scaled, zeroed at first contact, on the grid."""

    data: CurveSet                      # names, zeroed curves, grid, cell means on the grid
    scalars: List[dict]                 # each specimen's rupture point, stiffness, post-peak drop
    trigger_N: float                    # the first-contact force of data and model alike
    contact_zero_mm: List[float]        # where first contact lay on each curve as read
    diameters_mm: Optional[List[float]]     # measured diameters (curves scaled to the model's), or None
    aspects: Optional[List[float]]          # measured section aspects (loaded / transverse axis), or None
    fit_idx: List[int]
    hold_idx: List[int]

    @property
    def names(self) -> List[str]:
        return self.data.names

    def mean_rupture(self) -> Tuple[float, float]:
        """Mean rupture displacement (mm) and force (N): where the chain candidates' bounds sit."""
        f_r = float(np.mean([s["rupture_force_N"] for s in self.scalars if s["rupture_force_N"] is not None]))
        d_r = float(np.mean([s["rupture_displacement_mm"] for s in self.scalars
                             if s["rupture_displacement_mm"] is not None]))
        return d_r, f_r


def _check_specimens(cfg: LoopConfig, specimens) -> None:
    if len(specimens) < 2:
        raise DataError(f"the loop needs at least two measured specimens, got {len(specimens)}")
    if cfg.holdout < 0 or len(specimens) - cfg.holdout < 2:
        raise DataError(f"--holdout {cfg.holdout} leaves fewer than two of {len(specimens)} "
                        f"specimens for fitting")


def _every_or_none(names, given, key: str, what: str) -> bool:
    have = [key in g for g in given]
    if any(have) and not all(have):
        missing = [nm for nm, h in zip(names, have) if not h]
        raise DataError(f"measured {what} given for some specimens but not for {', '.join(missing)}; "
                        f"give every specimen's {what} or none")
    return all(have)


def _to_model_geometry(specimens, curves, geo, log):
    """Measured geometry is used, not fitted. Each curve goes to the model's diameter by
    geometric similarity (displacement and force x D_model / D, equal length), and the
    diameter_scaling candidate is not tried. With the axes of an elliptical section (loaded
    axis first) D is the equal-area diameter sqrt(a b), as the catalogue's elliptical section
    keeps the area, and the aspect a / b is returned for the model. Returns the curves, the
    diameters used (or None) and the aspects (or None)."""
    names = [s.name for s in specimens]
    given = [getattr(s, "geometry", None) or {} for s in specimens]
    with_axes = _every_or_none(names, given, "axes_mm", "section axes")
    if not (_every_or_none(names, given, "diameter_mm", "diameters") or with_axes):
        return curves, None, None
    if with_axes:
        diam = [math.sqrt(g["axes_mm"][0] * g["axes_mm"][1]) for g in given]
        aspects = [g["axes_mm"][0] / g["axes_mm"][1] for g in given]
        log("measured section axes used: " + ", ".join(
            f"{nm} {g['axes_mm'][0]:.4g} x {g['axes_mm'][1]:.4g} mm (equal-area {d:.4g} mm, aspect {r:.4g})"
            for nm, g, d, r in zip(names, given, diam, aspects))
            + f"; curves scaled to the model's {geo.diameter_mm:.4g} mm")
    else:
        diam, aspects = [g["diameter_mm"] for g in given], None
        log("measured diameters used: " + ", ".join(f"{nm} {d:.4g} mm" for nm, d in zip(names, diam))
            + f"; curves scaled to the model's {geo.diameter_mm:.4g} mm")
    ratio = [geo.diameter_mm / d for d in diam]
    return [(d * r, f * r) for (d, f), r in zip(curves, ratio)], diam, aspects


def prepare_measured(cfg: LoopConfig, specimens, stop_mm: float, geo, drop: float, log) -> MeasuredSet:
    """Stage 1: the measured curves at the model's diameter, from first contact, on the loop's grid."""
    _check_specimens(cfg, specimens)
    names = [s.name for s in specimens]
    curves = [(np.asarray(s.displacement_mm, float), np.asarray(s.force_N, float)) for s in specimens]
    curves, diameters, aspects = _to_model_geometry(specimens, curves, geo, log)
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
    return MeasuredSet(data, meas_sc, f_t, zeros, diameters, aspects,
                       list(range(n - cfg.holdout)), list(range(n - cfg.holdout, n)))


# --------------------------------------------------------------------------- the loop

@dataclass
class BaseStage:
    """Stage 3's output: the base model fitted on the fitting specimens."""

    objective: Objective
    model: Model
    fit: Fit
    centre_runs: np.ndarray     # the surrogate's centre seeds, zeroed at first contact as the data
    at_bound: List[str]         # base parameters fitted to a bound of their range

    @property
    def aic(self) -> float:
        return self.fit.chi2 + 2 * len(self.model.base)


def fit_base(cfg: LoopConfig, meas: MeasuredSet, des: Design, log) -> BaseStage:
    """Stage 3: fit the declared base parameters to the fitting set's mean curve."""
    sur, grid, f_t = des.surrogate, meas.data.grid_mm, meas.trigger_N
    zeroed_centre = np.array([curve_on_grid(*contact_zeroed(grid, c, f_t), grid) for c in sur.centre_runs])
    obj = Objective(meas.data, meas.fit_idx, meas.hold_idx, sur, cfg.n_bins, zeroed_centre)
    base_model = Model(sur, des.base, trigger_N=f_t)
    base_fit = fit_model(base_model, obj)
    log(f"base fit: chi2 = {base_fit.chi2:.2f} on {cfg.n_bins} bins, "
        + ", ".join(f"{k} = {v:.4g}" for k, v in base_fit.values.items()))
    n_fit = len(meas.fit_idx)
    log(f"model mean from {sur.n_seeds} centre packings, data mean from {n_fit} specimens: the model "
        f"mean's error is {math.sqrt(n_fit / sur.n_seeds):.2f} x the data mean's"
        # One model mean serves every comparison, so its error is shared by all of them: on the
        # analytic stand-in's 20 null datasets with one model, 6 seeds against 5 fit specimens
        # added an effect to 3 of 20, 12 seeds to 1 (docs/loop.md, "The null over 20 datasets")
        + ("" if sur.n_seeds >= 2 * n_fit else
           f" (give at least {2 * n_fit} --seeds, twice the fit specimens, to keep it from making false discoveries)"))
    stuck = list(base_fit.at_bound)
    for p in des.base:
        if p.name in stuck:
            log(f"base parameter {p.name} is at a bound of its range: widen it, e.g. --free "
                f"{widen_suggestion(p, base_fit.values[p.name])}; no effect is attributed until it is inside")
    return BaseStage(obj, base_model, base_fit, zeroed_centre, stuck)


WIDEN_ROUNDS = 3   # a capped chain parameter's range is doubled at most this often (and to its limit)


def widen_capped_chain_effects(cands: List[cat.Candidate], models: Dict[str, Model], fits: Dict[str, Fit],
                               obj: Objective, make_model, log) -> Dict[str, List[float]]:
    """Move the cap of a measuring-chain parameter that its fit reached, and fit again.

    A chain effect's range scales with the measured rupture point (a toe up
    to half the mean rupture displacement); it is a guard, not knowledge. A
    fit at the cap gives a size that is only a limit and an interval that
    collapses onto it: fresh packings that rupture early put the cap at
    1.255 mm, and a planted 1.2 mm toe was fitted 1.26 mm, interval 1.26-1.26.
    Chain effects need no simulation, so the range is doubled (up to where
    the effect would explain the whole measurement) before the null gate is
    drawn, and the gate's replicates see the range the candidate is scored
    with. ``cands``, ``models`` and ``fits`` are updated in place; returns
    {parameter: [scene cap, cap used]}.
    """
    out: Dict[str, List[float]] = {}
    for i, c in enumerate(cands):
        if c.kind != cat.KIND_CHAIN:
            continue
        for _ in range(WIDEN_ROUNDS):
            f = fits[c.name]
            if not any(p.bound_side(f.values[p.name]) == "upper" and p.can_widen() for p in c.params):
                break
            c, moved = cat.widened(c)
            cands[i], models[c.name] = c, make_model(c)
            fits[c.name] = fit_model(models[c.name], obj)
            for k, (old, new) in moved.items():
                out.setdefault(k, [old, new])[1] = new
                log(f"{c.name}: {k} was fitted at the cap {old:.4g} of its range; cap moved to {new:.4g}, fitted "
                    f"{fits[c.name].values[k]:.4g}")
    return out


def run_loop(cfg: LoopConfig, specimens, log=print) -> LoopResult:
    """The whole loop on measured curves (``specimens``: objects with name, displacement_mm, force_N)."""
    t0 = time.perf_counter()
    stop_mm, geo, drop = loop_scene(cfg.scene_path, cfg.base_overrides)
    meas = prepare_measured(cfg, specimens, stop_mm, geo, drop, log)
    cfg = with_centre_seeds(cfg, len(meas.fit_idx), log)
    # the model is fitted to the fit set's mean curve: the mean response at the fit set's aspects
    fit_aspects = None if meas.aspects is None else [meas.aspects[i] for i in meas.fit_idx]
    des = simulate_design(cfg, geo, meas.data.grid_mm, *meas.mean_rupture(), log, aspects=fit_aspects)
    if meas.diameters_mm is not None:
        des.candidates = [c for c in des.candidates if c.name != "diameter_scaling"]
    bs = fit_base(cfg, meas, des, log)
    rng = np.random.default_rng(cfg.null_seed)
    models = {c.name: Model(des.surrogate, des.base, c, trigger_N=meas.trigger_N) for c in des.candidates}
    fits: Dict[str, Fit] = {c.name: fit_model(models[c.name], bs.objective) for c in des.candidates}
    widened = widen_capped_chain_effects(des.candidates, models, fits, bs.objective,
                                         lambda c: Model(des.surrogate, des.base, c, trigger_N=meas.trigger_N), log)
    null = gt.null_gate(bs.objective, bs.model, bs.fit, [models[c.name] for c in des.candidates],
                        cfg.null_replicates, cfg.alpha, rng, log)
    judge = gt.CandidateJudge(cfg, meas.data, des.surrogate, bs, null)
    results = [judge.score(c, models[c.name], fits[c.name], log) for c in des.candidates]
    choice = gt.choose_winner(results, des.candidates, fits, des.base, bs.at_bound, judge.use_cv, log)
    left = gt.leftovers(cfg, bs, null, choice.winner, models, fits, des, meas.trigger_N, judge, rng, log)
    report = _curve_report(cfg, meas, des, bs, null, judge.cv_base, results, choice, left, fits, drop)
    report["widened_bounds"] = widened
    final = fits[choice.winner.name] if choice.winner else None
    res = LoopResult(report, meas.data, meas.data.grid_mm, bs.fit, final, choice.winner,
                     meas.fit_idx, meas.hold_idx)
    res.surrogate_sd = des.surrogate.seed_sd
    res.surrogate = des.surrogate
    res.objective = bs.objective
    res.trigger_N = meas.trigger_N
    res.rupture_drop_fraction = drop
    res.geometry_overrides = des.geometry_overrides
    if cfg.verify_runs > 0:
        verify(cfg, res, des.base, des.cache, log)
    report["timing"]["total_wall_s"] = time.perf_counter() - t0
    report["timing"]["simulations_run"] = des.cache.runs_done
    return res


def _errors_pair(fit: Fit, meas: MeasuredSet, drop: float) -> dict:
    """A fit's errors on the fitting and on the held-out specimens."""
    return {part: errors(fit.curve, meas.data, idx, meas.scalars, fit.runs, drop)
            for part, idx in (("fit", meas.fit_idx), ("holdout", meas.hold_idx))}


def _curve_report(cfg: LoopConfig, meas: MeasuredSet, des: Design, bs: BaseStage, null: gt.NullGate,
                  cv_base, results, choice: gt.Choice, left: gt.Leftovers, fits: Dict[str, Fit],
                  drop: float) -> dict:
    """loop_report.json of the loop on curves, before the simulated check. Long because it is
    one flat document of every stage's outcome, in the order the report file shows them."""
    names, data, winner, base_fit = meas.names, meas.data, choice.winner, bs.fit
    fit_idx, hold_idx, n = meas.fit_idx, meas.hold_idx, len(meas.names)
    final = fits[winner.name] if winner else None
    grid, sur, n_fit = data.grid_mm, des.surrogate, len(fit_idx)
    noise = [estimate_noise_sd(f) for _, f in data.curves]
    return {
        "scene": str(cfg.scene_path),
        "base_overrides": list(cfg.base_overrides),
        "specimens": {"fit": [names[i] for i in fit_idx], "holdout": [names[i] for i in hold_idx]},
        "grid_mm": [float(grid[0]), float(grid[-1]), int(grid.size)],
        "n_bins": cfg.n_bins,
        "seeds": list(cfg.seeds),
        "alpha": cfg.alpha,
        "trigger_force_N": meas.trigger_N,
        "rupture_drop_fraction": drop,
        "contact_zero_mm": {nm: float(z) for nm, z in zip(names, meas.contact_zero_mm)},
        "measured_diameters_mm": (dict(zip(names, meas.diameters_mm))
                                  if meas.diameters_mm is not None else None),
        "measured_section_aspects": (dict(zip(names, meas.aspects)) if meas.aspects is not None else None),
        "null_gate": {"replicates": cfg.null_replicates, "threshold_delta_chi2": null.threshold,
                      "centre_seeds": sur.n_seeds, "fit_specimens": n_fit,
                      "model_mean_error_over_data_mean_error": math.sqrt(n_fit / sur.n_seeds),
                      "base_residual_p_value": null.p_structured},
        "at_bound": bs.at_bound,
        "at_bound_with_effect": (list(fits[winner.name].at_bound) if winner else None),
        "withheld": choice.withheld,
        "leftover": left.leftover,
        "second_effect": left.second,
        "base": {"parameters": {p.name: {"value": base_fit.values[p.name], "sd": base_fit.sd.get(p.name),
                                         "unit": p.unit, "bounds": [p.lower, p.upper],
                                         "scene_value": p.reference,
                                         "at_bound": p.name in bs.at_bound} for p in des.base},
                 "chi2": base_fit.chi2, "aic": bs.aic, "holdout_chi2": base_fit.holdout_chi2,
                 "cv_chi2": cv_base,
                 "adequate": adequate(base_fit.chi2, cfg.n_bins, len(des.base))},
        "residual": {
            "scalars_fit": scalar_residuals(base_fit.runs, fit_idx, meas.scalars, drop),
            "scalars_holdout": scalar_residuals(base_fit.runs, hold_idx, meas.scalars, drop)
            if hold_idx else None,
            "mean_curve_N": (data.on_grid[fit_idx].mean(0) - base_fit.curve).tolist(),
            "per_specimen_rms_N": {names[i]: float(np.sqrt(np.nanmean((data.on_grid[i] - base_fit.curve) ** 2)))
                                   for i in range(n)},
        },
        # the same scalar parts after the effect, with their uncertainty: a chain effect cannot
        # change the rupture force, but the base parameters it frees from a bound can
        "residual_after": ({"scalars_fit": scalar_residuals(final.runs, fit_idx, meas.scalars, drop),
                            "scalars_holdout": scalar_residuals(final.runs, hold_idx, meas.scalars, drop)
                            if hold_idx else None} if final else None),
        "measured_scalars": {names[i]: meas.scalars[i] for i in range(n)},
        "force_noise_sd_N": {names[i]: noise[i] for i in range(n)},
        "effect": winner.name if winner else None,
        "effect_signature": winner.signature if winner else None,
        "effect_look_alikes": (winner.look_alikes or None) if winner else None,
        "comparable_candidates": choice.tied,
        "trading_effects": choice.trading,
        "parameters": _effect_parameters(cfg, winner, results, left),
        "refit_base_parameters": {p.name: final.values[p.name] for p in des.base} if final else None,
        "error_before": _errors_pair(base_fit, meas, drop),
        "error_after": _errors_pair(final, meas, drop) if final else None,
        "candidates": results,
        "timing": {"simulations": des.n_runs, "simulations_run": des.cache.runs_done,
                   "simulation_wall_s": des.sim_seconds, "total_wall_s": None},
    }


def _effect_parameters(cfg: LoopConfig, winner, results, left: gt.Leftovers) -> dict:
    """The added effect's parameters: the fit, the bootstrap and the interval the report states."""
    if winner is None:
        return {}
    row = next(r for r in results if r["name"] == winner.name)
    return {k: {**v, "bootstrap": left.intervals.get(k),
                "interval": gt.interval_to_take(winner.kind, left.intervals.get(k), row["size_range"], cfg.alpha)}
            for k, v in row["parameters"].items()}


# --------------------------------------------------------------------------- summary statistics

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
    units (:mod:`tdem.loop.summary`).
    """
    t0 = time.perf_counter()
    stop_mm, geo, drop = loop_scene(cfg.scene_path, cfg.base_overrides)
    targets = sm.summary_targets(summary)
    # every specimen behind the statistics is a fit specimen (there is no held-out set)
    cfg = with_centre_seeds(cfg, targets["rupture_force_N"][2], log)
    grid = np.linspace(0.95 * stop_mm / cfg.n_grid, 0.95 * stop_mm, cfg.n_grid)
    f_r = targets["rupture_force_N"][0]
    d_r = targets.get("rupture_displacement_mm", (0.5 * stop_mm,))[0]
    des = simulate_design(cfg, geo, grid, d_r, f_r, log)
    obj = sm.SummaryObjective(targets, [scalars(grid, c, drop) for c in des.surrogate.centre_runs],
                              des.surrogate.n_seeds, drop)
    rep = sm.fit_and_score(cfg, obj, des.surrogate, des.base, des.candidates, log)
    return {
        "mode": "summary statistics",
        "source": summary.source,
        "scene": str(cfg.scene_path),
        "rupture_drop_fraction": drop,
        "base_overrides": list(cfg.base_overrides),
        **rep,
        "seed_scalars": obj.seed_scalars,
        "timing": {"simulations": des.n_runs, "simulations_run": des.cache.runs_done,
                   "simulation_wall_s": des.sim_seconds, "total_wall_s": time.perf_counter() - t0},
    }
