"""TOML scene file -> validated :class:`~tdem.scene.schema.Scene`.

The accepted keys are described once, as data (``SCENE`` below): each TOML
key maps to a dataclass field, a kind of value, its SI unit and the range it
must lie in. The same description drives conversion, validation, the
"did you mean" suggestions and the checking of ``--set`` override paths.

Checks that involve more than one key (material pairs, particles inside walls,
stalk geometry, the loading wall) follow the table-driven pass.
"""
from __future__ import annotations

import copy
import csv
import difflib
import hashlib
import json
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from tdem.errors import SceneError
from tdem.scene.schema import (
    BondConfig,
    Interaction,
    Material,
    OutputConfig,
    ParticleBody,
    PithMode,
    Scene,
    SimulationConfig,
    StalkBody,
    Wall,
)
from tdem.units import describe_unit, to_si, to_si_vector

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib


# --------------------------------------------------------------------------
# Schema description
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Range:
    """An allowed range; ``text`` uses {} for the key name, e.g. '0 < {} <= 1'."""

    test: Callable[[float], bool]
    text: str


POSITIVE = Range(lambda x: x > 0, "{} > 0")
NON_NEGATIVE = Range(lambda x: x >= 0, "{} >= 0")
AT_LEAST_ONE = Range(lambda x: x >= 1, "{} >= 1")
AT_LEAST_THREE = Range(lambda x: x >= 3, "{} >= 3")
FRACTION_OPEN = Range(lambda x: 0 < x < 1, "0 < {} < 1")
FRACTION_UPPER = Range(lambda x: 0 < x <= 1, "0 < {} <= 1")
FRACTION_CLOSED = Range(lambda x: 0 <= x <= 1, "0 <= {} <= 1")
POISSON = Range(lambda x: 0 <= x < 0.5, "0 <= {} < 0.5")
BELOW_ONE = Range(lambda x: 0 <= x < 1, "0 <= {} < 1")
# random close packing of equal spheres is about 0.64; 0.74 is the densest packing possible
SOLID_FRACTION = Range(lambda x: 0 < x < 0.74, "0 < {} < 0.74")


@dataclass(frozen=True)
class Key:
    """One TOML key.

    kind: "quantity" (float in ``unit``), "vector" (``length`` floats),
    "vectors" (list of 3-vectors), "quantities" (list of floats), "int",
    "bool", "choice" (one of ``choices``), "name" (non-empty string),
    "pair" (two names), "raw" (interpreted by the section builder).
    """

    field: str
    kind: str
    unit: str = "dimensionless"
    range: Optional[Range] = None
    required: bool = False
    choices: Tuple[str, ...] = ()
    length: int = 3


@dataclass(frozen=True)
class Table:
    keys: Mapping[str, "Node"]
    # shown in "missing table" messages
    title: str = ""


@dataclass(frozen=True)
class MapOf:
    """A table of user-named sub-tables ([materials.NAME])."""

    item: Table


@dataclass(frozen=True)
class ArrayOf:
    """An array of tables ([[interactions]])."""

    item: Union[Table, "Variants"]


@dataclass(frozen=True)
class Variants:
    """Tables told apart by their ``kind`` key ([[bodies]])."""

    by_kind: Mapping[str, Table]


Node = Union[Key, Table, MapOf, ArrayOf, Variants]


def Q(field_name, unit, range_=None, required=False):
    return Key(field_name, "quantity", unit, range_, required)


def V(field_name, unit, length=3, range_=None, required=False):
    return Key(field_name, "vector", unit, range_, required, length=length)


def I(field_name, range_=None, required=False):
    return Key(field_name, "int", range=range_, required=required)


def C(field_name, *choices, required=False):
    return Key(field_name, "choice", choices=choices, required=required)


def B(field_name):
    return Key(field_name, "bool")


def N(field_name, required=False):
    return Key(field_name, "name", required=required)


SIMULATION = Table({
    "backend": C("backend", "cpu", "cuda", "vulkan", "auto"),
    "precision": C("precision", "f64", "f32"),
    "dt": Q("dt_s", "s", POSITIVE),
    "dt_fraction": Q("dt_fraction", "dimensionless", FRACTION_UPPER),
    "duration": Q("duration_s", "s", POSITIVE),
    "gravity": V("gravity_m_per_s2", "m/s^2"),
    "seed": I("seed", NON_NEGATIVE),
    "output_interval": Q("output_interval_s", "s", POSITIVE),
    "neighbour_skin_fraction": Q("neighbour_skin_fraction", "dimensionless", POSITIVE),
    "max_neighbours": I("max_neighbours", AT_LEAST_ONE),
    "density_scale": Q("density_scale", "dimensionless", AT_LEAST_ONE),
    "steps_per_batch": I("steps_per_batch", AT_LEAST_ONE),
    "threads": I("threads", AT_LEAST_ONE),
    "serial_below_particles": I("serial_below_particles", NON_NEGATIVE),
    "local_damping": Q("local_damping", "dimensionless", BELOW_ONE),
    "settle_time": Q("settle_time_s", "s", NON_NEGATIVE),
    "settle_local_damping": Q("settle_local_damping", "dimensionless", BELOW_ONE),
}, "[simulation]")

MATERIAL = Table({
    "density": Q("density_kg_m3", "kg/m^3", POSITIVE, required=True),
    "poisson": Q("poisson", "dimensionless", POISSON, required=True),
    "shear_modulus": Q("shear_modulus_Pa", "Pa", POSITIVE, required=True),
}, "[materials.NAME]")

INTERACTION = Table({
    "materials": Key("materials", "pair", required=True),
    "restitution": Q("restitution", "dimensionless", FRACTION_UPPER, required=True),
    "static_friction": Q("static_friction", "dimensionless", NON_NEGATIVE, required=True),
    "rolling_friction": Q("rolling_friction", "dimensionless", NON_NEGATIVE),
}, "[[interactions]]")

PARTICLES = Table({
    "kind": C("kind", "particles", "stalk", required=True),
    "material": N("material"),
    "positions": Key("positions_m", "vectors", "m"),
    "radii": Key("radii_m", "quantities", "m", POSITIVE),
    "velocities": Key("velocities_m_per_s", "vectors", "m/s"),
    "angular_velocities": Key("angular_velocities_rad_per_s", "vectors", "rad/s"),
    "file": Key("source_file", "raw"),
    "bonds": Key("bonds", "raw"),
}, "[[bodies]]")

PITH_MODE = Table({
    "mean_radius": Q("mean_radius_m", "m", POSITIVE),
    "sd": Q("sd_radius_m", "m", NON_NEGATIVE),
    "fraction": Q("fraction", "dimensionless", FRACTION_CLOSED),
    "count": I("count", AT_LEAST_ONE),
})

