"""One neighbour rebuild of this tree against another checkout's, on the same state, alternately.

    python benchmarks/rebuild_ab.py --other /path/to/old/checkout [SCENE] [--threads T] [--reps N]
        [--out FILE.json]

Builds the scene's Simulation with this tree, steps it 20 steps, then loads the
other checkout's ``tdem/engine/neighbours.py`` beside this one's and times a
forced rebuild with each, one after the other, ``--reps`` times (the phase
functions of both work on the same fields, so a field the old one lacks
stops it with Taichi's error). Prints the medians and the median of the
pairwise ratios; says whether the two built the same pair tables.
"""
# no `from __future__ import annotations`: Taichi reads the kernel annotations as objects

import argparse
import importlib.util
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", default=str(common.REPO / "scenes" / "orss_paper.toml"))
    p.add_argument("--other", required=True, help="the checkout to compare against (its root folder)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reps", type=int, default=9)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    other_file = Path(args.other).resolve() / "tdem" / "engine" / "neighbours.py"
    if not other_file.is_file():
        raise SystemExit(f"--other {args.other}: no tdem/engine/neighbours.py there; give a tdem checkout's root")

    import taichi as ti

    from tdem.engine import neighbours as this_nb
    from tdem.engine.scope import ALL
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    spec = importlib.util.spec_from_file_location("other_neighbours", other_file)
    other_nb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(other_nb)
    sim = Simulation(load_scene(args.scene, [f"simulation.threads={args.threads}",
                                             "simulation.serial_below_particles=1"]))
    s = sim.s
    sim.step(20)

    @ti.kernel
    def rebuild_this(s: ti.template()):
        this_nb.rebuild_neighbours(s, 0, ALL)

    @ti.kernel
    def rebuild_other(s: ti.template()):
        other_nb.rebuild_neighbours(s, 0, ALL)

    def timed(kernel):
        s.flag_rebuild[0] = 1
        s.any_rebuild[None] = 1
        ti.sync()
        t0 = time.perf_counter()
        kernel(s)
        ti.sync()
        return time.perf_counter() - t0

    def pair_sets():
        off, cnt, pj = s.own_off.to_numpy(), s.own_cnt.to_numpy(), s.pair_j.to_numpy()
        return {(i, int(pj[k])) for i in range(sim.n_particles) for k in range(off[i], off[i] + cnt[i])}

    timed(rebuild_other)
    other_pairs = pair_sets()
    timed(rebuild_this)
    same = pair_sets() == other_pairs
    t_this, t_other = [], []
    for _ in range(args.reps):
        t_other.append(timed(rebuild_other))
        t_this.append(timed(rebuild_this))
    ratios = [a / b for a, b in zip(t_this, t_other)]
    result = {"scene": args.scene, "n_particles": sim.n_particles, "pairs": int(s.n_pairs[0]),
              "threads": args.threads, "other": str(Path(args.other).resolve()),
              "rebuild_this_s": t_this, "rebuild_other_s": t_other,
              "median_this_s": common.median(t_this), "median_other_s": common.median(t_other),
              "median_ratio": common.median(ratios), "same_pair_sets": same,
              **common.provenance(common.taichi_threads())}
    print(f"{Path(args.scene).name}, {sim.n_particles} spheres, {args.threads} thread(s): rebuild "
          f"{1e3 * result['median_this_s']:.1f} ms (this) against {1e3 * result['median_other_s']:.1f} ms "
          f"(other), median ratio {result['median_ratio']:.3f}; the same pairs: {same}")
    if args.out:
        common.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
