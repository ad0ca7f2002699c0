"""How many specimens the mini scene's two unresolved planted cases need (docs/loop.md).

Usage (from the repository root; simulations are cached in DIR, about 20 s each on one core):

    python docs/loop_cases/specimen_count.py DIR pair [--counts 5,10,12,15,20] [--rng 5,6,7] [--centre C]
    python docs/loop_cases/specimen_count.py DIR cortex [--n 20]

``pair``: frame compliance 0.3 mm/N plus a 1.2 mm seating toe planted on n + 1 fresh packings
(seeds from 31; n fit, one held out), tests/test_loop.py's loop otherwise (2 level seeds, 60
replicates), with min(2 n, 24) centre seeds; for each n, seed set and rng draw of the diameters
and noise, what the loop names and the second effect's size.

``cortex``: a 3x stiffer cortex on n + 1 fresh packings, measured diameters given, against mean
curves simulated directly (12 packings each, no surrogate) at the truth and at stiffer bases
with the cortex unchanged: the chi2 on the loop's 12 bins, with the loop's pooled scatter.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import test_loop as t  # noqa: E402
from tdem.loop import loop as lp  # noqa: E402
from tdem.loop.curves import contact_zeroed  # noqa: E402
from tdem.loop.fit import Objective  # noqa: E402
from tdem.loop.simcache import SimCache  # noqa: E402
from tdem.loop.surrogate import curve_on_grid  # noqa: E402

FIRST_SEED = 31          # fresh packings: the tests use 1-6 (centre) and 11-16 (specimens)
CENTRE_CAP = 24
KN, CORTEX = "bond.normal_stiffness_per_area", "bond.cortex_stiffness_factor"


def _sets(seeds, extra=()):
    return [[t.STOP, f"simulation.seed={s}", *extra] for s in seeds]


def _specimens(cache, seeds, rng, rig=None, extra=(), give_diameter=False):
    return t.specimens_from(cache.simulate(t.SCENE, _sets(seeds, extra)), "s", rig, rng,
                            give_diameter=give_diameter)


def pair(cache, counts, rngs, centre_seeds=None):
    rig = {"toe_mm": t.PLANTED_TOE_MM, "frame_mm_per_N": 0.3}
    print("| fit specimens | centre seeds | packings | rng | named | second effect, mm/N (sd) | its gain / threshold |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for n in counts:
        centre = centre_seeds or min(2 * n, CENTRE_CAP)
        cfg = t._config(t.Draw(str(cache.folder)), seeds=tuple(range(1, centre + 1)))
        for first in (FIRST_SEED, FIRST_SEED + 10):
            seeds = range(first, first + n + 1)
            if seeds[-1] > FIRST_SEED + 20:
                continue
            cache.simulate(t.SCENE, lp.design_runs(cfg) + _sets(seeds))
            for rng in rngs:
                rep = lp.run_loop(cfg, _specimens(cache, seeds, rng, rig), log=lambda *a: None).report
                second, left = rep["second_effect"] or {}, rep["leftover"]
                size = "-"
                if second:
                    p = second["parameters"]["compliance_mm_per_N"]
                    size = f"{p['value']:.3f} ({p['sd']:.3f})"
                gain = (f"{left['best_second_gain']:.1f} / {left['second_threshold']:.1f}"
                        if "second_threshold" in left else left["verdict"])
                print(f"| {n} | {centre} | {seeds[0]}-{seeds[-1]} | {rng} | {rep['effect']} | "
                      f"{second.get('name', 'none')} {size} | {gain} |", flush=True)


def cortex(cache, n):
    seeds = range(FIRST_SEED, FIRST_SEED + n + 1)
    cfg = t._config(t.Draw(str(cache.folder)), free=f"{KN}=4.0e7:8.0e7", seeds=(1,))
    specs = _specimens(cache, seeds, 5, extra=(f"{CORTEX}=3",), give_diameter=True)
    stop_mm, geo, drop = lp.loop_scene(cfg.scene_path, cfg.base_overrides)
    meas = lp.prepare_measured(cfg, specs, stop_mm, geo, drop, lambda *a: None)
    grid, trigger = meas.data.grid_mm, meas.trigger_N
    points = [(4.61e7, 3.0), (4.61e7, 1.0), (6.4e7, 1.0), (7.0e7, 1.0), (7.5e7, 1.0), (8.0e7, 1.0), (8.5e7, 1.0),
              (6.4e7, 1.48)]
    model_seeds = range(1, 13)
    print(f"| base {KN} (N/m^3) | cortex factor | chi2 on {cfg.n_bins} bins ({len(model_seeds)} packings "
          f"against {len(meas.fit_idx)} specimens) | residual signs by bin |")
    print("| --- | --- | --- | --- |")
    for kn, factor in points:
        extra = ([f"{KN}={kn:g}"] if kn != 4.61e7 else []) + ([f"{CORTEX}={factor:g}"] if factor != 1.0 else [])
        runs = cache.simulate(t.SCENE, _sets(model_seeds, extra))
        zeroed = np.array([curve_on_grid(*contact_zeroed(grid, curve_on_grid(r.displacement_mm, r.force_N, grid),
                                                         trigger), grid) for r in runs])
        # the loop's own score: its objective with these packings in the centre seeds' place (the
        # pooled, smoothed, floored scatter of tdem.loop.fit), and their mean curve as the model
        obj = Objective(meas.data, meas.fit_idx, meas.hold_idx, None, cfg.n_bins, zeroed)
        r = obj.residual(zeroed.mean(0))
        print(f"| {kn:.3g} | {factor:g} | {float((r ** 2).sum()):.1f} | {''.join('+' if v > 0 else '-' for v in r)} |",
              flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("case", choices=["pair", "cortex"])
    ap.add_argument("--counts", default="5,10,12,15,20")
    ap.add_argument("--rng", default="5,6,7")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--centre", type=int, default=None, help="centre seeds (default min(2 n, 24))")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    cache = SimCache(a.cache, workers=a.workers)
    if a.case == "pair":
        pair(cache, [int(v) for v in a.counts.split(",")], [int(v) for v in a.rng.split(",")], a.centre)
    else:
        cortex(cache, a.n)


if __name__ == "__main__":
    main()
