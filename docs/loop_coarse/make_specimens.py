"""Synthetic 'measured' specimens for the coarse-scene loop demos in docs/loop.md.

Five coarse-scene compressions with packing seeds 3-7 (the loop's own design
runs use seeds 1 and 2), each scaled to a diameter drawn from N(15 mm, 0.3 mm)
and given 0.06 N of white load-cell noise (1 % of the ~6 N peak), in two sets
with one planted effect each that the loop is not told about:

  toe/     a 0.4 mm seating toe (measuring chain: the plain runs, mapped)
  cortex/  cortex bonds 2.5 x stiffer than the pith (inside the specimen:
           separate runs with bond.cortex_stiffness_factor = 2.5)

    python docs/loop_coarse/make_specimens.py OUT_DIR [--cache DIR] [--workers N]

The runs are cached (same cache format as `tdem loop --cache`), so passing the
loop's cache folder lets a rerun skip them.
"""
import argparse
from pathlib import Path

import numpy as np

from tdem.loop import effects as fx
from tdem.loop import synthetic as syn
from tdem.loop.simcache import SimCache

SCENE = Path(__file__).resolve().parents[2] / "scenes" / "orss_coarse.toml"
SEEDS = (3, 4, 5, 6, 7)
PLANTED = {
    "toe": ([], [(fx.SeatingToe(), {"d_toe_mm": 0.4})]),
    "cortex": (["bond.cortex_stiffness_factor=2.5"], []),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    cache = SimCache(args.cache or args.out / "sim_cache", workers=args.workers, log=print)
    for label, (overrides, chain) in PLANTED.items():
        runs = cache.simulate(SCENE, [[f"simulation.seed={s}"] + overrides for s in SEEDS])
        rng = np.random.default_rng(2026)  # the same diameters and noise draws in both sets
        for s, run in zip(SEEDS, runs):
            keep = run.displacement_mm > 0
            spec = syn.make_specimen(f"seed{s}", run.displacement_mm[keep], run.force_N[keep], rng, 15.0,
                                     diameter_sd_mm=0.3, chain=chain, noise_sd_N=0.06)
            path = syn.write_csv(args.out / label / f"measured_seed{s}.csv", spec)
            print(f"{path}: {len(spec.force_N)} points, peak {spec.force_N.max():.2f} N")


if __name__ == "__main__":
    main()
