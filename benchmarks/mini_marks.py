"""Platen force, intact bonds and kinetic energy of a scene at marks of platen travel.

    python benchmarks/mini_marks.py --backend cpu|cuda|vulkan --precision f32|f64 \\
        [--scene scenes/orss_mini.toml] [--marks 0.5,1.0,1.5] [--chunk 50]

Steps in chunks of --chunk steps and reports the first sample at or past each
mark (mm of travel since the platen first touched), so two backends are
compared at the same step counts. One backend per process (one ti.init).
docs/gpu.md has the CPU / Vulkan table this gives.
"""
from __future__ import annotations

import argparse
import json
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="scenes/orss_mini.toml")
    p.add_argument("--backend", choices=("cpu", "cuda", "vulkan"), required=True)
    p.add_argument("--precision", choices=("f64", "f32"), required=True)
    p.add_argument("--marks", default="0.5,1.0,1.5", help="platen travel in mm, comma-separated")
    p.add_argument("--chunk", type=int, default=50, help="steps between samples")
    args = p.parse_args(argv)

    from tdem.engine.runtime import device_name
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    scene = load_scene(args.scene, [f'simulation.backend="{args.backend}"', f'simulation.precision="{args.precision}"'])
    marks = [float(m) for m in args.marks.split(",")]
    sim = Simulation(scene)
    print(json.dumps({"arch": sim.arch, "device": device_name(), "precision": args.precision,
                      "particles": sim.n_particles, "dt_s": sim.dt_s}), flush=True)
    t0 = time.perf_counter()
    k = 0
    while k < len(marks) and not sim.finished:
        sim.step(args.chunk)
        travel_mm = sim.loading_displacement_m() * 1e3
        if travel_mm >= marks[k] - 1e-9:
            print(json.dumps({"steps": sim.steps, "travel_mm": round(travel_mm, 4), "force_N": sim.loading_force_N(),
                              "intact_bonds": sim.n_intact_bonds(), "kinetic_energy_J": sim.kinetic_energy_J(),
                              "wall_s": round(time.perf_counter() - t0, 1)}), flush=True)
            k += 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
