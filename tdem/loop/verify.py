"""The simulated check: the fitted models simulated, their errors from real curves.

When an effect was added, its simulated check must agree with the surrogate:
the simulated improved model (same packing seeds as the simulated base
model, so the packings cancel) must fit the fit set's mean curve better than
the simulated base model, on the loop's own chi2. Otherwise the effect is
withdrawn and the report says why.
"""
from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Dict, List, Optional, Sequence

import numpy as np

from tdem.loop import catalogue as cat
from tdem.loop.config import LoopConfig
from tdem.loop.curves import contact_zeroed, errors, recorded
from tdem.loop.effects import apply_chain
from tdem.loop.fit import Fit, Model
from tdem.loop.free import scene_overrides_for
from tdem.loop.gate import base_leftover
from tdem.loop.surrogate import curve_on_grid

if TYPE_CHECKING:
    from tdem.loop.loop import LoopResult
    from tdem.loop.simcache import SimCache


def verify(cfg: LoopConfig, res: "LoopResult", base, cache: "SimCache", log) -> None:
    """Simulate the fitted base model and the improved model; errors from real curves.

    The simulated curves are zeroed at first contact like the data; an
    effect the simulation does not confirm is withdrawn (:func:`_withdraw`).
    """
    seeds = list(cfg.seeds[: cfg.verify_runs])
    todo = [("base", res.base_fit, None)]
    if res.final_fit is not None:
        todo.append(("improved", res.final_fit, res.winner))
    chi: Dict[str, float] = {}
    for label, fit, win in todo:
        # measured sections: simulated at their mean aspect (the fits used each specimen's)
        ov = list(cfg.base_overrides) + list(res.geometry_overrides) + scene_overrides_for(base, fit.values, win)
        sims = cache.simulate(cfg.scene_path, [ov + [f"simulation.seed={s}"] for s in seeds])
        grids, runs = _as_compared(res, sims, fit, win)
        mean = np.nanmean(np.array(grids), axis=0)
        res.verify[label] = grids
        entry = _entry(res, seeds, mean, runs)
        if res.objective is not None:
            chi[label] = entry["chi2"] = float(np.sum(res.objective.residual(mean) ** 2))
            chi["surrogate " + label] = entry["surrogate_chi2_same_seeds"] = _surrogate_chi2(
                res, base, win, fit, len(seeds))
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
        _withdraw(res, why, cfg.alpha)


def _as_compared(res: "LoopResult", sims, fit: Fit, win: Optional[cat.Candidate]):
    """The simulated curves as the data are compared: through the winner's measuring chain,
    zeroed at first contact; on the grid and as samples within it."""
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
    return grids, runs


def _entry(res: "LoopResult", seeds: Sequence[int], mean: np.ndarray, runs: List) -> dict:
    meas = [res.report["measured_scalars"][n] for n in res.data.names]
    return {
        "seeds": seeds,
        "fit": errors(mean, res.data, res.fit_idx, meas, runs, res.rupture_drop_fraction),
        "holdout": errors(mean, res.data, res.hold_idx, meas, runs, res.rupture_drop_fraction),
    }


def _surrogate_chi2(res: "LoopResult", base, win, fit: Fit, n_seeds: int) -> float:
    """The surrogate's chi2 for the same packings (each seed's centre run plus the
    parameters' response): what the simulation is checked against, seed for seed."""
    m = Model(res.surrogate, list(base), win, trigger_N=res.trigger_N)
    runs_s = m.predict_runs(fit.values)[:n_seeds]
    with warnings.catch_warnings():   # grid points past a curve's end stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        pred = np.nanmean(np.array([curve_on_grid(d, f, res.grid_mm) for d, f in runs_s]), axis=0)
    return float(np.sum(res.objective.residual(pred) ** 2))


def _withdraw(res: "LoopResult", why: str, alpha: float) -> None:
    """The effect is not added: the model stays the base model, and its residual, tested
    against its own null, is what is left."""
    rep = res.report
    rep["withheld"] = why
    rep["withheld_effect"] = rep["effect"]
    rep["effect"] = None
    rep["effect_signature"] = None
    rep["effect_look_alikes"] = None
    rep["parameters"] = {}
    rep["refit_base_parameters"] = None
    rep["error_after"] = None
    rep["second_effect"] = None
    rep["leftover"] = base_leftover(res.base_fit.chi2, rep["null_gate"]["base_residual_p_value"], alpha)
    res.winner = None
    res.final_fit = None
