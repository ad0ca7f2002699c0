"""Outputs of ``tdem loop``: loop_report.json, report.md, PNG plots, the improved scene.

The improved scene is the base scene with the fitted keys (base parameters
and, when an effect inside the specimen won, its scene keys) written back as
TOML text by :func:`dump_toml` (a small writer for the value types scene
files use) and checked with :func:`tdem.scene.load_scene` before it is kept.
Measuring-chain effects are not scene keys; their fitted values go into a
comment block at the top of the file and into loop_report.json.
"""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import List, Mapping, Sequence


from tdem import io as tio
from tdem.errors import DataError
from tdem.loop.gate import size_range_span
from tdem.measure.curve import TRIGGER_FRACTION


# --------------------------------------------------------------------------- TOML writer

def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v) or math.isinf(v):
            raise ValueError("TOML scene values must be finite")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dump_toml(doc: Mapping, prefix: str = "") -> str:
    """TOML text for a document of tables, arrays of tables and plain values."""
    lines: List[str] = []
    for k, v in doc.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in doc.items():
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, dict):
            lines.append("")
            lines.append(f"[{name}]")
            body = dump_toml(v, name)
            if body:
                lines.append(body)
        elif _is_table_array(v):
            for item in v:
                lines.append("")
                lines.append(f"[[{name}]]")
                body = dump_toml(item, name)
                if body:
                    lines.append(body)
    return "\n".join(lines).strip("\n")


def write_scene(scene_path, overrides: Sequence[str], out_path, header: Sequence[str] = ()) -> Path:
    """Base scene + overrides as a TOML file; raises DataError when it does not load back."""
    from tdem.scene import load_scene
    from tdem.scene.load import apply_overrides

    doc = apply_overrides(tomllib.loads(Path(scene_path).read_text()), list(overrides), str(scene_path))
    text = "\n".join(f"# {h}" for h in header) + ("\n\n" if header else "") + dump_toml(doc) + "\n"
    out_path = Path(out_path)
    tio.write_text(out_path, text)
    try:
        load_scene(out_path)
    except Exception as err:  # the written file must be an ordinary scene
        raise DataError(f"{out_path}: the written scene does not load ({err}); report this as a bug")
    return out_path


# --------------------------------------------------------------------------- plots

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curves(res, path, after: bool) -> Path:
    plt = _plt()
    grid = res.grid_mm
    # with no effect added the "after" model is the base model: plot it, say so in the title
    fit = res.final_fit if after and res.final_fit is not None else res.base_fit
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for i, name in enumerate(res.data.names):
        held = i in res.hold_idx
        d, f = res.data.curves[i]
        ax.plot(d, f, lw=0.8, alpha=0.8, ls="--" if held else "-",
                label=f"{name}{' (held out)' if held else ''}")
    ax.plot(grid, res.data.on_grid[res.fit_idx].mean(0), color="k", lw=1.6, label="measured mean (fit set)")
    ax.plot(grid, fit.curve, color="tab:red", lw=2.2,
            label="model" + (f" + {res.winner.name}" if after and res.winner else " (base fit)"))
    if res.verify.get("improved" if after else "base"):
        for j, c in enumerate(res.verify["improved" if after else "base"]):
            ax.plot(grid, c, color="tab:red", lw=0.8, ls=":", label="simulated check" if j == 0 else None)
    ax.set_xlim(0, grid[-1])
    ax.set_xlabel("displacement (mm)")
    ax.set_ylabel("force (N)")
    ax.set_title("after: " + (res.winner.name if res.winner else "no effect added") if after
                 else "before: base model fitted")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    tio.write_png(fig, path)
    plt.close(fig)
    return Path(path)


