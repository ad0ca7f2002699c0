"""Sub-commands `tdem doe run|analyze|optimize` and `tdem calibrate`."""
from __future__ import annotations

import argparse
from pathlib import Path

from tdem.errors import DataError


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def register(subparsers) -> None:
    doe = subparsers.add_parser("doe", help="design of experiments: sweep a study, analyse it, optimise")
    dsub = doe.add_subparsers(dest="doe_command", metavar="DOE_COMMAND")
    doe.set_defaults(func=lambda args: (doe.print_help(), 2)[1])

    r = dsub.add_parser("run", help="run every design point of a study file (resumable)")
    r.add_argument("study", help="study file (TOML), e.g. doe/pb_screening.toml")
    r.add_argument("--out", required=True, help="output folder: runs.sqlite, runs.csv, runs/<run_id>/")
    r.add_argument("--workers", type=_positive_int, default=1, help="local worker processes (default 1)")
    r.add_argument("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT (shared file system)")
    r.add_argument("--batch", type=_positive_int, default=None, metavar="B",
                   help="advance B design points together in one set of fields (a batched ensemble per "
                        "worker job; same results as separate runs); default: one run per job")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_run)

    a = dsub.add_parser("analyze", help="ANOVA and model of a sweep folder or CSV table")
    a.add_argument("source", help="sweep folder (from 'tdem doe run') or CSV with coded factor columns")
    a.add_argument("--design", choices=("pb", "ccd", "path"), default=None,
                   help="pb: screening with curvature; ccd: quadratic response surface; path: steepest-ascent path "
                        "(default: from the study, else from the levels)")
    a.add_argument("--response", default=None, help="response column (default: the study's first)")
    a.add_argument("--out", default=None, help="report folder (default: beside the data)")
    a.add_argument("--target", type=float, default=None, help="target response (path analysis), in its unit")
    a.add_argument("--coding", default=None, help="CSV factor,unit,minus1,center,plus1 giving actual units of a plain table")
    a.add_argument("--alpha", type=float, default=0.05, help="significance level (default 0.05)")
    a.add_argument("--no-elimination", action="store_true", help="keep the full quadratic (no backward elimination)")
    a.set_defaults(func=_cmd_analyze)

    o = dsub.add_parser("optimize", help="factor settings that hit a target response (desirability)")
    o.add_argument("source", help="sweep folder of a CCD, an analysis folder or a model.json")
    o.add_argument("--target", type=float, required=True, help="target response, in its unit (e.g. 62.92 for N)")
    o.add_argument("--model", choices=("reduced", "full", "truncated"), default="reduced",
                   help="reduced: after backward elimination; full: full quadratic; truncated: full-model terms "
                        "with p < alpha, not refitted (the seed paper's eq. 9)")
    o.add_argument("--at", default=None, help="also evaluate the model here: CODE=VALUE,... in actual units")
    o.add_argument("--validate", type=int, default=0, metavar="N", help="run N packing seeds at the best solution")
    o.add_argument("--solutions", type=_positive_int, default=10, help="distinct solutions to list")
    o.add_argument("--out", default=None, help="report folder (default: <source>/optimize)")
    o.add_argument("--workers", type=_positive_int, default=1)
    o.add_argument("--scheduler", default=None)
    o.add_argument("--no-progress", action="store_true")
    o.set_defaults(func=_cmd_optimize)

    c = subparsers.add_parser("calibrate", help="screening -> path -> CCD -> optimum -> validation, one report")
    c.add_argument("studies", nargs="+", help="folder holding the three study files, or the three files")
    c.add_argument("--target", action="append", required=True, metavar="TARGET",
                   help="measured target: a number for the studies' first response (e.g. 62.92), or "
                        "RESPONSE=MEAN+-SD (e.g. rupture_force_N=62.92+-8.70); repeat for a second response "
                        "(e.g. rupture_displacement_mm=3.63+-0.73). The first drives the path")
    c.add_argument("--out", required=True, help="output folder")
    c.add_argument("--validate", type=int, default=5, metavar="N",
                   help="validation packing seeds at the optimum (default 5; 0: none)")
    c.add_argument("--tolerance", type=float, default=2.0, metavar="PCT",
                   help="the verdict's allowed distance of the first target's validated mean, in %% (default 2)")
    c.add_argument("--workers", type=_positive_int, default=1)
    c.add_argument("--scheduler", default=None)
    c.add_argument("--batch", type=_positive_int, default=None, metavar="B",
                   help="design points per batched ensemble (see tdem doe run --batch)")
    c.add_argument("--alpha", type=float, default=0.05)
    c.add_argument("--no-correction", action="store_true",
                   help="do not re-optimise with the offset the validation measured when it misses a target")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(func=_cmd_calibrate)


def _cmd_run(args) -> int:
    from tdem.doe.sweep import run_study
    res = run_study(args.study, args.out, workers=args.workers, scheduler=args.scheduler,
                    progress=not args.no_progress, batch=args.batch)
    print(f"{res.n_runs} runs: {res.n_skipped} already finished, {res.n_ok} finished now, {res.n_failed} failed; "
          f"results in {res.store_path} and {res.csv_path}")
    for rid, err in res.failed.items():
        print(f"  {rid}: {err}")
    return 0 if res.n_failed == 0 else 1


def _cmd_analyze(args) -> int:
    from tdem.doe.report import analyze
    if not 0 < args.alpha < 1:
        raise DataError(f"--alpha must be between 0 and 1, got {args.alpha}")
    out = analyze(args.source, design=args.design, response=args.response, out_dir=args.out, target=args.target,
                  coding=args.coding, alpha=args.alpha, eliminate=not args.no_elimination)
    print(f"{out.design} analysis written to {out.out_dir} (report.md, anova.csv, model.json, plots)"
          if out.design != "path" else f"path analysis written to {out.out_dir}")
    return 0


def _cmd_optimize(args) -> int:
    from tdem.doe import optimize as opt
    model = opt.load_model(args.source, args.model)
    sols = opt.optimize_target(model, args.target, n_solutions=args.solutions)
    at = opt.parse_at(args.at, model) if args.at else None
    src = Path(args.source)
    out = Path(args.out) if args.out else (src.parent if src.is_file() else src) / "optimize"
    val = None
    if args.validate:
        if args.validate < 2:
            raise DataError("--validate needs at least 2 seeds for a standard deviation")
        val = opt.validate(model, sols[0].actual, args.validate, out / "validation", args.target,
                           workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress)
    path = opt.write_optimize_report(out, model, args.target, sols, at, val)
    print(path.read_text())
    return 0


def _cmd_calibrate(args) -> int:
    from tdem.doe.calibrate import calibrate
    if args.validate == 1 or args.validate < 0:
        raise DataError(f"--validate {args.validate}: give 0 (no validation) or at least 2 seeds for an sd")
    if not args.tolerance > 0:
        raise DataError(f"--tolerance must be > 0 %, got {args.tolerance}")
    res = calibrate(args.studies, args.target, args.out, workers=args.workers, scheduler=args.scheduler,
                    progress=not args.no_progress, validate=args.validate, alpha=args.alpha, batch=args.batch,
                    tolerance_pct=args.tolerance, correct=not args.no_correction)
    print(res["verdict"])
    print(f"calibration report: {res['report']}")
    return 0
