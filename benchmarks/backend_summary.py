"""Step a scene on one backend and print a JSON summary (helper of gpu_check.sh).

    python benchmarks/backend_summary.py SCENE.toml --backend cpu|cuda|vulkan [--precision f32|f64] --steps N

The summary (platen force, kinetic energy, intact bonds, contacts, centroid
and a position checksum) is what gpu_check.sh compares between CPU and CUDA.
Batched replicas are measured by benchmarks/batch.py.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402


def summary(sim) -> dict:
    st = sim.state()
    return {
        "steps": sim.steps,
        "n_particles": sim.n_particles,
        "loading_force_N": sim.loading_force_N(),
        "wall_forces_N": sim.wall_forces_N().tolist(),
        "kinetic_energy_J": sim.kinetic_energy_J(),
        "intact_bonds": sim.n_intact_bonds(),
        "contacts": sim.n_contacts(),
        "centroid_m": st["position"].mean(axis=0).tolist(),
        "position": st["position"].tolist(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene")
    p.add_argument("--backend", choices=("cpu", "cuda", "vulkan"), required=True)
    p.add_argument("--precision", choices=("f64", "f32"), default=None, help="default: the scene's")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--out", required=True, metavar="FILE.json")
    args = p.parse_args(argv)

    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    base = [f'simulation.backend="{args.backend}"']
    if args.precision:
        base.append(f'simulation.precision="{args.precision}"')
    scene = load_scene(args.scene, base)
    t0 = time.perf_counter()
    sim = Simulation(scene)
    sim.step(1)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.step(args.steps - 1)
    s = summary(sim)
    loop_s = time.perf_counter() - t0
    from tdem.engine.runtime import device_name

    out = {"backend": args.backend, "arch": sim.arch, "device": device_name(), "scene": args.scene, "build_and_compile_s": build_s,
           "loop_s": loop_s, "steps_per_s": (args.steps - 1) / loop_s, **s}

    out["machine"] = common.machine(common.taichi_threads())
    common.write_json(args.out, out)
    print(json.dumps({k: v for k, v in out.items() if k not in ("position", "machine")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
