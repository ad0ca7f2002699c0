"""The ``tdem loop`` sub-command: the model-vs-data loop.

``tdem loop --scene SCENE --measured FILES... --out DIR`` fits the scene's
declared free parameters to measured curves, traces the residual to the
effect catalogue and adds the winning effect (:mod:`tdem.loop.loop`,
docs/loop.md); ``tdem loop --list-effects`` prints the catalogue. The
measured files are read as ``tdem measured`` reads them (:mod:`tdem.measure.cli`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from tdem.errors import DataError
from tdem.loop.config import LOOP_FILE_KEYS, MIN_CENTRE_SEEDS, LoopConfig
from tdem.measure.cli import parse_trigger
from tdem.measure.curve import TRIGGER_FRACTION, bin_curve


def register(subparsers) -> None:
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
    p.add_argument("--seeds", metavar="S1,S2,...", help="packing seeds at the surrogate centre (default 1..N, N twice the fit specimens, at least 3)")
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
                        f"(default: {100 * TRIGGER_FRACTION:g} %% of the mean measured peak force)")
    p.add_argument("--geometry", metavar="FILE",
                   help="measured specimen geometry: CSV/TSV with columns specimen, diameter (mm); "
                        "each curve is scaled to the model's diameter and diameter_scaling is not fitted")
    p.add_argument("--null-replicates", type=int, metavar="N",
                   help=f"bootstrap replicates of the null gate and the intervals "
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


_LOOP_KEYS = set(LOOP_FILE_KEYS)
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
    if args.list_effects:
        return _list_effects(args.scene)
    has_stats = args.rupture_force is not None or args.rupture_displacement is not None
    missing = [o for o, v in (("--scene", args.scene), ("--measured", args.measured or has_stats),
                              ("--out", args.out)) if not v]
    if missing:
        raise DataError(f"tdem loop needs {', '.join(missing)} (or --list-effects)")
    from tdem.loop import loop as lp

    conf = _read_loop_config(args.config) if args.config else {}
    where = args.config or "the command line"
    free = _free_params(args, conf, where)
    levels = _levels(args, conf)
    seeds, level_seeds = _seeds(args, conf, where)
    summary = _summary_source(args, has_stats)
    out = Path(args.out)
    # each setting: the command line, else the [loop] file, else LoopConfig's default (the one
    # set of defaults, shared with the Python API)
    cfg = lp.LoopConfig(
        scene_path=args.scene, free=free,
        candidates=args.effects.split(",") if args.effects else conf.get("effects"),
        levels=levels, seeds=seeds, level_seeds=level_seeds,
        cross_validate=not args.no_cross_validate and _setting(None, conf, "cross_validate", bool, where),
        holdout=_setting(args.holdout, conf, "holdout", int, where),
        alpha=_setting(args.alpha, conf, "alpha", float, where),
        workers=_setting(args.workers, conf, "workers", int, where),
        cache_dir=str(args.cache or lp.default_cache_dir(out)),
        base_overrides=_base_overrides(args, conf),
        verify_runs=_setting(args.verify_runs, conf, "verify_runs", int, where),
        n_bins=_setting(None, conf, "n_bins", int, where), n_grid=_setting(None, conf, "n_grid", int, where),
        null_replicates=_setting(args.null_replicates, conf, "null_replicates", int, where))
    _check_counts(cfg, where)
    if summary is not None:
        return _run_summary_loop(cfg, summary, out)
    return _run_curve_loop(args, conf, cfg, out)


def _list_effects(scene_path) -> int:
    from tdem.loop import catalogue as cat

    geo = cat.SceneGeometry(15.0, (0.0, 0.0, 7.5), 1, (0.0, 0.0, 15.02), 0.0)
    if scene_path:
        from tdem.scene import load_scene
        geo = cat.scene_geometry(load_scene(scene_path))
    print("tdem loop effect catalogue (chain-effect bounds scale with the measured rupture point; "
          "shown for rupture at 1 mm and 1 N)\n")
    print(cat.describe(cat.build_catalogue(geo, 1.0, 1.0)))
    return 0


def _base_overrides(args, conf: dict) -> tuple:
    """Overrides of every simulation: the [loop] file's ``set``, then the command line's."""
    return tuple(list(conf.get("set", [])) + list(args.set_))


def _free_params(args, conf: dict, where: str) -> list:
    """The base parameters: --free, else the [loop] file's ``free``, else the scene's defaults."""
    from tdem.loop import loop as lp

    free = [lp.parse_free(t) for t in args.free]
    if not free and conf.get("free") is not None:
        if isinstance(conf["free"], list) and all(isinstance(k, str) for k in conf["free"]):
            free = lp.default_free(args.scene, conf["free"], _base_overrides(args, conf))
        elif isinstance(conf["free"], dict):
            for k, v in conf["free"].items():
                if not (isinstance(v, list) and len(v) in (2, 3)):
                    raise DataError(f"{where}: free.{k} must be [lo, hi] or [lo, mid, hi]")
                free.append(lp.parse_free(f"{k}={':'.join(repr(float(x)) for x in v)}"))
        else:
            raise DataError(f"{where}: free must be a list of scene keys or a table {{key = [lo, hi]}}")
    if not free:
        free = lp.default_free(args.scene, None, _base_overrides(args, conf))
        listed = bool(lp.scene_calibration_free(args.scene))
        print(("no --free given: fitting the scene's [calibration] free keys " if listed else
               "no --free given: fitting the default base parameters ")
              + ", ".join(f"{p.name} = {p.lower:.4g}:{p.upper:.4g}" for p in free)
              + " (scene units; --free KEY=LO:HI or a [calibration] table chooses others)")
    return free


def _levels(args, conf: dict) -> dict:
    """Surrogate design levels: the [loop] file's, then --levels KEY=V1,V2 over them."""
    levels = {k: tuple(float(x) for x in v) for k, v in (conf.get("levels") or {}).items()}
    for t in args.levels:
        k, sep, vs = t.partition("=")
        try:
            levels[k.strip()] = tuple(float(x) for x in vs.split(","))
        except ValueError:
            raise DataError(f"--levels {t!r}: expected KEY=V1,V2 with numbers") from None
        if not sep:
            raise DataError(f"--levels {t!r}: expected KEY=V1,V2")
    from tdem.scene.keys import numeric_key_problem

    for k in levels:
        problem = numeric_key_problem(k)
        if problem:
            raise DataError(f"loop levels {k!r}: {problem}")
    return levels