PITH = Table({
    "fraction_by": C("fraction_by", "number", "volume"),
    "target_solid_fraction": Q("target_solid_fraction", "dimensionless", SOLID_FRACTION),
    "target_filling_rate": Q("target_filling_rate", "dimensionless", FRACTION_OPEN),
    "packing": C("packing", "overlap_free", "compressed"),
    "into_cortex": B("into_cortex"),
    "release_to_rest": B("release_to_rest"),
    "small": PITH_MODE,
    "large": PITH_MODE,
}, "[bodies.pith]")

STALK = Table({
    "kind": C("kind", "particles", "stalk", required=True),
    "material": N("material", required=True),
    "diameter": Q("diameter_m", "m", POSITIVE, required=True),
    "length": Q("length_m", "m", POSITIVE, required=True),
    "cortex_thickness": Q("cortex_thickness_m", "m", POSITIVE, required=True),
    "cortex_spheres_per_ring": I("cortex_spheres_per_ring", AT_LEAST_THREE),
    "ring_spacing": Q("ring_spacing_m", "m", POSITIVE),
    "cortex_radius": Q("cortex_radius_m", "m", POSITIVE),
    "axes": V("axes_m", "m", 2, POSITIVE),
    "center": V("center_m", "m"),
    "axis": C("axis", "x", "y", "z"),
    "cortex_material": N("cortex_material"),
    "pith_material": N("pith_material"),
    "overlap_tolerance": Q("overlap_tolerance", "dimensionless", FRACTION_OPEN),
    "cache": B("cache"),
    "pith": PITH,
}, "[[bodies]]")

BOND = Table({
    "normal_stiffness_per_area": Q("normal_stiffness_per_area_N_per_m3", "N/m^3", POSITIVE, True),
    "shear_stiffness_per_area": Q("shear_stiffness_per_area_N_per_m3", "N/m^3", POSITIVE, True),
    "critical_normal_stress": Q("critical_normal_stress_Pa", "Pa", POSITIVE, True),
    "critical_shear_stress": Q("critical_shear_stress_Pa", "Pa", POSITIVE, True),
    "disk_radius": Q("disk_radius_m", "m", POSITIVE),
    "disk_radius_scale": Q("disk_radius_scale", "dimensionless", POSITIVE),
    "contact_radius_factor": Q("contact_radius_factor", "dimensionless", AT_LEAST_ONE),
    "target_bonds_per_particle": Q("target_bonds_per_particle", "dimensionless", POSITIVE),
    "formation_time": Q("formation_time_s", "s", NON_NEGATIVE),
    "break_on_separation": B("break_on_separation"),
    "separation_factor": Q("separation_factor", "dimensionless", AT_LEAST_ONE),
    "damping_ratio": Q("damping_ratio", "dimensionless", NON_NEGATIVE),
    "cortex_stiffness_factor": Q("cortex_stiffness_factor", "dimensionless", POSITIVE),
    "cortex_strength_factor": Q("cortex_strength_factor", "dimensionless", POSITIVE),
    "strength_scatter": Q("strength_scatter", "dimensionless", NON_NEGATIVE),
}, "[bond]")

WALL = Table({
    "name": N("name", required=True),
    "kind": C("kind", "plane", required=True),
    "point": V("point_m", "m", required=True),
    "normal": V("normal", "dimensionless", required=True),
    "material": N("material", required=True),
    "velocity": V("velocity_m_per_s", "m/s"),
    "size": V("size_m", "m", 2, POSITIVE),
    "role": C("role", "loading"),
    "stop_displacement": Q("stop_displacement_m", "m", POSITIVE),
}, "[[walls]]")

OUTPUT = Table({
    "rupture_drop_fraction": Q("rupture_drop_fraction", "dimensionless", FRACTION_OPEN),
    "quasi_static_warning_ratio": Q("quasi_static_warning_ratio", "dimensionless", POSITIVE),
    "snapshots": I("snapshots", NON_NEGATIVE),
    "vtk": I("vtk", NON_NEGATIVE),
}, "[output]")

# what `tdem loop` (and a calibration) fits when the command line names nothing: scene keys
CALIBRATION = Table({
    "free": Key("free", "raw"),
}, "[calibration]")

SCENE = Table({
    "simulation": SIMULATION,
    "materials": MapOf(MATERIAL),
    "interactions": ArrayOf(INTERACTION),
    "bodies": ArrayOf(Variants({"particles": PARTICLES, "stalk": STALK})),
    "bond": BOND,
    "walls": ArrayOf(WALL),
    "output": OUTPUT,
    "calibration": CALIBRATION,
})

PARTICLE_COLUMNS = {
    "x": "m", "y": "m", "z": "m", "radius": "m",
    "vx": "m/s", "vy": "m/s", "vz": "m/s",
    "wx": "rad/s", "wy": "rad/s", "wz": "rad/s",
    "material": None,
}

# Relative size of the slack allowed when a particle or stalk just touches a wall,
# so that a sphere placed exactly on a plane is not rejected for rounding.
_TOUCH_TOLERANCE = 1e-9


# --------------------------------------------------------------------------
# Context for messages
# --------------------------------------------------------------------------


@dataclass
class _Context:
    file: str                    # the scene file as the user named it
    base_dir: Path               # relative paths in the scene are taken from here
    overridden: Tuple[str, ...] = ()

    def at(self, dotted: str) -> str:
        """'<dotted> in <file>', flagged when a --set override touched it."""
        text = f"{dotted} in {self.file}"
        if any(dotted == p or dotted.startswith(p + ".") or p.startswith(dotted + ".")
               for p in self.overridden):
            text += " (set by --set)"
        return text

    def fail(self, dotted: str, problem: str) -> SceneError:
        return SceneError(f"{self.at(dotted)}: {problem}")


def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def _suggest(word: str, allowed: Iterable[str]) -> Optional[str]:
    found = difflib.get_close_matches(word, list(allowed), n=1, cutoff=0.6)
    return found[0] if found else None


def _unknown_key(ctx: _Context, path: str, key: str, allowed: Sequence[str], note: str = "") -> SceneError:
    dotted = _join(path, key)
    close = _suggest(key, allowed)
    if close is not None:
        hint = f"did you mean '{_join(path, close)}'?"
    else:
        hint = "allowed keys here: " + ", ".join(allowed)
    return SceneError(f"unknown key '{dotted}' in {ctx.file}{note}; {hint}")


