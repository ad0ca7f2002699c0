"""tdem and LAMMPS (BPM + GRANULAR packages) on the same bonded stalk specimen.

    python benchmarks/lammps_side_by_side.py [--quick] [--scene PATH] [--steps N] [--repeats R] [--out FILE.json]
    python benchmarks/lammps_side_by_side.py --packing N [--repeats R] [--out FILE.json]

One specimen is built by tdem (default scenes/orss_coarse.toml, about 2,900
spheres and 10,000 bonds; ``--quick``: scenes/orss_mini.toml). The same
particles (positions, radii, masses), the same bond list and stiffnesses, the
same Hertz-Mindlin contacts, the same two platens, the same time step and the
same number of steps are then run by

* tdem on 1 and 2 CPU threads (one subprocess each: Taichi is initialised once
  per process), and
* LAMMPS (``lmp`` from the ``lammps`` wheel) with ``atom_style bpm/sphere``,
  ``bond_style bpm/rotational``, ``pair_style granular``, ``fix nve/bpm/sphere``,
  the bottom platen as ``fix wall/gran ... zplane`` and the moving top platen as
  ``fix wall/gran/region`` on a moving plane region, with 1 and 2 MPI ranks
  (mpich's ``mpiexec``; the GRANULAR and BPM styles have no OpenMP variants in
  this build, so plain MPI is LAMMPS's way to use 2 cores).

With ``--packing N`` the specimen is instead the no-bond packing case of
``benchmarks/run.py`` (about N glass spheres on a jittered lattice 1 % closer
than a diameter, in a box of six steel planes, the top one moving down at
0.1 m/s), built as run.py builds it; LAMMPS runs it with
``atom_style sphere``, ``pair_style granular`` and ``fix nve/sphere``, the side
walls as ``fix wall/gran ... xplane/yplane``; gravity and rolling friction are
off in both.

With ``--repeats R`` the runs alternate (tdem 1, LAMMPS 1, tdem 2, LAMMPS 2,
R times over) and the median of each is reported, with every repeat's speed
and CPU use in the JSON. The platen-force histories of the two codes are
compared on the samples where tdem's force is at least 10 % of its largest
value (pointwise differences, mean force ratio, ratio of least-squares
force-travel slopes), and plotted beside the JSON (``FILE.png``).

Parameter mapping (tdem -> LAMMPS):

* bond springs: K_r = S_n A, K_s = S_t A, K_t = S_t J, K_b = S_n I with
  A = pi R_B^2, J = pi R_B^4 / 2, I = J / 2; no bond damping in either code;
* contacts: ``hertz`` with k_n = 4/3 E*, ``tangential mindlin`` with
  k_t = 8 G* (LAMMPS scales both by the contact radius a = sqrt(R* delta), as
  tdem does), ``damping coeff_restitution`` (gamma_n = 2 sqrt(5/6) |beta|
  sqrt(2 E* a m*), tdem's law) and x_gamma_t = sqrt(8 G* / (2 E*)) so that the
  tangential dashpot is tdem's 2 sqrt(5/6) |beta| sqrt(8 G* a m*);
  wall contacts use the ORSS-steel E*, G*, restitution and friction with the
  particle's radius and mass, as tdem does;
* overlay/pair yes with special_bonds lj/coul 1 1 1: bonded spheres that
  overlap also feel the Hertz contact, as in tdem.

Differences that cannot be removed (stated in the JSON and in docs/benchmarks.md):

* bpm/rotational is a total-displacement bond (forces from the current
  configuration against the reference state, rotations from quaternions);
  tdem's parallel bond is incremental. They agree for small deformations;
* bpm/rotational splits the bond at mid-length for the shear-induced torques,
  tdem at the point dividing the centre line in the ratio of the radii (the
  same only for equal radii: cortex-cortex bonds);
* rolling friction is off in both runs (LAMMPS has no EDEM type A model);
* breakage is off in both: tdem's critical stresses are set to 1e15 Pa with no
  separation rule, LAMMPS runs ``break no`` with limits far above the loads
  (it stops with an error should any bond reach them);
* Coulomb sliding resets the history slightly differently (LAMMPS keeps the
  elastic part, tdem the whole limited force), which matters only for
  sliding contacts.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

import numpy as np  # noqa: E402

COMPARE_OVERRIDES = [
    "interactions.0.rolling_friction=0.0",
    "interactions.1.rolling_friction=0.0",
    'bond.critical_normal_stress="1e15 Pa"',
    'bond.critical_shear_stress="1e15 Pa"',
    "bond.break_on_separation=false",
    "bond.strength_scatter=0.0",
    # LAMMPS moves its platen from the first step: no settling phase (tdem's holds the walls
    # still and damps locally; the shipped coarse scene settles 3 ms, which offset the curves)
    "simulation.settle_time=0",
]


def packing_case(n_target: int, threads: int, workers: int, particle_order: str = "as_built"):
    """The no-bond packing case of benchmarks/run.py, as compared with LAMMPS GRANULAR.

    Built as a Scene in Python, as run.py does: its lattice is 1 % closer than a diameter,
    so spheres overlap each other and the walls by more than the resting contacts a scene
    file may hold. Rolling friction and gravity are off (LAMMPS's input has neither).
    """
    import dataclasses

    from run import packing_scene

    scene = packing_scene(n_target, "cpu", threads)
    sim_cfg = dataclasses.replace(scene.simulation, gravity_m_per_s2=(0.0, 0.0, 0.0),
                                  cpu_workers=workers if workers > 1 else None, particle_order=particle_order)
    interactions = tuple(dataclasses.replace(i, rolling_friction=0.0) for i in scene.interactions)
    return dataclasses.replace(scene, simulation=sim_cfg, interactions=interactions)


# ----------------------------------------------------------------- tdem side
def tdem_worker(args) -> int:
    """Run tdem in this process with args.threads threads; write curve and timing (and the specimen)."""
    from tdem.engine.engine import claim_machine
    from tdem.engine.simulation import Simulation
    from tdem.scene import load_scene

    claim_machine()   # one run alone on the machine, as `tdem run` is: the scene's defaults include the split
    overrides = COMPARE_OVERRIDES + [f"simulation.threads={args.worker_threads}", 'simulation.backend="cpu"']
    overrides += args.set or []
    if args.split_run and args.worker_threads > 1:
        # one run split between the threads (stepper.steps_workers) instead of the automatic kernel
        overrides.append(f"simulation.cpu_workers={args.worker_threads}")
    if args.packing:
        scene = packing_case(args.packing, args.worker_threads, args.worker_threads if args.split_run else 1,
                             args.packing_order)
    else:
        scene = load_scene(args.scene, overrides)
    t0 = time.perf_counter()
    sim = Simulation(scene)
    work = Path(args.workdir)
    if args.export:
        export_specimen(sim, scene, work / "specimen.npz")  # the state at t = 0
    sim.step(1)  # compiles the step kernel; its cost is excluded below
    build_s = time.perf_counter() - t0
    steps = args.steps - 1
    sample = args.sample
    times, top, bottom = [sim.time_s], [sim.loading_force_N()], [_bottom_force(sim)]
    t0, c0 = time.perf_counter(), time.process_time()
    done = 0
    while done < steps:
        n = sim.step(min(sample, steps - done))
        if n == 0:
            break
        done += n
        times.append(sim.time_s)
        top.append(sim.loading_force_N())
        bottom.append(_bottom_force(sim))
    loop_s = time.perf_counter() - t0
    cpu_s = time.process_time() - c0
    result = {
        "threads": int(args.worker_threads),
        "kernel": sim.engine.kernel,   # "workers": the run split between the threads (automatic or asked)
        "threads_used": common.taichi_threads(),
        "n_particles": sim.n_particles,
        "n_bonds": sim.n_bonds,
        "intact_bonds_end": sim.n_intact_bonds(),
        "dt_s": sim.dt_s,
        "timed_steps": done,
        "loop_s": loop_s,
        # CPU time of the process over the loop / (wall time x threads): below 100 % means other jobs took cores
        "cpu_s": cpu_s,
        "cpu_use_percent": 100.0 * cpu_s / (loop_s * int(args.worker_threads)),
        "build_and_compile_s": build_s,
        "steps_per_s": done / loop_s,
        "particle_steps_per_s": sim.n_particles * done / loop_s,
        "neighbour_rebuilds": sim.n_rebuilds,
        "contacts_end": sim.n_contacts(),
        "time_s": times,
        "top_force_N": top,
        "bottom_force_N": bottom,
    }
    common.write_json(work / f"tdem_{args.worker_threads}.json", result)
    return 0


def run_tdem_worker(work: Path, threads: int, more: list, timeout_s: float) -> dict:
    """:func:`tdem_worker` in a fresh process (one ti.init each, ``more``: its further options);
    the timing and curve it wrote."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--tdem-worker", str(threads), "--workdir", str(work), *more]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        print(proc.stdout + proc.stderr, file=sys.stderr)
        raise SystemExit(f"tdem worker with {threads} thread(s) failed")
    return json.loads((work / f"tdem_{threads}.json").read_text())


