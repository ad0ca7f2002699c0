"""Throughput of the tdem engine on three standard cases.

    python benchmarks/run.py [--backend cpu|cuda] [--quick] [--out FILE.json]

Cases:

(a) ``packing``: a granular packing without bonds, about 20,000 glass spheres
    (``--quick``: about 2,000) in a box of six plane walls, compressed by the
    moving top wall. The spheres start on a slightly jittered cubic lattice
    whose spacing is 1 % smaller than a diameter, so every lattice neighbour
    overlaps a little: the packing is pre-stressed and carries about three
    contacts per sphere from the first step (a settled random packing would
    need a long, CPU-heavy preparation run first).
(b) ``coarse``: scenes/orss_coarse.toml, the full-length stalk with coarse pith
    (about 2,700 spheres, 9,000 bonds).
(c) ``paper``: scenes/orss_paper.toml, the paper's model (about 28,000 spheres);
    skipped with a note in the JSON when it cannot be built.

For each case: build the Simulation (timed separately, includes kernel
compilation in a fresh process), step a warm-up, then time ``--reps``
repetitions of a fixed number of steps. Reported per repetition and as the
median: particle-steps per second, bond updates per second (intact bonds x
steps / s) and contacts per second (overlapping particle pairs x steps / s; the
pair count is the mean of the counts before and after the repetition, so it
is measured outside the timed window).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402  (benchmarks/common.py, beside this file)

import numpy as np  # noqa: E402

# steps per timed repetition and repetitions, per case: (full, quick)
CASE_STEPS = {"packing": (100, 40), "coarse": (200, 50), "paper": (100, 20)}
WARMUP_STEPS = {"packing": (20, 10), "coarse": (50, 20), "paper": (20, 5)}


def packing_scene(n_target: int, backend: str, threads, seed: int = 1, serial_below=None):
    """A pre-compressed box of about n_target glass spheres (1 mm radius), top wall moving down."""
    from tdem.scene.schema import (Interaction, Material, ParticleBody, Scene, SimulationConfig, Wall)

    side = max(2, int(round(n_target ** (1.0 / 3.0))))
    radius_m = 1.0e-3
    spacing_m = 0.99 * 2.0 * radius_m
    rng = np.random.default_rng(seed)
    idx = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(side), indexing="ij"), -1).reshape(-1, 3)
    pos = (idx + 0.5) * spacing_m + rng.uniform(-0.002, 0.002, idx.shape) * radius_m
    radii = radius_m * rng.uniform(0.995, 1.005, len(pos))
    # walls half a spacing from the outer layer: they overlap it half as much as neighbours overlap
    lo = 0.0
    hi = side * spacing_m
    glass = Material("glass", 2500.0, 0.2, 2.0e10)
    steel = Material("steel", 7850.0, 0.3, 7.94e10)
    walls = (
        Wall("bottom", "plane", (0.0, 0.0, lo), (0.0, 0.0, 1.0), "steel"),
        Wall("top", "plane", (0.0, 0.0, hi), (0.0, 0.0, -1.0), "steel", velocity_m_per_s=(0.0, 0.0, -0.1),
             role="loading"),
        Wall("x_lo", "plane", (lo, 0.0, 0.0), (1.0, 0.0, 0.0), "steel"),
        Wall("x_hi", "plane", (hi, 0.0, 0.0), (-1.0, 0.0, 0.0), "steel"),
        Wall("y_lo", "plane", (0.0, lo, 0.0), (0.0, 1.0, 0.0), "steel"),
        Wall("y_hi", "plane", (0.0, hi, 0.0), (0.0, -1.0, 0.0), "steel"),
    )
    body = ParticleBody("particles", "glass", tuple(map(tuple, pos)), tuple(radii.tolist()))
    return Scene(
        simulation=SimulationConfig(backend=backend, threads=threads, gravity_m_per_s2=(0.0, 0.0, -9.81),
                                    **({} if serial_below is None else {"serial_below_particles": int(serial_below)})),
        materials=(glass, steel),
        interactions=(Interaction(("glass", "glass"), 0.5, 0.5, 0.1), Interaction(("glass", "steel"), 0.5, 0.5, 0.1)),
        bodies=(body,),
        walls=walls,
    )


def _file_sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def toml_scene(path: Path, backend: str, threads, serial_below=None, extra=()):
    from tdem.scene import load_scene

    overrides = [f'simulation.backend="{backend}"'] + list(extra)
    if threads:
        overrides.append(f"simulation.threads={int(threads)}")
    if serial_below is not None:
        overrides.append(f"simulation.serial_below_particles={int(serial_below)}")
    return load_scene(path, overrides)


def measure(sim, steps: int, warmup: int, reps: int) -> dict:
    """Warm up, then time `reps` repetitions of `steps` steps (counts taken outside the timers)."""
    done = sim.step(warmup)
    rows = []
    contacts_before = sim.n_contacts()
    bonds_before = sim.n_intact_bonds()
    for _ in range(reps):
        rebuilds_before = sim.n_rebuilds
        t0, c0 = time.perf_counter(), time.process_time()
        n = sim.step(steps)
        _sync(sim)
        seconds = time.perf_counter() - t0
        cpu_seconds = time.process_time() - c0
        if n == 0:
            break
        contacts_after = sim.n_contacts()
        bonds_after = sim.n_intact_bonds()
        contacts = 0.5 * (contacts_before + contacts_after)
        bonds = 0.5 * (bonds_before + bonds_after)
        rows.append({
            "steps": n,
            "seconds": seconds,
            # CPU time of this process (all its threads): less sensitive than wall time to other jobs
            "cpu_seconds": cpu_seconds,
            "particle_steps_per_s": sim.n_particles * n / seconds,
            "bond_updates_per_s": bonds * n / seconds,
            "contacts_per_s": contacts * n / seconds,
            "mean_contacts": contacts,
            "mean_intact_bonds": bonds,
            "neighbour_rebuilds": sim.n_rebuilds - rebuilds_before,
        })
        contacts_before, bonds_before = contacts_after, bonds_after
        done += n
    keys = ("particle_steps_per_s", "bond_updates_per_s", "contacts_per_s", "seconds")
    summary = {f"median_{k}": common.median([r[k] for r in rows]) for k in keys}
    summary["steps_per_s"] = common.median([r["steps"] / r["seconds"] for r in rows])
    return {"repetitions": rows, **summary, "warmup_steps": warmup}


def _sync(sim):
    """Wait for queued GPU work so the timer sees it (no-op on the CPU)."""
    try:
        import taichi as ti

        ti.sync()
    except Exception:  # noqa: BLE001
        pass


def run_case(name: str, args) -> dict:
    from tdem.engine.simulation import Simulation

    steps, warmup = CASE_STEPS[name][args.quick], WARMUP_STEPS[name][args.quick]
    if args.steps:
        steps = args.steps
    reps = args.reps if args.reps else (3 if args.quick else 5)
    t0 = time.perf_counter()
    if name == "packing":
        n_target = args.packing_n or (2000 if args.quick else 20000)
        scene = packing_scene(n_target, args.backend, args.threads, serial_below=args.serial_below)
        label = f"cubic pre-compressed packing, {n_target} spheres requested"
    else:
        path = common.REPO / "scenes" / ("orss_coarse.toml" if name == "coarse" else "orss_paper.toml")
        if not path.exists():
            return {"case": name, "skipped": f"{path.relative_to(common.REPO)} does not exist"}
        scene = toml_scene(path, args.backend, args.threads, args.serial_below, args.set or ())
        label = f"{path.relative_to(common.REPO)} (sha256 {_file_sha(path)})"
    sim = Simulation(scene)
    build_s = time.perf_counter() - t0
    contacts_initial = sim.n_contacts()
    out = {
        "case": name,
        "scene": label,
        "n_particles": sim.n_particles,
        "n_bonds": sim.n_bonds,
        "n_walls": sim.n_walls,
        "dt_s": sim.dt_s,
        "serial_kernel": bool(sim.serial),
        "cpu_workers": int(sim.engine.split_workers),
        "overrides": list(args.set or []) if name != "packing" else [],
        "build_and_compile_s": build_s,
        "steps_per_repetition": steps,
        "contacts_initial": contacts_initial,
    }
    out.update(measure(sim, steps, warmup, reps))
    out["threads_used"] = common.taichi_threads()
    return out


def print_table(results):
    head = f"{'case':8} {'particles':>9} {'bonds':>7} {'contacts':>9} {'particle-steps/s':>17} " \
           f"{'bond updates/s':>15} {'contacts/s':>12} {'steps/s':>8}"
    print(head)
    for r in results:
        if "skipped" in r:
            print(f"{r['case']:8} skipped: {r['skipped']}")
            continue
        contacts = common.median([x["mean_contacts"] for x in r["repetitions"]])
        print(f"{r['case']:8} {r['n_particles']:9d} {r['n_bonds']:7d} {contacts:9.0f} "
              f"{r['median_particle_steps_per_s']:17.4g} {r['median_bond_updates_per_s']:15.4g} "
              f"{r['median_contacts_per_s']:12.4g} {r['steps_per_s']:8.1f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backend", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--quick", action="store_true", help="small packing, fewer steps, no paper stalk")
    p.add_argument("--out", default=None, metavar="FILE.json", help="write the results as JSON")
    p.add_argument("--cases", default=None,
                   help="comma-separated subset of packing,coarse,paper (default: all; --quick: packing,coarse)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for Taichi (default: all cores)")
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (default 5; --quick 3)")
    p.add_argument("--steps", type=int, default=None, help="steps per repetition (default per case)")
    p.add_argument("--packing-n", type=int, default=None, help="spheres in the packing case")
    p.add_argument("--serial-below", type=int, default=None, metavar="N",
                   help="simulation.serial_below_particles for every case (the one-launch serial kernel "
                        "below N spheres; 0 forces the parallel kernel, a large N the serial one)")
    p.add_argument("--set", action="append", default=None, metavar="KEY=VALUE",
                   help="scene override for the coarse and paper cases, e.g. simulation.cpu_workers=2")
    args = p.parse_args(argv)
    args.quick = int(bool(args.quick))
    cases = args.cases.split(",") if args.cases else (["packing", "coarse"] if args.quick else
                                                      ["packing", "coarse", "paper"])
    bad = [c for c in cases if c not in CASE_STEPS]
    if bad:
        p.error(f"unknown case {bad[0]!r}; choose from {', '.join(CASE_STEPS)}")

    results = []
    started = common.now_utc()
    load_start = os.getloadavg()
    for name in cases:
        try:
            results.append(run_case(name, args))
        except Exception as err:  # noqa: BLE001 - a case that cannot run is reported, not fatal
            if name != "paper":
                raise
            results.append({"case": name, "skipped": f"could not be built or run: {type(err).__name__}: {err}"})
        print(f"[{name}] done", file=sys.stderr, flush=True)
    report = {
        "benchmark": "tdem engine throughput",
        "date_utc": started,
        "command": common.command_line(),
        "backend": args.backend,
        "machine": common.machine(common.taichi_threads()),
        # other work on the machine slows every figure; 1-minute load averages at start and end
        "load_average_start": load_start,
        "load_average_end": os.getloadavg(),
        "results": results,
    }
    print_table(results)
    if args.out:
        common.write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
