"""The ``tdem measured`` sub-command: measured curves, summary statistics, bending tests.

``tdem measured FILES...`` reads test-machine exports (see
:mod:`tdem.measure.measured`), reports peak force, rupture force and
displacement and initial stiffness per specimen with their mean and sd, and
with ``--out DIR`` writes ``DIR/measured_summary.json`` and
``DIR/measured_curves.png``. ``.toml``/``.json`` files, or the
``--rupture-force``-style options, give summary statistics instead of
curves. ``tdem measured --bending FILE`` computes E and G from three-point
bending tests (:mod:`tdem.measure.bending`).
"""
from __future__ import annotations

from pathlib import Path
from typing import List

from tdem.errors import DataError
from tdem.measure.curve import BIN_COUNT, RUPTURE_DROP_FRACTION, TRIGGER_FRACTION


def register(subparsers) -> None:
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
                        f"(default: {100 * TRIGGER_FRACTION:g} %% of each specimen's peak force)")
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
    from tdem.measure import measured as m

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
    from tdem.measure import measured as m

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
           "trigger": args.trigger or f"{100 * TRIGGER_FRACTION:g} % of each specimen's peak force",
           "rupture_rule": f"on the curve binned over {BIN_COUNT} equal displacement bins of its travel",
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
    from tdem.measure import bending as b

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
