"""The report of `tdem calibrate`: one page with the path, the surfaces, the optimum, the validation and a verdict.

The verdict holds each target to what a calibration is judged by:

- the first target (the one the path climbs): the validated mean within
  ``tolerance_pct`` of it, and its 95 % confidence interval containing it;
- every further target given with a measured sd: the validated mean inside
  the measured mean +- sd; without an sd, its 95 % interval containing it.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Tuple

from tdem import io as tio
from tdem.doe import analysis as an
from tdem.doe import designs, optimize, report
from tdem.doe.study import unit_label


def _u(unit: str) -> str:
    return unit if unit not in ("", "-") else "(-)"


def analysis_folder(response: str, primary: str) -> str:
    """A stage's analysis subfolder for ``response``: the first target's is plain ``analysis``."""
    return "analysis" if response == primary else f"analysis_{response}"


def validation_png(response: str, primary: str, tag: str = "") -> str:
    """The validation plot's file name in optimum/ (``tag``: "" or "_corrected")."""
    return f"validation{tag}.png" if response == primary else f"validation{tag}_{response}.png"


def _validation_table(targets, vals, units, shift=None, predicted_label="model prediction",
                      full: bool = True) -> List[str]:
    """One row per target: the fresh packings' values, mean, sd, 95 % CI and the prediction (plus
    ``shift``, per response). ``full``: the target's sd beside it, and a row of failed runs."""
    lines = [f"| response | values | mean | sd | 95 % CI of the mean | target | target in CI | {predicted_label} |",
             "|---|---|---|---|---|---|---|---|"]
    for t in targets:
        v = vals[t.response]
        lines.append(f"| {t.response} ({_u(units[t.response])}) | {', '.join(f'{x:.4g}' for x in v.values)} | "
                     f"{v.mean:.4g} | {v.sd:.3g} | {v.ci95[0]:.4g} to {v.ci95[1]:.4g} | {t.value:g}"
                     f"{f' ± {t.sd:g}' if t.sd is not None and full else ''} | "
                     f"{'yes' if v.ci95[0] <= t.value <= v.ci95[1] else 'no'} | "
                     f"{v.predicted + (shift or {}).get(t.response, 0.0):.4g} |")
        if v.failed and full:
            lines.append(f"|  | failed or without a value: {'; '.join(f'{k}: {e}' for k, e in v.failed.items())} "
                         "|  |  |  |  |  |  |")
    return lines


def target_checks(targets, vals, units, tolerance_pct: float) -> List[Tuple[str, bool]]:
    """(sentence, met) per target against its validation."""
    checks = []
    for i, t in enumerate(targets):
        v = vals[t.response]
        u = _u(units[t.response])
        ci_in = v.ci95[0] <= t.value <= v.ci95[1]
        rel = 100.0 * (v.mean - t.value) / t.value
        if i == 0:
            ok = abs(rel) <= tolerance_pct and ci_in
            checks.append((f"{t.response}: validated mean {v.mean:.4g} {u} ({rel:+.2f} % from {t.value:g} {u}; "
                           f"allowed {tolerance_pct:g} %), 95 % CI {v.ci95[0]:.4g} to {v.ci95[1]:.4g} {u} "
                           f"{'contains' if ci_in else 'misses'} the target", ok))
        elif t.sd is not None:
            ok = abs(v.mean - t.value) <= t.sd
            checks.append((f"{t.response}: validated mean {v.mean:.4g} {u} "
                           f"{'inside' if ok else 'outside'} {t.value:g} ± {t.sd:g} {u} "
                           f"(95 % CI {v.ci95[0]:.4g} to {v.ci95[1]:.4g} {u})", ok))
        else:
            checks.append((f"{t.response}: validated mean {v.mean:.4g} {u}, 95 % CI {v.ci95[0]:.4g} to "
                           f"{v.ci95[1]:.4g} {u} {'contains' if ci_in else 'misses'} {t.value:g} {u}", ci_in))
    return checks