def plot_residual(res, path) -> Path:
    plt = _plt()
    grid = res.grid_mm
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for i, name in enumerate(res.data.names):
        ax.plot(grid, res.data.on_grid[i] - res.base_fit.curve, lw=0.8, alpha=0.7,
                ls="--" if i in res.hold_idx else "-", label=name)
    mean_res = res.data.on_grid[res.fit_idx].mean(0) - res.base_fit.curve
    ax.plot(grid, mean_res, color="k", lw=2, label="mean (fit set), base model")
    if res.final_fit is not None:
        ax.plot(grid, res.data.on_grid[res.fit_idx].mean(0) - res.final_fit.curve, color="tab:red",
                lw=2, label=f"mean, with {res.winner.name}")
    sd = res.surrogate_sd
    if sd is not None:
        ax.fill_between(grid, -sd, sd, color="0.8", alpha=0.5, label="packing-seed sd")
    ax.axhline(0, color="0.3", lw=0.8)
    ax.set_xlim(0, grid[-1])
    ax.set_xlabel("displacement (mm)")
    ax.set_ylabel("measured - simulated force (N)")
    ax.set_title("residual")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    tio.write_png(fig, path)
    plt.close(fig)
    return Path(path)


# --------------------------------------------------------------------------- markdown

def _f(v, spec=".4g", unit=""):
    if v is None:
        return "-"
    return f"{v:{spec}}{(' ' + unit) if unit else ''}"


def _err_rows(label, e):
    if not e:
        return []
    return [f"| {label} | {_f(e.get('rupture_force_error_N'), '+.3g', 'N')} "
            f"({_f(100 * e['rupture_force_abs_rel_error'] if e.get('rupture_force_abs_rel_error') is not None else None, '.1f', '%')}) "
            f"| {_f(e.get('rupture_displacement_error_mm'), '+.3g', 'mm')} "
            f"({_f(100 * e['rupture_displacement_abs_rel_error'] if e.get('rupture_displacement_abs_rel_error') is not None else None, '.1f', '%')}) "
            f"| {_f(e.get('curve_nrmse'), '.3f')} | {e.get('n_specimens')} |"]


def markdown(rep: dict) -> str:
    """report.md of the loop on curves, section by section."""
    sections = (_md_head, _md_result, _md_leftover, _md_null_gate, _md_base_fit, _md_residual,
                _md_candidates, _md_errors, _md_cost)
    return "\n".join(line for section in sections for line in section(rep))


def _md_head(rep: dict) -> List[str]:
    return ["# tdem loop report", "", f"Scene: `{rep['scene']}`"
            + (f" with `{' '.join(rep['base_overrides'])}`" if rep["base_overrides"] else ""), "",
            f"Specimens used for fitting: {', '.join(rep['specimens']['fit'])}; held out: "
            f"{', '.join(rep['specimens']['holdout']) or 'none'}.", "",
            f"Displacement of every curve, measured and simulated, counts from first contact: the "
            f"trigger force {rep['trigger_force_N']:.4g} N ({100 * TRIGGER_FRACTION:g} % of the mean measured peak "
            f"unless given).", ""] + _md_geometry(rep)


def _md_geometry(rep: dict) -> List[str]:
    """The measured geometry the loop used (not fitted)."""
    diam, asp = rep.get("measured_diameters_mm"), rep.get("measured_section_aspects")
    if not diam:
        return []
    line = ("Measured geometry, used and not fitted: curves scaled to the model's diameter from "
            + ("equal-area diameters " if asp else "diameters ")
            + ", ".join(f"{k} {v:.4g} mm" for k, v in diam.items()))
    if asp:
        line += ("; section aspects (loaded / transverse axis) " + ", ".join(f"{k} {v:.4g}" for k, v in asp.items())
                 + ", through the elliptical section's design runs")
    return [line + ".", ""]


def _md_result(rep: dict) -> List[str]:
    if rep.get("withheld") and not rep["effect"]:
        return ["## Result: no effect added", "", f"Not added: {rep['withheld']}.", "", *_md_trading(rep)]
    if not rep["effect"]:
        return ["## Result: no effect added", "",
                "No candidate improved the fit by more than the null allows (the improvement must beat "
                "the best improvement any candidate finds on replicates of the fitted base model, with "
                "lower AIC and lower cross-validated (or held-out) chi2), so the model stays as fitted.", "",
                *_md_not_excluded(rep)]
    L = [f"## Result: add **{rep['effect']}**", "",
         f"Residual signature it explains: {rep['effect_signature']}.", "",
         *([f"**The same signature can come from** {rep['effect_look_alikes']}.", ""]
           if rep.get("effect_look_alikes") else []),
         "| parameter | value | interval | interval from | sd (curvature) | sd (bootstrap) | unit |",
         "| --- | --- | --- | --- | --- | --- | --- |"]
    for k, p in rep["parameters"].items():
        b, iv = p.get("bootstrap") or {}, p.get("interval") or {}
        L.append(f"| {k} | {p['value']:.4g} | {interval_text(iv.get('range'))} | {interval_source(iv)} | "
                 f"{_f(p['sd'])} | {_f(b.get('sd'))} | {p['unit']} |")
    L += _md_effect_bounds(rep)
    L += _md_chain_range(rep)
    if rep.get("comparable_candidates"):
        L += ["", "Within 2 AIC units (comparable support; the cross-validated chi2 decided): "
              + ", ".join(rep["comparable_candidates"]) + "."]
    return L + ["", "Base parameters refitted with it: "
                + ", ".join(f"{k} = {v:.4g}" for k, v in rep["refit_base_parameters"].items()), ""]


