"""Sub-commands of the model-vs-data loop: ``tdem measured`` and ``tdem loop``.

``tdem loop --scene SCENE --measured FILES... --out DIR`` fits the scene's
declared free parameters to measured curves, traces the residual to the
effect catalogue and adds the winning effect (:mod:`tdem.loop.loop`,
docs/loop.md); ``tdem loop --list-effects`` prints the catalogue.


``tdem measured FILES...`` reads test-machine exports (see
:mod:`tdem.loop.measured`), reports peak force, rupture force and
displacement and initial stiffness per specimen with their mean and sd, and
with ``--out DIR`` writes ``DIR/measured_summary.json`` and
``DIR/measured_curves.png``. ``.toml``/``.json`` files, or the
``--rupture-force``-style options, give summary statistics instead of
curves. ``tdem measured --bending FILE`` computes E and G from three-point
bending tests (:mod:`tdem.loop.bending`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import List

from tdem.errors import DataError
from tdem.loop.config import LoopConfig
from tdem.measure.curve import RUPTURE_DROP_FRACTION


def register(subparsers) -> None:
    _register_measured(subparsers)
    _register_loop(subparsers)


def _register_measured(subparsers) -> None:
    p = subparsers.add_parser(
        "measured",
        help="analyse measured force-displacement curves or three-point bending tests",
        description=(
            "Read measured diametral-compression curves (CSV/TSV, Stable Micro Systems "
            "Exponent side-by-side exports, Mecmesin VectorPro text) and report peak force, "
            "rupture force and displacement and initial stiffness per specimen with mean and "
            "sd. TOML/JSON files or --rupture-force etc. give summary statistics instead. "
            "--bending computes the elastic modulus E = F l^3 / (48 delta I) and the shear "
            "modulus G = E / (2 (1 + nu)) (paper eqs 4-6)."
        ),
    )
    p.add_argument("files", nargs="*", metavar="FILE",
                   help="measured curve files, or .toml/.json summary files")
    p.add_argument("--frame", metavar="FILE",
                   help="frame-stiffness run without a sample (force vs machine deflection); "
                        "its deflection is subtracted from every curve")
    p.add_argument("--out", metavar="DIR",
                   help="write measured_summary.json and measured_curves.png "
                        "(or bending_summary.json) here; without it only the screen report")
    p.add_argument("--drop-fraction", type=float, metavar="X",
                   help="rupture = first peak after which the force falls by X x peak (default: the "
                        f"--scene's output.rupture_drop_fraction, else {RUPTURE_DROP_FRACTION:g})")
    p.add_argument("--scene", metavar="SCENE",
                   help="take the rupture rule (output.rupture_drop_fraction) from this scene, so the "
                        "measured ruptures follow the rule of its simulations' summary.json")
    p.add_argument("--trigger", metavar="FORCE",
                   help="first contact: the force that starts each curve, e.g. '5 g' or '0.05 N' "
                        "(default: 2 %% of each specimen's peak force)")
    s = p.add_argument_group("summary statistics instead of curves")
    s.add_argument("--rupture-force", metavar="'MEAN +- SD N'")
    s.add_argument("--rupture-displacement", metavar="'MEAN +- SD mm'")
    s.add_argument("--peak-force", metavar="'MEAN +- SD N'")
    s.add_argument("--initial-stiffness", metavar="'MEAN +- SD N/mm'")
    s.add_argument("--n", type=int, metavar="N", help="number of specimens behind the statistics")
    b = p.add_argument_group("three-point bending")
    b.add_argument("--bending", metavar="FILE_OR_TABLE",
                   help="a per-specimen table (loading force with second moment or diameter "
                        "columns) or bending force-deflection curves")
    b.add_argument("--span", metavar="LENGTH", help="support distance, e.g. '75 mm' (unless a column)")
    b.add_argument("--deflection", metavar="LENGTH",
                   help="deflection at which the table's loading force was read, e.g. '8 mm'")
    b.add_argument("--diameter", metavar="LENGTH", help="specimen diameter for curves, e.g. '15 mm'")
    b.add_argument("--second-moment", metavar="AREA_MOMENT",
                   help="second moment of area for curves, e.g. '2714.59 mm^4'")
    b.add_argument("--fit-to", metavar="LENGTH", default="8 mm",
                   help="curves: fit F/delta over 0..this deflection (default '8 mm', as the paper)")
    b.add_argument("--poisson", type=float, default=0.4,
                   help="Poisson's ratio for G = E / (2 (1 + nu)) (default 0.4, Table 2)")
    p.set_defaults(func=run_measured)


def _fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def run_measured(args) -> int:
    if args.bending:
        if args.files:
            raise DataError("give either --bending FILE or measured curve files, not both")
        return _run_bending(args)
    from tdem.loop import measured as m

    args.drop_fraction = measured_drop_fraction(args.drop_fraction, args.scene)
    summary_files = [f for f in args.files if Path(f).suffix.lower() in (".toml", ".json")]
    curve_files = [f for f in args.files if f not in summary_files]
    options = [args.rupture_force, args.rupture_displacement, args.peak_force, args.initial_stiffness]
    has_options = any(o is not None for o in options)
    if curve_files and args.n is not None and not (summary_files or has_options):
        raise DataError("--n goes with summary statistics; with curve files n is the number "
                        "of specimens read")
    if curve_files and (summary_files or has_options):
        raise DataError("give either measured curve files or summary statistics "
                        "(.toml/.json files or --rupture-force ...), not both")
    if not curve_files and not summary_files and not has_options and args.n is None:
        raise DataError("nothing to analyse: give measured curve files, a .toml/.json summary, "
                        "--rupture-force 'MEAN +- SD N', or --bending FILE")
    if curve_files:
        return _run_curves(args, m, curve_files)
    return _run_summary(args, m, summary_files, has_options)


def measured_drop_fraction(drop_fraction, scene_path) -> float:
    """The rupture rule of ``tdem measured``: --drop-fraction, or the --scene's, or the default."""
    if drop_fraction is not None and scene_path is not None:
        raise DataError("give --drop-fraction X or --scene SCENE (its output.rupture_drop_fraction), not both")
    if scene_path is not None:
        from tdem.scene import load_scene
        return load_scene(scene_path).output.rupture_drop_fraction
    if drop_fraction is None:
        return RUPTURE_DROP_FRACTION
    if not 0.0 < drop_fraction < 1.0:
        raise DataError(f"--drop-fraction must lie between 0 and 1 (exclusive), got {drop_fraction}")
    return drop_fraction