def _ccd_words(design: dict, k: int) -> str:
    kind = design.get("kind", "circumscribed")
    if kind == "face_centred":
        where = "axial points on the faces (alpha 1)"
    else:
        alpha = design.get("alpha", "rotatable")
        a = designs.axial_distance(k, alpha, kind)
        where = f"alpha {a:.4g} (coded, {alpha})" + (", scaled into the cube" if kind == "inscribed" else "")
    return f"{kind} central composite, {where}, {design.get('centre_points', 0)} centre points"


def _screening_lines(st, res, counts, carried_note, alpha) -> List[str]:
    screen = res["screening"]
    s = counts["screening"]
    lines = ["## 1. Screening", "",
             f"{s.n_runs} runs ({s.n_skipped} already done, {s.n_failed} failed)."]
    for t in res["targets"]:
        sc = res["screenings"][t.response]
        sig = screen.significant if t.response == screen.response else sc.significant
        lines.append(f"Significant for {t.response} (p < {alpha}), largest |t| first: "
                     f"{', '.join(sig) or 'none'}.")
    lines[-len(res["targets"])] += carried_note
    for t in res["targets"]:
        sc = res["screenings"][t.response]
        lines.append(f"Runs with a value of {t.response}: {sc.n_runs}, error df {sc.df_error}."
                     + (f" {sc.note[0].upper() + sc.note[1:]}." if sc.note else ""))
    resp_cols = [res["screenings"][t.response] for t in res["targets"]]
    head = "| factor | " + " | ".join(f"effect on {r.response} ({_u(r.unit)}) | p (-)" for r in resp_cols) + " |"
    lines += ["", head, "|---|" + "---|---|" * len(resp_cols)]
    by = [r.effects.set_index("code") for r in resp_cols]
    for code in resp_cols[0].effects["code"]:
        cells = []
        for e in by:
            cells += [f"{float(e.loc[code, 'effect']):.4g}", an.fmt_p(float(e.loc[code, "p"]))]
        lines.append(f"| {code} | " + " | ".join(cells) + " |")
    lines += ["", "![Pareto](screening/analysis/pareto.png)", ""]
    return lines


def _path_lines(res, counts, path_note) -> List[str]:
    path = res["path"]
    lines = ["## 2. Path of steepest ascent", "", f"Path: {path_note}. {counts['path'].n_runs} runs.", ""]
    lines += report.path_table(path, _u(path.unit), "none")
    lines += ["", f"Best step {path.best_step}; the central composite design is centred there with the "
                  f"neighbouring steps as coded -1 and +1.", "", "![Path](path/analysis/path.png)", ""]
    return lines