def interval_source(iv: Mapping) -> str:
    """Where a stated interval comes from, with its level: 'allowed sizes, 95 %'."""
    return f"{iv['source']}, {100 * iv['level']:.0f} %" if iv else "-"


def _md_chain_range(rep: dict) -> List[str]:
    """Why a measuring-chain effect's interval is the sizes the data allow, and its bootstrap's."""
    lines = []
    for k, p in rep["parameters"].items():
        iv, b = p.get("interval") or {}, p.get("bootstrap") or {}
        if iv.get("source") != "allowed sizes":
            continue
        lines += ["", f"**The interval of {k} is the sizes the curves allow** (its profile with the base "
                  f"refitted, within the null gate's threshold), not its bootstrap interval "
                  f"({interval_text(b.get('interval'))} {p['unit']}): on independent repeats with a planted "
                  f"measuring-chain effect the bootstrap intervals held it less often than their level (a frame "
                  f"compliance in 24 of 29 at 95 %; their replicates spread less than the fits do), the allowed "
                  f"sizes at about their level (28 of 30; docs/loop.md, \"Coverage of the intervals\")."]
    return lines


def _md_trading(rep: dict) -> List[str]:
    """Effects inside the specimen that explain the same curves, each with the sizes it allows."""
    names = rep.get("trading_effects") or []
    rows = [c for c in rep.get("candidates", ()) if c["name"] in names and c.get("size_range")]
    if not rows:
        return []
    items = [f"{c['name']} ({c['size_range']['parameter']} {size_range_span(c['size_range'])})" for c in rows]
    return ["**They trade**: each of these explains the curves at the sizes in brackets: " + "; ".join(items)
            + ".", ""]


def _md_not_excluded(rep: dict) -> List[str]:
    """The candidates that these curves allow at sizes a base parameter stands in for."""
    rows = [c for c in rep.get("candidates", ()) if (c.get("size_range") or {}).get("includes_absent")
            and c["size_range"]["trades_with"]]
    if not rows:
        return []
    items = [f"{c['name']} ({c['size_range']['parameter']} {size_range_span(c['size_range'])}, "
             f"against {', '.join(c['size_range']['trades_with'])})" for c in rows]
    return ["**Not excluded either**: with the base refitted these sizes fit within the gate's threshold too, "
            "the base parameter in brackets moving along them: " + "; ".join(items) + ". These curves fix only "
            "a combination of each with that base parameter; telling them apart needs a test that loads the "
            "specimen differently (table \"Sizes the data allow\").", ""]


def interval_text(iv) -> str:
    """An interval as the report prints it; an open end (a parameter at a bound of its range)
    reads as a limit: '>= 1.09', '<= 0.2'."""
    if not iv:
        return "-"
    lo, hi = iv
    if hi is None:
        return f">= {lo:.4g} (open)"
    if lo is None:
        return f"<= {hi:.4g} (open)"
    return f"{lo:.4g} - {hi:.4g}"


def covers(iv, truth: float) -> bool:
    """Whether the interval holds ``truth``; an open end (a limit) is unbounded on its side."""
    lo, hi = iv
    return (lo is None or lo <= truth) and (hi is None or truth <= hi)


