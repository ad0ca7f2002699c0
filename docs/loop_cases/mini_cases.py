"""The planted cases of tests/test_loop.py on the mini scene, as a table for docs/loop.md.

Usage (from the repository root; the 36 mini-scene simulations are cached in DIR):

    TDEM_LOOP_TEST_CACHE=DIR python -m pytest tests/test_loop.py     # simulate once
    python docs/loop_cases/mini_cases.py DIR [--replicates B] [--rng 5,6,7] [--only TEXT]

For each planted case and each rng draw of the diameters and noise: the effect the
loop names, the fitted size with its 95 % bootstrap interval, and the residual verdict.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import test_loop as t  # noqa: E402
from tdem.loop import effects as fx  # noqa: E402
from tdem.loop import loop as lp  # noqa: E402
from tdem.loop import report as rp  # noqa: E402

CASES = [
    ("nothing", "none", (), None, {}),
    (f"seating toe {t.PLANTED_TOE_MM:g} mm", "none", [(fx.SeatingToe(), {"d_toe_mm": t.PLANTED_TOE_MM})],
     ("seating_toe", "d_toe_mm", t.PLANTED_TOE_MM), {}),
    ("frame compliance 0.5 mm/N", "none", [(fx.FrameCompliance(), {"k_frame_N_per_mm": 2.0})],
     ("frame_compliance", "compliance_mm_per_N", 0.5), {}),
    ("cortex stiffness x 3, measured diameters given", "cortex_stiffness", (),
     ("cortex_stiffness", "bond.cortex_stiffness_factor", 3.0), {"give_diameter": True}),
    ("strength scatter 0.45", "strength_scatter", (), ("strength_scatter", "bond.strength_scatter", 0.45), {}),
    ("frame 0.3 mm/N + toe 0.3 mm", "none", [(fx.FrameCompliance(), {"k_frame_N_per_mm": 1 / 0.3}),
                                             (fx.SeatingToe(), {"d_toe_mm": 0.3})], None, {}),
    (f"frame 0.3 mm/N + toe {t.PLANTED_TOE_MM:g} mm", "none",
     [(fx.SeatingToe(), {"d_toe_mm": t.PLANTED_TOE_MM}), (fx.FrameCompliance(), {"k_frame_N_per_mm": 1 / 0.3})],
     None, {}),
    ("load-cell gain F (1 + 0.15 F / 1 N), not in the catalogue", "none", (), None, {"gain": 0.15}),
]


def _specimens(cache, planted, chain, rng, give_diameter=False, gain=None):
    specs = t._specimens(cache, planted=planted, chain=list(chain), rng_seed=rng, give_diameter=give_diameter)
    if gain is not None:   # a load cell that reads F (1 + gain F / 1 N)
        specs = [dataclasses.replace(sp, force_N=sp.force_N * (1 + gain * sp.force_N)) for sp in specs]
    return specs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--replicates", type=int, default=100)
    ap.add_argument("--rng", default="5")
    ap.add_argument("--only", default="", help="run only the cases whose label contains this text")
    a = ap.parse_args()
    print("| planted | rng | named | size, 95 % interval | covers | residual after |")
    print("| --- | --- | --- | --- | --- | --- |")
    t0 = time.perf_counter()
    for label, planted, chain, truth, extra in CASES:
        if a.only not in label:
            continue
        for r in [int(x) for x in a.rng.split(",")]:
            specs = _specimens(a.cache, planted, chain, r, **extra)
            cfg = t._config(a.cache, null_replicates=a.replicates, verify_runs=0)
            rep = lp.run_loop(cfg, specs, log=lambda *x: None).report
            size, cov = "-", "-"
            if rep["effect"]:
                size = "; ".join(f"{k} = {p['value']:.3g} ({rp.interval_text(p['bootstrap']['interval'])}) "
                                 f"{p['unit']}" for k, p in rep["parameters"].items())
                if truth and rep["effect"] == truth[0]:
                    cov = "yes" if rp.covers(rep["parameters"][truth[1]]["bootstrap"]["interval"], truth[2]) else "no"
            named = rep["effect"] or ("nothing (" + rep["withheld"] + ")" if rep.get("withheld") else "nothing")
            if rep.get("second_effect"):
                named += f" + {rep['second_effect']['name']}"
            print(f"| {label} | {r} | {named} | {size} | {cov} | {rep['leftover']['verdict']} "
                  f"(p = {rep['leftover']['null_p_value']:.2g}) |", flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
