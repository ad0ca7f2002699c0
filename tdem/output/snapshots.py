"""Snapshots of a run, for `tdem view RUN_DIR`.

`tdem run --snapshots N` writes, under RUN_DIR/snapshots/:

- ``snap_00000.npz`` ... one per snapshot: ``position (N,3)`` m, ``radius (N,)``
  m, ``region (N,)``, ``velocity (N,3)`` m/s, ``bond_intact (M,)`` bool,
  ``bond_ratio (M,)`` (max(sigma/sigma_c, tau/tau_c)), ``time_s``,
  ``displacement_mm``, ``force_N`` (scalars) and ``wall_points_m (n_walls,3)``
  so that a run cut short can still be replayed;
- ``bonds.npz``: ``i, j (M,)`` particle indices of every bond (written once);
- ``walls.npz``: ``points_m (S, n_walls, 3)`` wall points per snapshot,
  ``normals (n_walls,3)``, ``sizes_m (n_walls,2)``, ``names``, ``roles``
  (written when the writer is closed).

Positions and ratios are stored as float32: snapshots are for looking at,
the exact numbers of a run are in its CSV and npz outputs.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from tdem import io as tio
from tdem.engine.bond_law import failure_ratio
from tdem.errors import DataError

SNAPSHOT_DIR = "snapshots"
_SNAP_RE = re.compile(r"^snap_(\d{5,})\.npz$")


def ratio_of(bonds) -> np.ndarray:
    """The failure ratio of a live BondTable (separation counted when it is a failure mode).

    The engine's own definition (:func:`tdem.engine.bond_law.failure_ratio`), so the colour a
    bond is shown in and the point where the engine breaks it cannot drift apart.
    """
    sep = bonds.separation_ratio if getattr(bonds, "separation_failure", False) else None
    return failure_ratio(bonds.normal_ratio, bonds.shear_ratio, sep)


def snapshot_path(snap_dir, index: int) -> Path:
    return Path(snap_dir) / f"snap_{int(index):05d}.npz"


def write_snapshot(
    snap_dir,
    index: int,
    *,
    time_s: float,
    state: dict,
    bond_intact,
    bond_ratio,
    displacement_mm: float,
    force_N: float,
    wall_points_m=None,
) -> Path:
    """Write one snapshot file atomically; ``state`` is ``Simulation.state()``."""
    path = snapshot_path(snap_dir, index)
    arrays = dict(
        position=np.asarray(state["position"], dtype=np.float32),
        radius=np.asarray(state["radius"], dtype=np.float32),
        region=np.asarray(state["region"], dtype=np.int8),
        velocity=np.asarray(state["velocity"], dtype=np.float32),
        bond_intact=np.asarray(bond_intact, dtype=bool),
        bond_ratio=np.asarray(bond_ratio, dtype=np.float32),
        time_s=np.float64(time_s),
        displacement_mm=np.float64(displacement_mm),
        force_N=np.float64(force_N),
    )
    if wall_points_m is not None:
        arrays["wall_points_m"] = np.asarray(wall_points_m, dtype=np.float64).reshape(-1, 3)
    tio.write_npz(path, **arrays)
    return path


def write_snapshot_bonds(snap_dir, i, j) -> Path:
    path = Path(snap_dir) / "bonds.npz"
    tio.write_npz(path, i=np.asarray(i, dtype=np.int32), j=np.asarray(j, dtype=np.int32))
    return path


def write_snapshot_walls(snap_dir, points_m, normals, sizes_m, names, roles=None) -> Path:
    names = [str(n) for n in names]
    roles = ["" if r is None else str(r) for r in (roles if roles is not None else [""] * len(names))]
    path = Path(snap_dir) / "walls.npz"
    tio.write_npz(
        path,
        points_m=np.asarray(points_m, dtype=np.float64).reshape(-1, len(names), 3),
        normals=np.asarray(normals, dtype=np.float64).reshape(len(names), 3),
        sizes_m=np.asarray(sizes_m, dtype=np.float64).reshape(len(names), 2),
        names=np.array(names, dtype=str),
        roles=np.array(roles, dtype=str),
    )
    return path


class SnapshotWriter:
    """Writes the snapshot series of one run from a live ``Simulation``.

    >>> w = SnapshotWriter(out_dir / "snapshots", sim)
    >>> w.write(sim, displacement_mm=..., force_N=...)   # N times
    >>> w.close()                                        # writes walls.npz
    """

    def __init__(self, snap_dir, sim):
        self.snap_dir = Path(snap_dir)
        self.snap_dir.mkdir(parents=True, exist_ok=True)
        self.count = 0
        self._wall_points = []
        walls = list(sim.scene.walls)
        self._names = [w.name for w in walls]
        self._normals = np.array([w.normal for w in walls], dtype=float).reshape(-1, 3)
        self._sizes = np.array([w.size_m for w in walls], dtype=float).reshape(-1, 2)
        self._roles = [w.role for w in walls]
        bonds = sim.bonds()
        write_snapshot_bonds(self.snap_dir, bonds.i, bonds.j)

    def write(self, sim, *, displacement_mm: float, force_N: float) -> Path:
        bonds = sim.bonds()
        wall_points = np.asarray(sim.wall_points_m(), dtype=float).reshape(-1, 3)
        path = write_snapshot(
            self.snap_dir,
            self.count,
            time_s=sim.time_s,
            state=sim.state(),
            bond_intact=bonds.intact,
            bond_ratio=ratio_of(bonds),
            displacement_mm=displacement_mm,
            force_N=force_N,
            wall_points_m=wall_points,
        )
        self._wall_points.append(wall_points)
        self.count += 1
        return path

    def close(self) -> None:
        points = (
            np.stack(self._wall_points)
            if self._wall_points
            else np.zeros((0, len(self._names), 3))
        )
        write_snapshot_walls(self.snap_dir, points, self._normals, self._sizes, self._names, self._roles)


@dataclass
class SnapshotSeries:
    """A run's snapshots; scalar histories are loaded at once, frames on demand."""

    snap_dir: Path
    files: list
    time_s: np.ndarray
    displacement_mm: np.ndarray
    force_N: np.ndarray
    intact_bonds: np.ndarray               # (S,) intact bond count per snapshot
    bond_i: np.ndarray
    bond_j: np.ndarray
    wall_points_m: Optional[np.ndarray]    # (S, n_walls, 3) or None
    wall_normals: np.ndarray               # (n_walls, 3)
    wall_sizes_m: np.ndarray               # (n_walls, 2)
    wall_names: list
    wall_roles: list

    def __len__(self) -> int:
        return len(self.files)

    def frame(self, k: int) -> dict:
        """Arrays of snapshot ``k``: position, radius, region, velocity, bond_intact,
        bond_ratio, wall_points_m, time_s, displacement_mm, force_N."""
        path = self.files[k]
        try:
            with np.load(path) as z:
                out = {name: z[name] for name in z.files}
        except (OSError, ValueError, KeyError) as err:
            raise DataError(f"{path}: cannot read snapshot ({err}); the run may have been cut short") from err
        for name in ("time_s", "displacement_mm", "force_N"):
            out[name] = float(out[name])
        if "wall_points_m" not in out:
            if self.wall_points_m is not None and k < len(self.wall_points_m):
                out["wall_points_m"] = self.wall_points_m[k]
            else:
                out["wall_points_m"] = np.zeros((len(self.wall_names), 3))
        return out