def _md_effect_bounds(rep: dict) -> List[str]:
    """The effect's parameters at a bound of their range, and chain caps the loop moved."""
    L = []
    kind = next((c["kind"] for c in rep.get("candidates", ()) if c["name"] == rep.get("effect")), None)
    for k, p in rep["parameters"].items():
        side = p.get("at_bound")
        if side is None or math.isclose(p["bounds"][0 if side == "lower" else 1], p.get("absent_at", math.nan)):
            continue
        edge = p["bounds"][1 if side == "upper" else 0]
        how = (f"add a design level beyond it (--levels {k}=...) and run again" if kind == "specimen"
               else "this is the catalogue's limit for the effect, so it may stand in for another one")
        L += ["", f"**{k} is at the {side} bound of its range ({edge:.4g} {p['unit']})**: its size is a "
              f"{'lower' if side == 'upper' else 'upper'} limit, not a measurement, and its interval is "
              f"open on that side; {how}."]
    for k, p in rep["parameters"].items():
        if (p.get("bootstrap") or {}).get("past_range") == "upper":
            L += ["", f"The bootstrap interval of {k} reaches past the last design level ({p['bounds'][1]:.4g} "
                  f"{p['unit']}): no simulation bounds it there, so its upper end is open; add a design "
                  f"level beyond it (--levels {k}=...) to close it."]
    for k, p in rep["parameters"].items():
        wide = (p.get("bootstrap") or {}).get("widened_to")
        if wide:
            L += ["", f"The replicates of {k} reached the cap {p['bounds'][1]:.4g} of its range; its bootstrap interval "
                  f"was drawn with the cap moved to {wide:.4g} (the fit is inside the cap)."]
    for k, (old, new) in (rep.get("widened_bounds") or {}).items():
        L += ["", f"The fit reached the cap {old:.4g} of {k}, which scales with the measured rupture "
              f"point; the loop moved it to {new:.4g} before the null gate."]
    return L


def _md_leftover(rep: dict) -> List[str]:
    L = []
    lo = rep.get("leftover") or {}
    if lo:
        L += [f"Residual {'after the effect' if rep['effect'] else 'of the base model'}: chi2 = "
              f"{lo['chi2']:.2f}, p = {lo['null_p_value']:.3g} against its null: **{lo['verdict']}**."
              + (f" Best second candidate {lo['best_second']} (chi2 gain {lo['best_second_gain']:.2f}, "
                 f"null threshold {lo['second_threshold']:.2f})." if lo.get("best_second") else "")
              + (f" Not added: {lo['second_rejected']}." if lo.get("second_rejected") else ""), ""]
    if rep.get("second_effect"):
        se = rep["second_effect"]
        L += [f"Second effect: **{se['name']}** ("
              + ", ".join(f"{k} = {v['value']:.4g} {v['unit']}" for k, v in se["parameters"].items())
              + "); not written into improved_scene.toml (one effect per loop: add it and run again).", ""]
    L += _md_second_size_ranges(rep)
    if rep.get("at_bound"):
        L += ["**Base fit stuck**: " + ", ".join(rep["at_bound"]) + " at a bound of its range"
              + (f"; with {rep['effect']} it comes inside (the effect explains what pinned it)."
                 if rep["effect"] else "; widen the range (--free KEY=LO:HI) and run again before "
                 "reading any effect."), ""]
    return L


def _md_second_size_ranges(rep: dict) -> List[str]:
    """Beside the effect added, the sizes of each other candidate that the data allow."""
    ranges = (rep.get("leftover") or {}).get("second_size_ranges")
    if not ranges:
        return []
    thr = next(iter(ranges.values()))["threshold"]
    L = [f"Beside {rep['effect']}, the sizes of a second effect the data allow (profile with the base and "
         f"{rep['effect']} refitted, within the second gate's threshold {thr:.4g}): an effect too small to pass "
         "its gate may still be as large as the upper end.", "",
         "| second effect | allowed sizes | unit | no second effect | refitted along it (at the two ends) |",
         "| --- | --- | --- | --- | --- |"]
    for name, sr in ranges.items():
        moved = ", ".join(f"{k} {sr['others_at_ends'][k][0]:.4g} to {sr['others_at_ends'][k][1]:.4g}"
                          for k in sr["trades_with"]) or "-"
        L.append(f"| {name} | {size_range_span(sr, '.4g', with_unit=False)} | {sr['unit']} "
                 f"| {'allowed' if sr['includes_absent'] else 'rejected'} | {moved} |")
    return L + [""]


