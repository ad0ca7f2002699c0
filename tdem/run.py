"""`tdem run`: drive one Simulation to its end and write its outputs.

Outputs (all written atomically; see ``tdem.io``):

- ``walls.csv``: ``time_s,wall,fx_N,fy_N,fz_N`` — force exerted on each wall
  by the particles, one row per wall per output interval;
- ``curve.csv`` (when a wall has ``role = "loading"``):
  ``time_s,displacement_mm,force_N,intact_bonds,kinetic_energy_J`` — the
  loading platen's travel since first contact and the reaction on it;
- ``curve.png``: force and intact bonds against displacement;
- ``final_state.npz``: per-particle ``position, velocity, angular_velocity,
  radius, material, region`` (and bond arrays when there are bonds);
- ``summary.json``: counts, time step, throughput, rupture, yield point, quasi-static check;
  ``"complete": false`` when the run was interrupted or blew up.

Quasi-static indicator: the largest kinetic energy of the particles divided by
the work the loading platen has done so far; above
``output.quasi_static_warning_ratio`` the run warns that inertia is in the
force (slow the platen, or lower the density scaling).
"""
from __future__ import annotations

import contextlib
import signal
import sys
import time
from pathlib import Path

import numpy as np

from tdem import io as tio
from tdem.output import curve as files
from tdem.errors import SceneError, SimulationAborted

