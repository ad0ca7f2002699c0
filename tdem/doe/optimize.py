"""Settings that hit a target response: Derringer-Suich desirability, many local starts.

For a "target is best" goal, d(y) = ((y - lo) / (T - lo))^s for lo <= y <= T,
((hi - y) / (hi - T))^t for T <= y <= hi and 0 outside (Derringer & Suich
1980), with lo and hi the smallest and largest observed responses unless
given (Design-Expert's default). d is maximised over the design region
(coded box, by default the factorial cube +-1) with L-BFGS-B from a Latin
hypercube of starting points. Many settings reach d = 1 (a whole level set
of the surface hits the target), so solutions are listed by desirability
and then by distance from the design centre, where the model is best
supported, keeping only settings at least ``min_distance`` apart (coded).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from tdem import io as tio
from tdem.doe.analysis import SurfaceModel
from tdem.doe.designs import relative_error_pct
from tdem.doe.study import DesignRun, Study, format_override, unit_label
from tdem.errors import DataError


def desirability_target(y, lo: float, target: float, hi: float, s: float = 1.0, t: float = 1.0) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    d = np.zeros_like(y)
    below = (y >= lo) & (y <= target)
    above = (y > target) & (y <= hi)
    if target > lo:
        d[below] = ((y[below] - lo) / (target - lo)) ** s
    else:
        d[below] = 1.0
    if hi > target:
        d[above] = ((hi - y[above]) / (hi - target)) ** t
    return d


@dataclass
class Solution:
    coded: np.ndarray
    actual: np.ndarray
    predicted: float               # the first target's response
    desirability: float            # overall: geometric mean of the partial desirabilities
    predictions: Dict[str, float] = field(default_factory=dict)
    partial: Dict[str, float] = field(default_factory=dict)

    def as_dict(self, model: SurfaceModel) -> dict:
        return {"coded": {c: float(v) for c, v in zip(model.codes, self.coded)},
                "actual": {c: float(v) for c, v in zip(model.codes, self.actual)},
                "units": {f.code: f.unit for f in model.factors},
                "predicted": self.predicted, "unit": model.unit, "desirability": self.desirability,
                "predictions": dict(self.predictions), "partial_desirability": dict(self.partial)}


def optimize_target(model: SurfaceModel, target: float, lo: Optional[float] = None, hi: Optional[float] = None,
                    region=None, n_starts: int = 100, seed: int = 0, n_solutions: int = 10,
                    min_distance: float = 0.1) -> List[Solution]:
    """One response to one target value; limits default to the observed range."""
    ymin, ymax = float(np.min(model.y)), float(np.max(model.y))
    lo = min(ymin, target) if lo is None else float(lo)
    hi = max(ymax, target) if hi is None else float(hi)
    return optimize_targets([model], [(target, lo, hi)], region, n_starts, seed, n_solutions, min_distance)


def optimize_targets(models: Sequence[SurfaceModel], goals: Sequence[tuple], region=None, n_starts: int = 100,
                     seed: int = 0, n_solutions: int = 10, min_distance: float = 0.1) -> List[Solution]:
    """Settings that maximise the overall desirability D = (d_1 ... d_n)^(1/n) (Derringer-Suich).

    ``models`` share one design (the same factors, in one order); ``goals``
    holds (target, lo, hi) per model. Every start first walks down the sum
    of squared scaled distances to the targets (smooth, never flat), then
    climbs D itself, so starts where some d_i = 0 still arrive.
    """
    from scipy import optimize
    from scipy.stats import qmc
    m0 = models[0]
    for m in models[1:]:
        if m.codes != m0.codes:
            raise DataError(f"the models of {m0.response} and {m.response} have different factors "
                            f"({', '.join(m0.codes)} against {', '.join(m.codes)}); fit them to one design")
    k = len(m0.factors)
    region = region or m0.design_region or [(-1.0, 1.0)] * k
    bounds = np.array(region, dtype=float)
    forms = [m.quadratic_form() for m in models]
    goals = [(float(t), float(lo), float(hi)) for t, lo, hi in goals]
    for m, (t, lo, hi) in zip(models, goals):
        if not lo <= t <= hi:
            raise DataError(f"target {m.response} = {t:g} {m.unit} lies outside the desirability limits "
                            f"[{lo:g}, {hi:g}] {m.unit}; give limits around it (with tdem calibrate: its sd)")
        if lo == hi:
            raise DataError(f"desirability limits of {m.response} are equal; give lower and upper limits around "
                            f"the target (with tdem calibrate: its sd)")
    scales = [max(hi - t, t - lo) or 1.0 for t, lo, hi in goals]

    def predict(x):
        return np.array([b0 + b @ x + x @ B @ x for b0, b, B in forms])

    def overall(x):
        y = predict(x)
        d = [float(desirability_target([yi], lo, t, hi)[0]) for yi, (t, lo, hi) in zip(y, goals)]
        return float(np.prod(d)) ** (1.0 / len(d)), d, y

    def distance_and_grad(x):
        val, grad = 0.0, np.zeros_like(x)
        for (b0, b, B), (t, _, _), s in zip(forms, goals, scales):
            r = (b0 + b @ x + x @ B @ x - t) / s
            val += r * r
            grad += 2 * r * (b + 2 * B @ x) / s
        return val, grad

    starts = qmc.scale(qmc.LatinHypercube(d=k, seed=seed).random(n_starts), bounds[:, 0], bounds[:, 1])
    found = []
    for x0 in starts:
        x = np.clip(optimize.minimize(distance_and_grad, x0, jac=True, method="L-BFGS-B", bounds=bounds).x,
                    bounds[:, 0], bounds[:, 1])
        if len(models) > 1 or overall(x)[0] < 1.0:
            # D is piecewise smooth: a derivative-free polish from where the distance walk ended
            r = optimize.minimize(lambda z: -overall(np.clip(z, bounds[:, 0], bounds[:, 1]))[0], x,
                                  method="Powell", bounds=bounds, options={"xtol": 1e-6, "ftol": 1e-9})
            if -r.fun > overall(x)[0] + 1e-12:      # D is flat (0) far from the targets: keep the walk's end
                x = np.clip(r.x, bounds[:, 0], bounds[:, 1])
        found.append(x)
    found = np.array(found)
    scored = [overall(x) for x in found]
    dvals = np.array([s[0] for s in scored])
    dist = np.array([distance_and_grad(x)[0] for x in found])
    # best D first; among equal D (all 0 when no setting reaches every target's limits) the nearest to the
    # targets; then the nearest to the design centre, where the model is best supported
    order = np.lexsort((np.linalg.norm(found, axis=1), np.round(dist, 9), -np.round(dvals, 6)))
    sols: List[Solution] = []
    for i in order:
        if any(np.linalg.norm(found[i] - s.coded) < min_distance for s in sols):
            continue
        D, d, y = scored[i]
        sols.append(Solution(found[i], m0.to_actual(found[i][None, :])[0], float(y[0]), float(D),
                             {m.response: float(v) for m, v in zip(models, y)},
                             {m.response: float(v) for m, v in zip(models, d)}))
        if len(sols) >= n_solutions:
            break
    return sols


def parse_at(text: str, model: SurfaceModel) -> np.ndarray:
    """'L=0.78,B=0.47,H=5.21e7,G=4.61e7' (actual units of the model's factors) -> actual vector."""
    vals: Dict[str, float] = {}
    for part in text.split(","):
        if "=" not in part:
            raise DataError(f"--at {text!r}: each item must be CODE=VALUE (actual units), e.g. L=0.78")
        k, v = part.split("=", 1)
        try:
            vals[k.strip()] = float(v)
        except ValueError:
            raise DataError(f"--at: value of {k.strip()!r} is not a number: {v!r}") from None
    missing = [c for c in model.codes if c not in vals]
    extra = [c for c in vals if c not in model.codes]
    if missing or extra:
        raise DataError(f"--at must give every model factor ({', '.join(model.codes)}); "
                        f"missing: {', '.join(missing) or 'none'}; unknown: {', '.join(extra) or 'none'}")
    return np.array([vals[c] for c in model.codes])


def load_model(path, which: str = "reduced") -> SurfaceModel:
    """A model.json, a folder holding one, or a sweep folder (analysed on the fly as a CCD)."""
    p = Path(path)
    if p.is_dir() and (p / "model.json").exists():
        p = p / "model.json"
    if p.is_dir():
        from tdem.doe import analysis as an
        ds = an.load_dataset(p)
        res = an.analyze_surface(ds)
        return {"reduced": res.model, "full": res.full_model, "truncated": res.truncated_model}[which]
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise DataError(f"{p} does not exist; give a sweep folder, an analysis folder or a model.json") from None
    except json.JSONDecodeError as err:
        raise DataError(f"{p}: not a model.json ({err})") from None
    if d.get("kind") == "path":
        raise DataError(f"{p} is a path analysis; optimisation needs a response-surface model (analyse a CCD)")
    if which == "full" and "full_quadratic" in d:
        d = {**d["full_quadratic"], "study": d.get("study")}
    elif which == "truncated" and "truncated_full_quadratic" in d:
        d = {**d["truncated_full_quadratic"], "study": d.get("study")}
    return SurfaceModel.from_json(d)


def gap_line(predicted: float, target: float, unit: str) -> str:
    gap = predicted - target
    return (f"model prediction {predicted:.4g} {unit} vs target {target:g} {unit}: gap {gap:+.3g} {unit} "
            f"({100 * gap / target:+.2f} %)")


@dataclass
class Validation:
    values: List[float]
    seeds: List[int]
    mean: float
    sd: float
    ci95: tuple
    pi95: tuple
    target: float
    predicted: float
    relative_error_pct: float
    failed: Dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"values": self.values, "seeds": self.seeds, "mean": self.mean, "sd": self.sd,
                "ci95_of_mean": list(self.ci95), "interval95_one_run": list(self.pi95), "target": self.target,
                "predicted": self.predicted, "relative_error_pct": self.relative_error_pct, "failed": self.failed}