def _allowed_text(name: str, key: Key) -> str:
    """What a key accepts, for 'missing key' messages."""
    if key.kind == "choice":
        return "one of " + ", ".join(f'"{c}"' for c in key.choices)
    if key.kind in ("quantity", "vector", "vectors", "quantities"):
        what, example = describe_unit(key.unit)
        shape = {"vector": f"a list of {key.length} values of ", "vectors": "a list of [x, y, z] of ",
                 "quantities": "a list of "}.get(key.kind, "")
        text = f"{shape}{what}" + (f" ({key.unit})" if key.unit != "dimensionless" else "")
        if key.range is not None:
            text += ", " + key.range.text.format(name)
        if key.unit != "dimensionless":
            text += f", e.g. '{example}'"
        return text
    if key.kind == "int":
        text = "a whole number"
        return text + (", " + key.range.text.format(name) if key.range else "")
    if key.kind == "bool":
        return "true or false"
    if key.kind == "pair":
        return 'two material names, e.g. ["glass", "steel"]'
    return "a name"


# --------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _convert(value, key: Key, name: str, dotted: str, ctx: _Context):
    where = ctx.at(dotted)
    kind = key.kind
    if kind == "quantity":
        result = to_si(value, key.unit, where)
        _check_range(result, value, key, name, ctx, dotted)
        return result
    if kind == "vector":
        result = to_si_vector(value, key.unit, where, key.length)
        for k, component in enumerate(result):
            _check_range(component, value, key, name, ctx, f"{dotted}[{k}]")
        return result
    if kind in ("vectors", "quantities"):
        if not isinstance(value, (list, tuple)):
            raise ctx.fail(dotted, f"{value!r} is not a list; expected {_allowed_text(name, key)}")
        out = []
        for k, item in enumerate(value):
            item_where = ctx.at(f"{dotted}[{k}]")
            if kind == "vectors":
                out.append(to_si_vector(item, key.unit, item_where, 3))
            else:
                single = to_si(item, key.unit, item_where)
                _check_range(single, item, key, name, ctx, f"{dotted}[{k}]")
                out.append(single)
        return tuple(out)
    if kind == "int":
        if _is_int(value):
            result = int(value)
        elif isinstance(value, float) and value.is_integer():
            result = int(value)
        else:
            raise ctx.fail(dotted, f"{value!r} is not a whole number; expected {_allowed_text(name, key)}")
        _check_range(result, value, key, name, ctx, dotted)
        return result
    if kind == "bool":
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise ctx.fail(dotted, f"{value!r} is not true or false")
    if kind == "choice":
        if isinstance(value, str) and value in key.choices:
            return value
        allowed = ", ".join(f'"{c}"' for c in key.choices)
        close = _suggest(value, key.choices) if isinstance(value, str) else None
        hint = f' (did you mean "{close}"?)' if close else ""
        raise ctx.fail(dotted, f"{value!r} is not allowed; use one of {allowed}{hint}")
    if kind == "name":
        if isinstance(value, str) and value.strip():
            return value
        raise ctx.fail(dotted, f"{value!r} is not a name; expected a non-empty string")
    if kind == "pair":
        if (isinstance(value, (list, tuple)) and len(value) == 2
                and all(isinstance(v, str) and v for v in value)):
            return (value[0], value[1])
        raise ctx.fail(dotted, f"{value!r} is not a pair of names; expected {_allowed_text(name, key)}")
    if kind == "raw":
        return value
    raise AssertionError(f"unknown key kind {kind}")


def _check_range(result, raw, key: Key, name: str, ctx: _Context, dotted: str) -> None:
    if key.range is not None and not key.range.test(result):
        shown = _short(raw) if not isinstance(raw, (list, tuple)) else repr(result)
        if isinstance(raw, str):
            unit = "" if key.unit == "dimensionless" else " " + key.unit
            shown += f" (= {result:g}{unit})"
        raise ctx.fail(dotted, f"{shown} is out of range; allowed: {key.range.text.format(name)}")


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _read_table(raw, table: Table, path: str, ctx: _Context) -> Dict[str, object]:
    """Convert the leaf keys of ``raw``; returns {TOML name: value} for keys present.

    Sub-tables are returned as their raw dicts for the caller to read.
    """
    if not isinstance(raw, dict):
        raise ctx.fail(path, f"expected a table{' ' + table.title if table.title else ''}, got {_short(raw)}")
    allowed = list(table.keys)
    out: Dict[str, object] = {}
    for name, value in raw.items():
        node = table.keys.get(name)
        if node is None:
            raise _unknown_key(ctx, path, name, allowed)
        dotted = _join(path, name)
        if isinstance(node, Key):
            out[name] = _convert(value, node, name, dotted, ctx)
        elif isinstance(node, ArrayOf):
            if not isinstance(value, list) or not all(isinstance(item, dict) for item in value):
                raise ctx.fail(dotted, f"expected an array of tables [[{name}]], got {_short(value)}")
            out[name] = value
        else:
            if not isinstance(value, dict):
                title = node.title if isinstance(node, Table) and node.title else f"[{dotted}]"
                raise ctx.fail(dotted, f"expected a table {title}, got {_short(value)}")
            out[name] = value
    for name, node in table.keys.items():
        if isinstance(node, Key) and node.required and name not in raw:
            raise SceneError(
                f"missing required key '{_join(path, name)}' in {ctx.file}; "
                f"expected {_allowed_text(name, node)}"
            )
    return out


def _fields(values: Mapping[str, object], table: Table) -> Dict[str, object]:
    """Rename TOML keys to dataclass fields (leaf keys only)."""
    return {table.keys[k].field: v for k, v in values.items() if isinstance(table.keys[k], Key)}


# --------------------------------------------------------------------------
# Overrides
# --------------------------------------------------------------------------


def _parse_override_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        # bare words and quantities such as 0.8 mm
        return text.strip()


def _normalise_overrides(overrides, file: str) -> List[Tuple[str, object]]:
    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        return [(str(k), v) for k, v in overrides.items()]
    pairs = []
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise SceneError(
                f"--set {item!r} for {file}: expected KEY=VALUE, e.g. simulation.dt=\"2e-7 s\" or interactions.0.restitution=0.7"
            )
        key, _, text = item.partition("=")
        pairs.append((key.strip(), _parse_override_value(text)))
    return pairs


