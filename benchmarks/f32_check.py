"""Does single precision give the same answer? Run one scene in f64 and in f32 and compare.

    python benchmarks/f32_check.py [--scene scenes/orss_mini.toml] [--set KEY=VALUE ...] [--out DIR] [--control]

Each precision runs in its own ``tdem run`` subprocess: Taichi can be
initialised only once per process, with one default float type. The f64 run
is the reference. Compared: rupture force (N) and displacement (mm), peak
force (N), initial stiffness (N/mm), broken bonds, the NRMSE of the f32
force-displacement curve against the f64 one on a common displacement grid,
the platen speed measured from the curve (mm/s; a check on the f32 wall
position update), and the throughput of each run (particle-steps/s).
``--control`` adds a second f64 run with the time step lengthened by one f32
epsilon, to show how much two f64 runs differ from a rounding-sized nudge.

Writes ``f64/`` and ``f32/`` run folders, ``f32_check.json`` and
``f32_check.png`` (both curves) into --out, and prints a table.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402  (benchmarks/common.py: machine description, packing cache)

sys.path.insert(0, str(common.REPO))  # the tdem of this tree, as in the subprocesses

import numpy as np  # noqa: E402

from tdem.measure.curve import initial_stiffness, nrmse, resample  # noqa: E402

GRID_POINTS = 400


def run_tdem(scene: str, overrides: list, precision: str, out: Path, reuse: bool = False) -> dict:
    """One `tdem run` in a fresh process, using the tdem beside this script."""
    if reuse and (out / "summary.json").exists():
        return json.loads((out / "summary.json").read_text())
    cmd = [sys.executable, "-m", "tdem", "run", scene, "--out", str(out), "--quiet",
           "--set", f"simulation.precision={precision}"]
    for item in overrides:
        cmd += ["--set", item]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(common.REPO), os.environ.get("PYTHONPATH")])))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=common.REPO, env=env, capture_output=True, text=True)
    process_s = time.perf_counter() - t0
    print(f"[{precision}] exit {proc.returncode} after {process_s:.1f} s: {proc.stdout.strip()}", flush=True)
    if proc.returncode not in (0, 3):  # 3: the run ended early but wrote partial outputs
        sys.stderr.write(proc.stderr)
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {"complete": False}
    summary["exit_status"] = proc.returncode
    summary["process_time_s"] = process_s
    summary["command"] = " ".join(cmd)
    return summary


def read_curve(out: Path):
    """(time_s, displacement_mm, force_N) of the rows after first contact."""
    path = out / "curve.csv"
    if not path.exists():
        return np.zeros((0, 3))
    with path.open() as fh:
        rows = [(float(r["time_s"]), float(r["displacement_mm"]), float(r["force_N"])) for r in csv.DictReader(fh)]
    arr = np.array(rows, float).reshape(-1, 3)
    return arr[arr[:, 1] > 0]


def platen_speed_mm_per_s(curve) -> float:
    """Least-squares slope of platen travel against time: the wall's actual speed."""
    if len(curve) < 2:
        return float("nan")
    return float(np.polyfit(curve[:, 0], curve[:, 1], 1)[0])


def curve_nrmse(c32, c64, grid):
    """NRMSE of the f32 curve against the f64 one on grid (mm); None where they do not overlap."""
    try:
        return nrmse(resample(c32[:, 1], c32[:, 2], grid), resample(c64[:, 1], c64[:, 2], grid))
    except ValueError:  # fewer than two common points, or a flat reference
        return None


def compare(s64: dict, s32: dict, c64, c32) -> dict:
    res = {}
    for key in ("rupture_force_N", "rupture_displacement_mm", "peak_force_N", "n_bonds_broken"):
        a, b = s64.get(key), s32.get(key)
        res[key] = {"f64": a, "f32": b,
                    "rel_diff": (b - a) / abs(a) if a not in (None, 0) and b is not None else None}
    k64 = initial_stiffness(c64[:, 1], c64[:, 2]) if len(c64) >= 2 else float("nan")
    k32 = initial_stiffness(c32[:, 1], c32[:, 2]) if len(c32) >= 2 else float("nan")
    res["initial_stiffness_N_per_mm"] = {"f64": k64, "f32": k32, "rel_diff": (k32 - k64) / abs(k64)}
    e64 = float(c64[:, 1].max()) if len(c64) else float("nan")
    e32 = float(c32[:, 1].max()) if len(c32) else float("nan")
    res["end_displacement_mm"] = {"f64": e64, "f32": e32, "rel_diff": (e32 - e64) / abs(e64)}
    v64, v32 = platen_speed_mm_per_s(c64), platen_speed_mm_per_s(c32)
    res["platen_speed_mm_per_s"] = {"f64": v64, "f32": v32, "rel_diff": (v32 - v64) / abs(v64)}
    res["curve_nrmse"] = res["curve_nrmse_to_rupture"] = None
    if len(c64) >= 2 and len(c32) >= 2:
        top = min(c64[:, 1].max(), c32[:, 1].max())
        grid = np.linspace(0.0, top, GRID_POINTS)
        res["curve_nrmse"] = curve_nrmse(c32, c64, grid)
        res["curve_grid_mm"] = [0.0, float(top)]
        rupture_mm = s64.get("rupture_displacement_mm")
        if rupture_mm:  # the elastic branch alone: bond failure cascades later amplify any perturbation
            res["curve_nrmse_to_rupture"] = curve_nrmse(c32, c64, grid[grid <= rupture_mm])
    for key in ("particle_steps_per_s", "wall_time_s", "steps", "dt_s", "neighbour_rebuilds", "complete"):
        res[key] = {"f64": s64.get(key), "f32": s32.get(key)}
    sp64, sp32 = s64.get("particle_steps_per_s"), s32.get("particle_steps_per_s")
    res["f32_speed_up"] = sp32 / sp64 if sp64 and sp32 else None
    return res


