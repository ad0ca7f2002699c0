"""`tdem calibrate`: screening -> path of steepest ascent -> central composite -> optimum -> validation.

The three study files are told apart by their design type (plackett_burman
or full_factorial = screening, path, central_composite). One or more
targets (:mod:`tdem.doe.targets`): the first drives the screening and the
path; every target gets a response surface and a partial desirability. The
chain:

1. sweep the screening study and analyse it for every target response;
   the first response's significant factors (p < alpha) go on;
2. the path (:mod:`tdem.doe.path`): computed from the screening and walked
   until it brackets the target, stops improving, reaches a physical limit
   or its step cap (the default, when the path study writes no steps);
   or the path study's own steps as written (the seed paper's Table 6);
3. the step with the smallest relative error to the target (eq. 7) becomes
   the centre of the central composite design and its neighbouring steps
   its coded -1 and +1 (as Table 7 is built from Table 6); each further
   target's strongest screening factor joins the design, at most
   ``max_factors`` in all; factors left out stay where the path left them;
4. the CCD is swept and a quadratic fitted per target (backward elimination);
5. Derringer-Suich desirability over all targets; ``validate`` fresh
   packing seeds at the optimum, each target's mean, sd and 95 % interval,
   and a verdict line (:mod:`tdem.doe.calibration_report`).
"""
from __future__ import annotations

import hashlib
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from tdem.doe import analysis as an
from tdem.doe import calibration_report, designs, optimize, plots, report
from tdem.doe.path import walk_path
from tdem.doe.study import Study, factor_limits, load_study, unit_label
from tdem.doe.sweep import run_specs
from tdem.doe.targets import Target, parse_target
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


def ccd_study(template: Study, path_study: Study, screen_study: Study, coding: dict, held: Optional[dict] = None) -> Study:
    """The CCD to sweep: ``coding`` (code -> (centre, half range)) varied, every other factor held.

    A held factor stays where the path left it (``held``, code -> actual
    value: the best step's value for a factor that moved along the path),
    else at its centre.
    """
    held = held or {}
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
            factors.append(replace(f, centre=float(held.get(c, f.centre)), vary=False, step=None, base=None))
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



def _ranked(screen: an.ScreeningResult) -> List[str]:
    """Significant factors, largest |t| first."""
    eff = screen.effects.set_index("code")
    return sorted(screen.significant, key=lambda c: -abs(float(eff.loc[c, "t"])))


def _surface_round(cstudy: Study, sub: str, targets, sweep, analysis_dir, out: Path, alpha: float):
    """Sweep one central composite into ``out/sub``, fit every target's surface, optimise them together."""
    sweep(cstudy, sub)
    surfaces = {t.response: report.analyze(out / sub, design="ccd", response=t.response,
                                           out_dir=analysis_dir(sub, t.response), alpha=alpha).result
                for t in targets}
    models = [surfaces[t.response].model for t in targets]
    sols = optimize.optimize_targets(models, [(t.value, *t.limits(m.y)) for t, m in zip(targets, models)])
    if not sols:
        raise DataError(f"the optimiser found no setting; check the analysis in {out / sub}")
    return surfaces, models, sols


def ccd_codes(primary: an.ScreeningResult, others: Sequence[an.ScreeningResult],
              max_factors: Optional[int] = None) -> List[str]:
    """The response surface's factors: the primary response's strongest, and each other target's strongest.

    A second target (the deformation at rupture) is only reachable if the
    surface holds a factor that moves it, so each other response's most
    significant factor takes a place (if it is not among the first already),
    then the primary response's next strongest fill the rest.
    """
    chosen: List[str] = []
    first = _ranked(primary)
    if max_factors is None:
        max_factors = len(first) + len(others)
    wanted = [r[0] for r in (_ranked(o) for o in others) if r]
    n_primary = max(2, max_factors - len([w for w in wanted if w not in first[:max_factors]]))
    for c in first[:n_primary] + wanted + first[n_primary:]:
        if c not in chosen and len(chosen) < max_factors:
            chosen.append(c)
    return chosen


def _ccd_reach(design: dict, k: int) -> float:
    return designs.outermost_coded(k, design.get("alpha", "rotatable"), design.get("kind", "circumscribed"))


def _within_limits(coding: dict, st: dict, k: int):
    """The CCD coding moved (or shrunk) so that no design point crosses a factor's min / max; notes."""
    reach = _ccd_reach(st["ccd"].design, k)
    limits = factor_limits(st["screening"], st["path"], st["ccd"])
    out, notes = {}, []
    for c, (centre, half) in coding.items():
        lo, hi = limits.get(c, (None, None))
        unit = st["screening"].factor(c).unit
        c0, h0 = centre, half
        if lo is not None and hi is not None and 2 * half * reach > hi - lo:
            half = (hi - lo) / (2 * reach)
        if hi is not None and centre + half * reach > hi:
            centre = hi - half * reach
        if lo is not None and centre - half * reach < lo:
            centre = lo + half * reach
        if (centre, half) != (c0, h0):
            notes.append(f"{c}: centre {c0:.4g} -> {centre:.4g}, coded step {h0:.4g} -> {half:.4g} "
                         f"{unit_label(unit) or '(-)'}, so that no point crosses its limits "
                         f"[{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]")
        out[c] = (centre, half)
    return out, notes


