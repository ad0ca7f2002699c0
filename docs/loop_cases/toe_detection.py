"""Detection limit of the seating toe on the specimens of tests/test_loop.py, as a table for docs/loop.md.

Usage (from the repository root; the mini-scene simulations are cached in DIR):

    TDEM_LOOP_TEST_CACHE=DIR python -m pytest tests/test_loop.py     # simulate once
    python docs/loop_cases/toe_detection.py DIR [--toes 0.6,0.8,1.0,1.2] [--rng 5] [--mode test,cli] [--centre-seeds 1,2,3,4,5,6]

For each planted toe size: the toe's gain against the null gate's threshold and its null p-value,
what the loop names, the fitted size with its 95 % bootstrap interval, and whether the other
assertions of the test pass. Mode "test" is test_planted_seating_toe's loop (tests' config, all
seven candidates); mode "cli" is test_cli_writes_report_plots_and_a_loadable_scene's (`tdem loop`
with three candidates).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import planted as planted_rig  # noqa: E402
import test_loop as t  # noqa: E402
from tdem.loop import loop as lp  # noqa: E402
from tdem.loop import report as rp  # noqa: E402


def _quiet(*a):
    pass


def _row(rep, d):
    toe = next(c for c in rep["candidates"] if c["name"] == "seating_toe")
    row = {"effect": rep["effect"], "gain": toe["delta_chi2"],
           "threshold": rep["null_gate"]["threshold_delta_chi2"], "p": toe["null_p_value"],
           "size": "-", "covers": "-", "within_20": "-", "error_cut": "-"}
    if rep["effect"] == "seating_toe":
        p = rep["parameters"]["d_toe_mm"]
        iv = p["bootstrap"]["interval"]
        row.update(size=f"{p['value']:.3g} ({rp.interval_text(iv)})", covers=rp.covers(iv, d),
                   within_20=abs(p["value"] - d) <= 0.2 * d)
        b, a = rep["error_before"]["fit"], rep["error_after"]["fit"]
        row["error_cut"] = bool(a["curve_nrmse"] < b["curve_nrmse"] and toe["holdout_chi2"] < rep["base"]["holdout_chi2"]
                                and abs(a["rupture_force_error_N"]) <= abs(b["rupture_force_error_N"]) + 0.02)
    return row


def _cli_report(cache, rig, rng):
    from tdem.cli import main

    tmp = Path(tempfile.mkdtemp(prefix="toe_detection_"))
    files = [str(planted_rig.write_csv(tmp / f"toe{i}.csv", s))
             for i, s in enumerate(t._specimens(t.Draw(cache), rig=rig, rng_seed=rng))]
    argv = ["loop", "--scene", t.SCENE, "--measured", *files, "--out", str(tmp / "out"), "--set", t.STOP,
            "--free", "bond.normal_stiffness_per_area=4.0e7:5.2e7",
            "--effects", "seating_toe,frame_compliance,cortex_stiffness",
            "--levels", "bond.cortex_stiffness_factor=4", "--seeds", ",".join(map(str, t.CENTRE_SEEDS)),
            "--level-seeds", "2", "--cache", str(cache), "--verify-runs", "0", "--null-replicates", "60"]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(argv) == 0
    return json.loads((tmp / "out" / "loop_report.json").read_text())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--toes", default="0.6,0.8,1.0,1.2")
    ap.add_argument("--rng", default="5")
    ap.add_argument("--mode", default="test,cli")
    ap.add_argument("--centre-seeds", default=None,
                    help="centre packing seeds instead of the tests' (e.g. 1,2,3,4,5,6; simulated into the cache if missing)")
    a = ap.parse_args()
    if a.centre_seeds:
        t.CENTRE_SEEDS = tuple(int(x) for x in a.centre_seeds.split(","))
    print("| mode | rng | toe (mm) | gain / threshold | null p | named | size (95 % interval) | covers | within 20 % "
          "| error cut | trigger-zero check |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in [int(x) for x in a.rng.split(",")]:
        clean = None
        for d in [float(x) for x in a.toes.split(",")]:
            rig = {"toe_mm": d}
            for mode in a.mode.split(","):
                zero = "-"
                if mode == "test":
                    rep = lp.run_loop(t._config(t.Draw(a.cache)), t._specimens(t.Draw(a.cache), rig=rig, rng_seed=r), log=_quiet).report
                    if clean is None:
                        clean = lp.run_loop(t._config(t.Draw(a.cache)), t._specimens(t.Draw(a.cache), rng_seed=r), log=_quiet).report
                    fit = clean["specimens"]["fit"]
                    c = np.array([clean["contact_zero_mm"][nm] for nm in fit])
                    z = np.array([rep["contact_zero_mm"][nm] for nm in fit])
                    zero = bool(np.all(z - c >= np.sqrt(2 * d * c) - c - 0.02))
                else:
                    rep = _cli_report(a.cache, rig, r)
                w = _row(rep, d)
                print(f"| {mode} | {r} | {d:g} | {w['gain']:.1f} / {w['threshold']:.1f} | {w['p']:.3f} | "
                      f"{w['effect'] or 'nothing'} | {w['size']} | {w['covers']} | {w['within_20']} | {w['error_cut']} "
                      f"| {zero} |", flush=True)


if __name__ == "__main__":
    main()