def parse_trigger(text, where="--trigger"):
    """``'5 g'`` -> newtons (None stays None: the default trigger, a share of the peak)."""
    if text is None:
        return None
    from tdem.loop import measured as m

    st = m.parse_stat(text, "force", where)
    if st.sd is not None or not st.mean >= 0:
        raise DataError(f"{where} {text!r}: give one non-negative force with its unit, e.g. '5 g'")
    return st.mean


def describe_cut(cut) -> str:
    """One line: what the loading-branch rule removed from a record."""
    if not cut:
        return "nothing cut"
    return (f"first contact at line {cut['contact_line']} (trigger {cut['trigger_force_N']:.4g} N): "
            f"{cut['rows_before_contact']} rows and {cut['pre_contact_travel_mm']:.3f} mm of travel "
            f"before it cut; maximum travel {cut['max_travel_mm']:.3f} mm at line {cut['max_travel_line']}: "
            f"{cut['rows_after_max_travel']} rows after it cut (return stroke {cut['return_stroke_mm']:.3f} mm)")


def _run_curves(args, m, files: List[str]) -> int:
    specimens = m.read_measured(files, frame=args.frame, trigger_N=parse_trigger(args.trigger))
    rows = [m.analyse(s, drop_fraction=args.drop_fraction) for s in specimens]
    overall = m.overall(rows)
    doc = {"source": "curves", "files": files, "frame_file": args.frame,
           "drop_fraction": args.drop_fraction,
           "trigger": args.trigger or "2 % of each specimen's peak force",
           "rupture_rule": "on the curve binned over 200 equal displacement bins of its travel",
           "specimens": rows, "overall": overall}

    width = max(8, *(len(r["name"]) for r in rows))
    print(f"{'specimen':<{width}}  {'peak N':>8}  {'rupture N':>9}  {'rupture mm':>10}  {'k N/mm':>8}")
    for r in rows:
        print(f"{r['name']:<{width}}  {_fmt(r['peak_force_N']):>8}  {_fmt(r['rupture_force_N']):>9}  "
              f"{_fmt(r['rupture_displacement_mm'], '.3f'):>10}  {_fmt(r['initial_stiffness_N_per_mm']):>8}")
    _print_overall(overall)
    print("loading branch (displacement from first contact, to the maximum travel):")
    for r in rows:
        print(f"  {r['name']}: {describe_cut(r['cut'])}")
    no_rupture = [r["name"] for r in rows if r["rupture_force_N"] is None]
    if no_rupture:
        print(f"no rupture (no fall of {args.drop_fraction:g} x peak) in: {', '.join(no_rupture)}")
    if args.out:
        from tdem.io import write_json
        out = Path(args.out)
        write_json(out / "measured_summary.json", doc)
        _plot_curves(specimens, rows, out / "measured_curves.png")
        print(f"wrote {out / 'measured_summary.json'} and {out / 'measured_curves.png'}")
    return 0