def print_table(res: dict) -> None:
    rows = [("rupture force (N)", "rupture_force_N", "{:.4f}"),
            ("rupture displacement (mm)", "rupture_displacement_mm", "{:.4f}"),
            ("peak force (N), own range", "peak_force_N", "{:.4f}"),
            ("end displacement (mm)", "end_displacement_mm", "{:.4f}"),
            ("initial stiffness (N/mm)", "initial_stiffness_N_per_mm", "{:.4f}"),
            ("broken bonds (count)", "n_bonds_broken", "{}"),
            ("platen speed from curve (mm/s)", "platen_speed_mm_per_s", "{:.4f}"),
            ("wall time (s)", "wall_time_s", "{:.1f}"),
            ("throughput (particle-steps/s)", "particle_steps_per_s", "{:.4g}"),
            ("run complete", "complete", "{}")]

    def fmt(f, v):
        return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f.format(v)

    print(f"\n{'quantity':34s} {'f64':>14s} {'f32':>14s} {'f32 vs f64':>11s}")
    for label, key, f in rows:
        d = res[key]
        rel = d.get("rel_diff")
        print(f"{label:34s} {fmt(f, d['f64']):>14s} {fmt(f, d['f32']):>14s} "
              f"{fmt('{:+.2%}', rel) if rel is not None else '':>11s}")
    nr = res["curve_nrmse"]
    print(f"{'curve NRMSE, whole (% of range)':34s} {'':>14s} {fmt('{:.3%}', nr):>14s}")
    print(f"{'curve NRMSE, up to rupture':34s} {'':>14s} {fmt('{:.3%}', res.get('curve_nrmse_to_rupture')):>14s}")


def plot(curves: dict, res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tdem.io import write_png

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    styles = {"f64": dict(color="tab:blue", lw=1.6, label="f64 (reference)"),
              "f32": dict(color="tab:orange", lw=1.0, ls="--", label="f32"),
              "f64_control": dict(color="tab:gray", lw=1.0, ls=":", label="f64, dt x (1 + f32 eps)")}
    for name, c in curves.items():
        if len(c):
            ax.plot(c[:, 1], c[:, 2], **styles[name])
    nr = res["curve_nrmse"]
    ax.set_title("f32 vs f64" + (f": curve NRMSE {nr:.2%}" if nr is not None else ""))
    ax.set_xlabel("platen displacement since first contact (mm)")
    ax.set_ylabel("force (N)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    write_png(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="scenes/orss_mini.toml", help="scene file (TOML)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="scene override passed to both runs (repeatable)")
    p.add_argument("--out", default="/tmp/f32_check", help="output folder (created)")
    p.add_argument("--control", action="store_true",
                   help="also run f64 with dt lengthened by one f32 epsilon: the chaos floor of the comparison")
    p.add_argument("--reuse", action="store_true", help="compare the runs already in --out instead of running")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = str(Path(args.scene).resolve())

    summaries = {prec: run_tdem(scene, args.overrides, prec, out / prec, args.reuse) for prec in ("f64", "f32")}
    curves = {prec: read_curve(out / prec) for prec in ("f64", "f32")}
    res = compare(summaries["f64"], summaries["f32"], curves["f64"], curves["f32"])
    print_table(res)
    if args.control and summaries["f64"].get("dt_s"):
        # how far apart two f64 runs drift from a perturbation of f32 rounding size: the time
        # step lengthened by one f32 epsilon. A difference this large is chaos, not f32.
        dt_s = summaries["f64"]["dt_s"] * (1.0 + float(np.finfo(np.float32).eps))
        summaries["f64_control"] = run_tdem(scene, args.overrides + [f'simulation.dt="{dt_s!r} s"'], "f64",
                                            out / "f64_control", args.reuse)
        curves["f64_control"] = read_curve(out / "f64_control")
        res["control"] = compare(summaries["f64"], summaries["f64_control"], curves["f64"], curves["f64_control"])
        print("\ncontrol: f64 with dt x (1 + 1.19e-7), in the f32 column")
        print_table(res["control"])
    report = {"what": "f32 vs f64 accuracy check", "date_utc": common.now_utc(), "command": common.command_line(),
              "scene": scene, "overrides": args.overrides, "machine": common.machine(), "comparison": res,
              "runs": summaries}
    common.write_json(out / "f32_check.json", report)
    if len(curves["f64"]) and len(curves["f32"]):
        plot(curves, res, out / "f32_check.png")
    print(f"\nwrote {out / 'f32_check.json'} and {out / 'f32_check.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