def _seeds(args, conf: dict, where: str):
    """The packing seeds at the surrogate centre and how many of them run at each level."""
    seeds = conf.get("seeds", _default("seeds"))
    if args.seeds:
        try:
            seeds = [int(x) for x in args.seeds.split(",")]
        except ValueError:
            raise DataError(f"--seeds {args.seeds!r}: expected integers, e.g. 1,2,3") from None
    if seeds is not None and len(seeds) < 2:
        raise DataError("--seeds: give at least two packing seeds (their spread is the model's scatter)")
    # without seeds the loop takes twice the fit specimens (at least MIN_CENTRE_SEEDS)
    n_seeds = len(seeds) if seeds is not None else MIN_CENTRE_SEEDS
    level_seeds = (args.level_seeds if args.level_seeds is not None
                   else _setting(None, conf, "level_seeds", int, where) if "level_seeds" in conf
                   else min(_default("level_seeds"), n_seeds))
    if not 1 <= level_seeds <= n_seeds:
        raise DataError(f"--level-seeds {level_seeds}: must lie between 1 and the number of --seeds "
                        f"({n_seeds}{'' if seeds is not None else ', the fewest the default gives'})")
    return (tuple(seeds) if seeds is not None else None), level_seeds


def _summary_source(args, has_stats: bool):
    """Summary statistics to fit instead of curves (a .toml/.json file or the options), or None."""
    from tdem.measure import measured as m

    files = list(args.measured or [])
    summary_files = [f for f in files if Path(f).suffix.lower() in (".toml", ".json")]
    if summary_files and (len(summary_files) != len(files) or len(files) > 1 or has_stats):
        raise DataError("give either measured curve files or one source of summary statistics "
                        "(one .toml/.json file or --rupture-force ...), not both")
    if summary_files:
        summary = m.read_summary(summary_files[0])
        if args.n is not None:
            summary = m.MeasuredSummary(summary.source, args.n, summary.quantities)
        return summary
    if has_stats:
        if files:
            raise DataError("give either measured curve files or --rupture-force ..., not both")
        return m.summary_from_options(args.rupture_force, args.rupture_displacement, None, None, args.n)
    return None