def _set_path(document: dict, key: str, value, file: str) -> None:
    segments = [s.strip() for s in key.split(".")]
    if not key or any(not s for s in segments):
        raise SceneError(f"--set {key!r} for {file}: empty key segment; write dotted keys such as bond.disk_radius")
    node: Node = SCENE
    container = document
    for depth, segment in enumerate(segments):
        done = ".".join(segments[:depth])
        last = depth == len(segments) - 1
        where = f"--set {key} for {file}"
        if isinstance(node, (Table, MapOf, Variants)) and not isinstance(container, dict):
            raise SceneError(f"{where}: '{done}' in the file is not a table")
        if isinstance(node, Variants):
            kind = container.get("kind")
            if kind in node.by_kind:
                others = [k for k, t in node.by_kind.items() if k != kind and segment in t.keys]
                if segment not in node.by_kind[kind].keys and others:
                    raise SceneError(f"{where}: key '{_join(done, segment)}' is only for kind = \"{others[0]}\", "
                                     f"and this body has kind = \"{kind}\"")
                node = node.by_kind[kind]
            else:
                merged = {}
                for table in node.by_kind.values():
                    merged.update(table.keys)
                node = Table(merged)
        if isinstance(node, Table):
            if segment not in node.keys:
                close = _suggest(segment, node.keys)
                hint = f"did you mean '{_join(done, close)}'?" if close else "allowed keys here: " + ", ".join(node.keys)
                raise SceneError(f"{where}: unknown key '{_join(done, segment)}'; {hint}")
            child = node.keys[segment]
            if last:
                container[segment] = value
                return
            if not isinstance(child, (Key, ArrayOf)):
                nxt = container.setdefault(segment, {})
                if not isinstance(nxt, dict):
                    raise SceneError(f"{where}: '{_join(done, segment)}' in the file is not a table")
            else:
                nxt = container.get(segment)
            node, container = child, nxt
            continue
        if isinstance(node, MapOf):
            if last:
                container[segment] = value
                return
            nxt = container.setdefault(segment, {})
            if not isinstance(nxt, dict):
                raise SceneError(f"{where}: '{_join(done, segment)}' in the file is not a table")
            node, container = node.item, nxt
            continue
        if isinstance(node, ArrayOf) or isinstance(node, Key):
            if not isinstance(container, list):
                if isinstance(node, ArrayOf):
                    raise SceneError(
                        f"{where}: '{done}' has no entries in the file; add them to the file, then override"
                    )
                raise SceneError(f"{where}: '{done}' is a single value and has no sub-key '{segment}'")
            try:
                index = int(segment)
            except ValueError:
                raise SceneError(f"{where}: '{segment}' is not an index; '{done}' is a list, use {done}.0") from None
            if not 0 <= index < len(container):
                raise SceneError(
                    f"{where}: index {index} is out of range, '{done}' in the file has {len(container)} "
                    f"entries (0..{len(container) - 1})"
                )
            if last:
                container[index] = value
                return
            nxt = container[index]
            node = node.item if isinstance(node, ArrayOf) else node
            container = nxt
            continue
        raise AssertionError(node)


def apply_overrides(document: dict, overrides, file: str = "the scene") -> dict:
    """Return a copy of ``document`` with ``--set`` overrides applied.

    ``overrides`` is a list of "KEY=VALUE" strings (VALUE is read as a TOML
    value, falling back to a bare string) or a mapping {dotted key: value}.
    A key the schema does not know is an error.
    """
    result = copy.deepcopy(document)
    for key, value in _normalise_overrides(overrides, file):
        _set_path(result, key, value, file)
    return result


# --------------------------------------------------------------------------
# Files referenced by particle bodies
# --------------------------------------------------------------------------


@dataclass
class _Rows:
    header: List[str]
    rows: List[List[str]]
    lines: List[int]           # line number of each row in the file
    units: Optional[List[str]] = None