def _bottom_force(sim) -> float:
    """Force the particles exert on the bottom platen along its inward normal, pushing it out (N)."""
    k = next(i for i, w in enumerate(sim.scene.walls) if w.role != "loading")
    n = np.asarray(sim.scene.walls[k].normal, float)
    return float(-np.dot(sim.wall_forces_N()[k], n))


def export_specimen(sim, scene, path: Path) -> None:
    """Everything LAMMPS needs, in SI, taken from the tdem Simulation itself."""
    st = sim.state()
    pairs = np.asarray(sim.bonds().i), np.asarray(sim.bonds().j)
    pairs = np.stack(pairs, 1)
    if len(pairs):
        params = sim.bond_parameters(pairs)
    else:   # a granular packing: no bond law
        params = {key: np.zeros(0) for key in ("normal_stiffness_per_area_N_per_m3",
                                               "shear_stiffness_per_area_N_per_m3", "disk_radius_m")}
    mats = scene.materials
    used = sorted(set(sim.assembly.material.tolist()))
    if len(used) != 1:
        raise SystemExit(f"the side-by-side supports one particle material, the specimen has {len(used)}")
    pm = mats[used[0]]
    walls = scene.walls
    top = next(w for w in walls if w.role == "loading")
    bottom = next(w for w in walls if w.role != "loading" and tuple(w.normal) == (0.0, 0.0, 1.0))
    if top.material != bottom.material:
        raise SystemExit("the side-by-side supports platens of one material")
    wm = mats[scene.material_index(top.material)]
    pp = scene.interaction_for(pm.name, pm.name)
    pw = scene.interaction_for(pm.name, wm.name)
    # the other walls: pairs of still planes facing each other along x or y (a segment's end planes)
    sides = [w for w in walls if w is not top and w is not bottom]
    end_planes = []
    for axis in (0, 1):
        facing = [w for w in sides if abs(w.normal[axis]) == 1.0]
        if not facing:
            continue
        low = [w for w in facing if w.normal[axis] > 0]
        high = [w for w in facing if w.normal[axis] < 0]
        if (len(low), len(high)) != (1, 1) or low[0].material != high[0].material or any(
                np.any(np.asarray(w.velocity_m_per_s) != 0.0) for w in facing):
            raise SystemExit("the side-by-side supports still end planes in pairs, one of each material, along x or y")
        em = mats[scene.material_index(low[0].material)]
        pe = scene.interaction_for(pm.name, em.name)
        end_planes.append([axis, low[0].point_m[axis], high[0].point_m[axis], e_star_of(pm, em), g_star_of(pm, em),
                           pe.restitution, pe.static_friction])
    if len(sides) != 2 * len(end_planes):
        raise SystemExit("the side-by-side supports two platens (normals +z and -z) and end planes along x or y")

    e_star, g_star = e_star_of, g_star_of
    if tuple(top.normal) != (0.0, 0.0, -1.0) or tuple(bottom.normal) != (0.0, 0.0, 1.0):
        raise SystemExit("the side-by-side expects a bottom platen with normal +z and a top platen with normal -z")
    np.savez(
        path,
        position=st["position"], radius=st["radius"], mass=sim.mass_kg,
        bond_i=pairs[:, 0], bond_j=pairs[:, 1],
        kn=params["normal_stiffness_per_area_N_per_m3"], kt=params["shear_stiffness_per_area_N_per_m3"],
        rb=params["disk_radius_m"],
        dt=sim.dt_s, skin=sim.skin_m,
        pp=np.array([e_star(pm, pm), g_star(pm, pm), pp.restitution, pp.static_friction]),
        pw=np.array([e_star(pm, wm), g_star(pm, wm), pw.restitution, pw.static_friction]),
        bottom_z=bottom.point_m[2], top_z=top.point_m[2], top_vz=top.velocity_m_per_s[2],
        end_planes=np.array(end_planes, float).reshape(-1, 7),
    )