def _md_null_gate(rep: dict) -> List[str]:
    ng = rep.get("null_gate")
    if not ng:
        return []
    return [f"Null gate: {ng['replicates']} bootstrap replicates of the fitted base model "
            f"(specimen scatter over {ng['fit_specimens']} specimens and the model mean's error over "
            f"{ng['centre_seeds']} centre packings); chi2 gain needed: {ng['threshold_delta_chi2']:.2f}. "
            f"The model mean's error is {ng['model_mean_error_over_data_mean_error']:.2f} x the data "
            f"mean's" + ("" if ng["centre_seeds"] >= ng["fit_specimens"] else
                        f" (at least {ng['fit_specimens']} --seeds make it smaller)") + ".", ""]


def _md_base_fit(rep: dict) -> List[str]:
    L = ["## Base fit", "", f"chi2 = {rep['base']['chi2']:.2f} on {rep['n_bins']} bins, AIC = "
         f"{rep['base']['aic']:.2f}, held-out chi2 = {_f(rep['base']['holdout_chi2'], '.2f')}, "
         f"cross-validated chi2 = {_f(rep['base'].get('cv_chi2'), '.2f')}"
         f" ({'within' if rep['base'].get('adequate') else 'beyond'} the 1 % point of chi2 with "
         f"{rep['n_bins']} - k degrees of freedom)", "",
         "| parameter | fitted | sd | bounds | scene value |", "| --- | --- | --- | --- | --- |"]
    for k, p in rep["base"]["parameters"].items():
        L.append(f"| {k} | {p['value']:.4g} | {_f(p['sd'])} | {p['bounds'][0]:.4g} - {p['bounds'][1]:.4g} "
                 f"| {p['scene_value']:.4g} |")
    return L


def _md_residual(rep: dict) -> List[str]:
    after = (rep.get("residual_after") or {}).get("scalars_fit")
    head = "| quantity | measured | simulated | residual | 1-sd uncertainty |"
    rule = "| --- | --- | --- | --- | --- |"
    if after:
        head += f" residual with {rep['effect']} | 1-sd uncertainty |"
        rule += " --- | --- |"
    L = ["", "## Residual of the base fit (measured - simulated, fit set)", "", head, rule]
    for q, r in rep["residual"]["scalars_fit"].items():
        row = (f"| {q} | - | - | - | - |" if r is None else
               f"| {q} | {r['measured']:.4g} | {r['simulated']:.4g} | {r['residual']:+.4g} | {r['uncertainty']:.3g} |")
        if after:
            a = after.get(q)
            row += " - | - |" if a is None else f" {a['residual']:+.4g} | {a['uncertainty']:.3g} |"
        L.append(row)
    return L + ["", "Uncertainty: specimen sd / sqrt(n) and packing-seed sd / sqrt(n_seeds) in quadrature.", ""]


