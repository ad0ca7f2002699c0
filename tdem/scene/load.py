"""TOML scene file -> validated :class:`~tdem.scene.schema.Scene`.

Every key is declared once, on its dataclass field in :mod:`tdem.scene.schema`;
the tables the loader reads are generated from those (:mod:`tdem.scene.keys`).
The loader's jobs each have a module:

- :mod:`tdem.scene.convert`: values to SI, one key and one table at a time, messages;
- :mod:`tdem.scene.overrides`: ``--set`` overrides and dotted keys in a document;
- :mod:`tdem.scene.files`: the CSV files a particles body names;
- :mod:`tdem.scene.sections`: bodies, walls and the bond, with their own rules;
- :mod:`tdem.scene.checks`: rules across tables (materials, pairs, walls);
- :mod:`tdem.scene.canonical`: the canonical scene and its hash.

This module reads a file or a document through them in order.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

from tdem.errors import SceneError
from tdem.scene.canonical import canonical_scene, scene_digest, scene_hash
from tdem.scene.checks import (check_interactions, check_material_names, check_particles_apart,
                               check_particles_clear_of_walls,
                               check_stalk_clear_of_walls)
from tdem.scene.convert import Context, convert, read_table, unknown_key
from tdem.scene.declare import (AT_LEAST_ONE, AT_LEAST_THREE, BELOW_ONE, FRACTION_CLOSED, FRACTION_OPEN,
                                FRACTION_UPPER, NON_NEGATIVE, POISSON, POSITIVE, SOLID_FRACTION, ArrayOf, Key,
                                MapOf, Node, Range, Table, Variants, fields_of)
from tdem.scene.files import PARTICLE_COLUMNS
from tdem.scene.keys import (BOND, CALIBRATION, INTERACTION, MATERIAL, OUTPUT, PARTICLES, PITH, PITH_MODE, SCENE,
                             SIMULATION, STALK, WALL)
from tdem.scene.overrides import apply_overrides, document_value, normalise_overrides, set_path
from tdem.scene.schema import Interaction, Material, OutputConfig, Scene, SimulationConfig
from tdem.scene.sections import as_list, build_bond, build_particles, build_stalk, build_walls, calibration_free

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "load_scene", "scene_from_document", "apply_overrides", "document_value", "canonical_scene", "scene_digest",
    "scene_hash", "SceneError",
    # the declared tables and their vocabulary, for code that walks the schema
    "SCENE", "SIMULATION", "MATERIAL", "INTERACTION", "PARTICLES", "STALK", "PITH", "PITH_MODE", "BOND", "WALL",
    "OUTPUT", "CALIBRATION", "PARTICLE_COLUMNS", "Key", "Table", "MapOf", "ArrayOf", "Variants", "Node", "Range",
    "POSITIVE", "NON_NEGATIVE", "AT_LEAST_ONE", "AT_LEAST_THREE", "FRACTION_OPEN", "FRACTION_UPPER",
    "FRACTION_CLOSED", "POISSON", "BELOW_ONE", "SOLID_FRACTION",
]


def _materials(top: dict, ctx: Context):
    if "materials" not in top or not top["materials"]:
        raise SceneError(f"missing required table [materials] in {ctx.file}; define at least one, e.g. "
                         f"[materials.glass] with density, poisson and shear_modulus")
    return tuple(Material(name=name, **fields_of(read_table(raw, MATERIAL, f"materials.{name}", ctx), MATERIAL))
                 for name, raw in top["materials"].items())


def _bodies(document: dict, ctx: Context, has_bond: bool):
    """The bodies, and for the wall checks (path, body, arrays or None for a stalk) of each."""
    raw_bodies = as_list(document.get("bodies"), "bodies", ctx)
    if not raw_bodies:
        raise SceneError(f"missing required table [[bodies]] in {ctx.file}; add at least one body "
                         f"(kind = \"particles\" or kind = \"stalk\")")
    placed = []
    for k, raw in enumerate(raw_bodies):
        path = f"bodies.{k}"
        kind = raw.get("kind")
        if kind is None:
            raise SceneError(f"missing required key '{path}.kind' in {ctx.file}; expected \"particles\" or \"stalk\"")
        kind = convert(kind, PARTICLES.keys["kind"], "kind", f"{path}.kind", ctx)
        table, other, other_kind = (STALK, PARTICLES, "particles") if kind == "stalk" else \
            (PARTICLES, STALK, "stalk")
        for name in raw:
            if name not in table.keys and name in other.keys:
                raise unknown_key(ctx, path, name, list(table.keys), f' (only for kind = "{other_kind}")')
        if kind == "stalk":
            placed.append((path, build_stalk(raw, path, ctx), None))
        else:
            placed.append((path, *build_particles(raw, path, ctx, has_bond)))
    return tuple(body for _, body, _ in placed), placed


def _check_across(materials, interactions, bodies, placed, walls, ctx: Context) -> None:
    check_material_names(bodies, walls, {m.name for m in materials}, ctx)
    check_interactions(materials, interactions, bodies, walls, ctx)
    for path, body, arrays in placed:
        if arrays is None:
            check_stalk_clear_of_walls(path, body, walls, ctx)
        else:
            check_particles_clear_of_walls(path, *arrays, walls, ctx)
            check_particles_apart(path, *arrays, ctx)


def scene_from_document(document: dict, source_path: Optional[str] = None,
                        overridden: Sequence[str] = ()) -> Scene:
    """Validate a parsed TOML document (after overrides) and build the Scene."""
    file = str(source_path) if source_path is not None else "<scene>"
    base_dir = Path(source_path).parent if source_path is not None else Path(".")
    ctx = Context(file, base_dir, tuple(overridden))
    top = read_table(document, SCENE, "", ctx)

    simulation = SimulationConfig(**fields_of(read_table(top.get("simulation", {}), SIMULATION, "simulation", ctx),
                                              SIMULATION))
    materials = _materials(top, ctx)
    interactions = tuple(
        Interaction(**fields_of(read_table(raw, INTERACTION, f"interactions.{k}", ctx), INTERACTION))
        for k, raw in enumerate(as_list(document.get("interactions"), "interactions", ctx))
    )
    bond = build_bond(top["bond"], ctx) if "bond" in top else None
    walls = build_walls(as_list(document.get("walls"), "walls", ctx), ctx)
    bodies, placed = _bodies(document, ctx, bond is not None)
    _check_across(materials, interactions, bodies, placed, walls, ctx)

    output = OutputConfig(**fields_of(read_table(top.get("output", {}), OUTPUT, "output", ctx), OUTPUT))
    free = calibration_free(top.get("calibration", {}), document, ctx)

    if simulation.duration_s is None and not any(w.role == "loading" for w in walls):
        raise SceneError(f"missing required key 'simulation.duration' in {file}; without a wall with "
                         f"role = \"loading\" nothing else ends the run, e.g. duration = \"0.01 s\"")

    return Scene(
        simulation=simulation,
        materials=materials,
        interactions=interactions,
        bodies=bodies,
        walls=walls,
        bond=bond,
        output=output,
        calibration_free=free,
        source_path=source_path if source_path is None else str(source_path),
        document=document,
    )


def load_scene(path, overrides: Union[Sequence[str], Mapping[str, object], None] = None) -> Scene:
    """Read a TOML scene file, apply ``--set`` overrides, validate, return the Scene."""
    file = str(path)
    try:
        raw_bytes = Path(path).read_bytes()
    except OSError as err:
        raise SceneError(f"{file}: cannot read scene file ({err.strerror or err})") from None
    try:
        document = tomllib.loads(raw_bytes.decode("utf-8"))
    except UnicodeDecodeError:
        raise SceneError(f"{file}: not a UTF-8 text file; a scene is a TOML file") from None
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{file}: malformed TOML: {err}") from None
    pairs = normalise_overrides(overrides, file)
    for key, value in pairs:
        set_path(document, key, value, file)
    return scene_from_document(document, file, [key for key, _ in pairs])
