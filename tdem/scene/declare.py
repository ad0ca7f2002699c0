"""The vocabulary a scene key is declared in, once, on its dataclass field.

A field of a :mod:`tdem.scene.schema` dataclass says, through one of the
helpers below (``quantity("m", POSITIVE, "disk radius of a bond")``), its TOML
key, kind of value, SI unit, allowed range, default and one-line doc.
:func:`table_of` turns a dataclass into the :class:`Table` the loader,
``--set``, the hash, the DOE and loop key checks and ``docs/scene-keys.md``
read, so adding a key is one edit: the field.

The declaration sits on the dataclass rather than the dataclass being made
from a table because the dataclasses are the API the builders, the engine and
the tests construct directly; their attribute names, defaults and types stay
readable where they are used.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Dict, Mapping, Optional, Tuple, Union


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
    doc: str = ""
    default: object = None


@dataclass(frozen=True)
class Table:
    keys: Mapping[str, "Node"]
    # shown in "missing table" messages
    title: str = ""
    doc: str = ""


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

_META = "tdem"   # the dataclasses.field metadata entry a declaration lives under


@dataclass(frozen=True)
class Group:
    """A TOML sub-table whose keys are fields of the enclosing dataclass ([bodies.pith])."""

    key: str
    title: str
    doc: str = ""


@dataclass(frozen=True)
class _Spec:
    kind: str
    doc: str
    key: Optional[str] = None            # TOML name; None: the field's name
    unit: str = "dimensionless"
    range: Optional[Range] = None
    required: Optional[bool] = None      # None: required when the field has no default
    choices: Tuple[str, ...] = ()
    length: int = 3
    group: Optional[Group] = None
    item: object = None                  # the dataclass (or {kind: dataclass}) of a table node
    title: str = ""


_NO_DEFAULT = dataclasses.MISSING


def _declared(spec: _Spec, default=_NO_DEFAULT, factory=_NO_DEFAULT):
    if factory is not _NO_DEFAULT:
        return dataclasses.field(default_factory=factory, metadata={_META: spec})
    return dataclasses.field(default=default, metadata={_META: spec})


def quantity(unit: str, range_: Optional[Range], doc: str, default=_NO_DEFAULT, **spec):
    """A number in ``unit`` (strings with units are converted to SI)."""
    return _declared(_Spec("quantity", doc, unit=unit, range=range_, **spec), default)


def quantities(unit: str, range_: Optional[Range], doc: str, default=_NO_DEFAULT, **spec):
    """A list of numbers in ``unit``."""
    return _declared(_Spec("quantities", doc, unit=unit, range=range_, **spec), default)


def vector(unit: str, doc: str, default=_NO_DEFAULT, length: int = 3, range_: Optional[Range] = None, **spec):
    """A list of ``length`` numbers in ``unit``."""
    return _declared(_Spec("vector", doc, unit=unit, range=range_, length=length, **spec), default)


def vectors(unit: str, doc: str, default=_NO_DEFAULT, **spec):
    """A list of [x, y, z] in ``unit``."""
    return _declared(_Spec("vectors", doc, unit=unit, **spec), default)


def integer(range_: Optional[Range], doc: str, default=_NO_DEFAULT, **spec):
    return _declared(_Spec("int", doc, range=range_, **spec), default)


def flag(doc: str, default=_NO_DEFAULT, **spec):
    return _declared(_Spec("bool", doc, **spec), default)


def choice(choices: Tuple[str, ...], doc: str, default=_NO_DEFAULT, **spec):
    return _declared(_Spec("choice", doc, choices=tuple(choices), **spec), default)


def identifier(doc: str, default=_NO_DEFAULT, **spec):
    """A non-empty string (a material or wall name)."""
    return _declared(_Spec("name", doc, **spec), default)


def pair(doc: str, default=_NO_DEFAULT, **spec):
    return _declared(_Spec("pair", doc, **spec), default)


def raw(doc: str, default=_NO_DEFAULT, **spec):
    """A value the section builder reads itself (a file name, a bond list)."""
    return _declared(_Spec("raw", doc, **spec), default)


def table(item, title: str, doc: str, default=_NO_DEFAULT, factory=_NO_DEFAULT, **spec):
    """A sub-table read into the dataclass ``item``."""
    return _declared(_Spec("table", doc, item=item, title=title, **spec), default, factory)


def table_map(item, title: str, doc: str, default=_NO_DEFAULT, **spec):
    """User-named sub-tables ([materials.NAME]), each an ``item``."""
    return _declared(_Spec("map", doc, item=item, title=title, **spec), default)


def array(item, title: str, doc: str, default=_NO_DEFAULT, **spec):
    """An array of tables; ``item`` is a dataclass or {kind: dataclass} told apart by ``kind``."""
    return _declared(_Spec("array", doc, item=item, title=title, **spec), default)


def undeclared(default=_NO_DEFAULT, factory=_NO_DEFAULT):
    """A field no TOML key sets (a table's name, provenance)."""
    if factory is not _NO_DEFAULT:
        return dataclasses.field(default_factory=factory)
    return dataclasses.field(default=default)


def spec_of(f: dataclasses.Field) -> Optional[_Spec]:
    return f.metadata.get(_META)


def field_default(f: dataclasses.Field):
    """The field's default (its factory's value), or MISSING."""
    if f.default is not _NO_DEFAULT:
        return f.default
    if f.default_factory is not _NO_DEFAULT:
        return f.default_factory()
    return _NO_DEFAULT


def _node(f: dataclasses.Field, spec: _Spec, defaults) -> Node:
    if spec.kind == "table":
        # a sub-table's keys default to the fields of the field's default (StalkBody.small)
        default = field_default(f) if defaults is None else getattr(defaults, f.name)
        return table_of(spec.item, spec.title, spec.doc, None if default is _NO_DEFAULT else default)
    if spec.kind == "map":
        return MapOf(table_of(spec.item, spec.title, spec.doc))
    if spec.kind == "array":
        if isinstance(spec.item, Mapping):
            return ArrayOf(Variants({k: table_of(cls, spec.title, spec.doc) for k, cls in spec.item.items()}))
        return ArrayOf(table_of(spec.item, spec.title, spec.doc))
    default = field_default(f) if defaults is None else getattr(defaults, f.name)
    required = spec.required if spec.required is not None else default is _NO_DEFAULT
    return Key(f.name, spec.kind, spec.unit, spec.range, required, spec.choices, spec.length, spec.doc,
               None if default is _NO_DEFAULT else default)


def table_of(cls, title: str = "", doc: str = "", defaults=None) -> Table:
    """The TOML table a declared dataclass is read from, keys in field order.

    A :class:`Group` puts its fields into a sub-table, placed where its first
    field stands. ``defaults``: an instance whose values are the keys' defaults
    (a sub-table's default), instead of the fields' own.
    """
    keys: Dict[str, Node] = {}
    groups: Dict[str, Dict[str, Node]] = {}
    for f in dataclasses.fields(cls):
        spec = spec_of(f)
        if spec is None:
            continue
        node = _node(f, spec, defaults)
        key = spec.key or f.name
        if spec.group is None:
            keys[key] = node
            continue
        if spec.group.key not in groups:
            groups[spec.group.key] = {}
            keys[spec.group.key] = spec.group
        groups[spec.group.key][key] = node
    for key, node in keys.items():
        if isinstance(node, Group):
            keys[key] = Table(groups[key], node.title, node.doc)
    return Table(keys, title, doc)


def fields_of(values: Mapping[str, object], table_: Table) -> Dict[str, object]:
    """Rename TOML keys to dataclass fields (leaf keys only)."""
    return {table_.keys[k].field: v for k, v in values.items() if isinstance(table_.keys[k], Key)}


def declared_problem(obj) -> Optional[Tuple[str, str]]:
    """(TOML key, what is wrong) for the first field of ``obj`` outside its declared range or choices.

    The loader reports these while it converts; this is for dataclasses built
    in Python, so the builders hold them to the same declaration.
    """
    for f in dataclasses.fields(obj):
        spec = spec_of(f)
        value = getattr(obj, f.name)
        if spec is None or value is None:
            continue
        key = (spec.key or f.name) if spec.group is None else f"{spec.group.key}.{spec.key or f.name}"
        if spec.kind == "choice" and value not in spec.choices:
            return key, f"{value!r} is not allowed; use one of " + ", ".join(f'"{c}"' for c in spec.choices)
        if spec.range is None or spec.kind not in ("quantity", "int", "vector", "quantities"):
            continue
        for number in (value if isinstance(value, (list, tuple)) else (value,)):
            if not spec.range.test(number):
                return key, f"{number!r} is out of range; allowed: {spec.range.text.format(key.split('.')[-1])}"
    return None