def e_star_of(a, b):
    return 1.0 / ((1 - a.poisson**2) / a.youngs_modulus_Pa + (1 - b.poisson**2) / b.youngs_modulus_Pa)


def g_star_of(a, b):
    return 1.0 / ((2 - a.poisson) / a.shear_modulus_Pa + (2 - b.poisson) / b.shear_modulus_Pa)


# --------------------------------------------------------------- LAMMPS side
def lammps_inputs(spec: dict, steps: int, sample: int, work: Path) -> Path:
    x, r, m = spec["position"], spec["radius"], spec["mass"]
    n = len(r)
    bi, bj = spec["bond_i"], spec["bond_j"]
    area = math.pi * spec["rb"] ** 2
    j_polar = 0.5 * math.pi * spec["rb"] ** 4
    i_bend = 0.5 * j_polar
    springs = np.stack([spec["kn"] * area, spec["kt"] * area, spec["kt"] * j_polar, spec["kn"] * i_bend], 1)
    kinds, bond_type = np.unique(np.round(springs, 12), axis=0, return_inverse=True)
    bond_type = bond_type.reshape(-1)
    density = m / (4.0 / 3.0 * math.pi * r**3)
    skin = float(spec["skin"])
    lo = x.min(axis=0) - 4 * r.max()
    hi = x.max(axis=0) + 4 * r.max()
    lo[2] = min(lo[2], float(spec["bottom_z"]) - r.max())
    hi[2] = max(hi[2], float(spec["top_z"]) + r.max())
    bonded = len(bi) > 0
    box = ["", f"{lo[0]:.12g} {hi[0]:.12g} xlo xhi", f"{lo[1]:.12g} {hi[1]:.12g} ylo yhi",
           f"{lo[2]:.12g} {hi[2]:.12g} zlo zhi", ""]
    if bonded:
        lines = ["tdem specimen for LAMMPS", "", f"{n} atoms", "1 atom types", f"{len(bi)} bonds",
                 f"{len(kinds)} bond types"] + box + ["Atoms # bpm/sphere", ""]
        # bpm/sphere atom line: id molecule type diameter density x y z
        lines += [f"{k + 1} 1 1 {2 * r[k]:.17g} {density[k]:.17g} {x[k, 0]:.17g} {x[k, 1]:.17g} {x[k, 2]:.17g}"
                  for k in range(n)]
        lines += ["", "Bonds", ""]
        lines += [f"{k + 1} {bond_type[k] + 1} {bi[k] + 1} {bj[k] + 1}" for k in range(len(bi))]
    else:
        # a granular packing: atom_style sphere, line id type diameter density x y z
        lines = ["tdem specimen for LAMMPS", "", f"{n} atoms", "1 atom types"] + box + ["Atoms # sphere", ""]
        lines += [f"{k + 1} 1 {2 * r[k]:.17g} {density[k]:.17g} {x[k, 0]:.17g} {x[k, 1]:.17g} {x[k, 2]:.17g}"
                  for k in range(n)]
    (work / "specimen.data").write_text("\n".join(lines) + "\n")

    ep, gp, rest_p, mu_p = spec["pp"]
    ew, gw, rest_w, mu_w = spec["pw"]

    def contact(e_s, g_s, rest, mu):
        xt = math.sqrt(8.0 * g_s / (2.0 * e_s))
        return (f"hertz {4.0 / 3.0 * e_s:.12g} {rest:.12g} tangential mindlin {8.0 * g_s:.12g} {xt:.12g} {mu:.12g} "
                "damping coeff_restitution")

    bond_lines = []
    for t, (kr, ks, kt, kb) in enumerate(kinds, start=1):
        # limits far above anything the compared window reaches: B stays << 1 (bpm/rotational sums the ratios)
        bond_lines.append(f"bond_coeff {t} {kr:.12g} {ks:.12g} {kt:.12g} {kb:.12g} "
                          f"{kr * 1e-2:.6g} {ks * 1e-2:.6g} {kt * 10:.6g} {kb * 10:.6g} 0 0 0 0")
    # ghosts must reach every bond partner; LAMMPS warns below 1.5 x the longest bond
    bond_len = np.linalg.norm(x[bj] - x[bi], axis=1).max() if len(bi) else 0.0
    ghost = max(2.0 * r.max() + skin, 1.5 * bond_len + skin)
    # a segment's end planes: one fix per axis, both planes (no force output needed)
    end_fixes = "".join(
        f"fix ends_{'xy'[int(axis)]} all wall/gran granular {contact(e_s, g_s, rest, mu)} "
        f"{'xy'[int(axis)]}plane {lo_m:.17g} {hi_m:.17g}\n"
        for axis, lo_m, hi_m, e_s, g_s, rest, mu in spec.get("end_planes", np.zeros((0, 7))))
    bond_block = ("bond_style bpm/rotational overlay/pair yes smooth no break no\n" + "\n".join(bond_lines)
                  if bonded else "")
    script = f"""# generated by benchmarks/lammps_side_by_side.py
units si
dimension 3
boundary m m f
{'atom_style bpm/sphere' if bonded else 'atom_style sphere'}
newton on off
comm_modify vel yes cutoff {ghost:.6g}
read_data specimen.data
{'special_bonds lj/coul 1 1 1' if bonded else ''}
pair_style granular
pair_coeff * * {contact(ep, gp, rest_p, mu_p)}
{bond_block}
neighbor {skin:.6g} bin
neigh_modify every 1 delay 0 check yes
timestep {float(spec['dt']):.17g}
fix integrate all {'nve/bpm/sphere' if bonded else 'nve/sphere'}
fix bottom all wall/gran granular {contact(ew, gw, rest_w, mu_w)} zplane {float(spec['bottom_z']):.17g} NULL contacts
variable dz equal {float(spec['top_vz']):.17g}*time
region platen plane 0 0 {float(spec['top_z']):.17g} 0 0 -1 side in move NULL NULL v_dz units box
fix top all wall/gran/region granular {contact(ew, gw, rest_w, mu_w)} region platen contacts
{end_fixes}compute ftop all reduce sum f_top[4]
compute fbot all reduce sum f_bottom[4]
variable ftop equal -c_ftop
variable fbot equal c_fbot
thermo_style custom step time v_ftop v_fbot
thermo_modify format float %.12g norm no
thermo {sample}
run {steps}
"""
    path = work / "in.specimen"
    path.write_text(script)
    return path


