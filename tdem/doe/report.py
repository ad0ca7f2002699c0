"""`tdem doe analyze`: run the analysis for a design and write anova.csv, model.json, report.md and plots."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from tdem import io as tio
from tdem.doe import analysis as an
from tdem.doe import plots
from tdem.doe.study import unit_label
from tdem.errors import DataError

DESIGNS = ("pb", "ccd", "path")


@dataclass
class AnalysisOutput:
    design: str
    out_dir: Path
    result: object            # ScreeningResult | SurfaceResult | PathResult
    model: Optional[an.SurfaceModel]
    files: List[Path]


def default_out(path: Path, response: str) -> Path:
    p = Path(path)
    if p.is_dir():
        return p / f"analysis_{response}"
    return p.parent / f"{p.stem}_analysis"


def _factor_table(factors) -> str:
    lines = ["| code | factor | unit | coded -1 | coded 0 | coded +1 |", "|---|---|---|---|---|---|"]
    for f in factors:
        u = unit_label(f.unit) or "-"
        lines.append(f"| {f.code} | {f.name or f.key or f.code} | {u} | {f.low:.6g} | {f.centre:.6g} | {f.high:.6g} |")
    return "\n".join(lines)


def linear_model(ds: an.Dataset, screen: an.ScreeningResult) -> an.SurfaceModel:
    d = ds.data.dropna(subset=[screen.response])
    X = d[ds.codes].values.astype(float)
    y = d[screen.response].values.astype(float)
    terms = [(i,) for i in range(len(ds.codes))]
    coefs = np.array([screen.intercept] + list(screen.effects["coef"].values), dtype=float)
    return an.SurfaceModel(ds.factors, screen.response, screen.unit, terms, coefs, X, y, ds.source,
                           ds.study.to_dict() if ds.study else None, [(-1.0, 1.0)] * len(ds.codes))


def analyze(path, design: Optional[str] = None, response: Optional[str] = None, out_dir=None,
            target: Optional[float] = None, coding=None, alpha: float = 0.05, eliminate: bool = True,
            plots_on: bool = True) -> AnalysisOutput:
    p = Path(path)
    if design is not None and design not in DESIGNS:
        raise DataError(f"--design {design!r} is unknown; allowed: {', '.join(DESIGNS)}")
    if design == "path" and p.is_file() and not _is_sweep_csv(p):
        ds = an.path_dataset_from_table(p, response or "rupture_force_N")
    else:
        ds = an.load_dataset(p, response, coding)
    design = design or an.guess_design(ds)
    response = an._response_of(ds, response)
    if target is None and ds.study is not None:
        target = ds.study.target
    if len(ds.data.dropna(subset=[response])) == 0:
        raise DataError(f"{p}: no finished run has a value for {response!r}")
    if design == "path" and target is None:
        raise DataError("a path analysis needs --target (the measured value the path should reach)")
    out = Path(out_dir) if out_dir else default_out(p, response)
    out.mkdir(parents=True, exist_ok=True)
    if design == "pb":
        return _screening(ds, response, out, alpha, plots_on, target)
    if design == "ccd":
        return _surface(ds, response, out, alpha, eliminate, plots_on, target)
    if target is None:
        raise DataError("a path analysis needs --target (the measured value the path should reach)")
    return _path(ds, response, out, target, plots_on)


def _is_sweep_csv(p: Path) -> bool:
    head = p.read_text(encoding="utf-8", errors="replace").splitlines()[:1]
    return bool(head) and "_coded" in head[0]


def _screening(ds, response, out, alpha, plots_on, target) -> AnalysisOutput:
    sc = an.analyze_screening(ds, response, alpha)
    files = []
    tio.write_csv(out / "anova.csv", ["source", "df", "ss", "ms", "F", "p"], an.anova_csv_rows(sc.anova))
    files.append(out / "anova.csv")
    tio.write_csv(out / "effects.csv", ["code", "effect", "coef", "se_coef", "t", "p"],
                  ([r.code, r.effect, r.coef, r.se_coef, r.t, r.p] for r in sc.effects.itertuples()))
    files.append(out / "effects.csv")
    model = linear_model(ds, sc)
    mj = model.to_json()
    mj["kind"] = "screening"
    mj["significant"] = sc.significant
    mj["alpha"] = alpha
    mj["curvature"] = sc.curvature
    mj["effects"] = sc.effects.to_dict(orient="records")
    tio.write_json(out / "model.json", mj)
    files.append(out / "model.json")
    if plots_on:
        files.append(plots.pareto(sc, ds.factors, out / "pareto.png"))
        files.append(plots.main_effects(ds, sc, out / "main_effects.png"))
    u = sc.unit
    lines = [f"# Screening analysis: {response}", "", f"Data: `{ds.source}` ({sc.n_runs} runs with a response). "
             + ds.note(response) + (f" Note: {sc.note}." if sc.note else ""),
             "", "## Factors", "", _factor_table(ds.factors), "",
             f"## ANOVA (type-2 sums of squares, curvature = centre-point indicator; response in {u})", "",
             an.anova_markdown(sc.anova, u), "", "## Effects (coded units)", "",
             f"| factor | effect ({u}) | coefficient ({u}) | SE coef ({u}) | t (-) | p (-) |",
             "|---|---|---|---|---|---|"]
    for r in sc.effects.itertuples():
        lines.append(f"| {r.code} | {r.effect:.4g} | {r.coef:.4g} | {r.se_coef:.4g} | {r.t:.3f} | {an.fmt_p(r.p)} |")
    lines += ["", f"Critical t (two-sided, alpha {alpha}, df {sc.df_error}): {sc.t_crit:.3f} (-).", "",
              "Significant factors (p < %g), largest |t| first: %s." % (alpha, ", ".join(sc.significant) or "none")]
    if sc.curvature:
        c = sc.curvature
        lines.append(f"Curvature: centre-point mean {c['centre_mean']:.4g} {u} vs factorial mean "
                     f"{c['factorial_mean']:.4g} {u}, F = {c['F']:.3g} (-), p = {an.fmt_p(c['p'])} (-).")
    if plots_on:
        lines += ["", "![Pareto chart](pareto.png)", "", "![Main effects](main_effects.png)"]
    tio.write_text(out / "report.md", "\n".join(lines) + "\n")
    files.append(out / "report.md")
    return AnalysisOutput("pb", out, sc, model, files)


def _surface(ds, response, out, alpha, eliminate, plots_on, target) -> AnalysisOutput:
    res = an.analyze_surface(ds, response, alpha, eliminate)
    files = []
    tio.write_csv(out / "anova.csv", ["source", "df", "ss", "ms", "F", "p"], an.anova_csv_rows(res.anova))
    tio.write_csv(out / "anova_full_quadratic.csv", ["source", "df", "ss", "ms", "F", "p"],
                  an.anova_csv_rows(res.full_anova))
    files += [out / "anova.csv", out / "anova_full_quadratic.csv"]
    mj = res.model.to_json()
    mj["kind"] = "response_surface"
    mj["statistics"] = {"r2": res.r2, "r2_adj": res.r2_adj, "r2_pred": res.r2_pred, "press": res.press,
                        "adequate_precision": res.adequate_precision}
    mj["removed_terms"] = res.removed
    mj["full_quadratic"] = res.full_model.to_json()
    mj["full_quadratic"]["statistics"] = {k: res.full_stats[k] for k in ("r2", "r2_adj", "r2_pred", "press",
                                                                          "adequate_precision")}
    mj["truncated_full_quadratic"] = res.truncated_model.to_json()
    tio.write_json(out / "model.json", mj)
    files.append(out / "model.json")
    u = res.unit
    if plots_on:
        files.append(plots.residual_diagnostics(res, out / "residuals.png"))
        for (i, j) in plots.surface_pairs(res.model):
            name = f"surface_{res.model.codes[i]}_{res.model.codes[j]}.png"
            files.append(plots.response_surface(res.model, i, j, out / name))
    fs = res.full_stats
    lines = [f"# Response-surface analysis: {response}", "", f"Data: `{ds.source}` ({res.n_runs} runs). "
             + ds.note(response), "",
             "## Factors", "", _factor_table(ds.factors), "",
             f"## Full quadratic model (coded units; response in {u})", "",
             an.anova_markdown(res.full_anova, u), "",
             f"R² = {fs['r2']:.4f} (-), adjusted R² = {fs['r2_adj']:.4f} (-), predicted R² = {fs['r2_pred']:.4f} (-), "
             f"PRESS = {fs['press']:.4g} {u}², adequate precision = {fs['adequate_precision']:.4g} (-), "
             f"residual SD = {fs['sd']:.4g} {u}.", "",
             "Coefficients of the full quadratic (coded units):", "",
             "`" + res.full_model.equation_coded() + "`", "",
             f"Its terms with p < {alpha} (plus the main effects they contain), coefficients not refitted "
             f"(the form of the seed paper's eq. 9):", "",
             "`" + res.truncated_model.equation_coded() + "`", ""]
    if eliminate:
        lines += [f"## Reduced model (backward elimination, p > {alpha} removed, hierarchy kept)", "",
                  f"Removed terms, in order: {', '.join(res.removed) or 'none'}.", "",
                  an.anova_markdown(res.anova, u), "",
                  f"R² = {res.r2:.4f} (-), adjusted R² = {res.r2_adj:.4f} (-), predicted R² = {res.r2_pred:.4f} (-), "
                  f"adequate precision = {res.adequate_precision:.4g} (-).", "",
                  f"| term | coefficient ({u}, coded) | SE ({u}) | t (-) | p (-) |", "|---|---|---|---|---|"]
        for r in res.coefficients.itertuples():
            lines.append(f"| {r.term} | {r.coef:.5g} | {r.se:.3g} | {r.t:.3f} | {an.fmt_p(r.p)} |")
    lines += ["", "Equation in coded units:", "", "`" + res.model.equation_coded() + "`", "",
              "Equation in actual units:", "", "`" + res.model.equation_actual() + "`", ""]
    if plots_on:
        lines += ["![Residual diagnostics](residuals.png)", ""]
        for (i, j) in plots.surface_pairs(res.model):
            name = f"surface_{res.model.codes[i]}_{res.model.codes[j]}.png"
            lines += [f"![Response surface {res.model.codes[i]}-{res.model.codes[j]}]({name})", ""]
    tio.write_text(out / "report.md", "\n".join(lines) + "\n")
    files.append(out / "report.md")
    return AnalysisOutput("ccd", out, res, res.model, files)


def path_table(pr, unit_text: str, missing: str) -> List[str]:
    """The path's markdown table: each step's factor values, response and relative error;
    ``missing`` stands where a step has no value."""
    lines = ["| step | " + " | ".join(f"{f.code} ({unit_label(f.unit) or '-'})" for f in pr.factors) +
             f" | {pr.response} ({unit_text}) | relative error (%) |", "|" + "---|" * (len(pr.factors) + 3)]
    for r in pr.table.itertuples(index=False):
        vals = list(r)
        lines.append("| " + " | ".join([str(int(vals[0]))] + [f"{v:.4g}" for v in vals[1:-2]] +
                                       [an.fmt(vals[-2]) or missing, an.fmt(vals[-1], 4)]) + " |")
    return lines


def _path(ds, response, out, target, plots_on) -> AnalysisOutput:
    pr = an.analyze_path(ds, target, response)
    files = []
    cols = list(pr.table.columns)
    tio.write_csv(out / "path.csv", cols, pr.table.itertuples(index=False))
    files.append(out / "path.csv")
    tio.write_json(out / "model.json", {"kind": "path", "response": response, "unit": pr.unit, "target": target,
                                        "best_step": pr.best_step,
                                        "next_coding": {c: {"centre": v[0], "half_range": v[1],
                                                            "low": v[0] - v[1], "high": v[0] + v[1]}
                                                        for c, v in pr.coding.items()},
                                        "factors": [f.to_dict() for f in pr.factors]})
    files.append(out / "model.json")
    if plots_on:
        files.append(plots.path_plot(pr, out / "path.png"))
    u = pr.unit
    lines = [f"# Path of steepest ascent: {response}", "", f"Target: {target:g} {u}. Relative error R_E = "
             f"|F_sim - F_target| / F_target x 100 % (seed paper eq. 7).", ""]
    lines += path_table(pr, u, "no value (see runs.csv)")
    lines += ["", f"Best step: {pr.best_step} (relative error {pr.table['relative_error_pct'][pr.best_step]:.2f} %).",
              "Next design region (coded +-1 = neighbouring steps):", "",
              "| factor | low | centre | high | unit |", "|---|---|---|---|---|"]
    for f in pr.factors:
        c, h = pr.coding[f.code]
        lines.append(f"| {f.code} | {c - h:.4g} | {c:.4g} | {c + h:.4g} | {unit_label(f.unit) or '-'} |")
    if plots_on:
        lines += ["", "![Path](path.png)"]
    tio.write_text(out / "report.md", "\n".join(lines) + "\n")
    files.append(out / "report.md")
    return AnalysisOutput("path", out, pr, None, files)
