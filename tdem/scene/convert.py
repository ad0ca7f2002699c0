"""Reading TOML values into SI: one key at a time, one table at a time, with messages.

Every message names the file and the dotted key, flags a value a ``--set``
override put there, and says what the key accepts (from its declaration).
"""
from __future__ import annotations

import difflib
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, Optional, Sequence, Tuple

import numpy as np

from tdem.errors import SceneError
from tdem.scene.declare import ArrayOf, Key, Table
from tdem.units import describe_unit, to_si, to_si_vector


@dataclass
class Context:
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


def join(path: str, key) -> str:
    """``path.key``; an empty key names the table itself (a rule across its keys)."""
    if key == "":
        return path
    return f"{path}.{key}" if path else str(key)


def suggest(word: str, allowed: Iterable[str]) -> Optional[str]:
    found = difflib.get_close_matches(word, list(allowed), n=1, cutoff=0.6)
    return found[0] if found else None


def unknown_key(ctx: Context, path: str, key: str, allowed: Sequence[str], note: str = "") -> SceneError:
    dotted = join(path, key)
    close = suggest(key, allowed)
    if close is not None:
        hint = f"did you mean '{join(path, close)}'?"
    else:
        hint = "allowed keys here: " + ", ".join(allowed)
    return SceneError(f"unknown key '{dotted}' in {ctx.file}{note}; {hint}")


def allowed_text(name: str, key: Key) -> str:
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


def is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def convert(value, key: Key, name: str, dotted: str, ctx: Context):
    where = ctx.at(dotted)
    kind = key.kind
    if kind == "quantity":
        result = to_si(value, key.unit, where)
        check_range(result, value, key, name, ctx, dotted)
        return result
    if kind == "vector":
        result = to_si_vector(value, key.unit, where, key.length)
        for k, component in enumerate(result):
            check_range(component, value, key, name, ctx, f"{dotted}[{k}]")
        return result
    if kind in ("vectors", "quantities"):
        if not isinstance(value, (list, tuple)):
            raise ctx.fail(dotted, f"{value!r} is not a list; expected {allowed_text(name, key)}")
        out = []
        for k, item in enumerate(value):
            item_where = ctx.at(f"{dotted}[{k}]")
            if kind == "vectors":
                out.append(to_si_vector(item, key.unit, item_where, 3))
            else:
                single = to_si(item, key.unit, item_where)
                check_range(single, item, key, name, ctx, f"{dotted}[{k}]")
                out.append(single)
        return tuple(out)
    if kind == "int":
        if is_int(value):
            result = int(value)
        elif isinstance(value, float) and value.is_integer():
            result = int(value)
        else:
            raise ctx.fail(dotted, f"{value!r} is not a whole number; expected {allowed_text(name, key)}")
        check_range(result, value, key, name, ctx, dotted)
        return result
    if kind == "bool":
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise ctx.fail(dotted, f"{value!r} is not true or false")
    if kind == "choice":
        if isinstance(value, str) and value in key.choices:
            return value
        allowed = ", ".join(f'"{c}"' for c in key.choices)
        close = suggest(value, key.choices) if isinstance(value, str) else None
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
        raise ctx.fail(dotted, f"{value!r} is not a pair of names; expected {allowed_text(name, key)}")
    if kind == "raw":
        return value
    raise AssertionError(f"unknown key kind {kind}")


def check_range(result, raw, key: Key, name: str, ctx: Context, dotted: str) -> None:
    if key.range is not None and not key.range.test(result):
        shown = short(raw) if not isinstance(raw, (list, tuple)) else repr(result)
        if isinstance(raw, str):
            unit = "" if key.unit == "dimensionless" else " " + key.unit
            shown += f" (= {result:g}{unit})"
        raise ctx.fail(dotted, f"{shown} is out of range; allowed: {key.range.text.format(name)}")


def short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def read_table(raw, table: Table, path: str, ctx: Context) -> Dict[str, object]:
    """Convert the leaf keys of ``raw``; returns {TOML name: value} for keys present.

    Sub-tables are returned as their raw dicts for the caller to read.
    """
    if not isinstance(raw, dict):
        raise ctx.fail(path, f"expected a table{' ' + table.title if table.title else ''}, got {short(raw)}")
    allowed = list(table.keys)
    out: Dict[str, object] = {}
    for name, value in raw.items():
        node = table.keys.get(name)
        if node is None:
            raise unknown_key(ctx, path, name, allowed)
        dotted = join(path, name)
        if isinstance(node, Key):
            out[name] = convert(value, node, name, dotted, ctx)
        elif isinstance(node, ArrayOf):
            if not isinstance(value, list) or not all(isinstance(item, dict) for item in value):
                raise ctx.fail(dotted, f"expected an array of tables [[{name}]], got {short(value)}")
            out[name] = value
        else:
            if not isinstance(value, dict):
                title = node.title if isinstance(node, Table) and node.title else f"[{dotted}]"
                raise ctx.fail(dotted, f"expected a table {title}, got {short(value)}")
            out[name] = value
    for name, node in table.keys.items():
        if isinstance(node, Key) and node.required and name not in raw:
            raise SceneError(
                f"missing required key '{join(path, name)}' in {ctx.file}; "
                f"expected {allowed_text(name, node)}"
            )
    return out