def _read_csv(path: Path, dotted: str, ctx: _Context) -> _Rows:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise ctx.fail(dotted, f"cannot read '{path}' ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise ctx.fail(dotted, f"'{path}' is not a UTF-8 text file") from None
    rows, lines = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        rows.append([cell.strip() for cell in next(csv.reader([line]))])
        lines.append(number)
    if not rows:
        raise ctx.fail(dotted, f"'{path}' is empty; expected a header row")
    return _Rows([h.lower() for h in rows[0]], rows[1:], lines[1:])


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _file_where(ctx: _Context, dotted: str, path: Path, line: int) -> str:
    return f"{ctx.at(dotted)}, {path.name} line {line}"


def _read_particle_file(path: Path, dotted: str, ctx: _Context) -> Dict[str, object]:
    table = _read_csv(path, dotted, ctx)
    header = table.header
    for name in header:
        if name not in PARTICLE_COLUMNS:
            close = _suggest(name, PARTICLE_COLUMNS)
            hint = f"did you mean '{close}'?" if close else "allowed: " + ", ".join(PARTICLE_COLUMNS)
            raise ctx.fail(dotted, f"unknown column '{name}' in {path.name}; {hint}")
    if len(set(header)) != len(header):
        raise ctx.fail(dotted, f"{path.name} repeats a column name in its header {header}")
    for needed in ("x", "y", "z", "radius"):
        if needed not in header:
            raise ctx.fail(dotted, f"{path.name} has no '{needed}' column; the header needs x,y,z,radius")
    for group in (("vx", "vy", "vz"), ("wx", "wy", "wz")):
        present = [c for c in group if c in header]
        if present and len(present) != 3:
            raise ctx.fail(dotted, f"{path.name} has {present} but not all of {list(group)}")
    numeric = [c for c in header if PARTICLE_COLUMNS[c] is not None]
    scale = {c: 1.0 for c in numeric}
    rows, lines = table.rows, table.lines
    # an optional second header row gives each column's unit (empty: SI)
    if rows and not _is_number(rows[0][header.index("x")] if len(rows[0]) == len(header) else "0"):
        units_row, unit_line = rows[0], lines[0]
        if len(units_row) != len(header):
            raise SceneError(f"{_file_where(ctx, dotted, path, unit_line)}: the units row has "
                             f"{len(units_row)} cells, the header {len(header)}")
        for column, unit in zip(header, units_row):
            if column in scale and unit and unit != "-":
                scale[column] = to_si(f"1 {unit}", PARTICLE_COLUMNS[column],
                                      f"{_file_where(ctx, dotted, path, unit_line)}, unit of '{column}'")
        rows, lines = rows[1:], lines[1:]
    if not rows:
        raise ctx.fail(dotted, f"{path.name} has no particle rows")
    values = {c: np.empty(len(rows)) for c in numeric}
    materials = [] if "material" in header else None
    for k, (row, line) in enumerate(zip(rows, lines)):
        if len(row) != len(header):
            raise SceneError(f"{_file_where(ctx, dotted, path, line)}: {len(row)} cells, "
                             f"the header has {len(header)} ({','.join(header)})")
        for column, cell in zip(header, row):
            if column == "material":
                materials.append(cell)
                continue
            try:
                number = float(cell)
            except ValueError:
                raise SceneError(f"{_file_where(ctx, dotted, path, line)}: {column} {cell!r} "
                                 f"is not a number") from None
            if not math.isfinite(number):
                raise SceneError(f"{_file_where(ctx, dotted, path, line)}: {column} {cell!r} is not finite")
            values[column][k] = number * scale[column]
    bad = np.flatnonzero(~(values["radius"] > 0))
    if bad.size:
        k = int(bad[0])
        raise SceneError(f"{_file_where(ctx, dotted, path, lines[k])}: radius {rows[k][header.index('radius')]!r} "
                         f"is out of range; allowed: radius > 0")
    return {"values": values, "materials": materials, "lines": lines}


def _read_bonds(value, n_particles: int, dotted: str, ctx: _Context) -> Tuple[Tuple[int, int], ...]:
    """Bonds from a CSV file with columns i,j or an inline list of [i, j]."""
    pairs: List[Tuple[int, int]] = []
    wheres: List[str] = []
    if isinstance(value, str):
        path = ctx.base_dir / value
        table = _read_csv(path, dotted, ctx)
        if table.header != ["i", "j"]:
            raise ctx.fail(dotted, f"{path.name} header is {','.join(table.header)}; expected i,j")
        for row, line in zip(table.rows, table.lines):
            where = _file_where(ctx, dotted, path, line)
            if len(row) != 2:
                raise SceneError(f"{where}: expected 2 cells i,j, got {len(row)}")
            try:
                pairs.append((int(row[0]), int(row[1])))
            except ValueError:
                raise SceneError(f"{where}: {row} are not whole numbers (zero-based particle rows)") from None
            wheres.append(where)
    elif isinstance(value, (list, tuple)):
        for k, item in enumerate(value):
            where = ctx.at(f"{dotted}[{k}]")
            if not (isinstance(item, (list, tuple)) and len(item) == 2 and all(_is_int(v) for v in item)):
                raise SceneError(f"{where}: {item!r} is not a pair of whole numbers [i, j]")
            pairs.append((int(item[0]), int(item[1])))
            wheres.append(where)
    else:
        raise ctx.fail(dotted, f"{value!r}: expected a file name such as \"bonds.csv\" or a list of [i, j]")
    seen = set()
    for (i, j), where in zip(pairs, wheres):
        for index in (i, j):
            if not 0 <= index < n_particles:
                raise SceneError(f"{where}: particle {index} does not exist; rows are numbered 0..{n_particles - 1}")
        if i == j:
            raise SceneError(f"{where}: bond {i}-{j} joins a particle to itself")
        if (min(i, j), max(i, j)) in seen:
            raise SceneError(f"{where}: bond {i}-{j} is listed twice")
        seen.add((min(i, j), max(i, j)))
    return tuple(pairs)


# --------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------


def _build_particles(raw: dict, path: str, ctx: _Context, has_bond: bool):
    values = _read_table(raw, PARTICLES, path, ctx)
    inline = [k for k in ("positions", "radii") if k in values]
    source_file = values.get("file")
    lines = None
    if source_file is not None:
        if not isinstance(source_file, str) or not source_file:
            raise ctx.fail(_join(path, "file"), f"{source_file!r} is not a file name")
        if inline or "velocities" in values or "angular_velocities" in values:
            extra = inline + [k for k in ("velocities", "angular_velocities") if k in values]
            raise ctx.fail(_join(path, "file"), f"give particles either in a file or inline, not both "
                                                f"(remove {', '.join(extra)} or file)")
        file_path = ctx.base_dir / source_file
        data = _read_particle_file(file_path, _join(path, "file"), ctx)
        cols = data["values"]
        positions = np.column_stack([cols["x"], cols["y"], cols["z"]])
        radii = cols["radius"]
        velocities = np.column_stack([cols[c] for c in ("vx", "vy", "vz")]) if "vx" in cols else None
        spins = np.column_stack([cols[c] for c in ("wx", "wy", "wz")]) if "wx" in cols else None
        lines = data["lines"]
        materials = data["materials"]
        if materials is not None:
            default = values.get("material")
            for k, name in enumerate(materials):
                if not name:
                    if default is None:
                        raise SceneError(f"{_file_where(ctx, _join(path, 'file'), file_path, lines[k])}: "
                                         f"empty material and the body has no material key")
                    materials[k] = default
            values.setdefault("material", materials[0])
            materials = tuple(materials)
        source = str(file_path)
    else:
        if len(inline) != 2:
            missing = "radii" if "positions" in values else "positions"
            raise SceneError(f"missing required key '{_join(path, missing)}' in {ctx.file}; a particles body "
                             f"needs positions and radii, or file = \"packing.csv\"")
        positions = np.asarray(values["positions"], dtype=float).reshape(-1, 3)
        radii = np.asarray(values["radii"], dtype=float)
        if len(positions) == 0:
            raise ctx.fail(_join(path, "positions"), "is empty; give at least one particle")
        if len(radii) != len(positions):
            raise ctx.fail(_join(path, "radii"), f"has {len(radii)} values but positions has {len(positions)}")
        velocities = spins = None
        for key in ("velocities", "angular_velocities"):
            if key in values:
                arr = np.asarray(values[key], dtype=float).reshape(-1, 3)
                if len(arr) != len(positions):
                    raise ctx.fail(_join(path, key), f"has {len(arr)} rows but positions has {len(positions)}")
                if key == "velocities":
                    velocities = arr
                else:
                    spins = arr
        materials = None
        source = None
    if "material" not in values:
        raise SceneError(f"missing required key '{_join(path, 'material')}' in {ctx.file}; expected a material name")
    bonds = None
    if "bonds" in values:
        if not has_bond:
            raise ctx.fail(_join(path, "bonds"), "bonds are listed but the scene has no [bond] table with their "
                                                 "stiffness and strength")
        bonds = _read_bonds(values["bonds"], len(radii), _join(path, "bonds"), ctx)

    def vectors(arr):
        return None if arr is None else tuple(tuple(float(v) for v in row) for row in arr)

    body = ParticleBody(
        kind="particles",
        material=values["material"],
        positions_m=vectors(positions),
        radii_m=tuple(float(r) for r in radii),
        velocities_m_per_s=vectors(velocities),
        angular_velocities_rad_per_s=vectors(spins),
        materials=materials,
        bonds=bonds,
        source_file=source,
    )
    return body, (positions, radii, lines, Path(source).name if source else None)


def _build_stalk(raw: dict, path: str, ctx: _Context) -> StalkBody:
    values = _read_table(raw, STALK, path, ctx)
    fields = _fields(values, STALK)
    pith_path = _join(path, "pith")
    if "pith" in values:
        pith = _read_table(values["pith"], PITH, pith_path, ctx)
        if "target_filling_rate" in pith and "target_solid_fraction" in pith:
            raise ctx.fail(pith_path, "give target_solid_fraction (of the cylinder inside the cortex) or "
                                      "target_filling_rate (of the whole stalk, the paper's measure), not both")
        counted = [m for m in ("small", "large") if isinstance(pith.get(m), dict) and "count" in pith[m]]
        if len(counted) == 1:
            other = "large" if counted[0] == "small" else "small"
            raise ctx.fail(_join(pith_path, f"{other}.count"), "is missing: give count for both pith modes "
                                                                "or for neither")
        fields.update(_fields(pith, PITH))
        for mode_name in ("small", "large"):
            if mode_name in pith:
                mode_values = _read_table(pith[mode_name], PITH_MODE, _join(pith_path, mode_name), ctx)
                default: PithMode = getattr(StalkBody, mode_name)
                mode = PithMode(
                    mean_radius_m=mode_values.get("mean_radius", default.mean_radius_m),
                    sd_radius_m=mode_values.get("sd", default.sd_radius_m),
                    fraction=mode_values.get("fraction", default.fraction),
                    count=mode_values.get("count", default.count),
                )
                fields[mode_name] = mode
    stalk = StalkBody(**fields)
    _check_stalk_geometry(stalk, path, ctx)
    return stalk


def _check_stalk_geometry(s: StalkBody, path: str, ctx: _Context) -> None:
    """The builder's own feasibility rules (tdem.build.stalk), reported with file and key."""
    mm = 1e3
    a, b = _semi_axes(s)
    outer = min(a, b)
    what = "half the smaller of axes" if s.axes_m is not None else "half the diameter"
    if s.cortex_thickness_m >= outer:
        raise ctx.fail(_join(path, "cortex_thickness"),
                       f"{s.cortex_thickness_m * mm:g} mm leaves no pith; it must be less than {what} "
                       f"({outer * mm:g} mm)")
    r3 = _cortex_radius(s)
    if r3 >= outer:
        raise ctx.fail(_join(path, "cortex_radius"),
                       f"{r3 * mm:g} mm must be less than {what} ({outer * mm:g} mm)")
    # rings sit every ring_spacing, the first half a spacing from the end
    if round(s.length_m / s.ring_spacing_m) < 1:
        raise ctx.fail(_join(path, "ring_spacing"),
                       f"{s.ring_spacing_m * mm:g} mm leaves no room for a cortex ring on a "
                       f"{s.length_m * mm:g} mm stalk; shorten the spacing or lengthen the stalk")
    modes = (("small", s.small), ("large", s.large))
    for name, mode in modes:
        if mode.mean_radius_m - 3.0 * mode.sd_radius_m <= 0.0:
            raise ctx.fail(_join(path, f"pith.{name}.sd"),
                           f"mean - 3 sd = {(mode.mean_radius_m - 3 * mode.sd_radius_m) * mm:g} mm; "
                           f"pith radii are drawn within mean +- 3 sd and must stay positive")
    problem = s.pith_fraction_error()
    if problem:
        raise ctx.fail(_join(path, "pith"), problem)
    # the pith is the region farther than 2 r3 (one cortex sphere diameter) from the surface
    pith_half_width = outer - 2.0 * r3
    for name, mode in modes:
        largest = mode.mean_radius_m + 3.0 * mode.sd_radius_m
        if mode.fraction > 0 and (2.0 * largest > pith_half_width or 4.0 * largest > s.length_m):
            raise ctx.fail(_join(path, f"pith.{name}.mean_radius"),
                           f"pith spheres up to mean + 3 sd = {largest * mm:g} mm do not fit in the pith "
                           f"(half width {what} - 2 x cortex sphere radius = {pith_half_width * mm:g} mm, "
                           f"which must hold two of them; length {s.length_m * mm:g} mm, four); "
                           f"thin the cortex or use smaller pith spheres")
    if a != b:
        sharpest = outer ** 2 / max(a, b)
        largest = max(m.mean_radius_m + 3.0 * m.sd_radius_m for _, m in modes)
        if 2.0 * r3 + largest >= sharpest:
            raise ctx.fail(_join(path, "axes"),
                           f"the ellipse is too flat: its sharpest curvature radius {sharpest * mm:g} mm is "
                           f"below a cortex sphere diameter plus a pith sphere ({(2 * r3 + largest) * mm:g} mm); "
                           f"use rounder axes")


def _semi_axes(s: StalkBody) -> Tuple[float, float]:
    if s.axes_m is not None:
        return 0.5 * s.axes_m[0], 0.5 * s.axes_m[1]
    return 0.5 * s.diameter_m, 0.5 * s.diameter_m


def _cortex_radius(s: StalkBody) -> float:
    return s.cortex_radius_m if s.cortex_radius_m is not None else 0.5 * s.cortex_thickness_m


# Global directions of the section's first axis (2a), second axis (2b) and the stalk axis,
# the cyclic mapping documented in tdem.build.stalk.
_STALK_FRAME = {
    "x": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),
    "y": ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "z": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
}