def _ccd_lines(res, counts) -> List[str]:
    cstudy = res["ccd_study"]
    held = [f for f in cstudy.held]
    folder = res.get("ccd_folder", "ccd")
    lines = ["## 3. Central composite design", ""]
    rounds = res.get("rounds") or []
    if len(rounds) > 1:
        lines += ["Sequential response surface: the optimum of a round lay on its region's boundary short of "
                  "the targets, so the next round was centred there with the same widths.", "",
                  "| round | folder | runs | best overall desirability D (-) | its coded setting |", "|---|---|---|---|---|"]
        for i, r in enumerate(rounds):
            lines.append(f"| {i + 1} | `{r['folder']}` | {r['runs']} | {r['desirability']:.4f} | "
                         f"{', '.join(f'{c:+.2f}' for c in r['coded'])} |")
        lines += ["", f"The last round (`{folder}`):", ""]
    lines += [f"{counts[folder].n_runs} runs: {_ccd_words(cstudy.design, len(cstudy.varied))}; factors "
              f"{', '.join(res['ccd_codes'])}.", "", report._factor_table(cstudy.varied), "",
             "Held: " + ", ".join(f"{f.code} = {f.centre:.4g} {unit_label(f.unit) or '(-)'}" for f in held) + ".", ""]
    if res.get("limit_notes"):
        lines += ["Moved inside the factors' physical limits: " + "; ".join(res["limit_notes"]) + ".", ""]
    for t in res["targets"]:
        surf = res["surfaces"][t.response]
        sub = analysis_folder(t.response, res["targets"][0].response)
        lines += [f"**{t.response}** ({_u(surf.unit)}): R² = {surf.r2:.4f} (-), adjusted R² = {surf.r2_adj:.4f} (-), "
                  f"predicted R² = {surf.r2_pred:.4f} (-), adequate precision = {surf.adequate_precision:.4g} (-); "
                  f"removed terms: {', '.join(surf.removed) or 'none'}.", "",
                  "`" + surf.model.equation_coded() + "`", ""]
        for png in sorted((Path(counts[folder].out_dir) / sub).glob("surface_*.png")):
            lines.append(f"![{t.response} {png.stem}]({folder}/{sub}/{png.name})")
        lines += [f"![Residuals {t.response}]({folder}/{sub}/residuals.png)", ""]
    return lines


def _optimum_lines(res) -> List[str]:
    targets = res["targets"]
    models = [res["surfaces"][t.response].model for t in targets]
    factors = models[0].factors
    lines = ["## 4. Optimum", "",
             "Derringer-Suich target desirability per response (1 at the target, 0 at the limits: "
             "mean ± 2 sd when the sd is given, else the observed range), overall D the geometric mean.", "",
             "| # | " + " | ".join(f"{f.code} ({unit_label(f.unit) or '-'})" for f in factors) + " | " +
             " | ".join(f"predicted {m.response} ({_u(m.unit)})" for m in models) + " | D (-) |",
             "|" + "---|" * (len(factors) + len(models) + 2)]
    for i, s in enumerate(res["solutions"][:5]):
        lines.append(f"| {i + 1} | " + " | ".join(f"{v:.4g}" for v in s.actual) + " | " +
                     " | ".join(f"{s.predictions[m.response]:.4g}" for m in models) + f" | {s.desirability:.4f} |")
    best = res["solutions"][0]
    lines += ["", "Chosen: " + ", ".join(f"{f.code} = {v:.4g} {unit_label(f.unit) or '(-)'}"
                                          for f, v in zip(factors, best.actual)) + "; " +
              "; ".join(optimize.gap_line(best.predictions[m.response], t.value, _u(m.unit))
                        for t, m in zip(targets, models)) + ".", ""]
    return lines


def _validation_lines(res) -> List[str]:
    vals = res["validations"]
    if not vals:
        return ["## 5. Validation", "", "Not run (`--validate 0`).", ""]
    first = next(iter(vals.values()))
    lines = ["## 5. Validation", "", f"{len(first.seeds)} new packing seeds ({', '.join(map(str, first.seeds))}) "
             f"at the chosen setting (runs in `{res.get('validation_folder')}`).", ""]
    units = {t.response: res["surfaces"][t.response].unit for t in res["targets"]}
    lines += _validation_table(res["targets"], vals, units) + [""]
    primary = res["targets"][0].response
    for t in res["targets"]:
        lines.append(f"![Validation {t.response}](optimum/{validation_png(t.response, primary)})")
    return lines + [""]