_LABELS = {"peak_force_N": ("peak force", "N"), "rupture_force_N": ("rupture force", "N"),
           "rupture_displacement_mm": ("rupture displacement", "mm"),
           "initial_stiffness_N_per_mm": ("initial stiffness", "N/mm")}


def _print_overall(overall) -> None:
    for q, st in overall.items():
        if st is None:
            continue
        label, unit = _LABELS[q]
        sd = "" if st.get("sd") is None else f" +- {st['sd']:.3g}"
        n = "" if st.get("n") is None else f"  (n = {st['n']})"
        print(f"{label:>21}: {st['mean']:.4g}{sd} {unit}{n}")


def _run_summary(args, m, files: List[str], has_options: bool) -> int:
    if len(files) + int(has_options) > 1:
        raise DataError("give one source of summary statistics: one .toml/.json file or the options")
    summ = m.read_summary(files[0]) if files else m.summary_from_options(
        args.rupture_force, args.rupture_displacement, args.peak_force, args.initial_stiffness, args.n)
    if files and args.n is not None:
        summ = m.MeasuredSummary(summ.source, args.n, summ.quantities)
    overall = summ.overall()
    print(f"summary statistics from {summ.source}")
    _print_overall(overall)
    if args.out:
        from tdem.io import write_json
        out = Path(args.out)
        write_json(out / "measured_summary.json",
                   {"source": summ.source, "n": summ.n, "specimens": [], "overall": overall})
        print(f"wrote {out / 'measured_summary.json'}")
    return 0


