"""The loop on summary statistics: targets, their standardised residual, fits and scores.

:func:`tdem.loop.loop.run_summary_loop` runs it; the statistics are described
there. Targets are the means of rupture force (needed), rupture displacement
and initial stiffness with their sd and number of specimens.
"""
from __future__ import annotations

import math
from typing import Dict, List, Sequence, Tuple

import numpy as np
from scipy import stats

from tdem.errors import DataError
from tdem.loop import catalogue as cat
from tdem.loop.curves import mean_scalars, mean_sd
from tdem.loop.fit import AIC_TIE, Model, adequate, grid_search_fit

SUMMARY_TARGETS = ("rupture_force_N", "rupture_displacement_mm", "initial_stiffness_N_per_mm")


def summary_targets(summary) -> Dict[str, Tuple[float, float, int]]:
    """Mean, sd and number of specimens of each target the summary gives."""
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
    return targets


class SummaryObjective:
    """Each target standardised by sqrt(sd^2 / n + seed_sd^2 / n_seeds)."""

    def __init__(self, targets, seed_scalars: Sequence[dict], n_seeds: int, drop: float):
        self.targets, self.seed_scalars, self.drop = targets, list(seed_scalars), drop
        self.sig = {}
        for q, (m, sd, n) in targets.items():
            _, sd_s = mean_sd([x[q] for x in self.seed_scalars])
            self.sig[q] = math.sqrt(sd ** 2 / n + (sd_s or 0.0) ** 2 / n_seeds)

    def residual(self, runs) -> np.ndarray:
        sc = mean_scalars(runs, self.drop)
        return np.array([(sc[q] - self.targets[q][0]) / self.sig[q] if sc[q] is not None else 10.0
                         for q in self.targets])

    def describe(self, model: Model, values, chi2: float) -> dict:
        sc = mean_scalars(model.predict_runs(values), self.drop)
        return {"predicted": {q: sc[q] for q in self.targets}, "chi2": chi2}

    def errors(self, predicted) -> dict:
        """Predicted - target of each target (None where the model shows none)."""
        return {q: (predicted[q] - self.targets[q][0]) if predicted[q] is not None else None
                for q in self.targets}


def _score(cfg, obj: SummaryObjective, model: Model, c: cat.Candidate, base: Sequence[cat.FreeParam],
           bchi2: float, m_tests: int, log) -> dict:
    """A candidate's row: fitted with the base parameters, tested by LR p-value, AIC and adequacy."""
    vals, chi2 = grid_search_fit(model, obj.residual, n_per_dim=17 if len(model.params) <= 2 else 7)
    k_base, k = len(base), len(c.params)
    aic_base = bchi2 + 2 * k_base
    gain = bchi2 - chi2
    p = float(stats.chi2.sf(max(gain, 0.0), k))
    aic = chi2 + 2 * (k_base + k)
    is_adequate = adequate(chi2, len(obj.targets), k_base + k)
    ok = p < cfg.alpha / m_tests and aic < aic_base and is_adequate
    row = {"name": c.name, "kind": c.kind, "n_params": k, "adequate": is_adequate,
           "parameters": {q.name: {"value": vals[q.name], "sd": None, "unit": q.unit,
                                   "absent_at": q.reference, "bounds": [q.lower, q.upper]}
                          for q in c.params},
           "base_parameters": {q.name: vals[q.name] for q in base},
           "chi2": chi2, "delta_chi2": gain, "aic": aic, "delta_aic": aic_base - aic,
           "lr_p_value": p, "holdout_chi2": None, "cv_chi2": None, "significant": bool(ok),
           "verdict": "significant" if ok else ("p >= alpha / m" if p >= cfg.alpha / m_tests
                                                else "AIC not lower" if aic >= aic_base
                                                else "still misses the statistics"),
           **obj.describe(model, vals, chi2)}
    log(f"  {c.name:<20} chi2 {chi2:8.2f}  dAIC {aic_base - aic:+8.2f}  p {p:.2g}  {row['verdict']}")
    return row


def fit_and_score(cfg, obj: SummaryObjective, sur, base: List[cat.FreeParam],
                  cands: Sequence[cat.Candidate], log) -> dict:
    """Fit the base model and every candidate; the report's targets, fits, winner and errors."""
    targets = obj.targets
    base_model = Model(sur, base)
    bvals, bchi2 = grid_search_fit(base_model, obj.residual)
    k_base = len(base)
    log(f"base fit: chi2 = {bchi2:.2f} on {len(targets)} targets, "
        + ", ".join(f"{k} = {v:.4g}" for k, v in bvals.items()))
    m_tests = max(1, len(cands))
    results = [_score(cfg, obj, Model(sur, base, c), c, base, bchi2, m_tests, log) for c in cands]
    signif = sorted([r for r in results if r["significant"]], key=lambda r: r["aic"])
    winner = None
    if signif and (len(signif) == 1 or signif[1]["aic"] - signif[0]["aic"] >= AIC_TIE):
        winner = signif[0]["name"]
    won = next((r for r in results if r["name"] == winner), None)
    base_pred = obj.describe(base_model, bvals, bchi2)["predicted"]
    return {
        "targets": {q: {"mean": m, "sd": sd, "n": n, "sigma_of_mean_and_seeds": obj.sig[q]}
                    for q, (m, sd, n) in targets.items()},
        "base": {"parameters": {p.name: {"value": bvals[p.name], "unit": p.unit, "bounds": [p.lower, p.upper],
                                         "scene_value": p.reference} for p in base},
                 "chi2": bchi2, "aic": bchi2 + 2 * k_base, "predicted": base_pred,
                 "adequate": adequate(bchi2, len(targets), k_base)},
        "residual": {q: targets[q][0] - base_pred[q] if base_pred[q] is not None else None for q in targets},
        "effect": winner,
        "explaining_candidates": [r["name"] for r in signif],
        "parameters": won["parameters"] if won else {},
        "error_before": obj.errors(base_pred),
        "error_after": obj.errors(won["predicted"]) if won else None,
        "candidates": results,
    }