def validation_stats(values: Sequence[float], target: float, predicted: float, seeds=()) -> Validation:
    from scipy import stats
    v = np.asarray(values, dtype=float)
    n = len(v)
    if n == 0:
        raise DataError("no validation run finished; see the validation folder's runs.csv for the errors")
    mean = float(v.mean())
    sd = float(v.std(ddof=1)) if n > 1 else float("nan")
    if n > 1:
        tq = float(stats.t.ppf(0.975, n - 1))
        ci = (mean - tq * sd / math.sqrt(n), mean + tq * sd / math.sqrt(n))
        pi = (mean - tq * sd * math.sqrt(1 + 1 / n), mean + tq * sd * math.sqrt(1 + 1 / n))
    else:
        ci = pi = (float("nan"), float("nan"))
    return Validation([float(x) for x in v], list(seeds), mean, sd, ci, pi, float(target), float(predicted),
                      float(relative_error_pct(mean, target)))


def validation_specs(study: Study, model: SurfaceModel, actual: np.ndarray, n: int, first_seed: int = 1001) -> List[DesignRun]:
    """N runs at one setting with different packing seeds (seeds unlike the design's, by default)."""
    held = [f for f in study.factors if f.code not in model.codes]
    by_code = {f.code: f for f in study.factors}
    specs = []
    for r in range(n):
        seed = first_seed + r
        ov = list(study.fixed_overrides)
        ov += [format_override(f.key, f.centre, f.unit) for f in held]
        for c, v in zip(model.codes, actual):
            if c not in by_code:
                raise DataError(f"model factor {c!r} is not in the study {study.name!r}; cannot validate")
            ov.append(format_override(by_code[c].key, float(v), by_code[c].unit))
        ov.append(f"simulation.seed={seed}")
        coded = {c: float(by_code[c].coded(v)) for c, v in zip(model.codes, actual)}
        specs.append(DesignRun(f"val-{r + 1:02d}", r + 1, "validation", coded,
                             {c: float(v) for c, v in zip(model.codes, actual)}, seed, study.scene_path, tuple(ov)))
    return specs