def _stalk_materials(s: StalkBody) -> Tuple[str, ...]:
    cortex = s.cortex_material or s.material
    pith = s.pith_material or s.material
    return tuple(dict.fromkeys((cortex, pith)))


def _build_walls(raw_walls, ctx: _Context) -> Tuple[Wall, ...]:
    walls = []
    names = set()
    for k, raw in enumerate(raw_walls):
        path = f"walls.{k}"
        values = _read_table(raw, WALL, path, ctx)
        fields = _fields(values, WALL)
        normal = np.asarray(fields["normal"], dtype=float)
        length = float(np.linalg.norm(normal))
        if not length > 0:
            raise ctx.fail(_join(path, "normal"), "is the zero vector; give the direction into the domain, "
                                                  "e.g. [0.0, 0.0, 1.0]")
        fields["normal"] = tuple(float(v) for v in normal / length)
        if fields["name"] in names:
            raise ctx.fail(_join(path, "name"), f"'{fields['name']}' is used by another wall; names must be unique")
        names.add(fields["name"])
        if fields.get("role") == "loading":
            if "stop_displacement_m" not in fields:
                raise SceneError(f"missing required key '{path}.stop_displacement' in {ctx.file}; "
                                 f"a loading wall needs it, e.g. stop_displacement = \"4 mm\"")
            if not any(fields.get("velocity_m_per_s", (0.0, 0.0, 0.0))):
                raise ctx.fail(_join(path, "velocity"), "a loading wall must move; give a non-zero velocity, "
                                                        "e.g. [0.0, 0.0, \"-10 mm/min\"]")
        elif "stop_displacement_m" in fields:
            raise ctx.fail(_join(path, "stop_displacement"), 'only a wall with role = "loading" stops the run; '
                                                             'add role = "loading" or remove stop_displacement')
        walls.append(Wall(**fields))
    loading = [k for k, w in enumerate(walls) if w.role == "loading"]
    if len(loading) > 1:
        raise ctx.fail(f"walls.{loading[1]}.role", f'walls {loading} all have role = "loading"; at most one may')
    return tuple(walls)