def _run_bending(args) -> int:
    from tdem.loop import bending as b

    span = b.parse_length_m(args.span, "--span") if args.span else None
    if b.is_bending_table(args.bending):
        deflection = b.parse_length_m(args.deflection, "--deflection") if args.deflection else None
        specs = b.read_bending_table(args.bending, span_m=span, deflection_m=deflection)
    else:
        if span is None:
            raise DataError(f"{args.bending}: bending curves need the support distance: --span '75 mm'")
        diameter = b.parse_length_m(args.diameter, "--diameter") if args.diameter else None
        if args.second_moment:
            i2 = b.parse_area_moment_m4(args.second_moment, "--second-moment")
        elif diameter is not None:
            i2 = b.second_moment_circle_m4(diameter)
        else:
            raise DataError(f"{args.bending}: bending curves need --diameter '15 mm' or "
                            f"--second-moment '2714.59 mm^4'")
        fit_to_mm = b.parse_length_m(args.fit_to, "--fit-to") * 1e3
        specs = b.bending_from_curves([args.bending], span, i2, fit_to_mm, diameter)
    doc = b.summarise(specs, args.poisson)
    width = max(8, *(len(str(r["name"])) for r in doc["specimens"]))
    print(f"{'specimen':<{width}}  {'I mm^4':>9}  {'F N':>7}  {'delta mm':>8}  {'span mm':>7}  "
          f"{'E MPa':>7}  {'G MPa':>7}")
    for r in doc["specimens"]:
        print(f"{str(r['name']):<{width}}  {r['second_moment_mm4']:>9.2f}  {r['loading_force_N']:>7.2f}  "
              f"{r['deflection_mm']:>8.3g}  {r['span_mm']:>7.4g}  {r['elastic_modulus_Pa'] / 1e6:>7.2f}  "
              f"{r['shear_modulus_Pa'] / 1e6:>7.3f}")
    o = doc["overall"]
    sd = o["elastic_modulus_Pa"]["sd"]
    print(f"mean E = {o['elastic_modulus_Pa']['mean'] / 1e6:.2f}"
          f"{'' if sd is None else f' +- {sd / 1e6:.2f}'} MPa (n = {o['n']}); "
          f"G = E / (2 (1 + {args.poisson:g})) = {o['shear_modulus_Pa']:.4g} Pa")
    if args.out:
        from tdem.io import write_json
        out = Path(args.out)
        write_json(out / "bending_summary.json", {"source_file": args.bending, **doc})
        print(f"wrote {out / 'bending_summary.json'}")
    return 0


def _plot_curves(specimens, rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tdem.io import write_png

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for s, r in zip(specimens, rows):
        (line,) = ax.plot(s.displacement_mm, s.force_N, lw=1.0, label=s.name)
        if r["rupture_force_N"] is not None:
            ax.plot(r["rupture_displacement_mm"], r["rupture_force_N"], "o", ms=5,
                    color=line.get_color(), mfc="none")
    ax.set_xlabel("displacement (mm)" + (", frame corrected" if specimens[0].frame_corrected else ""))
    ax.set_ylabel("force (N)")
    ax.set_title("measured curves (circles: rupture)")
    ax.grid(alpha=0.3)
    if len(specimens) <= 12:
        ax.legend(fontsize=7)
    write_png(fig, path)
    plt.close(fig)


# --------------------------------------------------------------------------- tdem loop

def _register_loop(subparsers) -> None:
    p = subparsers.add_parser(
        "loop",
        help="fit a scene to measured curves, trace the residual to candidate effects, add the winner",
        description=(
            "Close the loop with measured data: fit the scene's free parameters (--free) to the "
            "measured curves on the whole curve, find the residual, score every candidate effect "
            "(--list-effects) fitted together with the base parameters by AIC, a likelihood-ratio "
            "test and held-out specimens, and add the winner only if it is significant. Writes "
            "loop_report.json, report.md, curves_before/after.png, residual.png, fitted_scene.toml "
            "and, when an effect is added, improved_scene.toml. See docs/loop.md."),
    )
    p.add_argument("--scene", metavar="SCENE", help="base scene (TOML)")
    p.add_argument("--measured", nargs="+", metavar="FILE", help="measured curve files (tdem measured formats)")
    p.add_argument("--out", metavar="DIR", help="output folder")
    p.add_argument("--list-effects", action="store_true", help="print the effect catalogue and exit")
    p.add_argument("--config", metavar="FILE",
                   help="TOML file with a [loop] table (free, effects, levels, seeds, holdout, set, ...)")
    p.add_argument("--free", action="append", default=[], metavar="KEY=LO:HI",
                   help="a base parameter to fit, e.g. bond.normal_stiffness_per_area=3e7:7e7 (repeatable)")
    p.add_argument("--effects", metavar="A,B,...", help="candidates to try (default: all)")
    p.add_argument("--levels", action="append", default=[], metavar="KEY=V1,V2",
                   help="surrogate design levels of an in-specimen scene key (repeatable)")
    p.add_argument("--seeds", metavar="S1,S2,...", help="packing seeds at the surrogate centre (default 1,2,3)")
    p.add_argument("--level-seeds", type=int, metavar="N",
                   help="run every surrogate design level with the first N seeds and average the paired "
                        "differences (default 2, or fewer when there are fewer --seeds)")
    p.add_argument("--holdout", type=int, metavar="N", help="hold out the last N specimens (default 1)")
    p.add_argument("--no-cross-validate", action="store_true",
                   help="judge candidates on the held-out specimens' chi2 instead of the leave-one-out "
                        "cross-validated chi2")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set_",
                   help="override applied to every simulation (like tdem run --set)")
    p.add_argument("--frame", metavar="FILE", help="frame-stiffness run subtracted from every curve")
    p.add_argument("--trigger", metavar="FORCE",
                   help="first-contact force for the measured and the simulated curves, e.g. '5 g' "
                        "(default: 2 %% of the mean measured peak force)")
    p.add_argument("--geometry", metavar="FILE",
                   help="measured specimen geometry: CSV/TSV with columns specimen, diameter (mm); "
                        "each curve is scaled to the model's diameter and diameter_scaling is not fitted")
    p.add_argument("--null-replicates", type=int, metavar="N",
                   help=f"parametric-bootstrap replicates of the null gate and the intervals "
                        f"(default {_default('null_replicates')})")
    p.add_argument("--workers", type=int, metavar="N",
                   help=f"parallel simulations (default {_default('workers')})")
    p.add_argument("--cache", metavar="DIR", help="simulation cache (default DIR/sim_cache)")
    p.add_argument("--verify-runs", type=int, metavar="N",
                   help=f"simulate the fitted models with N seeds to check the surrogate "
                        f"(default {_default('verify_runs')})")
    p.add_argument("--alpha", type=float, help="significance level before Bonferroni (default 0.05)")
    s = p.add_argument_group("summary statistics instead of curves (or a .toml/.json --measured file)")
    s.add_argument("--rupture-force", metavar="'MEAN +- SD N'")
    s.add_argument("--rupture-displacement", metavar="'MEAN +- SD mm'")
    s.add_argument("--n", type=int, metavar="N", help="number of specimens behind the statistics")
    p.set_defaults(func=run_loop_cli)