def validate(model: SurfaceModel, actual: np.ndarray, n: int, out_dir, target: float, runner=None, workers: int = 1,
             scheduler=None, progress: bool = True, first_seed: int = 1001) -> Validation:
    return validate_models([model], actual, n, out_dir, [target], runner, workers, scheduler, progress,
                           first_seed)[model.response]


def validate_models(models: Sequence[SurfaceModel], actual: np.ndarray, n: int, out_dir, targets: Sequence[float],
                    runner=None, workers: int = 1, scheduler=None, progress: bool = True,
                    first_seed: int = 1001) -> Dict[str, Validation]:
    """N fresh packings at one setting; per model's response, the statistics against its target."""
    from dataclasses import replace
    from tdem.doe.sweep import run_specs
    model = models[0]
    if not model.study:
        raise DataError("validation runs need a model fitted to a sweep (its study names the scene and factor keys); "
                        "this model came from a plain table")
    study = Study.from_dict(model.study)
    # the validation store lists exactly the model's factors, whatever the study varied
    vstudy = replace(study, name=f"{study.name}-validation",
                     factors=tuple(replace(f, vary=f.code in model.codes) for f in study.factors))
    specs = validation_specs(vstudy, model, actual, n, first_seed)
    run_specs(vstudy, out_dir, workers=workers, scheduler=scheduler, runner=runner, progress=progress,
              specs=specs)
    from tdem.runs.store import RunStore
    store = RunStore(out_dir, [f.code for f in vstudy.varied], vstudy.responses)
    try:
        rows = {r["run_id"]: r for r in store.rows()}
    finally:
        store.close()
    out = {}
    for m, target in zip(models, targets):
        vals, seeds, failed = [], [], {}
        for s in specs:
            r = rows.get(s.run_id)
            if r and r["status"] == "ok" and r.get(m.response) is not None:
                vals.append(float(r[m.response]))
                seeds.append(s.seed)
            else:
                failed[s.run_id] = (r or {}).get("error") or f"no {m.response}"
        pred = float(m.predict_actual(actual[None, :])[0])
        v = validation_stats(vals, target, pred, seeds)
        v.failed = failed
        out[m.response] = v
    return out


