"""The tables that become one dataclass each, with the rules read off the file itself.

A body, a wall or the bond is converted key by key (:mod:`tdem.scene.convert`),
then asked its own cross-field rules (``problem()`` on its class); what
only the file can tell (a key given at all, inline values or a file) is
checked here.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Tuple

import numpy as np

from tdem.errors import SceneError
from tdem.scene.convert import Context, join, read_table, short
from tdem.scene.declare import fields_of
from tdem.scene.files import file_where, read_bonds, read_particle_file
from tdem.scene.keys import BOND, CALIBRATION, PARTICLES, PITH, PITH_MODE, STALK, WALL, scene_key
from tdem.scene.overrides import document_value
from tdem.scene.schema import BondConfig, ParticleBody, PithMode, StalkBody, Wall


def _spheres_from_file(values: dict, path: str, ctx: Context) -> dict:
    """The spheres of ``file = "..."``: arrays, per-row materials and line numbers; may set values["material"]."""
    source_file = values["file"]
    if not isinstance(source_file, str) or not source_file:
        raise ctx.fail(join(path, "file"), f"{source_file!r} is not a file name")
    extra = [k for k in ("positions", "radii", "velocities", "angular_velocities") if k in values]
    if extra:
        raise ctx.fail(join(path, "file"), f"give particles either in a file or inline, not both "
                                           f"(remove {', '.join(extra)} or file)")
    file_path = ctx.base_dir / source_file
    data = read_particle_file(file_path, join(path, "file"), ctx)
    cols = data["values"]
    lines = data["lines"]
    materials = data["materials"]
    if materials is not None:
        default = values.get("material")
        for k, name in enumerate(materials):
            if not name:
                if default is None:
                    raise SceneError(f"{file_where(ctx, join(path, 'file'), file_path, lines[k])}: "
                                     f"empty material and the body has no material key")
                materials[k] = default
        values.setdefault("material", materials[0])
        materials = tuple(materials)
    return {"positions": np.column_stack([cols["x"], cols["y"], cols["z"]]), "radii": cols["radius"],
            "velocities": np.column_stack([cols[c] for c in ("vx", "vy", "vz")]) if "vx" in cols else None,
            "spins": np.column_stack([cols[c] for c in ("wx", "wy", "wz")]) if "wx" in cols else None,
            "lines": lines, "materials": materials, "source": str(file_path)}


def _spheres_inline(values: dict, path: str, ctx: Context) -> dict:
    if "positions" not in values or "radii" not in values:
        missing = "radii" if "positions" in values else "positions"
        raise SceneError(f"missing required key '{join(path, missing)}' in {ctx.file}; a particles body "
                         f"needs positions and radii, or file = \"packing.csv\"")
    positions = np.asarray(values["positions"], dtype=float).reshape(-1, 3)
    radii = np.asarray(values["radii"], dtype=float)
    if len(positions) == 0:
        raise ctx.fail(join(path, "positions"), "is empty; give at least one particle")
    if len(radii) != len(positions):
        raise ctx.fail(join(path, "radii"), f"has {len(radii)} values but positions has {len(positions)}")
    rates = {}
    for key, name in (("velocities", "velocities"), ("angular_velocities", "spins")):
        rates[name] = None
        if key in values:
            rates[name] = np.asarray(values[key], dtype=float).reshape(-1, 3)
            if len(rates[name]) != len(positions):
                raise ctx.fail(join(path, key), f"has {len(rates[name])} rows but positions has {len(positions)}")
    return {"positions": positions, "radii": radii, **rates, "lines": None, "materials": None, "source": None}


def _vectors(arr):
    return None if arr is None else tuple(tuple(float(v) for v in row) for row in arr)


def build_particles(raw: dict, path: str, ctx: Context, has_bond: bool):
    """The body, and (positions, radii, file line numbers, file name) for the wall checks."""
    values = read_table(raw, PARTICLES, path, ctx)
    spheres = (_spheres_from_file if values.get("file") is not None else _spheres_inline)(values, path, ctx)
    if "material" not in values:
        raise SceneError(f"missing required key '{join(path, 'material')}' in {ctx.file}; expected a material name")
    bonds = None
    if "bonds" in values:
        if not has_bond:
            raise ctx.fail(join(path, "bonds"), "bonds are listed but the scene has no [bond] table with their "
                                                "stiffness and strength")
        bonds = read_bonds(values["bonds"], len(spheres["radii"]), join(path, "bonds"), ctx)
    source = spheres["source"]
    body = ParticleBody(
        kind="particles",
        material=values["material"],
        positions_m=_vectors(spheres["positions"]),
        radii_m=tuple(float(r) for r in spheres["radii"]),
        velocities_m_per_s=_vectors(spheres["velocities"]),
        angular_velocities_rad_per_s=_vectors(spheres["spins"]),
        materials=spheres["materials"],
        bonds=bonds,
        source_file=source,
    )
    return body, (spheres["positions"], spheres["radii"], spheres["lines"], Path(source).name if source else None)


def build_stalk(raw: dict, path: str, ctx: Context) -> StalkBody:
    values = read_table(raw, STALK, path, ctx)
    fields = fields_of(values, STALK)
    pith_path = join(path, "pith")
    if "pith" in values:
        pith = read_table(values["pith"], PITH, pith_path, ctx)
        # both have defaults, so giving both is seen only here, in the file
        if "target_filling_rate" in pith and "target_solid_fraction" in pith:
            raise ctx.fail(pith_path, "give target_solid_fraction (of the cylinder inside the cortex) or "
                                      "target_filling_rate (of the whole stalk, the paper's measure), not both")
        fields.update(fields_of(pith, PITH))
        for mode_name in ("small", "large"):
            if mode_name in pith:
                mode_values = read_table(pith[mode_name], PITH_MODE, join(pith_path, mode_name), ctx)
                default: PithMode = getattr(StalkBody, mode_name)
                fields[mode_name] = dataclasses.replace(default, **fields_of(mode_values, PITH_MODE))
    stalk = StalkBody(**fields)
    problem = stalk.problem()
    if problem:
        raise ctx.fail(join(path, problem[0]), problem[1])
    return stalk


def build_bond(raw, ctx: Context) -> BondConfig:
    values = read_table(raw, BOND, "bond", ctx)
    fields = fields_of(values, BOND)
    bond = BondConfig(**fields)
    problem = bond.problem(given=fields)
    if problem:
        raise ctx.fail(join("bond", problem[0]), problem[1])
    return bond


def build_walls(raw_walls, ctx: Context) -> Tuple[Wall, ...]:
    walls = []
    names = set()
    for k, raw in enumerate(raw_walls):
        path = f"walls.{k}"
        values = read_table(raw, WALL, path, ctx)
        fields = fields_of(values, WALL)
        normal = np.asarray(fields["normal"], dtype=float)
        length = float(np.linalg.norm(normal))
        if not length > 0:
            raise ctx.fail(join(path, "normal"), "is the zero vector; give the direction into the domain, "
                                                  "e.g. [0.0, 0.0, 1.0]")
        fields["normal"] = tuple(float(v) for v in normal / length)
        if fields["name"] in names:
            raise ctx.fail(join(path, "name"), f"'{fields['name']}' is used by another wall; names must be unique")
        names.add(fields["name"])
        if fields.get("role") == "loading":
            if "stop_displacement_m" not in fields:
                raise SceneError(f"missing required key '{path}.stop_displacement' in {ctx.file}; "
                                 f"a loading wall needs it, e.g. stop_displacement = \"4 mm\"")
            if not any(fields.get("velocity_m_per_s", (0.0, 0.0, 0.0))):
                raise ctx.fail(join(path, "velocity"), "a loading wall must move; give a non-zero velocity, "
                                                        "e.g. [0.0, 0.0, \"-10 mm/min\"]")
        elif "stop_displacement_m" in fields:
            raise ctx.fail(join(path, "stop_displacement"), 'only a wall with role = "loading" stops the run; '
                                                             'add role = "loading" or remove stop_displacement')
        elif "stop_after_rupture_m" in fields:
            raise ctx.fail(join(path, "stop_after_rupture"), 'only a wall with role = "loading" has a curve that '
                                                              'ruptures; add role = "loading" or remove '
                                                              'stop_after_rupture')
        walls.append(Wall(**fields))
    loading = [k for k, w in enumerate(walls) if w.role == "loading"]
    if len(loading) > 1:
        raise ctx.fail(f"walls.{loading[1]}.role", f'walls {loading} all have role = "loading"; at most one may')
    return tuple(walls)


def as_list(raw, name: str, ctx: Context) -> list:
    if raw is None:
        return []
    if not isinstance(raw, list) or not all(isinstance(item, dict) for item in raw):
        raise ctx.fail(name, f"expected an array of tables [[{name}]]")
    return raw


def calibration_free(raw, document: dict, ctx: Context) -> Tuple[str, ...]:
    """``[calibration] free``: the scene keys to fit by default, each one the scene sets to a number."""
    table = read_table(raw, CALIBRATION, "calibration", ctx)
    if "free" not in table:
        return ()
    keys = table["free"]
    if not (isinstance(keys, list) and keys and all(isinstance(k, str) and k for k in keys)):
        raise ctx.fail("calibration.free", f"expected a list of scene keys, got {short(keys)}; "
                       "e.g. free = [\"bond.normal_stiffness_per_area\", \"bond.disk_radius\"]")
    for k, key in enumerate(keys):
        value = document_value(document, key)
        number = value
        if isinstance(value, str):
            try:
                number = float(value.split()[0])
            except (ValueError, IndexError):
                number = None
        if isinstance(number, bool) or not isinstance(number, (int, float)):
            why = "the scene does not set it" if value is None else f"its value {short(value)} is not a number"
            if value is None and scene_key(key) is None:
                why += " and it is not a scene key (docs/scene-keys.md lists them)"
            raise ctx.fail(f"calibration.free.{k}", f"{key!r} cannot be fitted: {why}; list keys the "
                           "scene sets to a number or a quantity, e.g. \"bond.normal_stiffness_per_area\"")
    if len(set(keys)) != len(keys):
        raise ctx.fail("calibration.free", "names a key twice; list each key once")
    return tuple(keys)
