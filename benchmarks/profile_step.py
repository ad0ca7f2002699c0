"""Where the time of one tdem step goes: kick/drift, neighbour rebuild, forces.

    python benchmarks/profile_step.py [SCENE.toml] [--steps N] [--out FILE.json]

The fused step kernel (tdem/engine/stepper.py) runs three phases in one
launch. Here each phase is wrapped in its own kernel and timed separately on
the same state (the phase functions are the engine's own, unchanged):

* ``kick_drift``: first half-kick and drift, wall motion;
* ``rebuild`` with the rebuild flag forced on: the cost of one neighbour
  rebuild (cell binning, counting, filling the pair tables with history carry-over);
  the engine only pays it when a sphere has moved half the skin, so its share
  per step is that cost times the measured rebuild rate;
* ``compute_forces``: contacts, bonds, walls, gather and second half-kick.

It also times the fused step itself and an empty kernel launch (the fixed cost
of one Python-to-Taichi call).
"""
# no `from __future__ import annotations`: Taichi reads the kernel annotations as objects

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", default=str(common.REPO / "scenes" / "orss_coarse.toml"))
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import taichi as ti

    from tdem.engine.forces import compute_forces
    from tdem.engine.integrator import kick_drift
    from tdem.engine.neighbours import rebuild_neighbours
    from tdem.engine.scope import ALL
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    overrides = [f"simulation.threads={args.threads}"] if args.threads else []
    sim = Simulation(load_scene(args.scene, overrides))
    if sim.serial:
        print("note: this scene runs the serial kernel (few particles); phases are timed as parallel kernels")
    s = sim.s

    @ti.kernel
    def k_kick(s: ti.template()):
        kick_drift(s, 0, ALL)

    @ti.kernel
    def k_rebuild(s: ti.template()):
        rebuild_neighbours(s, 0, ALL)

    @ti.kernel
    def k_forces(s: ti.template()):
        compute_forces(s, 0, ALL, 1.0)

    @ti.kernel
    def k_empty():
        pass

    def timed(fn, n):
        fn()  # compile
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        ti.sync()
        return (time.perf_counter() - t0) / n

    n = args.steps
    sim.step(20)  # warm the fused kernel and leave the first-contact transient
    r0, st0 = sim.n_rebuilds, sim.steps
    ti.sync()
    t0 = time.perf_counter()
    sim.step(n)
    ti.sync()
    fused = (time.perf_counter() - t0) / n
    rebuild_rate = (sim.n_rebuilds - r0) / (sim.steps - st0)

    def phases():
        k_kick(s)
        k_rebuild(s)
        k_forces(s)

    separate = timed(phases, n)
    kick = timed(lambda: k_kick(s), n)

    def forced_rebuild():
        s.flag_rebuild[0] = 1
        s.any_rebuild[None] = 1
        k_rebuild(s)

    rebuild = timed(forced_rebuild, max(10, n // 5))
    idle_rebuild = timed(lambda: k_rebuild(s), n)
    forces = timed(lambda: k_forces(s), n)
    empty = timed(k_empty, 2000)
    # kick_drift moved the state; forces and kicks are consistent again after one rebuild check
    amortised_rebuild = rebuild_rate * rebuild + (1 - rebuild_rate) * idle_rebuild
    total = kick + amortised_rebuild + forces
    result = {
        "scene": args.scene,
        "n_particles": sim.n_particles,
        "n_bonds": sim.n_bonds,
        "contacts": sim.n_contacts(),
        "threads_used": common.taichi_threads(),
        "serial_kernel": bool(sim.serial),
        "fused_step_s": fused,
        "three_kernels_step_s": separate,
        "kick_drift_s": kick,
        "rebuild_when_triggered_s": rebuild,
        "rebuild_check_when_idle_s": idle_rebuild,
        "rebuilds_per_step": rebuild_rate,
        "compute_forces_s": forces,
        "empty_kernel_launch_s": empty,
        "share_forces": forces / total,
        "share_rebuild_amortised": amortised_rebuild / total,
        "share_kick_drift": kick / total,
        **common.provenance(common.taichi_threads()),
    }
    for k, v in result.items():
        if k not in ("machine",):
            print(f"{k:28} {v}")
    if args.out:
        common.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
