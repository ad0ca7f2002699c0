"""Batched ensemble against the same replicas run one after another.

    python benchmarks/batch.py [--scene scenes/orss_coarse.toml] [--replicas 8] [--steps 400]
                               [--backend cpu|cuda] [--threads N] [--repeats 3] [--out FILE.json]
                               [--no-separate]

Replica k is the scene with ``simulation.seed = k`` (a different packing).
Both modes build every replica first (packings from the cache, kernels
compiled) and take one step, then time ``--steps`` further steps, in
``--repeats`` windows that alternate between the two modes:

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
    p.add_argument("--repeats", type=int, default=3, help="timed windows of each mode, interleaved")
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
    kernel = ens.engine.kernel
    result.update(n_particles=n_particles, particles_total=int(sum(n_particles)), arch=ens.engine.arch,
                  batched_kernel=kernel)
    sims = []
    if not args.no_separate:
        t0 = time.perf_counter()
        for sc in scenes:
            sims.append(Simulation(sc))
            sims[-1].step(1)
        ti.sync()
        result["separate_setup_s"] = time.perf_counter() - t0

    def ensemble_steps(n):
        # an Ensemble stops where any member's settling ends; a Simulation steps through it
        done = 0
        while done < n:
            k = ens.step(n - done)
            if k == 0:
                raise SystemExit(f"a replica finished after {done} of {n} steps; ask for fewer --steps")
            done += k

    # interleaved windows: a load change on the machine hits both modes alike
    batched_s, separate_s = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ensemble_steps(args.steps)
        ti.sync()
        batched_s.append(time.perf_counter() - t0)
        if sims:
            t0 = time.perf_counter()
            for sim in sims:
                if sim.step(args.steps) != args.steps:
                    raise SystemExit("a separate run finished early; ask for fewer --steps")
            ti.sync()
            separate_s.append(time.perf_counter() - t0)
    total_ps = sum(n_particles) * args.steps
    result.update(batched_loop_s=batched_s,
                  batched_particle_steps_per_s=[total_ps / x for x in batched_s])
    if sims:
        batched_x = [m.positions_m() for m in ens.members]
        diff = max(float(np.max(np.abs(sim.positions_m() - x))) for sim, x in zip(sims, batched_x))
        ratios = [b_sep / b_bat for b_sep, b_bat in zip(separate_s, batched_s)]
        result.update(separate_loop_s=separate_s,
                      separate_particle_steps_per_s=[total_ps / x for x in separate_s],
                      batched_over_separate=ratios,
                      batched_over_separate_median=float(np.median(ratios)),
                      max_position_difference_m=diff)
    del ens

    result["machine"] = common.machine(common.taichi_threads())
    result["command"] = common.command_line()
    result["when"] = common.now_utc()
    def per_s(xs):
        return ", ".join(f"{x:.3g}" for x in xs)

    print(f"{args.replicas} replicas of {args.scene} ({sum(n_particles)} particles in all), "
          f"{args.steps} steps x {args.repeats} windows, {result['arch']}, batched kernel {kernel}")
    print(f"  batched : {per_s(result['batched_particle_steps_per_s'])} particle-steps/s "
          f"(setup {result['batched_setup_s']:.1f} s)")
    if sims:
        print(f"  separate: {per_s(result['separate_particle_steps_per_s'])} particle-steps/s "
              f"(setup {result['separate_setup_s']:.1f} s)")
        print(f"  batched / separate throughput: {per_s(result['batched_over_separate'])} "
              f"(median {result['batched_over_separate_median']:.2f}x); "
              f"largest position difference {result['max_position_difference_m']:.3g} m")
    if args.out:
        common.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