def _md_candidates(rep: dict) -> List[str]:
    L = ["## Candidates", "",
         "| effect | kind | k | chi2 | chi2 gain | dAIC | null p | held-out chi2 | cross-validated chi2 | parameters | verdict |",
         "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in sorted(rep["candidates"], key=lambda c: c["aic"]):
        ps = ", ".join(f"{k} = {p['value']:.4g} +- {_f(p['sd'], '.2g')} {p['unit']}" for k, p in c["parameters"].items())
        L.append(f"| {c['name']} | {c['kind']} | {c['n_params']} | {c['chi2']:.2f} | {c['delta_chi2']:+.2f} "
                 f"| {c['delta_aic']:+.2f} | {_f(c.get('null_p_value'), '.2g')} | {_f(c['holdout_chi2'], '.2f')} "
                 f"| {_f(c.get('cv_chi2'), '.2f')} | {ps} | {c['verdict']} |")
    return L + ["", f"Significance level {rep['alpha']} on the null of the best improvement over "
                f"{len(rep['candidates'])} candidates (no further correction needed).", ""] + _md_size_ranges(rep)


def _md_size_ranges(rep: dict) -> List[str]:
    """Per candidate, the sizes the data do not reject (tdem.loop.gate.size_range)."""
    rows = [c for c in sorted(rep["candidates"], key=lambda c: c["aic"]) if c.get("size_range")]
    if not rows:
        return []
    base_keys = list(rows[0]["size_range"]["others_at_ends"])
    L = ["## Sizes the data allow", "",
         "Each candidate held at each size of its range with the base parameters refitted: the sizes whose "
         f"chi2 lies within the null gate's threshold ({rows[0]['size_range']['threshold']:.4g}) of the best. "
         "Where \"no effect\" is allowed the upper end is what these curves exclude. Where a base parameter "
         "moves along the range, the curves do not tell that effect from the base parameter: they fix a "
         "combination of the two, and a test that loads the specimen differently is needed to separate them.", "",
         "| effect | allowed sizes | unit | no effect | " + " | ".join(f"{k} at the two ends" for k in base_keys) + " |",
         "| --- | --- | --- | --- | " + " | ".join("---" for _ in base_keys) + " |"]
    for c in rows:
        sr = c["size_range"]
        ends = " | ".join(f"{a:.4g} to {b:.4g}" + (" (at a bound)" if k in sr["others_at_bound"] else "")
                          for k, (a, b) in sr["others_at_ends"].items())
        L.append(f"| {c['name']} | {size_range_span(sr, '.4g', with_unit=False)} "
                 f"| {sr['unit']} | {'allowed' if sr['includes_absent'] else 'rejected'} | {ends} |")
    moved = [f"{c['name']} up to {c['size_range']['widened_to']:.4g} {c['size_range']['unit']}"
             for c in rows if c["size_range"].get("widened_to") is not None]
    if moved:
        L += ["", "Allowed up to the cap of their range, which scales with the data, these were searched "
              "with the cap moved: " + ", ".join(moved) + "."]
    return L + [""]


def _md_errors(rep: dict) -> List[str]:
    L = ["## Errors before and after", "",
         "| model, specimens | rupture force error (mean abs) | deformation at rupture error (mean abs) "
         "| curve NRMSE | n |", "| --- | --- | --- | --- | --- |"]
    for when in ("error_before", "error_after"):
        e = rep.get(when)
        if e:
            tag = "before" if when == "error_before" else "after"
            L += _err_rows(f"{tag}, fit", e["fit"]) + _err_rows(f"{tag}, held out", e["holdout"])
    if rep.get("verified"):
        L += ["", "Checked by simulation at the fitted values (seeds "
              f"{rep['verified']['base']['seeds']}):", ""]
        L += ["| model, specimens | rupture force error | deformation error | curve NRMSE | n |",
              "| --- | --- | --- | --- | --- |"]
        for label, v in rep["verified"].items():
            L += _err_rows(f"{label} (simulated), fit", v["fit"]) + _err_rows(f"{label} (simulated), held out", v["holdout"])
    return L


def _md_cost(rep: dict) -> List[str]:
    t = rep["timing"]
    return ["", "## Cost", "", f"{t['simulations']} surrogate design runs ({t['simulations_run']} simulated now, "
            f"the rest from the cache), simulation wall time {t['simulation_wall_s']:.0f} s, total "
            f"{_f(t['total_wall_s'], '.0f', 's')}.", "",
            "Plots: curves_before.png, curves_after.png, residual.png.", ""]


def write_outputs(res, cfg, out_dir) -> dict:
    from tdem.loop import catalogue as cat
    from tdem.loop.free import scene_overrides_for

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep = res.report
    base = [cat.FreeParam(k, p["unit"], p["bounds"][0], p["bounds"][1], p["scene_value"])
            for k, p in rep["base"]["parameters"].items()]
    fitted = list(cfg.base_overrides) + scene_overrides_for(base, res.base_fit.values, None)
    write_scene(cfg.scene_path, fitted, out / "fitted_scene.toml",
                ["tdem loop: the base scene with its free parameters fitted (no effect added)"])
    files = ["fitted_scene.toml"]
    if res.winner is not None:
        vals = res.final_fit.values
        ov = list(cfg.base_overrides) + scene_overrides_for(base, vals, res.winner)
        header = [f"tdem loop: base scene + fitted keys + effect '{res.winner.name}'"]
        if res.winner.kind != cat.KIND_SPECIMEN:
            header.append(f"measuring-chain effect '{res.winner.name}' (not a scene key; apply it to "
                          f"simulated curves, tdem.loop.effects):")
            header += [f"  {p.name} = {vals[p.name]:.6g} {p.unit}" for p in res.winner.params]
        write_scene(cfg.scene_path, ov, out / "improved_scene.toml", header)
        files.append("improved_scene.toml")
    plot_curves(res, out / "curves_before.png", after=False)
    plot_curves(res, out / "curves_after.png", after=True)
    plot_residual(res, out / "residual.png")
    files += ["curves_before.png", "curves_after.png", "residual.png", "report.md", "loop_report.json"]
    rep["files"] = files
    tio.write_text(out / "report.md", markdown(rep))
    tio.write_json(out / "loop_report.json", rep)
    return rep


# --------------------------------------------------------------------------- summary-statistics loop

def summary_markdown(rep: dict) -> str:
    L = ["# tdem loop report (summary statistics)", "",
         f"Scene: `{rep['scene']}`" + (f" with `{' '.join(rep['base_overrides'])}`" if rep["base_overrides"] else ""),
         f"Data: {rep['source']}", "", "| target | mean | sd | n | sigma used |", "| --- | --- | --- | --- | --- |"]
    for q, t in rep["targets"].items():
        L.append(f"| {q} | {t['mean']:.4g} | {t['sd']:.4g} | {t['n']} | {t['sigma_of_mean_and_seeds']:.3g} |")
    b = rep["base"]
    L += ["", f"Base fit: chi2 = {b['chi2']:.2f}, "
          + ", ".join(f"{k} = {p['value']:.4g} {p['unit']}" for k, p in b["parameters"].items())
          + "; predicted " + ", ".join(f"{q} = {_f(v)}" for q, v in b["predicted"].items()), "",
          "Residual (measured - simulated): " + ", ".join(f"{q} = {_f(v, '+.4g')}" for q, v in rep["residual"].items()),
          ""]
    if rep["effect"]:
        L += [f"**Effect added: {rep['effect']}** (clear of the others by at least 2 AIC units).", ""]
    elif rep["explaining_candidates"]:
        L += ["**No single effect added**: these candidates explain the statistics significantly but "
              "within 2 AIC units of each other, so summary statistics cannot tell them apart "
              "(curves or held-out specimens can): " + ", ".join(rep["explaining_candidates"]) + ".", ""]
    elif not any(c.get("adequate") for c in rep["candidates"]) and not b.get("adequate"):
        L += ["**No effect added**: the base model misses the statistics far beyond their "
              "uncertainty and no candidate brings it within reach (chi^2 above its 1 % point for "
              "every one). The residual is beyond what the catalogue expresses: fix the base model "
              "first (e.g. free parameters with a wider range).", ""]
    else:
        L += ["**No effect added**: no candidate improves the fit significantly.", ""]
    L += ["| effect | kind | chi2 | dAIC | LR p | parameters | predicted | verdict |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in sorted(rep["candidates"], key=lambda c: c["aic"]):
        ps = ", ".join(f"{k} = {p['value']:.4g}" for k, p in c["parameters"].items())
        bp = ", ".join(f"{k.split('.')[-1]} = {v:.4g}" for k, v in c["base_parameters"].items())
        pr = ", ".join(f"{q} = {_f(v)}" for q, v in c["predicted"].items())
        L.append(f"| {c['name']} | {c['kind']} | {c['chi2']:.2f} | {c['delta_aic']:+.2f} | {c['lr_p_value']:.2g} "
                 f"| {ps}; {bp} | {pr} | {c['verdict']} |")
    t = rep["timing"]
    L += ["", f"Cost: {t['simulations']} design runs ({t['simulations_run']} simulated now), simulation "
          f"wall time {t['simulation_wall_s']:.0f} s, total {t['total_wall_s']:.0f} s.", ""]
    return "\n".join(L)


def write_summary_outputs(rep: dict, cfg, out_dir) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep["files"] = ["report.md", "loop_report.json"]
    tio.write_text(out / "report.md", summary_markdown(rep))
    tio.write_json(out / "loop_report.json", rep)
    return rep