def _correction_lines(res) -> List[str]:
    corr = res.get("correction")
    if not corr:
        return []
    targets = res["targets"]
    models = [res["surfaces"][t.response].model for t in targets]
    factors = models[0].factors
    best = corr["solutions"][0]
    lines = ["## 6. Correction for the design's packings", "",
             "The validation missed a target. The design ran on few packing seeds, which are not the average "
             "packing, so every response is shifted by the offset the fresh packings measured (validated mean - "
             "prediction: " +
             ", ".join(f"{t.response} {corr['offsets'][t.response]:+.3g} {_u(m.unit)}" for t, m in zip(targets, models))
             + "), the optimum is sought again on the shifted surfaces and validated on the next "
             f"{len(next(iter(corr['validations'].values())).seeds)} seeds (runs in `{corr['folder']}`).", "",
             "New setting: " + ", ".join(f"{f.code} = {v:.4g} {unit_label(f.unit) or '(-)'}"
                                          for f, v in zip(factors, best.actual)) + ".", ""]
    units = {m.response: m.unit for m in models}
    lines += _validation_table(targets, corr["validations"], units, shift=corr["offsets"],
                               predicted_label="shifted prediction", full=False) + [""]
    for t in targets:
        name = validation_png(t.response, targets[0].response, "_corrected")
        lines.append(f"![Corrected validation {t.response}](optimum/{name})")
    return lines + [""]


def _validation_count(res) -> str:
    n = [len(next(iter(v.values())).seeds) for v in (res["validations"], (res.get("correction") or {}).get("validations"))
         if v]
    return "".join(f", validation {k}" for k in n)


def write(out: Path, st: dict, res: dict, counts: dict, path_note: str, carried_note: str, alpha: float,
          tolerance_pct: float) -> Tuple[str, str]:
    """Write out/report.md and out/calibration.json; return (text, verdict line)."""
    targets = res["targets"]
    units = {t.response: res["surfaces"][t.response].unit for t in targets}
    final = res["correction"]["validations"] if res.get("correction") else res["validations"]
    if final:
        checks = target_checks(targets, final, units, tolerance_pct)
        met = all(ok for _, ok in checks)
        verdict = ("Verdict: CALIBRATED" if met else "Verdict: NOT CALIBRATED") + \
            (" (after the correction for the design's packings, section 6). " if res.get("correction") else ". ") + \
            "; ".join(("met: " if ok else "missed: ") + text for text, ok in checks) + "."
    else:
        checks, verdict = [], "Verdict: not validated (no validation runs); the optimum is a model prediction only."
    lines = ["# Calibration to " + ", ".join(t.text(units[t.response]) for t in targets), "", verdict, "",
             f"Studies: screening `{st['screening'].source}`, path `{st['path'].source}`, central composite "
             f"`{st['ccd'].source}`. Output folder `{out}`. Runs: " +
             ", ".join(f"{k} {c.n_runs}" for k, c in counts.items()) + _validation_count(res) + ".", ""]
    lines += _screening_lines(st, res, counts, carried_note, alpha)
    lines += _path_lines(res, counts, path_note)
    lines += _ccd_lines(res, counts)
    lines += _optimum_lines(res)
    lines += _validation_lines(res)
    lines += _correction_lines(res)
    text = "\n".join(lines) + "\n"
    tio.write_text(out / "report.md", text)
    best = res["solutions"][0]
    models = [res["surfaces"][t.response].model for t in targets]
    walk = res["walk"]
    doc = {"targets": [t.as_dict() for t in targets], "units": units, "verdict": verdict,
           "checks": [{"text": c, "met": ok} for c, ok in checks],
           "path": {"stop": walk.stop if walk else "written", "reason": walk.reason if walk else path_note,
                    "best_step": res["path"].best_step},
           "ccd_factors": res["ccd_codes"], "ccd_rounds": res.get("rounds"), "optimum": best.as_dict(models[0]),
           "validation": {k: v.as_dict() for k, v in (res["validations"] or {}).items()},
           "correction": None if not res.get("correction") else {
               "offsets": res["correction"]["offsets"], "optimum": res["correction"]["solutions"][0].as_dict(models[0]),
               "validation": {k: v.as_dict() for k, v in res["correction"]["validations"].items()}},
           "runs": {k: c.n_runs for k, c in counts.items()}}
    tio.write_json(out / "calibration.json", doc)
    return text, verdict
