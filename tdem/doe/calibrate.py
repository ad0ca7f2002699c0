"""`tdem calibrate`: screening -> path of steepest ascent -> central composite -> optimum -> validation.

The three study files are told apart by their design type (plackett_burman
or full_factorial = screening, path, central_composite). The chain:

1. sweep and analyse the screening study; its significant factors (p < alpha)
   go on;
2. the path: if the path study says ``from_screening = true`` in [design], its
   steps are the screening coefficients scaled so the key factor (largest
   |t| unless ``key_factor`` is given) moves ``key_step_coded`` coded units
   per step, starting from the corner of lowest predicted response
   (Montgomery's steepest ascent); otherwise the path study's own steps are
   used as written (the seed paper's Table 6 path);
3. the step with the smallest relative error to the target (eq. 7) becomes
   the centre of the central composite design and its neighbouring steps
   its coded -1 and +1 (as Table 7 is built from Table 6);
4. the CCD is swept and a quadratic fitted (backward elimination);
5. desirability optimisation at the target; ``validate`` packing seeds at the
   chosen setting check the model against fresh runs.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from tdem import io as tio
from tdem.doe import analysis as an
from tdem.doe import designs, optimize, report
from tdem.doe.study import Study, load_study, unit_label
from tdem.doe.sweep import run_specs
from tdem.errors import DataError


def find_studies(inputs: Sequence) -> dict:
    paths: List[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            # a folder may also hold scene files: keep the TOML files that have a [study] table
            for q in sorted(p.glob("*.toml")):
                try:
                    if "study" in tomllib.loads(q.read_text(encoding="utf-8")):
                        paths.append(q)
                except (tomllib.TOMLDecodeError, UnicodeDecodeError):
                    continue
        elif p.is_file():
            paths.append(p)
        else:
            raise DataError(f"{p} does not exist; give a folder of study files or the study files themselves")
    found = {}
    for p in paths:
        st = load_study(p)
        role = {"plackett_burman": "screening", "full_factorial": "screening", "path": "path",
                "central_composite": "ccd"}[st.design_type]
        if role in found:
            raise DataError(f"two {role} studies given ({found[role].source} and {p}); give one of each")
        found[role] = st
    missing = [r for r in ("screening", "path", "ccd") if r not in found]
    if missing:
        raise DataError(f"calibration needs a screening, a path and a central composite study; missing: "
                        f"{', '.join(missing)}")
    return found


def auto_path_study(screen_study: Study, screen: an.ScreeningResult, template: Study, target: float) -> Study:
    d = template.design
    sig = list(screen.significant)
    eff = screen.effects.set_index("code")
    key = d.get("key_factor") or max(sig, key=lambda c: abs(float(eff.loc[c, "t"])))
    if key not in sig:
        raise DataError(f"{template.source}: key_factor {key!r} is not a significant screening factor ({', '.join(sig)})")
    key_step = float(d.get("key_step_coded", 0.25))
    coefs = np.array([float(eff.loc[c, "coef"]) for c in sig])
    # predicted response at the design centre tells whether the target lies up or down the surface
    sign = 1 if target >= screen.intercept else -1
    steps_coded = designs.steepest_ascent_steps(coefs, sig.index(key), key_step, sign)
    base_coded = -np.sign(coefs) * sign          # corner of lowest (ascent) / highest (descent) prediction
    n_steps = int(d.get("n_steps") or math.ceil(2.0 / key_step))
    factors = []
    for f in screen_study.factors:
        if f.code in sig:
            i = sig.index(f.code)
            factors.append(replace(f, vary=True, step=float(steps_coded[i] * f.half_range),
                                   base=float(f.actual(base_coded[i]))))
        else:
            factors.append(replace(f, vary=False, step=None, base=None))
    design = {"type": "path", "n_steps": n_steps, "from_screening": True, "key_factor": key,
              "key_step_coded": key_step}
    return replace(template, factors=tuple(factors), design=design, name=template.name)


def ccd_study(template: Study, path_study: Study, screen_study: Study, coding: dict) -> Study:
    by_code = {}
    for st in (screen_study, path_study, template):       # later studies win
        for f in st.factors:
            by_code[f.code] = f
    factors = []
    for c, f in by_code.items():
        if c in coding:
            centre, half = coding[c]
            factors.append(replace(f, centre=float(centre), half_range=float(half), vary=True, step=None, base=None))
        else:
            factors.append(replace(f, vary=False, step=None, base=None))
    order = [c for c in coding] + [c for c in by_code if c not in coding]
    factors.sort(key=lambda f: order.index(f.code))
    return replace(template, factors=tuple(factors))


def _carried_along(screen: an.ScreeningResult, alpha: float, out: Path):
    """The screening with two factors at least, and a sentence on the one carried along, if any.

    A response surface needs two factors: when the screening finds only one
    significant, the next largest effect is carried along (and said so).
    """
    if not screen.significant:
        raise DataError(f"no factor is significant at alpha {alpha} in the screening ({out / 'screening'}); "
                        f"widen the factor ranges or raise alpha")
    if len(screen.significant) >= 2 or len(screen.effects) < 2:
        return screen, ""
    ranked = list(screen.effects.assign(abs_t=screen.effects["t"].abs())
                  .sort_values("abs_t", ascending=False)["code"])
    extra = [c for c in ranked if c not in screen.significant][: 2 - len(screen.significant)]
    note = (f" Only {', '.join(screen.significant)} is significant; {', '.join(extra)} (next largest "
            "|t|) is carried into the path and the response surface, which needs two factors.")
    return replace(screen, significant=list(screen.significant) + extra), note


def _path_study(screen_study: Study, screen: an.ScreeningResult, tpl: Study, target: float):
    """The path study to sweep, and how its steps were chosen (a phrase for the report)."""
    if tpl.design.get("from_screening"):
        pstudy = auto_path_study(screen_study, screen, tpl, target)
        return pstudy, (f"steps from the screening coefficients, key factor {pstudy.design['key_factor']} at "
                        f"{pstudy.design['key_step_coded']} coded units per step")
    varied = [f.code for f in tpl.varied]
    note = "steps as written in the path study"
    if set(varied) != set(screen.significant):
        note += f" (it varies {', '.join(varied)}; the screening found {', '.join(screen.significant)} significant)"
    return tpl, note


def calibrate(inputs, target: float, out_dir, workers: int = 1, scheduler=None, runner=None, progress: bool = True,
              validate: int = 3, alpha: float = 0.05, batch: Optional[int] = None) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    st = find_studies(inputs if isinstance(inputs, (list, tuple)) else [inputs])
    kw = dict(workers=workers, scheduler=scheduler, runner=runner, progress=progress, batch=batch)
    resp = st["screening"].responses[0]

    def sweep(study, sub):
        r = run_specs(study, out / sub, **kw)
        if r.n_failed:
            print(f"tdem: {sub}: {r.n_failed} run(s) failed; see {out / sub / 'runs.csv'}")
        return r

    # 1. screening
    sres = sweep(st["screening"], "screening")
    scr = report.analyze(out / "screening", design="pb", response=resp, out_dir=out / "screening" / "analysis",
                         alpha=alpha)
    screen, carried_note = _carried_along(scr.result, alpha, out)
    # 2. path
    tpl = st["path"]
    pstudy, path_note = _path_study(st["screening"], screen, tpl, target)
    pres_sweep = sweep(pstudy, "path")
    par = report.analyze(out / "path", design="path", response=resp, out_dir=out / "path" / "analysis",
                         target=target)
    path = par.result
    # 3-4. central composite around the best step
    cstudy = ccd_study(st["ccd"], pstudy, st["screening"], path.coding)
    cres = sweep(cstudy, "ccd")
    car = report.analyze(out / "ccd", design="ccd", response=resp, out_dir=out / "ccd" / "analysis", alpha=alpha)
    surf = car.result
    model = surf.model
    # 5. optimisation and validation
    sols = optimize.optimize_target(model, target)
    if not sols:
        raise DataError("the optimiser found no setting; check the CCD analysis")
    best = sols[0]
    val = None
    if validate and validate > 0:
        val = optimize.validate(model, best.actual, int(validate), out / "validation", target, runner=runner,
                                workers=workers, scheduler=scheduler, progress=progress)
    optimize.write_optimize_report(out / "optimum", model, target, sols, None, val)

    u = model.unit
    lines = [f"# Calibration of {resp} to {target:g} {u}", "",
             f"Studies: screening `{st['screening'].source}`, path `{tpl.source}`, central composite "
             f"`{st['ccd'].source}`. Output folder `{out}`.", "",
             "## 1. Screening", "",
             f"{sres.n_runs} runs ({sres.n_skipped} already done, {sres.n_failed} failed). Significant factors "
             f"(p < {alpha}), largest |t| first: {', '.join(screen.significant)}.{carried_note}", "",
             f"| factor | effect ({u}) | t (-) | p (-) |", "|---|---|---|---|"]
    for r in screen.effects.itertuples():
        lines.append(f"| {r.code} | {r.effect:.4g} | {r.t:.3f} | {an.fmt_p(r.p)} |")
    lines += ["", "![Pareto](screening/analysis/pareto.png)", "",
              "## 2. Path of steepest ascent", "", f"Path: {path_note}. {pres_sweep.n_runs} runs.", "",
              "| step | " + " | ".join(f"{f.code} ({unit_label(f.unit) or '-'})" for f in path.factors) +
              f" | {resp} ({u}) | relative error (%) |", "|" + "---|" * (len(path.factors) + 3)]
    for row in path.table.itertuples(index=False):
        vals = list(row)
        lines.append("| " + " | ".join([str(int(vals[0]))] + [f"{v:.4g}" for v in vals[1:-2]] +
                                       [an.fmt(vals[-2]), an.fmt(vals[-1], 4)]) + " |")
    lines += ["", f"Best step {path.best_step}; the central composite design is centred there with the "
                  f"neighbouring steps as coded -1 and +1.", "", "![Path](path/analysis/path.png)", "",
              "## 3. Central composite design", "",
              f"{cres.n_runs} runs: {_ccd_words(cstudy.design, len(cstudy.varied))}.", "",
              report._factor_table(cstudy.varied), "",
              f"R² = {surf.r2:.4f} (-), adjusted R² = {surf.r2_adj:.4f} (-), predicted R² = {surf.r2_pred:.4f} (-), "
              f"adequate precision = {surf.adequate_precision:.4g} (-); removed terms: {', '.join(surf.removed) or 'none'}.",
              "", "`" + model.equation_coded() + "`", "", "`" + model.equation_actual() + "`", "",
              "![Residuals](ccd/analysis/residuals.png)", "",
              "## 4. Optimum and validation", ""]
    lines += optimize.report_lines(model, target, sols[:5], None, val)
    if val is not None:
        lines += ["", "![Validation](optimum/validation.png)"]
    tio.write_text(out / "report.md", "\n".join(lines) + "\n")
    return {"screening": screen, "path": path, "surface": surf, "solutions": sols, "validation": val,
            "ccd_study": cstudy, "path_study": pstudy, "report": str(out / "report.md")}


def _ccd_words(design: dict, k: int) -> str:
    alpha = design.get("alpha", "rotatable")
    a = designs.rotatable_alpha(k) if alpha == "rotatable" else (1.0 if alpha == "face" else float(alpha))
    return (f"{design.get('kind', 'circumscribed')} central composite, alpha {a:.4g} (coded, {alpha}), "
            f"{design.get('centre_points', 0)} centre points")