def _check_counts(cfg: LoopConfig, where: str) -> None:
    if cfg.workers < 1:
        raise DataError(f"{where}: workers = {cfg.workers}: give at least 1 (parallel simulations)")
    if cfg.verify_runs < 0:
        raise DataError(f"{where}: verify_runs = {cfg.verify_runs}: give 0 (no simulated check) or more")
    if cfg.null_replicates < 20:
        raise DataError(f"--null-replicates {cfg.null_replicates}: give at least 20 (the gate is the "
                        f"95 % point of their distribution)")


def _run_summary_loop(cfg: LoopConfig, summary, out: Path) -> int:
    from tdem.loop import loop as lp
    from tdem.loop import report as rp

    rep = rp.write_summary_outputs(lp.run_summary_loop(cfg, summary), cfg, out)
    named = rep["effect"] or "none"
    print(f"effect added: {named}; candidates that explain the statistics: "
          f"{', '.join(rep['explaining_candidates']) or 'none'}")
    print(f"wrote {', '.join(str(out / f) for f in rep['files'])}")
    return 0


def _read_specimens(args, conf: dict):
    """The measured curves, from first contact at one trigger force for all, and that force."""
    from tdem.measure import measured as m

    files = list(args.measured or [])
    trigger = parse_trigger(args.trigger or conf.get("trigger"))
    if trigger is None:
        # one trigger for every curve: TRIGGER_FRACTION of the mean peak of the records as read
        first = m.read_measured(files, frame=args.frame)
        trigger = TRIGGER_FRACTION * sum(float(bin_curve(s.displacement_mm, s.force_N)[1].max())
                                         for s in first) / len(first)
    specimens = m.read_measured(files, frame=args.frame, trigger_N=trigger)
    geometry_file = args.geometry or conf.get("geometry")
    if geometry_file:
        specimens = m.apply_geometry(specimens, m.read_geometry(geometry_file))
    return specimens, trigger


def _run_curve_loop(args, conf: dict, cfg: LoopConfig, out: Path) -> int:
    from tdem.loop import loop as lp
    from tdem.loop import report as rp

    specimens, cfg.trigger_N = _read_specimens(args, conf)
    rep = rp.write_outputs(lp.run_loop(cfg, specimens), cfg, out)
    print(f"effect added: {rep['effect'] or 'none (' + (rep.get('withheld') or 'no candidate beats the null') + ')'}")
    for k, p in rep["parameters"].items():
        stated = p.get("interval") or {}
        iv = stated.get("range")
        print(f"  {k} = {p['value']:.4g} {p['unit']}"
              + (f", interval {rp.interval_text(iv)} {p['unit']} ({rp.interval_source(stated)})" if iv else "")
              + (f" (at the {p['at_bound']} bound of its range)" if p.get("at_bound")
                 and iv and None in iv else ""))
    if rep.get("effect_look_alikes"):
        print(f"  the same signature can come from {rep['effect_look_alikes']}")
    if rep.get("leftover"):
        print(f"residual: {rep['leftover']['verdict']} (p = {rep['leftover']['null_p_value']:.3g})")
    print(f"wrote {', '.join(str(out / f) for f in rep['files'])}")
    return 0