def _check_particles_clear_of_walls(body_path: str, positions, radii, lines, file_name, walls,
                                    ctx: _Context) -> None:
    for wall in walls:
        distance = (positions - np.asarray(wall.point_m)) @ np.asarray(wall.normal)
        inside = np.flatnonzero(distance < radii * (1.0 - _TOUCH_TOLERANCE))
        if inside.size:
            k = int(inside[0])
            if lines is None:
                where = ctx.at(f"{body_path}.positions[{k}]")
            else:
                where = f"{ctx.at(body_path + '.file')}, {file_name} line {lines[k]}"
            raise SceneError(
                f"{where}: particle {k} at {tuple(round(float(v), 9) for v in positions[k])} m with radius "
                f"{radii[k]:g} m overlaps wall '{wall.name}' (distance from its plane {distance[k]:g} m < radius); "
                f"move the particle or the wall"
            )


def _check_stalk_clear_of_walls(body_path: str, s: StalkBody, walls, ctx: _Context) -> None:
    # The stalk's spheres are built later; its bounding (elliptic) cylinder is a cheap stand-in.
    first, second, axis = (np.asarray(v) for v in _STALK_FRAME[s.axis])
    a, b = _semi_axes(s)
    for wall in walls:
        n = np.asarray(wall.normal)
        # largest extent of the cylinder towards the wall: half its length along the axis
        # plus the section ellipse's support in the normal's direction
        reach = (0.5 * s.length_m * abs(float(n @ axis))
                 + math.hypot(a * float(n @ first), b * float(n @ second)))
        distance = float((np.asarray(s.center_m) - np.asarray(wall.point_m)) @ n)
        if distance - reach < -_TOUCH_TOLERANCE * s.diameter_m:
            raise ctx.fail(
                body_path,
                f"the stalk (centre {s.center_m} m, section {2 * a:g} x {2 * b:g} m, length {s.length_m:g} m "
                f"along {s.axis}) crosses wall '{wall.name}' (centre {distance:g} m from its plane, needs "
                f">= {reach:g} m); move the stalk's center or the wall",
            )


def _check_interactions(materials, interactions, bodies, walls, ctx: _Context) -> None:
    defined = {m.name for m in materials}
    seen = {}
    for k, it in enumerate(interactions):
        for name in it.materials:
            if name not in defined:
                raise ctx.fail(f"interactions.{k}.materials", _undefined(name, defined))
        pair = frozenset(it.materials)
        if pair in seen:
            raise ctx.fail(f"interactions.{k}.materials",
                           f"{list(it.materials)} repeats interactions.{seen[pair]}; give each pair once")
        seen[pair] = k
    # which materials can meet: every particle material with every other and with every wall
    particle = {}   # material -> where it is used
    for k, body in enumerate(bodies):
        if isinstance(body, StalkBody):
            names = _stalk_materials(body)
        else:
            names = tuple(dict.fromkeys(body.materials)) if body.materials is not None else (body.material,)
        for name in names:
            particle.setdefault(name, f"bodies.{k}")
    wall_materials = {}
    for w in walls:
        wall_materials.setdefault(w.material, f"wall '{w.name}'")
    names = list(particle)
    needed = []
    for a_index, a in enumerate(names):
        for b in names[a_index:]:
            needed.append((a, b, f"particles of {particle[a]} and {particle[b]}"))
        for b, where in wall_materials.items():
            needed.append((a, b, f"particles of {particle[a]} and {where}"))
    for a, b, why in needed:
        if frozenset((a, b)) not in seen:
            raise SceneError(
                f"interactions in {ctx.file}: no entry for materials '{a}' and '{b}', which can meet "
                f"({why}); add [[interactions]] with materials = [\"{a}\", \"{b}\"], restitution and "
                f"static_friction"
            )


def _undefined(name: str, defined) -> str:
    close = _suggest(name, sorted(defined))
    hint = f"; did you mean '{close}'?" if close else ""
    listed = ", ".join(sorted(defined)) or "none"
    return f"material '{name}' is not defined in [materials] (defined: {listed}){hint}"


def _check_material_names(scene_bodies, walls, defined, ctx: _Context) -> None:
    for k, body in enumerate(scene_bodies):
        for key in ("material", "cortex_material", "pith_material"):
            name = getattr(body, key, None)
            if name is not None and name not in defined:
                raise ctx.fail(f"bodies.{k}.{key}", _undefined(name, defined))
        if isinstance(body, ParticleBody) and body.materials is not None:
            for row, name in enumerate(body.materials):
                if name not in defined:
                    raise ctx.fail(f"bodies.{k}.file", f"row {row}: " + _undefined(name, defined))
    for k, wall in enumerate(walls):
        if wall.material not in defined:
            raise ctx.fail(f"walls.{k}.material", _undefined(wall.material, defined))


def _as_list(raw, name: str, ctx: _Context) -> list:
    if raw is None:
        return []
    if not isinstance(raw, list) or not all(isinstance(item, dict) for item in raw):
        raise ctx.fail(name, f"expected an array of tables [[{name}]]")
    return raw