# a particle faster than this has blown up (m/s): nothing in a compression test
# or a settling pile moves at a fraction of it
RUNAWAY_SPEED_M_PER_S = 1.0e3


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="run a scene headless and write its outputs",
                              description="Run a scene headless: progress on screen, outputs in --out.")
    p.add_argument("scene", help="scene file (TOML)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set bond.disk_radius='0.8 mm' (repeatable)")
    p.add_argument("--snapshots", type=int, default=None, metavar="N",
                   help="save N snapshots for `tdem view RUN_DIR` (default: output.snapshots)")
    p.add_argument("--vtk", type=int, default=None, metavar="N",
                   help="write N VTU snapshots and a .pvd series for ParaView (default: output.vtk)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cli_run)


def _cli_run(args) -> int:
    from tdem.engine.engine import claim_machine
    from tdem.scene import load_scene

    claim_machine()   # one run in this process: split it between idle cores (engine.SPLIT_FROM_PARTICLES)

    scene = load_scene(args.scene, args.overrides)
    summary = run_scene(scene, args.out, progress=not args.quiet, snapshots=args.snapshots, vtk=args.vtk)
    _print_summary(summary, args.out)
    return 0 if summary.get("complete") else 3


def run_scene_file(scene_path, out_dir, overrides=None, progress: bool = False) -> dict:
    """Load, run and write one scene; the entry point of DOE sweeps."""
    from tdem.scene import load_scene

    scene = load_scene(scene_path, list(overrides or []))
    return run_scene(scene, out_dir, progress=progress)


@contextlib.contextmanager
def _sigterm_as_ctrl_c():
    """Inside, SIGTERM behaves like Ctrl-C (flush the outputs and stop); the old handler comes back after."""
    def on_term(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread (sweep worker threads)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_scene(scene, out_dir, progress: bool = True, snapshots=None, vtk=None, simulation=None) -> dict:
    """Run a loaded Scene to its end; return the summary (also in summary.json)."""
    from tdem.engine.simulation import Simulation

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # a previous summary would look like this run's result until the new one lands
    (out / "summary.json").unlink(missing_ok=True)
    with _sigterm_as_ctrl_c():
        # interrupted or failed before the first step: nothing was computed, nothing is written
        t_build = time.perf_counter()
        sim = simulation or Simulation(scene)
        build_s = time.perf_counter() - t_build
        recorder = Recorder(sim, out, snapshots=scene.output.snapshots if snapshots is None else snapshots,
                            vtk=scene.output.vtk if vtk is None else vtk)
        t0 = time.perf_counter()
        error = _advance(sim, recorder, t0, progress)
    wall_time = time.perf_counter() - t0
    summary = recorder.finish(wall_time_s=wall_time, build_time_s=build_s, error=error)
    if error is not None:
        if error.startswith("interrupted"):
            raise KeyboardInterrupt
        raise SimulationAborted(f"{error}; partial outputs in {out} are marked incomplete")
    return summary


def _advance(sim, recorder: "Recorder", t0: float, progress: bool):
    """Step ``sim`` to its end, sampling as ``recorder`` asks; the error that stopped it, or None."""
    bar = None
    try:
        total = sim.end_step
        if progress and np.isfinite(total):
            from tqdm import tqdm

            bar = tqdm(total=int(total), unit="step", dynamic_ncols=True, file=sys.stderr,
                       desc=f"{sim.n_particles} particles")
        recorder.sample()
        while not sim.finished:
            done = sim.step(recorder.steps_to_next_sample())
            if done == 0:
                break
            recorder.sample()
            if bar is not None:
                elapsed = time.perf_counter() - t0
                bar.update(done)
                bar.set_postfix_str(f"t={sim.time_s * 1e3:.3f} ms, "
                                    f"{sim.n_particles * sim.steps / max(elapsed, 1e-9):.3g} particle-steps/s, "
                                    f"bonds {recorder.last_intact}", refresh=False)
    except KeyboardInterrupt:
        return "interrupted (Ctrl-C or SIGTERM)"
    except SimulationAborted as exc:
        return str(exc)
    finally:
        if bar is not None:
            bar.close()
    return None


def run_ensemble(scenes, out_dirs, progress: bool = False) -> list:
    """Run scenes as one batched ensemble; each gets the outputs of `tdem run` in its own folder.

    The members advance together (:class:`tdem.engine.ensemble.Ensemble`) and
    each is sampled at exactly the steps a run of its own would sample, so its
    curve, final state and summary numbers are those of :func:`run_scene`
    (bitwise on the CPU in f64). Returns, per scene, its summary dict, or the
    SimulationAborted that ended it (its partial outputs are marked
    incomplete); one member failing does not stop the others.
    """
    from tdem.engine.ensemble import Ensemble

    outs = [Path(d) for d in out_dirs]
    if len(outs) != len(scenes):
        raise ValueError("run_ensemble needs one output folder per scene")
    for o in outs:
        o.mkdir(parents=True, exist_ok=True)
        (o / "summary.json").unlink(missing_ok=True)
    with _sigterm_as_ctrl_c():
        t_build = time.perf_counter()
        ens = Ensemble(scenes)
        run = _EnsembleRun(ens, outs, time.perf_counter() - t_build)
        run.advance(progress)
    return run.results


class _EnsembleRun:
    """The members of one ensemble, their recorders and how each one ended."""

    def __init__(self, ens, outs, build_s: float):
        self.ens = ens
        self.outs = outs
        self.build_s = build_s
        self.recs = [Recorder(m, o, snapshots=0, vtk=0) for m, o in zip(ens.members, outs)]
        self.t0 = time.perf_counter()
        self.info = {"size": len(outs), "particles": int(ens.n_particles), "build_time_s": build_s,
                     "kernel": ens.engine.kernel, "cpu_threads": int(ens.engine.threads)}
        self.results: list = [None] * len(outs)

    def close(self, r: int, error=None) -> None:
        """Member ``r`` has ended: write its outputs, keep its summary (or its error)."""
        self.ens.retire(r, error)
        info = dict(self.info, index=r, batch_wall_time_s=time.perf_counter() - self.t0)
        summary = self.recs[r].finish(wall_time_s=info["batch_wall_time_s"], build_time_s=self.build_s,
                                      error=error, extra={"batch": info})
        self.results[r] = summary if error is None else SimulationAborted(
            f"{error}; partial outputs in {self.outs[r]} are marked incomplete")

    def sample(self, r: int) -> None:
        try:
            self.recs[r].sample()
        except SimulationAborted as exc:
            self.close(r, str(exc))

    def advance(self, progress: bool) -> None:
        """Step the members together to their ends; a member closes when it finishes or fails."""
        ens, n = self.ens, len(self.outs)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=int(sum(m.end_step for m in ens.members)), unit="step", dynamic_ncols=True,
                       file=sys.stderr, desc=f"batch of {n}")
        try:
            for r in range(n):
                self.sample(r)
            while self._step(bar):
                pass
        except KeyboardInterrupt:
            for r in range(n):
                if self.results[r] is None:
                    self.close(r, "interrupted (Ctrl-C or SIGTERM)")
            raise
        finally:
            if bar is not None:
                bar.close()

    def _step(self, bar) -> bool:
        """Close the finished members, then step the live ones to the next sample; False when all ended."""
        ens = self.ens
        live = [r for r in ens.live if self.results[r] is None]
        for r in range(len(self.outs)):
            if self.results[r] is None and r not in live:   # finished (its last sample is taken)
                self.close(r, ens.errors.get(r))
        if not live:
            return False
        target = {r: ens.members[r].steps + self.recs[r].steps_to_next_sample() for r in live}
        done = ens.step(min(target[r] - ens.members[r].steps for r in live))
        if done == 0:
            return False
        for r in live:
            if self.results[r] is not None:
                continue
            if r in ens.errors:
                self.close(r, ens.errors[r])
            elif ens.members[r].steps == target[r] or ens.members[r].finished:
                self.sample(r)
        if bar is not None:
            bar.update(done * len(live))
            bar.set_postfix_str(f"{len(live)} running, {ens.n_particles} particles", refresh=False)
        return True


class Recorder:
    """Samples a running Simulation and writes every output of `tdem run`."""

    def __init__(self, sim, out: Path, snapshots: int = 0, vtk: int = 0):
        self.sim = sim
        self.out = out
        scene = sim.scene
        cfg = scene.simulation
        total_steps = sim.end_step
        if not np.isfinite(total_steps):
            raise SceneError(f"{scene.source_path or 'scene'}: nothing ends this run; set simulation.duration "
                             "or give a wall role = \"loading\" with stop_displacement")
        interval = cfg.output_interval_s or (total_steps * sim.dt_s / 200.0)
        self.sample_every = max(1, int(round(interval / sim.dt_s)))
        self.total_steps = int(total_steps)
        self.wall_rows = []
        self.curve_rows = []
        self.ke_max = 0.0
        self.work_J = 0.0
        self.last_intact = sim.n_intact_bonds()
        self.loading = sim.loading_wall
        self.n_snap = int(snapshots or 0)
        self.n_vtk = int(vtk or 0)
        self.snap_steps = self._marks(self.n_snap)
        self.vtk_steps = self._marks(self.n_vtk)
        self.snapshot_writer = None
        self.vtk_entries = []
        if self.n_snap:
            from tdem.output.snapshots import SnapshotWriter

            self.snapshot_writer = SnapshotWriter(out / "snapshots", sim)
        self.initial_bonds = sim.n_bonds
        from tdem.prepare import initial_contact_state

        # resting contacts a packing starts with (a settled packing from another code, a dense pith)
        self.initial_contacts = initial_contact_state(scene, sim.assembly)
        wall = scene.walls[self.loading] if self.loading is not None else None
        self.stop_after_rupture_mm = (None if wall is None or wall.stop_after_rupture_m is None
                                      else 1e3 * wall.stop_after_rupture_m)
        self.stopped_after_rupture = False
        self.peak_force_N = 0.0             # the largest force so far (cheap test before the rupture rule)
        self.has_fallen = False             # the force has once fallen drop_fraction below its peak

    def _marks(self, n: int) -> list:
        if n <= 0:
            return []
        return sorted(set(int(round(k * self.total_steps / max(n - 1, 1))) for k in range(n)))

    def steps_to_next_sample(self) -> int:
        s = self.sim.steps
        nxt = (s // self.sample_every + 1) * self.sample_every
        for marks in (self.snap_steps, self.vtk_steps):
            later = [m for m in marks if m > s]
            if later:
                nxt = min(nxt, later[0])
        return max(1, min(nxt, self.total_steps) - s)

    def sample(self) -> None:
        sim = self.sim
        t = sim.time_s
        forces = sim.wall_forces_N()
        ke = sim.kinetic_energy_J()
        if not (np.all(np.isfinite(forces)) and np.isfinite(ke)):
            raise SimulationAborted(self._blowup("forces or energies became NaN/inf"))
        vmax = float(np.sqrt(2.0 * ke / float(np.min(sim.mass_kg))))
        if vmax > RUNAWAY_SPEED_M_PER_S:
            st = sim.state()
            speed = np.linalg.norm(st["velocity"], axis=1)
            if speed.max() > RUNAWAY_SPEED_M_PER_S:
                raise SimulationAborted(self._blowup(f"a particle reached {speed.max():.3g} m/s"))
        if sim.steps % self.sample_every == 0 or sim.steps >= self.total_steps or sim.steps == 0:
            for k, name in enumerate(sim.wall_names):
                self.wall_rows.append((t, name, *forces[k]))
            if self.loading is not None:
                disp = sim.loading_displacement_m()
                f = sim.loading_force_N()
                intact = sim.n_intact_bonds()
                if self.curve_rows:
                    d_prev, f_prev = self.curve_rows[-1][1] * 1e-3, self.curve_rows[-1][2]
                    self.work_J += 0.5 * (f + f_prev) * (disp - d_prev)
                if sim.steps >= sim.settle_steps:   # the settling release is not the test's inertia
                    self.ke_max = max(self.ke_max, ke)
                self.curve_rows.append((t, disp * 1e3, f, intact, ke))
                self.last_intact = intact
                if self.stop_after_rupture_mm is not None:
                    self._stop_if_ruptured()
        if sim.steps in self.snap_steps and self.snapshot_writer is not None:
            self.snapshot_writer.write(sim, displacement_mm=sim.loading_displacement_m() * 1e3,
                                       force_N=sim.loading_force_N())
        if sim.steps in self.vtk_steps:
            from tdem.output.vtk import walls_from_sim, write_vtu_snapshot

            self.vtk_entries.append(write_vtu_snapshot(self.out / "vtk", len(self.vtk_entries), t, sim.state(),
                                                       sim.bonds() if sim.n_bonds else None, walls_from_sim(sim)))

    def _stop_if_ruptured(self) -> None:
        """End the run once the curve so far has a rupture that the summary will report, the
        platen is stop_after_rupture past its peak, and the force has not climbed back above it.

        The rupture is the summary's own rule on exactly the rows recorded so far, which are
        the rows the summary will read, so the run reports that rupture. The rows up to the
        stop are those of the whole stroke (the run is deterministic); the whole stroke would
        report another rupture only if its force later rose past 1 / min_force_fraction (5x)
        this peak. A fall the force climbs back over within the margin (a first-touch chatter
        peak) does not stop the run: the later rise decides, as it does on the whole stroke.
        """
        disp_mm, f = self.curve_rows[-1][1], self.curve_rows[-1][2]
        self.peak_force_N = max(self.peak_force_N, f)
        drop = self.sim.scene.output.rupture_drop_fraction
        if disp_mm <= 0.0 or not self.has_fallen and f > (1.0 - drop) * self.peak_force_N:
            return                           # no fall yet: nothing to look for
        self.has_fallen = True
        from tdem.measure.curve import find_rupture

        rows = np.array([r[1:3] for r in self.curve_rows if r[1] > 0.0], float)
        rup = find_rupture(rows[:, 0], rows[:, 1], drop_fraction=drop) if len(rows) >= 3 else None
        if rup is None or disp_mm < rup.displacement_mm + self.stop_after_rupture_mm - 1e-9:
            return
        if rows[:, 1][rows[:, 0] > rup.displacement_mm].max(initial=-np.inf) > rup.force_N:
            return                           # it recovered: not the fall that ends the test
        self.stopped_after_rupture = True
        self.sim.end_now()

    def _blowup(self, what: str) -> str:
        sim = self.sim
        return (f"numerical blow-up at step {sim.steps} (t = {sim.time_s:.4g} s): {what}; likely causes: a time "
                f"step too large for the stiffest contact or bond (dt = {sim.dt_s:.3g} s, Rayleigh "
                f"{sim.rayleigh_dt_s:.3g} s, bond {sim.bond_dt_s:.3g} s), a stiffness far above the material's, or "
                "particles overlapping at the start")

    def finish(self, wall_time_s: float, build_time_s: float, error=None, extra=None) -> dict:
        from tdem.engine.runtime import backend_of_arch, device_name

        sim = self.sim
        scene = sim.scene
        out = self.out
        complete = error is None
        files.write_wall_forces(out / "walls.csv", self.wall_rows)
        files.write_final_state(out / "final_state.npz", sim.state(), sim.bonds() if sim.n_bonds else None)
        summary = {
            "complete": complete,
            "error": error,
            "scene": str(scene.source_path) if scene.source_path else None,
            "scene_hash": _scene_hash(scene),
            "backend": backend_of_arch(sim.arch),      # what ran: cpu, cuda or vulkan
            "arch": sim.arch,
            "device": device_name(),
            "precision": scene.simulation.precision,
            "n_particles": sim.n_particles,
            "n_walls": sim.n_walls,
            "steps": sim.steps,
            "simulated_time_s": sim.time_s,
            "dt_s": sim.dt_s,
            "rayleigh_dt_s": sim.rayleigh_dt_s,
            "bond_dt_s": sim.bond_dt_s if np.isfinite(sim.bond_dt_s) else None,
            "build_time_s": build_time_s,
            "wall_time_s": wall_time_s,
            "particle_steps_per_s": sim.n_particles * sim.steps / max(wall_time_s, 1e-12),
            "neighbour_rebuilds": sim.n_rebuilds,
            "neighbour_skin_m": sim.model.skin_m,
            # simulation.adaptive_skin widens it while rebuilds come every few steps (engine/skin.py)
            "largest_neighbour_skin_m": sim.engine.largest_skin_m(sim.replica),
            # the run ended stop_after_rupture past the rupture peak, before its stop_displacement
            "stopped_after_rupture": self.stopped_after_rupture,
        }
        stalk = sim.assembly.info.get("stalk")
        if stalk:
            summary["stalk"] = {k: v for k, v in stalk.items() if not isinstance(v, (list, dict))}
            summary["solid_fraction"] = stalk.get("pith_solid_fraction")
        if sim.n_bonds or scene.bond is not None:
            b = sim.bonds()
            from tdem.engine.bond_law import BREAK_MODES, MODE_INTACT

            modes = {name: int(np.count_nonzero(b.break_mode == code)) for code, name in BREAK_MODES.items()
                     if code != MODE_INTACT}
            from tdem.specimen.bonds import bond_statistics

            counts = bond_statistics(np.stack([b.i, b.j], axis=1), sim.n_particles, sim.assembly.region)
            summary.update(n_bonds=len(b), n_bonds_broken=int(np.count_nonzero(~b.intact)),
                           bonds_per_particle=counts["bonds_per_particle"],
                           coordination_number=counts["coordination_number"],
                           bonds_by_region={k[len("n_bonds_"):]: v for k, v in counts.items()
                                            if k.startswith("n_bonds_")},
                           contact_radius_factor=scene.bond.contact_radius_factor if scene.bond else None,
                           bonds_broken_by_mode=modes)
        if self.initial_contacts is not None:
            summary["initial_contacts"] = self.initial_contacts
        if self.loading is not None:
            files.write_curve(out / "curve.csv", self.curve_rows)
            summary["end_displacement_mm"] = self.curve_rows[-1][1] if self.curve_rows else None
            summary.update(self._curve_summary())
            if self.curve_rows:
                files.plot_curve(self.curve_rows, summary, out / "curve.png")
        if self.snapshot_writer is not None:
            self.snapshot_writer.close()
        if self.vtk_entries:
            from tdem.output.vtk import write_pvd

            write_pvd(out / "vtk", self.vtk_entries)
        summary.update(extra or {})
        tio.write_json(out / "summary.json", summary)
        return summary

    def _curve_summary(self) -> dict:
        from tdem.measure.curve import find_rupture, find_yield, initial_stiffness

        scene = self.sim.scene
        rows = np.array([r[:3] for r in self.curve_rows], float) if self.curve_rows else np.zeros((0, 3))
        res = {"rupture_force_N": None, "rupture_displacement_mm": None,
               "peak_force_N": float(rows[:, 2].max()) if len(rows) else None,
               "rupture_drop_fraction": scene.output.rupture_drop_fraction}
        touched = rows[rows[:, 1] > 0] if len(rows) else rows
        if len(touched) >= 3:
            rup = find_rupture(touched[:, 1], touched[:, 2], drop_fraction=scene.output.rupture_drop_fraction)
            if rup is not None:
                res["rupture_force_N"] = float(rup.force_N)
                res["rupture_displacement_mm"] = float(rup.displacement_mm)
            res.update(initial_stiffness_N_per_mm=None, yield_force_N=None, yield_displacement_mm=None)
            try:
                res["initial_stiffness_N_per_mm"] = float(initial_stiffness(
                    touched[:, 1], touched[:, 2], drop_fraction=scene.output.rupture_drop_fraction))
                # a stalk that yields rather than snaps has no 15 % drop: its knee is reported beside it
                knee = find_yield(touched[:, 1], touched[:, 2])
            except ValueError:
                knee = None
            if knee is not None:
                res.update(yield_force_N=float(knee.force_N), yield_displacement_mm=float(knee.displacement_mm))
        # the specimen must be at rest when the platen arrives: bonds broken and kinetic
        # energy left at the first sample with the platen touching
        contact = next((k for k, row in enumerate(self.curve_rows) if row[1] > 0.0), None)
        if contact is not None:
            row = self.curve_rows[contact]
            if self.sim.n_bonds:
                broke = self.sim.bonds().break_time_s
                res["bonds_broken_before_contact"] = int(np.count_nonzero(broke[np.isfinite(broke)] < row[0]))
            res["kinetic_energy_at_contact_J"] = float(row[4])
            res["contact_time_s"] = float(row[0])
        ratio = self.ke_max / self.work_J if self.work_J > 0 else None
        res["platen_work_J"] = self.work_J
        res["peak_kinetic_energy_J"] = self.ke_max
        res["quasi_static_ratio"] = ratio
        limit = scene.output.quasi_static_warning_ratio
        res["quasi_static_warning"] = None
        if ratio is not None and ratio > limit:
            res["quasi_static_warning"] = (f"peak kinetic energy is {ratio:.2%} of the platen work (limit "
                                           f"{limit:.0%}): inertia is in the force; slow the platen or reduce "
                                           "simulation.density_scale")
        return res


def _scene_hash(scene):
    try:
        from tdem.scene import scene_hash

        return scene_hash(scene)
    except Exception:  # a scene built in code has no document to hash
        return None


def _print_summary(summary: dict, out) -> None:
    lines = [f"{summary['n_particles']} particles, {summary['steps']} steps of {summary['dt_s']:.3g} s "
             f"in {summary['wall_time_s']:.1f} s ({summary['particle_steps_per_s']:.3g} particle-steps/s, "
             f"{summary['backend']})"]
    if "n_bonds" in summary:
        lines.append(f"bonds: {summary['n_bonds']} ({summary['bonds_per_particle']:.2f} per particle, "
                     f"coordination number {summary['coordination_number']:.2f}), "
                     f"{summary['n_bonds_broken']} broken")
    if "rupture_force_N" in summary:
        if summary["rupture_force_N"] is not None:
            lines.append(f"rupture: {summary['rupture_force_N']:.2f} N at {summary['rupture_displacement_mm']:.3f} mm")
            if summary.get("stopped_after_rupture"):
                d_end = summary.get("end_displacement_mm")
                lines.append(f"stopped after the rupture at {d_end:.3f} mm of platen travel (stop_after_rupture)")
        else:
            lines.append(f"no rupture found (peak force {summary['peak_force_N'] or 0:.2f} N)")
        if summary.get("quasi_static_warning"):
            lines.append("warning: " + summary["quasi_static_warning"])
    lines.append(f"outputs in {out}")
    print("\n".join(lines))