def report_lines(model: SurfaceModel, target: float, sols: List[Solution], at=None, validation: Optional[Validation] = None,
                 chosen: int = 0) -> List[str]:
    u = model.unit
    hdr = "| # | " + " | ".join(f"{f.code} ({unit_label(f.unit) or '-'})" for f in model.factors) + \
          f" | predicted {model.response} ({u}) | desirability (-) |"
    lines = [f"Target: {model.response} = {target:g} {u} (Derringer-Suich target desirability, limits = observed "
             f"range {float(np.min(model.y)):.4g}-{float(np.max(model.y)):.4g} {u}).", "",
             "Model: `" + model.equation_coded() + "`", "", hdr, "|" + "---|" * (len(model.factors) + 3)]
    for i, s in enumerate(sols):
        lines.append(f"| {i + 1} | " + " | ".join(f"{v:.4g}" for v in s.actual) + f" | {s.predicted:.4f} | "
                     f"{s.desirability:.4f} |")
    if sols:
        s = sols[chosen]
        lines += ["", f"Chosen solution #{chosen + 1}: " + ", ".join(
            f"{f.code} = {v:.4g} {unit_label(f.unit) or '(-)'}" for f, v in zip(model.factors, s.actual)) + "; "
            + gap_line(s.predicted, target, u) + "."]
    if at is not None:
        pred = float(model.predict_actual(np.asarray(at)[None, :])[0])
        pi = model.prediction(model.to_coded(np.asarray(at)[None, :]))
        lines += ["", "At the given setting " + ", ".join(
            f"{f.code} = {v:.4g} {unit_label(f.unit) or '(-)'}" for f, v in zip(model.factors, at)) + ": "
            + gap_line(pred, target, u) + f"; 95 % prediction interval of one run {pi['pi'][0]:.4g} to "
            f"{pi['pi'][1]:.4g} {u}."]
    if validation is not None:
        v = validation
        lines += ["", f"## Validation ({len(v.values)} packing seeds: {', '.join(map(str, v.seeds))})", "",
                  f"- values: {', '.join(f'{x:.4g}' for x in v.values)} {u}",
                  f"- mean {v.mean:.4g} {u}, SD {v.sd:.3g} {u}, 95 % CI of the mean {v.ci95[0]:.4g} to "
                  f"{v.ci95[1]:.4g} {u}, 95 % interval of one run {v.pi95[0]:.4g} to {v.pi95[1]:.4g} {u}",
                  f"- target {v.target:g} {u}: mean - target = {v.mean - v.target:+.3g} {u}, relative error "
                  f"(eq. 7) {v.relative_error_pct:.2f} %; target {'inside' if v.ci95[0] <= v.target <= v.ci95[1] else 'outside'} "
                  f"the 95 % CI of the mean",
                  f"- model prediction {v.predicted:.4g} {u}: mean - prediction = {v.mean - v.predicted:+.3g} {u}; "
                  f"prediction {'inside' if v.ci95[0] <= v.predicted <= v.ci95[1] else 'outside'} the 95 % CI of the mean"]
        if v.failed:
            lines.append("- failed runs: " + "; ".join(f"{k}: {e}" for k, e in v.failed.items()))
    return lines


def write_optimize_report(out: Path, model: SurfaceModel, target: float, sols, at=None, validation=None) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cols = ["rank"] + [f"{c}_coded" for c in model.codes] + list(model.codes) + [f"predicted_{model.response}",
                                                                               "desirability"]
    tio.write_csv(out / "solutions.csv", cols, ([i + 1] + list(s.coded) + list(s.actual) + [s.predicted, s.desirability]
                                              for i, s in enumerate(sols)))
    doc = {"target": target, "response": model.response, "unit": model.unit,
           "solutions": [s.as_dict(model) for s in sols]}
    if at is not None:
        doc["at"] = {"actual": dict(zip(model.codes, map(float, at))),
                     "predicted": float(model.predict_actual(np.asarray(at)[None, :])[0])}
    if validation is not None:
        doc["validation"] = validation.as_dict()
        from tdem.doe import plots
        plots.validation_plot(validation.values, target, validation.predicted, model.unit, model.response,
                              out / "validation.png")
    tio.write_json(out / "optimum.json", doc)
    lines = [f"# Optimisation: {model.response} to {target:g} {model.unit}", ""] + \
        report_lines(model, target, sols, at, validation)
    if validation is not None:
        lines += ["", "![Validation](validation.png)"]
    tio.write_text(out / "report.md", "\n".join(lines) + "\n")
    return out / "report.md"