def scene_from_document(document: dict, source_path: Optional[str] = None,
                        overridden: Sequence[str] = ()) -> Scene:
    """Validate a parsed TOML document (after overrides) and build the Scene."""
    file = str(source_path) if source_path is not None else "<scene>"
    base_dir = Path(source_path).parent if source_path is not None else Path(".")
    ctx = _Context(file, base_dir, tuple(overridden))
    top = _read_table(document, SCENE, "", ctx)

    simulation = SimulationConfig(**_fields(_read_table(top.get("simulation", {}), SIMULATION, "simulation", ctx),
                                            SIMULATION))

    if "materials" not in top or not top["materials"]:
        raise SceneError(f"missing required table [materials] in {file}; define at least one, e.g. "
                         f"[materials.glass] with density, poisson and shear_modulus")
    materials = []
    for name, raw in top["materials"].items():
        values = _read_table(raw, MATERIAL, f"materials.{name}", ctx)
        materials.append(Material(name=name, **_fields(values, MATERIAL)))
    defined = {m.name for m in materials}

    interactions = tuple(
        Interaction(**_fields(_read_table(raw, INTERACTION, f"interactions.{k}", ctx), INTERACTION))
        for k, raw in enumerate(_as_list(document.get("interactions"), "interactions", ctx))
    )

    bond = None
    if "bond" in top:
        values = _read_table(top["bond"], BOND, "bond", ctx)
        if ("disk_radius" in values) == ("disk_radius_scale" in values):
            raise ctx.fail("bond", "give exactly one of disk_radius (fixed, e.g. \"0.78 mm\") or "
                                   "disk_radius_scale (times the smaller radius)")
        if "contact_radius_factor" in values and "target_bonds_per_particle" in values:
            raise ctx.fail("bond", "give contact_radius_factor (the bonding range) or target_bonds_per_particle "
                                   "(B/N, the range is then chosen on the packing), not both; remove one")
        if "separation_factor" in values and not values.get("break_on_separation", False):
            raise ctx.fail("bond.separation_factor", "has no effect without break_on_separation = true; "
                                                     "set that too, or remove separation_factor")
        bond = BondConfig(**_fields(values, BOND))

    walls = _build_walls(_as_list(document.get("walls"), "walls", ctx), ctx)

    raw_bodies = _as_list(document.get("bodies"), "bodies", ctx)
    if not raw_bodies:
        raise SceneError(f"missing required table [[bodies]] in {file}; add at least one body "
                         f"(kind = \"particles\" or kind = \"stalk\")")
    bodies = []
    placed = []
    for k, raw in enumerate(raw_bodies):
        path = f"bodies.{k}"
        kind = raw.get("kind")
        if kind is None:
            raise SceneError(f"missing required key '{path}.kind' in {file}; expected \"particles\" or \"stalk\"")
        kind = _convert(kind, PARTICLES.keys["kind"], "kind", f"{path}.kind", ctx)
        if kind == "stalk":
            for name in raw:
                if name not in STALK.keys and name in PARTICLES.keys:
                    raise _unknown_key(ctx, path, name, list(STALK.keys), ' (only for kind = "particles")')
            body = _build_stalk(raw, path, ctx)
            placed.append((path, body, None))
        else:
            for name in raw:
                if name not in PARTICLES.keys and name in STALK.keys:
                    raise _unknown_key(ctx, path, name, list(PARTICLES.keys), ' (only for kind = "stalk")')
            body, arrays = _build_particles(raw, path, ctx, bond is not None)
            placed.append((path, body, arrays))
        bodies.append(body)

    _check_material_names(bodies, walls, defined, ctx)
    _check_interactions(materials, interactions, bodies, walls, ctx)
    for path, body, arrays in placed:
        if arrays is None:
            _check_stalk_clear_of_walls(path, body, walls, ctx)
        else:
            _check_particles_clear_of_walls(path, *arrays, walls, ctx)

    output = OutputConfig(**_fields(_read_table(top.get("output", {}), OUTPUT, "output", ctx), OUTPUT))
    calibration_free = _calibration_free(top.get("calibration", {}), document, ctx)

    if simulation.duration_s is None and not any(w.role == "loading" for w in walls):
        raise SceneError(f"missing required key 'simulation.duration' in {file}; without a wall with "
                         f"role = \"loading\" nothing else ends the run, e.g. duration = \"0.01 s\"")

    return Scene(
        simulation=simulation,
        materials=tuple(materials),
        interactions=interactions,
        bodies=tuple(bodies),
        walls=walls,
        bond=bond,
        output=output,
        calibration_free=calibration_free,
        source_path=source_path if source_path is None else str(source_path),
        document=document,
    )


def document_value(document: dict, dotted: str):
    """The raw value at a dotted scene key (``bond.disk_radius``, ``walls.1.velocity``), None if absent."""
    node = document
    for seg in dotted.split("."):
        if isinstance(node, list) and seg.isdigit() and int(seg) < len(node):
            node = node[int(seg)]
        elif isinstance(node, dict) and seg in node:
            node = node[seg]
        else:
            return None
    return node


def _calibration_free(raw, document: dict, ctx: _Context) -> Tuple[str, ...]:
    """``[calibration] free``: the scene keys to fit by default, each one the scene sets to a number."""
    table = _read_table(raw, CALIBRATION, "calibration", ctx)
    if "free" not in table:
        return ()
    keys = table["free"]
    if not (isinstance(keys, list) and keys and all(isinstance(k, str) and k for k in keys)):
        raise ctx.fail("calibration.free", f"expected a list of scene keys, got {_short(keys)}; "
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
            why = "the scene does not set it" if value is None else f"its value {_short(value)} is not a number"
            raise ctx.fail(f"calibration.free.{k}", f"{key!r} cannot be fitted: {why}; list keys the "
                           "scene sets to a number or a quantity, e.g. \"bond.normal_stiffness_per_area\"")
    if len(set(keys)) != len(keys):
        raise ctx.fail("calibration.free", "names a key twice; list each key once")
    return tuple(keys)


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
    pairs = _normalise_overrides(overrides, file)
    for key, value in pairs:
        _set_path(document, key, value, file)
    return scene_from_document(document, file, [key for key, _ in pairs])


# --------------------------------------------------------------------------
# Hash
# --------------------------------------------------------------------------


def _referenced_files(scene: Scene) -> List[Path]:
    base = Path(scene.source_path).parent if scene.source_path else Path(".")
    files = []
    for body in (scene.document or {}).get("bodies", []) or []:
        if not isinstance(body, dict):
            continue
        for key in ("file", "bonds"):
            if isinstance(body.get(key), str):
                files.append(base / body[key])
    return files


# significant digits of a float in the canonical scene: unit conversion leaves the last bit
# to chance ("0.78 mm" is 0.0007800000000000001 m, 7.8e-4 is 0.00078), and values that
# agree to 12 digits are one physical scene
_CANONICAL_DIGITS = 12


def _canonical(value):
    if isinstance(value, float):
        return float(f"{value:.{_CANONICAL_DIGITS}g}")
    if isinstance(value, dict):
        return {k: _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return value


def canonical_scene(scene: Scene) -> dict:
    """The validated scene as plain data: SI values, no spelling, no provenance.

    What the scene computes and nothing else: the TOML's spelling (``3.2e7``
    or ``"32000000 N/m^3"``, key order, defaults written out or left out),
    the file's location and the data files' names drop out; the data files'
    contents are in it as the values read from them.
    """
    import dataclasses

    bare = dataclasses.replace(scene, source_path=None, document=None)
    doc = dataclasses.asdict(bare)
    for body in doc["bodies"]:
        body.pop("source_file", None)
    return _canonical(doc)


def scene_digest(scene: Scene) -> str:
    """sha256 (64 hex digits) of :func:`canonical_scene` and the bytes of the files it names."""
    digest = hashlib.sha256()
    digest.update(json.dumps(canonical_scene(scene), sort_keys=True, separators=(",", ":"),
                             default=str).encode("utf-8"))
    for path in _referenced_files(scene):
        digest.update(b"\0file\0")
        try:
            digest.update(hashlib.sha256(path.read_bytes()).digest())
        except OSError:
            digest.update(b"unreadable")
    return digest.hexdigest()


def scene_hash(scene: Scene) -> str:
    """First 16 hex digits of :func:`scene_digest` (summary.json's ``scene_hash``).

    It does not depend on how the TOML file spells its values, on its key
    order or formatting, nor on where it lives.
    """
    return scene_digest(scene)[:16]