def _default(name: str):
    """LoopConfig's default for a setting: the only place the loop's defaults are set."""
    f = {f.name: f for f in dataclasses.fields(LoopConfig)}[name]
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _setting(cli_value, conf: dict, key: str, kind, where: str):
    """The command line's value, else the [loop] file's, else LoopConfig's default."""
    if cli_value is not None:
        return cli_value
    if key not in conf:
        return _default(key)
    value = conf[key]
    if kind is bool:
        ok, expected = isinstance(value, bool), "true or false"
    elif kind is int:
        ok, expected = isinstance(value, int) and not isinstance(value, bool), "an integer"
    else:
        ok, expected = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
    if not ok:
        raise DataError(f"{where}: [loop] {key} = {value!r}: expected {expected}")
    return kind(value)


_LOOP_KEYS = {"free", "effects", "levels", "seeds", "level_seeds", "cross_validate", "holdout", "set", "workers", "verify_runs", "alpha",
              "n_bins", "n_grid", "null_replicates", "trigger", "geometry"}
_CALIBRATION_KEYS = {"free"}


def _read_loop_config(path) -> dict:
    import tomllib

    try:
        doc = tomllib.loads(Path(path).read_text())
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.strerror or err})") from None
    except tomllib.TOMLDecodeError as err:
        raise DataError(f"{path}: not valid TOML ({err})") from None
    table = doc.get("loop")
    cal = doc.get("calibration")
    if cal is not None:
        # [calibration] free = ["KEY", ...] or {KEY = [lo, hi]}: the keys the loop frees by default
        if not isinstance(cal, dict) or set(cal) - _CALIBRATION_KEYS:
            raise DataError(f"{path}: [calibration] takes only 'free' (a list of scene keys or a "
                            f"table {{key = [lo, hi]}})")
        table = dict(table or {})
        table.setdefault("free", cal.get("free"))
    if not isinstance(table, dict):
        raise DataError(f"{path}: no [loop] table (keys: {', '.join(sorted(_LOOP_KEYS))})")
    bad = set(table) - _LOOP_KEYS
    if bad:
        raise DataError(f"{path}: unknown key(s) {', '.join(sorted(bad))} in [loop]; allowed: "
                        f"{', '.join(sorted(_LOOP_KEYS))}")
    return table