_REQUIRED = ("position", "radius", "region", "velocity", "bond_intact", "bond_ratio",
             "time_s", "displacement_mm", "force_N")


def find_snapshot_dir(run_dir) -> Optional[Path]:
    """RUN_DIR/snapshots, or RUN_DIR itself when it holds snap_*.npz; None if neither."""
    run_dir = Path(run_dir)
    for cand in (run_dir / SNAPSHOT_DIR, run_dir):
        if cand.is_dir() and any(_SNAP_RE.match(p.name) for p in cand.iterdir()):
            return cand
    return None


def read_snapshots(run_dir) -> SnapshotSeries:
    """Open the snapshot series of a run folder (RUN_DIR or RUN_DIR/snapshots)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise DataError(f"{run_dir}: not a folder; give a scene .toml file or a run folder written by `tdem run --snapshots N`")
    snap_dir = find_snapshot_dir(run_dir)
    if snap_dir is None:
        raise DataError(
            f"{run_dir}: no snapshots/snap_*.npz in this folder; "
            "write them with `tdem run SCENE --out DIR --snapshots N`"
        )
    files = sorted(
        (p for p in snap_dir.iterdir() if _SNAP_RE.match(p.name)),
        key=lambda p: int(_SNAP_RE.match(p.name).group(1)),
    )
    bonds_path = snap_dir / "bonds.npz"
    if bonds_path.exists():
        with np.load(bonds_path) as z:
            bond_i = np.asarray(z["i"], dtype=np.int64)
            bond_j = np.asarray(z["j"], dtype=np.int64)
    else:
        bond_i = bond_j = np.zeros(0, dtype=np.int64)

    times, disp, force, intact = [], [], [], []
    n_particles = None
    for p in files:
        try:
            with np.load(p) as z:
                missing = [k for k in _REQUIRED if k not in z.files]
                if missing:
                    raise DataError(f"{p}: snapshot lacks {', '.join(missing)}; expected the arrays {', '.join(_REQUIRED)}")
                times.append(float(z["time_s"]))
                disp.append(float(z["displacement_mm"]))
                force.append(float(z["force_N"]))
                n = z["position"].shape[0]
                flags = z["bond_intact"]
                m = flags.shape[0]
                intact.append(int(np.count_nonzero(flags)))
        except (OSError, ValueError) as err:
            raise DataError(f"{p}: cannot read snapshot ({err}); delete it or rerun `tdem run --snapshots`") from err
        if n_particles is None:
            n_particles = n
        elif n != n_particles:
            raise DataError(f"{p}: {n} particles but the first snapshot has {n_particles}; snapshots of different runs are mixed in {snap_dir}")
        if m != len(bond_i):
            raise DataError(f"{p}: {m} bond flags but bonds.npz lists {len(bond_i)} bonds; snapshots of different runs are mixed in {snap_dir}")

    walls_path = snap_dir / "walls.npz"
    if walls_path.exists():
        with np.load(walls_path) as z:
            wall_points = np.asarray(z["points_m"], dtype=float)
            normals = np.asarray(z["normals"], dtype=float).reshape(-1, 3)
            sizes = np.asarray(z["sizes_m"], dtype=float).reshape(-1, 2)
            names = [str(s) for s in z["names"]]
            roles = [str(s) for s in z["roles"]] if "roles" in z.files else [""] * len(names)
    else:
        wall_points = None
        normals = np.zeros((0, 3))
        sizes = np.zeros((0, 2))
        names, roles = [], []
    return SnapshotSeries(
        snap_dir=snap_dir,
        files=files,
        time_s=np.array(times),
        displacement_mm=np.array(disp),
        force_N=np.array(force),
        intact_bonds=np.array(intact, dtype=float),
        bond_i=bond_i,
        bond_j=bond_j,
        wall_points_m=wall_points,
        wall_normals=normals,
        wall_sizes_m=sizes,
        wall_names=names,
        wall_roles=roles,
    )


def snapshot_indices(total_steps: int, n_snapshots: int) -> Sequence[int]:
    """Step numbers at which to take ``n_snapshots`` evenly spaced snapshots (first and last included)."""
    if n_snapshots <= 0:
        return []
    if n_snapshots == 1:
        return [int(total_steps)]
    return sorted({int(round(x)) for x in np.linspace(0, total_steps, n_snapshots)})
