"""Quantities with units, converted to SI.

Scene values may be plain numbers (taken as SI) or strings such as
``"0.78 mm"``, ``"500 mm/min"`` or ``"4.61e7 N/m^3"``. :func:`to_si` checks
that the units fit the key and returns the SI magnitude as a float.

pint parses the strings; its registry takes about half a second to build, so
it is created on first use only, and plain numbers never touch it.
"""
from __future__ import annotations

import math
import numbers
import re
from functools import lru_cache
from typing import Sequence, Tuple

from tdem.errors import SceneError

_registry = None

# Canonical SI unit of each kind of key -> (what it is called, an example value).
# The dimension names are what error messages show.
_KINDS = {
    "m": ("length", "0.78 mm"),
    "s": ("time", "2e-7 s"),
    "kg": ("mass", "0.5 g"),
    "m/s": ("velocity", "500 mm/min"),
    "m/s^2": ("acceleration", "9.81 m/s^2"),
    "Pa": ("pressure", "4.56 MPa"),
    "N": ("force", "10 kN"),
    "N/m": ("stiffness", "2e5 N/m"),
    "N/m^3": ("stiffness per area", "4.61e7 N/m^3"),
    "kg/m^3": ("density", "1028 kg/m^3"),
    "rad/s": ("angular velocity", "1 rad/s"),
    "J": ("energy", "1 mJ"),
    "dimensionless": ("a plain number", "0.3"),
}

# "[1, 2, 3] mm" or "(1, 2, 3) mm": a vector sharing one unit.
_VECTOR_WITH_UNIT = re.compile(r"^\s*[\[(]([^\[\]()]*)[\])]\s*(.*?)\s*$")


def registry():
    """The module's single pint registry (built on first call)."""
    global _registry
    if _registry is None:
        import pint

        reg = pint.UnitRegistry()
        # Older pint releases lack gram-force; newer ones define it already.
        for name, definition in (
            ("gram_force", "gram_force = gram * g_0 = gf"),
            ("kilogram_force", "kilogram_force = kilogram * g_0 = kgf"),
        ):
            try:
                reg.parse_units(name)
            except Exception:
                reg.define(definition)
        _registry = reg
    return _registry


@lru_cache(maxsize=None)
def _canonical(dimension: str) -> str:
    """Map a pint-style dimension ('[length]/[time]') or unit to a key of _KINDS."""
    if dimension in _KINDS:
        return dimension
    reg = registry()
    try:
        wanted = reg.get_dimensionality(dimension)
    except Exception as err:
        raise ValueError(f"unknown dimension {dimension!r}") from err
    for unit in _KINDS:
        if _dimensionality(unit) == wanted:
            return unit
    raise ValueError(f"no canonical SI unit for dimension {dimension!r}")


@lru_cache(maxsize=None)
def _dimensionality(unit: str):
    reg = registry()
    return reg.Quantity(1.0, "" if unit == "dimensionless" else unit).dimensionality


def _describe_dimensionality(dim) -> str:
    for unit, (name, _) in _KINDS.items():
        if _dimensionality(unit) == dim:
            return name
    return str(dim)


def describe_unit(unit: str) -> Tuple[str, str]:
    """(what the quantity is called, an example value) for a canonical unit such as "m/s"."""
    return _KINDS[_canonical(unit)]


def _is_plain_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and type(value).__name__ != "bool_"


def _expected(unit: str) -> str:
    name, example = _KINDS[unit]
    if unit == "dimensionless":
        return f"expected {name}, e.g. {example}"
    return f"expected {name} ({unit}), e.g. '{example}'"