def run_lammps(work: Path, ranks: int, timeout_s: float) -> dict:
    # the lmp and the mpiexec of the same MPI: pip's lammps and mpich sit beside this Python (a
    # system mpiexec, e.g. Open MPI brought by Debian's liggghts, refuses root and cannot start
    # pip's MPICH build)
    here = Path(sys.executable).parent
    lmp = str(here / "lmp") if (here / "lmp").exists() else shutil.which("lmp")
    mpiexec = str(here / "mpiexec") if (here / "mpiexec").exists() else shutil.which("mpiexec")
    env = dict(os.environ)
    lib = str(Path(sys.executable).resolve().parent.parent / "lib")
    venv_lib = str(Path(sys.executable).parent.parent / "lib")
    env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (venv_lib, lib, env.get("LD_LIBRARY_PATH", "")) if p)
    env["OMP_NUM_THREADS"] = "1"
    log = work / f"log.lammps.{ranks}"
    cmd = [mpiexec, "-n", str(ranks), lmp, "-in", "in.specimen", "-log", log.name, "-screen", "none"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=timeout_s)
    wall_s = time.perf_counter() - t0
    text = log.read_text() if log.exists() else ""
    if proc.returncode != 0:
        tail = (text + proc.stdout + proc.stderr).strip().splitlines()[-15:]
        raise RuntimeError(f"LAMMPS with {ranks} rank(s) failed (exit {proc.returncode}):\n" + "\n".join(tail))
    loop = re.search(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", text)
    rows = []
    in_thermo = False
    for line in text.splitlines():
        if line.split()[:2] == ["Step", "Time"]:
            in_thermo = True
            continue
        if line.startswith("Loop time"):
            in_thermo = False
        if in_thermo:
            parts = line.split()
            # warnings may interleave with the thermo rows
            if len(parts) == 4 and re.fullmatch(r"\d+", parts[0]):
                rows.append([float(p) for p in parts])
    rows = np.array(rows)
    breakdown = {}
    for name in ("Pair", "Bond", "Neigh", "Comm", "Output", "Modify", "Other"):
        mt = re.search(rf"^{name}\s*\|\s*([0-9.eE+-]+)\s*\|\s*([0-9.eE+-]+)\s*\|\s*([0-9.eE+-]+)\s*\|[^|]*\|\s*"
                       rf"([0-9.eE+-]+)", text, re.M)
        if mt:
            breakdown[name] = {"avg_s": float(mt.group(2)), "percent": float(mt.group(4))}
    cpu_use = re.search(r"([0-9.]+)% CPU use with", text)
    neigh = re.search(r"Dangerous builds = (\d+)", text)
    builds = re.search(r"Neighbor list builds = (\d+)", text)
    loop_s, nproc, steps, atoms = float(loop.group(1)), int(loop.group(2)), int(loop.group(3)), int(loop.group(4))
    return {
        "ranks": nproc,
        "loop_s": loop_s,
        "process_wall_s": wall_s,
        "timed_steps": steps,
        "n_atoms": atoms,
        "steps_per_s": steps / loop_s,
        "particle_steps_per_s": atoms * steps / loop_s,
        "cpu_use_percent": float(cpu_use.group(1)) if cpu_use else None,
        "neighbour_builds": int(builds.group(1)) if builds else None,
        "dangerous_builds": int(neigh.group(1)) if neigh else None,
        "time_breakdown": breakdown,
        "time_s": rows[:, 1].tolist() if len(rows) else [],
        "top_force_N": rows[:, 2].tolist() if len(rows) else [],
        "bottom_force_N": rows[:, 3].tolist() if len(rows) else [],
        "command": " ".join(["mpiexec", "-n", str(ranks), "lmp", "-in", "in.specimen"]),
    }


# ---------------------------------------------------------------- comparing
def compare_curves(t_a, f_a, t_b, f_b, floor_fraction=0.1) -> dict:
    """Relative difference of two platen-force histories on their common sample times.

    Points where the reference force is below ``floor_fraction`` of its largest
    value are left out (first touch: relative errors of tiny forces mean
    nothing).
    """
    t_a, f_a, t_b, f_b = map(np.asarray, (t_a, f_a, t_b, f_b))
    if len(t_a) < 2 or len(t_b) < 2:
        return {"points": 0}
    t_end = min(t_a[-1], t_b[-1])
    grid = t_a[t_a <= t_end * (1.0 + 1e-9)]  # LAMMPS prints times to 12 digits
    fa = np.interp(grid, t_a, f_a)
    fb = np.interp(grid, t_b, f_b)
    keep = np.abs(fa) >= floor_fraction * np.max(np.abs(fa))
    if not np.any(keep):
        return {"points": 0}
    rel = (fb[keep] - fa[keep]) / fa[keep]
    # secant stiffness over the last quarter of the window: a slope, insensitive to the first-touch time
    q = grid >= grid[0] + 0.75 * (grid[-1] - grid[0])
    slope_a = np.polyfit(grid[q], fa[q], 1)[0] if q.sum() >= 2 else float("nan")
    slope_b = np.polyfit(grid[q], fb[q], 1)[0] if q.sum() >= 2 else float("nan")
    # least-squares force-travel slope over the whole loaded window: averages out the
    # oscillations of the dynamic loading, which a pointwise ratio does not
    slope_all_a = np.polyfit(grid[keep], fa[keep], 1)[0] if keep.sum() >= 2 else float("nan")
    slope_all_b = np.polyfit(grid[keep], fb[keep], 1)[0] if keep.sum() >= 2 else float("nan")
    return {
        "points": int(keep.sum()),
        "mean_force_ratio": float(np.mean(fb[keep]) / np.mean(fa[keep])),
        "slope_ratio_loaded_window": float(slope_all_b / slope_all_a) if slope_all_a else float("nan"),
        "force_end_tdem_N": float(fa[-1]),
        "force_end_lammps_N": float(fb[-1]),
        "max_abs_rel_diff": float(np.max(np.abs(rel))),
        "rms_rel_diff": float(np.sqrt(np.mean(rel**2))),
        "rel_diff_at_end": float((fb[-1] - fa[-1]) / fa[-1]),
        "slope_ratio_last_quarter": float(slope_b / slope_a) if slope_a else float("nan"),
    }


def plot_curves(path: Path, tdem_runs: dict, lammps_runs: dict, top_vz: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for k, r in tdem_runs.items():
        ax.plot(np.asarray(r["time_s"]) * abs(top_vz) * 1e3, r["top_force_N"], label=f"tdem, {k} thread(s)",
                lw=2 if k == min(tdem_runs) else 1)
    for k, r in lammps_runs.items():
        ax.plot(np.asarray(r["time_s"]) * abs(top_vz) * 1e3, r["top_force_N"], "--",
                label=f"LAMMPS, {k} rank(s)")
    ax.set_xlabel("platen travel (mm)")
    ax.set_ylabel("top platen force (N)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    from tdem.io import write_png

    write_png(fig, path)
    plt.close(fig)


def lammps_available() -> str | None:
    """None when lmp, mpiexec and the needed styles are usable, else what is missing."""
    exe = Path(sys.executable).parent
    if not (shutil.which("lmp") or (exe / "lmp").exists()):
        return "no `lmp` executable (pip install lammps mpich into the venv)"
    if not (shutil.which("mpiexec") or (exe / "mpiexec").exists()):
        return "no `mpiexec` (pip install mpich into the venv)"
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="mini scene, fewer steps")
    p.add_argument("--packing", type=int, default=None, metavar="N",
                   help="instead of a stalk: the no-bond packing case of benchmarks/run.py with about N spheres "
                        "(LAMMPS GRANULAR alone; default steps 1000)")
    p.add_argument("--scene", default=None, help="scene TOML (default scenes/orss_coarse.toml; --quick: orss_mini)")
    p.add_argument("--set", action="append", default=None, metavar="KEY=VALUE", help="extra scene override")
    p.add_argument("--steps", type=int, default=None, help="steps run by both codes (default 3000; --quick 400)")
    p.add_argument("--sample", type=int, default=None, help="force sample interval in steps (default 50)")
    p.add_argument("--threads", default="1,2", help="thread / rank counts to compare (default 1,2)")
    p.add_argument("--out", default=None, metavar="FILE.json")
    p.add_argument("--workdir", default=None, help="keep the LAMMPS inputs and logs here")
    p.add_argument("--timeout", type=float, default=900.0, help="limit per run in seconds")
    p.add_argument("--repeats", type=int, default=1,
                   help="runs of each code and thread count, interleaved; the median is reported (default 1)")
    p.add_argument("--split-run", action="store_true",
                   help="on more than one thread, tdem splits the run between its threads (simulation.cpu_workers)")
    p.add_argument("--tdem-worker", dest="worker_threads", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--packing-order", choices=("as_built", "spatial"), default="as_built",
                   help="--packing: number the spheres as built (a lattice) or along a space-filling curve")
    p.add_argument("--export", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.packing and args.worker_threads is None and (args.scene or args.set or args.quick):
        raise SystemExit("--packing builds its own specimen; leave out --scene, --set and --quick")
    args.scene = args.scene or str(common.REPO / "scenes" / ("orss_mini.toml" if args.quick else "orss_coarse.toml"))
    args.steps = args.steps or (400 if args.quick else (1000 if args.packing else 3000))
    args.sample = args.sample or 50
    if args.worker_threads is not None:
        return tdem_worker(args)

    counts = [int(c) for c in args.threads.split(",") if c.strip()]
    started = common.now_utc()
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="tdem_lammps_"))
    work.mkdir(parents=True, exist_ok=True)
    report = {
        "benchmark": ("tdem vs LAMMPS GRANULAR, same packing (no bonds)" if args.packing
                      else "tdem vs LAMMPS BPM, same bonded specimen"),
        "date_utc": started,
        "command": common.command_line(),
        "scene": (f"benchmarks/run.py packing case, about {args.packing} spheres" if args.packing else
                  str(Path(args.scene).resolve().relative_to(common.REPO)) if Path(args.scene).resolve().is_relative_to(
                      common.REPO) else args.scene),
        "scene_sha256": None if args.packing else __import__("hashlib").sha256(Path(args.scene).read_bytes()).hexdigest()[:12],
        "overrides_both": (["rolling friction 0", "gravity 0"] if args.packing else COMPARE_OVERRIDES + (args.set or [])),
        "tdem_split_run": bool(args.split_run),
        "steps": args.steps,
        "sample_interval_steps": args.sample,
        "machine": common.machine(None),
        "load_average_start": os.getloadavg(),
    }

    def run_tdem(threads: int, export: bool) -> dict:
        more = ["--scene", args.scene, "--steps", str(args.steps), "--sample", str(args.sample)]
        if args.packing:
            more += ["--packing", str(args.packing), "--packing-order", args.packing_order]
        for s in args.set or []:
            more += ["--set", s]
        if args.split_run:
            more.append("--split-run")
        if export:
            more.append("--export")
        out = run_tdem_worker(work, threads, more, args.timeout)
        print(f"[tdem {threads} thread(s)] {out['steps_per_s']:.1f} steps/s", file=sys.stderr)
        return out

    # the first tdem run also writes the specimen for LAMMPS
    first = run_tdem(counts[0], export=True)
    missing = lammps_available()
    spec = dict(np.load(work / "specimen.npz"))
    report["specimen"] = {"n_particles": int(len(spec["radius"])), "n_bonds": int(len(spec["bond_i"])),
                          "dt_s": float(spec["dt"]), "neighbour_skin_m": float(spec["skin"])}
    if missing:
        report["lammps"] = {"skipped": missing}
    else:
        lammps_inputs(spec, args.steps, args.sample, work)
        report["lammps_input"] = (work / "in.specimen").read_text()

    # tdem and LAMMPS alternate, so a burst of other load on the machine hits both alike
    tdem_all = {k: [] for k in counts}
    lammps_all = {k: [] for k in counts}
    for rep in range(args.repeats):
        for threads in counts:
            tdem_all[threads].append(first if (rep == 0 and threads == counts[0]) else run_tdem(threads, False))
            if missing:
                continue
            try:
                lr = run_lammps(work, threads, args.timeout)
            except (RuntimeError, subprocess.TimeoutExpired) as err:
                report.setdefault("lammps_errors", {})[str(threads)] = str(err)
                print(err, file=sys.stderr)
                continue
            lammps_all[threads].append(lr)
            print(f"[LAMMPS {threads} rank(s)] {lr['steps_per_s']:.1f} steps/s", file=sys.stderr)

    def median_run(runs):
        """The run with the median speed (the lower middle one for an even count), with all speeds listed."""
        ranked = sorted(runs, key=lambda r: r["steps_per_s"])
        chosen = dict(ranked[(len(ranked) - 1) // 2])
        chosen["steps_per_s_all_repeats"] = [r["steps_per_s"] for r in runs]
        chosen["cpu_use_percent_all_repeats"] = [r.get("cpu_use_percent") for r in runs]
        return chosen

    tdem_runs = {k: median_run(v) for k, v in tdem_all.items() if v}
    lammps_runs = {k: median_run(v) for k, v in lammps_all.items() if v}
    report["repeats"] = args.repeats
    report["tdem"] = {str(k): v for k, v in tdem_runs.items()}
    if not missing:
        report["lammps"] = {str(k): v for k, v in lammps_runs.items()}

    # agreement of the elastic platen force, and throughput ratios at equal thread counts
    ref = tdem_runs[counts[0]]
    report["agreement"] = {}
    for ranks, lr in lammps_runs.items():
        report["agreement"][f"lammps_{ranks}_vs_tdem_{counts[0]}"] = compare_curves(
            ref["time_s"], ref["top_force_N"], lr["time_s"], lr["top_force_N"])
    for threads, tr in tdem_runs.items():
        if threads != counts[0]:
            report["agreement"][f"tdem_{threads}_vs_tdem_{counts[0]}"] = compare_curves(
                ref["time_s"], ref["top_force_N"], tr["time_s"], tr["top_force_N"])
    report["throughput_ratio_tdem_over_lammps"] = {
        str(k): tdem_runs[k]["steps_per_s"] / lammps_runs[k]["steps_per_s"]
        for k in counts if k in tdem_runs and k in lammps_runs
    }
    report["load_average_end"] = os.getloadavg()
    report["workdir"] = str(work)

    print(f"specimen: {report['specimen']['n_particles']} spheres, {report['specimen']['n_bonds']} bonds, "
          f"dt {report['specimen']['dt_s']:.4g} s, {args.steps} steps")
    print(f"{'code':8} {'threads':>7} {'steps/s':>9} {'particle-steps/s':>17} {'force at end (N)':>17} {'CPU use':>8}")
    for k, r in tdem_runs.items():
        print(f"{'tdem':8} {k:7d} {r['steps_per_s']:9.1f} {r['particle_steps_per_s']:17.4g} "
              f"{r['top_force_N'][-1]:17.5g} {r['cpu_use_percent']:7.0f}%")
    for k, r in lammps_runs.items():
        print(f"{'LAMMPS':8} {k:7d} {r['steps_per_s']:9.1f} {r['particle_steps_per_s']:17.4g} "
              f"{r['top_force_N'][-1] if r['top_force_N'] else float('nan'):17.5g} "
              f"{r['cpu_use_percent'] if r['cpu_use_percent'] is not None else float('nan'):7.0f}%")
    for k, v in report["throughput_ratio_tdem_over_lammps"].items():
        print(f"throughput tdem / LAMMPS at {k} thread(s)/rank(s): {v:.3f}")
    for name, a in report["agreement"].items():
        if a.get("points"):
            print(f"platen force {name}: max |rel diff| {a['max_abs_rel_diff']:.3%}, rms {a['rms_rel_diff']:.3%}, "
                  f"mean force ratio {a['mean_force_ratio']:.4f}, "
                  f"slope ratio (loaded window) {a['slope_ratio_loaded_window']:.4f}")
    if args.out:
        common.write_json(args.out, report)
        if lammps_runs:
            plot_curves(Path(args.out).with_suffix(".png"), tdem_runs, lammps_runs, float(spec["top_vz"]))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
