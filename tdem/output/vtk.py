"""VTK export for ParaView: `tdem run --vtk N`.

Each snapshot is up to three unstructured-grid files written with meshio
(binary, zlib-compressed VTU), plus one ``series.pvd`` that lists them per
time so ParaView opens the whole run as one time series (a multiblock with
one block per part):

- ``particles_00000.vtu``: one vertex cell per sphere; point data
  ``radius_m``, ``velocity_m_per_s``, ``speed_m_per_s``,
  ``angular_velocity_rad_per_s``, ``region`` (0 free, 1 cortex, 2 pith),
  ``material``. Show them with the Glyph filter (sphere glyph, scale by
  ``radius_m``, scale factor 2);
- ``bonds_00000.vtu``: one line cell per bond between the particle centres;
  cell data ``stress_ratio`` (max(sigma/sigma_c, tau/tau_c)),
  ``normal_ratio``, ``shear_ratio``, ``broken`` (0/1), ``break_mode``
  (0 intact, 1 tensile, 2 shear, 3 separation), ``break_time_s`` (NaN while
  intact). Threshold on ``broken`` to hide broken bonds;
- ``walls_00000.vtu``: one quad per wall (its size around its point); cell
  data ``wall_index`` (order of the scene's [[walls]]), ``normal`` and, when
  known, ``force_N`` (force of the particles on the wall).

Coordinates are in metres.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterable, Mapping, Optional, Sequence, Tuple

import numpy as np

from tdem import io as tio
from tdem.engine.bond_law import failure_ratio
from tdem.output.geometry import wall_corners

PVD_NAME = "series.pvd"
PARTS = ("particles", "bonds", "walls")


def _write_mesh_atomic(path: Path, mesh) -> None:
    import meshio

    with tio.atomic_path(path, suffix=".vtu") as tmp:
        meshio.write(tmp, mesh, file_format="vtu")


def _get(obj, name):
    if isinstance(obj, Mapping):
        return obj[name]
    return getattr(obj, name)


def walls_from_sim(sim) -> dict:
    """The ``walls`` argument of :func:`write_vtu_snapshot` for a live Simulation."""
    walls = list(sim.scene.walls)
    return {
        "points_m": np.asarray(sim.wall_points_m(), dtype=float).reshape(-1, 3),
        "normals": np.array([w.normal for w in walls], dtype=float).reshape(-1, 3),
        "sizes_m": np.array([w.size_m for w in walls], dtype=float).reshape(-1, 2),
        "names": [w.name for w in walls],
        "forces_N": np.asarray(sim.wall_forces_N(), dtype=float).reshape(-1, 3),
    }


def write_vtu_snapshot(out_dir, index: int, time_s: float, state: Mapping, bonds=None,
                       walls: Optional[Mapping] = None) -> Tuple[float, list]:
    """Write the VTU files of one snapshot into ``out_dir``.

    ``state`` is ``Simulation.state()``; ``bonds`` a ``BondTable`` (or mapping with
    i, j, intact, normal_ratio, shear_ratio and optionally break_mode,
    break_time_s) or None; ``walls`` a mapping with points_m (n,3), normals (n,3),
    sizes_m (n,2) and optionally forces_N (n,3) (see :func:`walls_from_sim`), or None.
    Returns ``(time_s, [file names])``, an entry for :func:`write_pvd`.
    """
    out_dir = Path(out_dir)
    tag = f"{int(index):05d}"
    position = np.asarray(state["position"], dtype=np.float64).reshape(-1, 3)
    meshes = {"particles": _particle_mesh(state, position),
              "bonds": _bond_mesh(bonds, position) if bonds is not None else None,
              "walls": _wall_mesh(walls) if walls is not None else None}
    files = []
    for part in PARTS:
        if meshes[part] is not None:
            name = f"{part}_{tag}.vtu"
            _write_mesh_atomic(out_dir / name, meshes[part])
            files.append(name)
    return (float(time_s), files)


def _particle_mesh(state: Mapping, position: np.ndarray):
    import meshio

    n = len(position)
    velocity = np.asarray(state["velocity"], dtype=np.float64).reshape(n, 3)
    point_data = {
        "radius_m": np.asarray(state["radius"], dtype=np.float64).reshape(n),
        "velocity_m_per_s": velocity,
        "speed_m_per_s": np.linalg.norm(velocity, axis=1),
        "region": np.asarray(state["region"], dtype=np.int32).reshape(n),
    }
    if "angular_velocity" in state:
        point_data["angular_velocity_rad_per_s"] = np.asarray(state["angular_velocity"], dtype=np.float64).reshape(n, 3)
    if "material" in state:
        point_data["material"] = np.asarray(state["material"], dtype=np.int32).reshape(n)
    return meshio.Mesh(points=position, cells=[("vertex", np.arange(n, dtype=np.int64).reshape(n, 1))],
                       point_data=point_data)


def _bond_mesh(bonds, position: np.ndarray):
    """Bonds as lines between particle centres; None when there are none."""
    import meshio

    i = np.asarray(_get(bonds, "i"), dtype=np.int64).reshape(-1)
    if not len(i):
        return None
    j = np.asarray(_get(bonds, "j"), dtype=np.int64).reshape(-1)
    intact = np.asarray(_get(bonds, "intact"), dtype=bool).reshape(-1)
    normal_ratio = np.asarray(_get(bonds, "normal_ratio"), dtype=np.float64).reshape(-1)
    shear_ratio = np.asarray(_get(bonds, "shear_ratio"), dtype=np.float64).reshape(-1)
    m = len(i)
    cell_data = {
        "stress_ratio": [failure_ratio(normal_ratio, shear_ratio)],
        "normal_ratio": [normal_ratio],
        "shear_ratio": [shear_ratio],
        "broken": [(~intact).astype(np.int32)],
    }
    for key, dtype, fill in (("break_mode", np.int32, None), ("break_time_s", np.float64, np.nan),
                             ("separation_ratio", np.float64, np.nan)):
        try:
            cell_data[key] = [np.asarray(_get(bonds, key), dtype=dtype).reshape(m)]
        except (KeyError, AttributeError):
            cell_data[key] = [(~intact).astype(np.int32)] if key == "break_mode" else [np.full(m, fill)]
    return meshio.Mesh(points=position, cells=[("line", np.stack([i, j], axis=1))], cell_data=cell_data)


def _wall_mesh(walls: Mapping):
    """Walls as quads of their drawn size; None when there are none."""
    import meshio

    points = np.asarray(walls["points_m"], dtype=np.float64).reshape(-1, 3)
    nw = len(points)
    if not nw:
        return None
    normals = np.asarray(walls["normals"], dtype=np.float64).reshape(nw, 3)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    sizes = np.asarray(walls["sizes_m"], dtype=np.float64).reshape(nw, 2)
    corners = np.concatenate([wall_corners(points[k], normals[k], sizes[k]) for k in range(nw)])
    cell_data = {"wall_index": [np.arange(nw, dtype=np.int32)], "normal": [normals]}
    forces = walls.get("forces_N") if isinstance(walls, Mapping) else None
    if forces is not None:
        cell_data["force_N"] = [np.asarray(forces, dtype=np.float64).reshape(nw, 3)]
    return meshio.Mesh(points=corners, cells=[("quad", np.arange(4 * nw, dtype=np.int64).reshape(nw, 4))],
                       cell_data=cell_data)


def write_pvd(out_dir, entries: Iterable[Tuple[float, Sequence[str]]], name: str = PVD_NAME) -> Path:
    """Write the ParaView collection listing every snapshot's files at its time.

    Parts are numbered by kind (particles 0, bonds 1, walls 2) so a block keeps
    its number even in snapshots where another part is missing.
    """
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for time_s, files in entries:
        for f in files:
            kind = Path(f).name.split("_")[0]
            part = PARTS.index(kind) if kind in PARTS else len(PARTS)
            ET.SubElement(coll, "DataSet", timestep=repr(float(time_s)), group="", part=str(part), file=str(f))
    ET.indent(root)
    text = '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
    path = Path(out_dir) / name
    tio.write_text(path, text)
    return path


def read_pvd(path) -> list:
    """``[(time_s, part, file)]`` of a .pvd written by :func:`write_pvd` (for tests and tools)."""
    root = ET.parse(path).getroot()
    return [(float(d.get("timestep")), int(d.get("part")), d.get("file")) for d in root.iter("DataSet")]


class VtkSeriesWriter:
    """Writes a run's VTK series from a live Simulation; ``close()`` writes the .pvd.

    >>> w = VtkSeriesWriter(out_dir / "vtk")
    >>> w.write(sim)          # N times
    >>> w.close()
    """

    def __init__(self, out_dir):
        self.out_dir = Path(out_dir)
        self.entries: list = []

    def write(self, sim) -> Tuple[float, list]:
        entry = write_vtu_snapshot(self.out_dir, len(self.entries), sim.time_s, sim.state(),
                                   sim.bonds(), walls_from_sim(sim))
        self.entries.append(entry)
        # Rewritten each time so an interrupted run still opens in ParaView.
        write_pvd(self.out_dir, self.entries)
        return entry

    def close(self) -> Path:
        return write_pvd(self.out_dir, self.entries)