@lru_cache(maxsize=4096)
def _parse_string(text: str, unit: str) -> Tuple[str, float]:
    """('', SI value) on success, or (problem, nan) for the caller to report."""
    stripped = text.strip()
    if not stripped:
        return "is empty", math.nan
    try:
        # A string holding only a number (e.g. from a CSV) is SI like a plain number.
        return "", float(stripped)
    except ValueError:
        pass
    reg = registry()
    try:
        quantity = reg.Quantity(stripped)
    except Exception as err:
        reason = _first_sentence(str(err)) or type(err).__name__
        return f"cannot be read as a quantity ({reason})", math.nan
    if not isinstance(quantity, reg.Quantity):
        # pint returns a bare number for strings such as "2*3"
        return "", float(quantity)
    if quantity.dimensionality != _dimensionality(unit):
        return f"has units of {_describe_dimensionality(quantity.dimensionality)}", math.nan
    try:
        magnitude = quantity.to(unit).magnitude
        return "", float(magnitude)
    except Exception as err:
        return f"cannot be converted to {unit} ({_first_sentence(str(err))})", math.nan


def to_si(value, dimension: str, where: str) -> float:
    """Return ``value`` in SI units of ``dimension`` as a float.

    ``dimension`` is a canonical unit such as "m", "m/s", "N/m^3",
    "dimensionless", or a pint dimension such as "[length]".
    ``where`` names the key for messages ("simulation.dt in x.toml").
    Plain numbers are taken as already SI. Raises SceneError.
    """
    unit = _canonical(dimension)
    if _is_plain_number(value):
        result = float(value)
    elif isinstance(value, str):
        problem, result = _parse_string(value, unit)
        if problem:
            raise SceneError(f"{where}: {value!r} {problem}, {_expected(unit)}")
    else:
        raise SceneError(
            f"{where}: {_show(value)} is a {_type_name(value)}, {_expected(unit)}"
        )
    if not math.isfinite(result):
        raise SceneError(f"{where}: {_show(value)} is not a finite number, {_expected(unit)}")
    return result


def to_si_vector(value, dimension: str, where: str, length: int = 3) -> Tuple[float, ...]:
    """Return a vector of ``length`` SI floats.

    Accepts a list whose items are numbers or strings with units
    (``[0, 0, "-9.81 m/s^2"]``) or one string with a shared unit
    (``"[0, 0, -9.81] m/s^2"``).
    """
    unit = _canonical(dimension)
    items: Sequence
    shared_unit = ""
    if isinstance(value, str):
        match = _VECTOR_WITH_UNIT.match(value)
        if not match:
            raise SceneError(
                f"{where}: {value!r} is not a vector; give {length} values, "
                f"e.g. {_vector_example(unit, length)}"
            )
        items = [part.strip() for part in match.group(1).split(",") if part.strip()]
        shared_unit = match.group(2)
    elif isinstance(value, (list, tuple)) or type(value).__name__ == "ndarray":
        items = list(value)
    else:
        raise SceneError(
            f"{where}: {_show(value)} is a {_type_name(value)}, expected a list of {length} values, "
            f"e.g. {_vector_example(unit, length)}"
        )
    if len(items) != length:
        raise SceneError(
            f"{where}: {_show(value)} has {len(items)} values, expected {length}, "
            f"e.g. {_vector_example(unit, length)}"
        )
    result = []
    for k, item in enumerate(items):
        if shared_unit:
            item = f"{item} {shared_unit}"
        result.append(to_si(item, unit, f"{where}[{k}]"))
    return tuple(result)


def _vector_example(unit: str, length: int) -> str:
    example = _KINDS[unit][1]
    if unit == "dimensionless":
        return "[" + ", ".join(["0.0"] * (length - 1) + ["1.0"]) + "]"
    magnitude, _, symbol = example.partition(" ")
    return "[" + ", ".join(["0.0"] * (length - 1) + [magnitude]) + f"] {symbol}"


def _first_sentence(text: str) -> str:
    line = text.strip().splitlines()[0] if text.strip() else ""
    return line.split(". ")[0].rstrip(".")


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _type_name(value) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, dict):
        return "table"
    if isinstance(value, (list, tuple)):
        return "list"
    return type(value).__name__
