"""Batched ensemble against the same replicas run one after another.

    python benchmarks/batch.py [--scene scenes/orss_coarse.toml] [--replicas 8] [--steps 400]
                               [--backend cpu|cuda] [--threads N] [--out FILE.json] [--no-separate]

Replica k is the scene with ``simulation.seed = k`` (a different packing).
Both modes build every replica first (packings from the cache, kernels
compiled) and take one step, then time ``--steps`` further steps:

- separate: one Simulation per replica, stepped one after another;
- batched: one Ensemble of all replicas (tdem.engine.ensemble).

Prints particle-steps per second of each and their ratio, and checks that the
final positions of every replica agree between the two modes (bitwise on the
CPU in f64; the largest difference is reported on a GPU).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="scenes/orss_coarse.toml")
    p.add_argument("--replicas", type=int, default=8)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--backend", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, metavar="FILE.json")
    p.add_argument("--no-separate", action="store_true", help="time the batched mode only")
    args = p.parse_args(argv)

    import taichi as ti

    from tdem.engine.ensemble import Ensemble
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    base = [f'simulation.backend="{args.backend}"']
    if args.threads:
        base.append(f"simulation.threads={args.threads}")
    scenes = [load_scene(args.scene, base + [f"simulation.seed={k}"]) for k in range(1, args.replicas + 1)]
    n_particles = []
    result = {"scene": args.scene, "replicas": args.replicas, "steps": args.steps, "backend": args.backend}

    t0 = time.perf_counter()
    ens = Ensemble(scenes)
    ens.step(1)
    ti.sync()
    result["batched_setup_s"] = time.perf_counter() - t0
    n_particles = [m.n_particles for m in ens.members]
    t0 = time.perf_counter()
    ens.step(args.steps)
    ti.sync()
    batched_s = time.perf_counter() - t0
    batched_x = [m.positions_m() for m in ens.members]
    total_ps = sum(n_particles) * args.steps
    result.update(n_particles=n_particles, particles_total=int(sum(n_particles)), arch=ens.engine.arch,
                  batched_loop_s=batched_s, batched_particle_steps_per_s=total_ps / batched_s)
    del ens

    if not args.no_separate:
        sims = []
        t0 = time.perf_counter()
        for sc in scenes:
            sims.append(Simulation(sc))
            sims[-1].step(1)
        ti.sync()
        result["separate_setup_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for sim in sims:
            sim.step(args.steps)
        ti.sync()
        separate_s = time.perf_counter() - t0
        diff = max(float(np.max(np.abs(sim.positions_m() - x))) for sim, x in zip(sims, batched_x))
        result.update(separate_loop_s=separate_s, separate_particle_steps_per_s=total_ps / separate_s,
                      batched_over_separate=separate_s / batched_s, max_position_difference_m=diff)

    result["machine"] = common.machine(common.taichi_threads())
    result["command"] = common.command_line()
    result["when"] = common.now_utc()
    print(f"{args.replicas} replicas of {args.scene} ({sum(n_particles)} particles in all), "
          f"{args.steps} steps, {result['arch']}")
    print(f"  batched : {result['batched_particle_steps_per_s']:.4g} particle-steps/s "
          f"({batched_s:.2f} s; setup {result['batched_setup_s']:.1f} s)")
    if not args.no_separate:
        print(f"  separate: {result['separate_particle_steps_per_s']:.4g} particle-steps/s "
              f"({result['separate_loop_s']:.2f} s; setup {result['separate_setup_s']:.1f} s)")
        print(f"  batched / separate throughput: {result['batched_over_separate']:.2f}x; "
              f"largest position difference {result['max_position_difference_m']:.3g} m")
    if args.out:
        common.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
