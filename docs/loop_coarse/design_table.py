"""Rupture point and loading branch of every design run of a loop, read from its cache.

The direction table of docs/loop.md ("what the design runs show") comes from this:

    python docs/loop_coarse/design_table.py RUNS/sim_cache bond.normal_stiffness_per_area=4.0e7:5.2e7
    python docs/loop_coarse/design_table.py RUNS/sim_cache bond.normal_stiffness_per_area=3e8:4.6e8:7e8 --level-seeds 1

Arguments as the loop was given them (free parameter, seeds, seeds per level);
every candidate at its default levels. Runs not in the cache are reported
missing, never simulated.
"""
import argparse
import json
from pathlib import Path

import numpy as np

from tdem.loop import loop as lp
from tdem.loop.simcache import _read_curve, scene_key

SCENE = Path(__file__).resolve().parents[2] / "scenes" / "orss_coarse.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", type=Path)
    ap.add_argument("free", nargs="+", help="KEY=LO:HI as given to tdem loop --free")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--level-seeds", type=int, default=2)
    ap.add_argument("--scene", type=Path, default=SCENE)
    args = ap.parse_args()
    seeds = tuple(int(s) for s in args.seeds.split(","))
    cfg = lp.LoopConfig(str(args.scene), [lp.parse_free(f) for f in args.free], seeds=seeds,
                        level_seeds=min(args.level_seeds, len(seeds)), cache_dir=str(args.cache))
    print("seed  rupture force (N)  at (mm)  force at 1 mm (N)  at 2 mm (N)  design point")
    for ov in lp.design_runs(cfg):
        folder = args.cache / scene_key(str(args.scene), ov)
        seed = next(o for o in ov if o.startswith("simulation.seed=")).split("=")[1]
        point = " ".join(o for o in ov if not o.startswith("simulation.seed=")) or "centre"
        if not (folder / "summary.json").exists():
            print(f"{seed:>4}  missing from the cache  {point}")
            continue
        s = json.loads((folder / "summary.json").read_text())
        d, f = _read_curve(folder)
        fr, dr = s.get("rupture_force_N"), s.get("rupture_displacement_mm")
        rupture = f"{fr:17.2f}  {dr:7.2f}" if fr is not None else f"{'none (peak ' + format(f.max(), '.2f') + ')':>17}  {'-':>7}"
        print(f"{seed:>4}  {rupture}  {np.interp(1.0, d, f):17.2f}  {np.interp(2.0, d, f):11.2f}  {point}")


if __name__ == "__main__":
    main()