def _as_targets(target, responses: Sequence[str]) -> List[Target]:
    items = target if isinstance(target, (list, tuple)) else [target]
    out = []
    for t in items:
        if isinstance(t, Target):
            out.append(t)
        elif isinstance(t, (int, float)):
            out.append(Target(responses[0], float(t)))
        else:
            out.append(parse_target(str(t), responses[0]))
    for t in out:
        if t.response not in responses:
            raise DataError(f"target {t.response}: the studies model {', '.join(responses)}; name one of them")
    return out


class _Chain:
    """The stages of one calibration, sharing its output folder, studies, targets and sweep settings."""

    def __init__(self, st: dict, targets: List[Target], out: Path, alpha: float, **sweep_kw):
        self.st, self.targets, self.out, self.alpha, self.kw = st, targets, out, alpha, sweep_kw
        self.primary = targets[0]
        self.resp = self.primary.response
        self.counts = {}

    def sweep(self, study: Study, sub: str):
        r = run_specs(study, self.out / sub, **self.kw)
        if r.n_failed:
            print(f"tdem: {sub}: {r.n_failed} run(s) failed; see {self.out / sub / 'runs.csv'}")
        self.counts[sub] = r
        return r

    def analysis_dir(self, sub: str, response: str) -> Path:
        return self.out / sub / calibration_report.analysis_folder(response, self.resp)

    def screening(self):
        """(the first target's screening, carried along to two factors; every target's; a note)."""
        self.sweep(self.st["screening"], "screening")
        screens = {t.response: report.analyze(self.out / "screening", design="pb", response=t.response,
                                              out_dir=self.analysis_dir("screening", t.response),
                                              alpha=self.alpha).result
                   for t in self.targets}
        screen, note = _carried_along(screens[self.resp], self.alpha, self.out)
        return screen, screens, note

    def path(self, screen: an.ScreeningResult):
        """(path study as run, its walk or None, the path analysis, a phrase for the report)."""
        tpl, resp = self.st["path"], self.resp
        if tpl.design.get("from_screening"):
            walk = walk_path(self.st["screening"], screen, tpl, self.primary.value, resp,
                             self.st["screening"].response_unit(resp), self.out / "path",
                             lambda s: self.sweep(s, "path"), chunk=max(2, self.kw.get("workers") or 1))
            pstudy = walk.study
            note = (f"computed from the screening coefficients, key factor {pstudy.design['key_factor']} at "
                    f"{pstudy.design['key_step_coded']} coded units per step; it stopped because {walk.reason}")
        else:
            pstudy, walk = tpl, None
            self.sweep(pstudy, "path")
            varied = [f.code for f in tpl.varied]
            note = "steps as written in the path study"
            if set(varied) != set(screen.significant):
                note += f" (it varies {', '.join(varied)}; the screening found {', '.join(screen.significant)} significant)"
        path = report.analyze(self.out / "path", design="path", response=resp,
                              out_dir=self.out / "path" / "analysis", target=self.primary.value).result
        return pstudy, walk, path, note

    def first_coding(self, screen, screens, pstudy, path):
        """(CCD factor codes, their coding around the best step, where the other path factors stay, notes)."""
        codes = ccd_codes(screen, [screens[t.response] for t in self.targets[1:]],
                          self.st["ccd"].design.get("max_factors"))
        best_row = path.table[path.table["step"] == path.best_step].iloc[0]
        held = {f.code: float(best_row[f.code]) for f in pstudy.varied}
        coding = {}
        for c in codes:
            if c in path.coding:
                coding[c] = path.coding[c]
            else:
                f = self.st["screening"].factor(c)
                coding[c] = (f.centre, f.half_range)
        coding, moved = _within_limits(coding, self.st, len(codes))
        return codes, coding, held, moved

    def surfaces(self, pstudy, codes, coding, held, moved):
        """Central composite rounds: the next centred on a boundary optimum that misses the targets."""
        rounds = []
        max_rounds = int(self.st["ccd"].design.get("max_rounds", 1))
        for k in range(max_rounds):
            sub = "ccd" if k == 0 else f"ccd{k + 1}"
            cstudy = ccd_study(self.st["ccd"], pstudy, self.st["screening"], coding, held)
            surfaces, models, sols = _surface_round(cstudy, sub, self.targets, self.sweep, self.analysis_dir,
                                                    self.out, self.alpha)
            best = sols[0]
            rounds.append({"folder": sub, "runs": self.counts[sub].n_runs, "desirability": best.desirability,
                           "coded": [float(x) for x in best.coded], "coding": dict(coding)})
            if best.desirability >= 0.999 or k == max_rounds - 1:
                break
            if not (np.abs(best.coded) >= 0.98 * _ccd_reach(cstudy.design, len(codes))).any():
                break     # the surface's best lies inside its region: a wider search would not be supported
            coding = {c: (float(v), coding[c][1]) for c, v in zip(models[0].codes, best.actual)}
            coding, more = _within_limits(coding, self.st, len(codes))
            moved = moved + more
        return cstudy, surfaces, models, sols, rounds, moved

    def validation(self, models, best, n: int, first_seed: int = 1001, tag: str = "", offsets=None):
        """(per-target Validation, its folder) at the optimum; one folder per setting and seeds, so a
        rerun that lands elsewhere (new runs, new targets) keeps the old runs."""
        setting = ",".join(f"{c}={v:.9g}" for c, v in zip(models[0].codes, best.actual))
        setting += f";{first_seed}" if first_seed != 1001 else ""
        vdir = self.out / "validation" / ("at-" + hashlib.sha256(setting.encode()).hexdigest()[:10])
        vals = optimize.validate_models(models, best.actual, n, vdir, [t.value for t in self.targets],
                                        runner=self.kw.get("runner"), workers=self.kw.get("workers", 1),
                                        scheduler=self.kw.get("scheduler"), progress=self.kw.get("progress", True),
                                        first_seed=first_seed)
        for t, m in zip(self.targets, models):
            v = vals[t.response]
            name = calibration_report.validation_png(t.response, self.resp, tag)
            shift = (offsets or {}).get(t.response, 0.0)      # the corrected optimum's prediction includes it
            plots.validation_plot(v.values, t.value, v.predicted + shift, m.unit, t.response,
                                  self.out / "optimum" / name)
        return vals, vdir

    def correction(self, models, vals, n: int, tolerance_pct: float):
        """When validation misses a target, the optimum is sought again with every response shifted by
        the offset the fresh packings measured (validated mean - prediction: the design ran on a few
        packing seeds, which are not the average packing), and validated on the next n seeds, so the
        verdict rests on packings that chose nothing. None when every target was met."""
        units = {m.response: m.unit for m in models}
        checks = calibration_report.target_checks(self.targets, vals, units, tolerance_pct)
        if all(ok for _, ok in checks):
            return None
        offsets = {t.response: vals[t.response].mean - vals[t.response].predicted for t in self.targets}
        goals = []
        for t, m in zip(self.targets, models):
            lo, hi = t.limits(m.y + offsets[t.response])
            goals.append((t.value - offsets[t.response], lo - offsets[t.response], hi - offsets[t.response]))
        sols = optimize.optimize_targets(models, goals)
        first_seed = 1001 + n
        vals2, vdir = self.validation(models, sols[0], n, first_seed, tag="_corrected", offsets=offsets)
        return {"offsets": offsets, "solutions": sols, "validations": vals2,
                "folder": str(vdir.relative_to(self.out)), "first_seed": first_seed}