def run_loop_cli(args) -> int:
    from tdem.loop import catalogue as cat

    if args.list_effects:
        geo = cat.SceneGeometry(15.0, (0.0, 0.0, 7.5), 1, (0.0, 0.0, 15.02), 0.0)
        if args.scene:
            from tdem.scene import load_scene
            geo = cat.scene_geometry(load_scene(args.scene))
        print("tdem loop effect catalogue (chain-effect bounds scale with the measured rupture point; "
              "shown for rupture at 1 mm and 1 N)\n")
        print(cat.describe(cat.build_catalogue(geo, 1.0, 1.0)))
        return 0
    has_stats = args.rupture_force is not None or args.rupture_displacement is not None
    missing = [o for o, v in (("--scene", args.scene), ("--measured", args.measured or has_stats),
                              ("--out", args.out)) if not v]
    if missing:
        raise DataError(f"tdem loop needs {', '.join(missing)} (or --list-effects)")
    from tdem.loop import loop as lp
    from tdem.loop import measured as m
    from tdem.loop import report as rp

    conf = _read_loop_config(args.config) if args.config else {}
    where = args.config or "the command line"
    free = [lp.parse_free(t) for t in args.free]
    if not free and conf.get("free") is not None:
        if isinstance(conf["free"], list) and all(isinstance(k, str) for k in conf["free"]):
            free = lp.default_free(args.scene, conf["free"], list(conf.get("set", [])) + list(args.set_))
        elif isinstance(conf["free"], dict):
            for k, v in conf["free"].items():
                if not (isinstance(v, list) and len(v) in (2, 3)):
                    raise DataError(f"{where}: free.{k} must be [lo, hi] or [lo, mid, hi]")
                free.append(lp.parse_free(f"{k}={':'.join(repr(float(x)) for x in v)}"))
        else:
            raise DataError(f"{where}: free must be a list of scene keys or a table {{key = [lo, hi]}}")
    if not free:
        free = lp.default_free(args.scene, None, list(conf.get("set", [])) + list(args.set_))
        listed = bool(lp.scene_calibration_free(args.scene))
        print(("no --free given: fitting the scene's [calibration] free keys " if listed else
               "no --free given: fitting the default base parameters ")
              + ", ".join(f"{p.name} = {p.lower:.4g}:{p.upper:.4g}" for p in free)
              + " (scene units; --free KEY=LO:HI or a [calibration] table chooses others)")
    effects = args.effects.split(",") if args.effects else conf.get("effects")
    levels = {}
    for k, v in (conf.get("levels") or {}).items():
        levels[k] = tuple(float(x) for x in v)
    for t in args.levels:
        k, sep, vs = t.partition("=")
        try:
            levels[k.strip()] = tuple(float(x) for x in vs.split(","))
        except ValueError:
            raise DataError(f"--levels {t!r}: expected KEY=V1,V2 with numbers") from None
        if not sep:
            raise DataError(f"--levels {t!r}: expected KEY=V1,V2")
    seeds = list(conf.get("seeds", _default("seeds")))
    if args.seeds:
        try:
            seeds = [int(x) for x in args.seeds.split(",")]
        except ValueError:
            raise DataError(f"--seeds {args.seeds!r}: expected integers, e.g. 1,2,3") from None
    if len(seeds) < 2:
        raise DataError("--seeds: give at least two packing seeds (their spread is the model's scatter)")
    level_seeds = (args.level_seeds if args.level_seeds is not None
                   else _setting(None, conf, "level_seeds", int, where) if "level_seeds" in conf
                   else min(_default("level_seeds"), len(seeds)))
    if not 1 <= level_seeds <= len(seeds):
        raise DataError(f"--level-seeds {level_seeds}: must lie between 1 and the number of --seeds "
                        f"({len(seeds)})")
    files = list(args.measured or [])
    summary_files = [f for f in files if Path(f).suffix.lower() in (".toml", ".json")]
    if summary_files and (len(summary_files) != len(files) or len(files) > 1 or has_stats):
        raise DataError("give either measured curve files or one source of summary statistics "
                        "(one .toml/.json file or --rupture-force ...), not both")
    summary = None
    if summary_files:
        summary = m.read_summary(summary_files[0])
        if args.n is not None:
            summary = m.MeasuredSummary(summary.source, args.n, summary.quantities)
    elif has_stats:
        if files:
            raise DataError("give either measured curve files or --rupture-force ..., not both")
        summary = m.summary_from_options(args.rupture_force, args.rupture_displacement, None, None, args.n)
    out = Path(args.out)
    # each setting: the command line, else the [loop] file, else LoopConfig's default (the one
    # set of defaults, shared with the Python API)
    cfg = lp.LoopConfig(
        scene_path=args.scene, free=free, candidates=effects, levels=levels, seeds=tuple(seeds),
        level_seeds=level_seeds,
        cross_validate=not args.no_cross_validate and _setting(None, conf, "cross_validate", bool, where),
        holdout=_setting(args.holdout, conf, "holdout", int, where),
        alpha=_setting(args.alpha, conf, "alpha", float, where),
        workers=_setting(args.workers, conf, "workers", int, where),
        cache_dir=str(args.cache or lp.default_cache_dir(out)),
        base_overrides=tuple(list(conf.get("set", [])) + list(args.set_)),
        verify_runs=_setting(args.verify_runs, conf, "verify_runs", int, where),
        n_bins=_setting(None, conf, "n_bins", int, where), n_grid=_setting(None, conf, "n_grid", int, where),
        null_replicates=_setting(args.null_replicates, conf, "null_replicates", int, where))
    if cfg.workers < 1:
        raise DataError(f"{where}: workers = {cfg.workers}: give at least 1 (parallel simulations)")
    if cfg.verify_runs < 0:
        raise DataError(f"{where}: verify_runs = {cfg.verify_runs}: give 0 (no simulated check) or more")
    if cfg.null_replicates < 20:
        raise DataError(f"--null-replicates {cfg.null_replicates}: give at least 20 (the gate is the "
                        f"95 % point of their distribution)")
    if summary is not None:
        rep = lp.run_summary_loop(cfg, summary)
        rep = rp.write_summary_outputs(rep, cfg, out)
        named = rep["effect"] or "none"
        print(f"effect added: {named}; candidates that explain the statistics: "
              f"{', '.join(rep['explaining_candidates']) or 'none'}")
        print(f"wrote {', '.join(str(out / f) for f in rep['files'])}")
        return 0
    trigger = parse_trigger(args.trigger or conf.get("trigger"))
    if trigger is None:
        # one trigger for every curve: 2 % of the mean peak of the records as read
        first = m.read_measured(files, frame=args.frame)
        from tdem.measure.curve import TRIGGER_FRACTION, bin_curve
        trigger = TRIGGER_FRACTION * sum(float(bin_curve(s.displacement_mm, s.force_N)[1].max())
                                         for s in first) / len(first)
    specimens = m.read_measured(files, frame=args.frame, trigger_N=trigger)
    geometry_file = args.geometry or conf.get("geometry")
    if geometry_file:
        specimens = m.apply_geometry(specimens, m.read_geometry(geometry_file))
    cfg.trigger_N = trigger
    res = lp.run_loop(cfg, specimens)
    rep = rp.write_outputs(res, cfg, out)
    print(f"effect added: {rep['effect'] or 'none (' + (rep.get('withheld') or 'no candidate beats the null') + ')'}")
    for k, p in rep["parameters"].items():
        b = p.get("bootstrap") or {}
        iv = b.get("interval")
        print(f"  {k} = {p['value']:.4g} {p['unit']}"
              + (f", 95 % interval {iv[0]:.4g} - {iv[1]:.4g} {p['unit']}" if iv else ""))
    if rep.get("leftover"):
        print(f"residual: {rep['leftover']['verdict']} (p = {rep['leftover']['null_p_value']:.3g})")
    print(f"wrote {', '.join(str(out / f) for f in rep['files'])}")
    return 0