def calibrate(inputs, target, out_dir, workers: int = 1, scheduler=None, runner=None, progress: bool = True,
              validate: int = 5, alpha: float = 0.05, batch: Optional[int] = None, tolerance_pct: float = 2.0,
              correct: bool = True) -> dict:
    """The whole chain into ``out_dir``; ``target`` is a number (the first response), a Target, or a list.

    With several targets, the screening and the path follow the first; the
    response surface holds a factor for each; the optimum maximises their
    joint desirability and the validation reports every one.
    """
    st = find_studies(inputs if isinstance(inputs, (list, tuple)) else [inputs])
    targets = _as_targets(target, st["screening"].responses)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)       # only once the studies and targets are known to be good
    chain = _Chain(st, targets, out, alpha, workers=workers, scheduler=scheduler, runner=runner, progress=progress,
                   batch=batch)
    screen, screens, carried_note = chain.screening()
    pstudy, walk, path, path_note = chain.path(screen)
    codes, coding, held, moved = chain.first_coding(screen, screens, pstudy, path)
    cstudy, surfaces, models, sols, rounds, moved = chain.surfaces(pstudy, codes, coding, held, moved)
    best = sols[0]
    vals, vdir = chain.validation(models, best, int(validate)) if validate and validate > 0 else (None, None)
    corr = chain.correction(models, vals, int(validate), tolerance_pct) if vals and correct else None
    resp = chain.resp
    optimize.write_optimize_report(out / "optimum", models[0], targets[0].value, sols, None,
                                   vals[resp] if vals else None)
    result = {"screening": screen, "screenings": screens, "path": path, "walk": walk, "surface": surfaces[resp],
              "surfaces": surfaces, "solutions": sols, "validation": vals[resp] if vals else None,
              "validations": vals, "targets": targets, "ccd_study": cstudy, "path_study": pstudy,
              "ccd_codes": codes, "rounds": rounds, "ccd_folder": rounds[-1]["folder"], "limit_notes": moved,
              "validation_folder": str(vdir.relative_to(out)) if vals else None, "correction": corr}
    text, verdict = calibration_report.write(out, st, result, chain.counts, path_note, carried_note, alpha,
                                             tolerance_pct)
    result["report"] = str(out / "report.md")
    result["verdict"] = verdict
    return result
