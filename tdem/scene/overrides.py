"""``--set KEY=VALUE`` overrides: parsed as TOML values, their paths checked against the declared tables."""
from __future__ import annotations

import copy
from typing import List, Mapping, Tuple

from tdem.errors import SceneError
from tdem.scene.convert import join, suggest
from tdem.scene.declare import ArrayOf, Key, MapOf, Node, Table, Variants
from tdem.scene.keys import SCENE

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def parse_override_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        # bare words and quantities such as 0.8 mm
        return text.strip()


def normalise_overrides(overrides, file: str) -> List[Tuple[str, object]]:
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
        pairs.append((key.strip(), parse_override_value(text)))
    return pairs


def set_path(document: dict, key: str, value, file: str) -> None:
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
                    raise SceneError(f"{where}: key '{join(done, segment)}' is only for kind = \"{others[0]}\", "
                                     f"and this body has kind = \"{kind}\"")
                node = node.by_kind[kind]
            else:
                merged = {}
                for table in node.by_kind.values():
                    merged.update(table.keys)
                node = Table(merged)
        if isinstance(node, Table):
            if segment not in node.keys:
                close = suggest(segment, node.keys)
                hint = f"did you mean '{join(done, close)}'?" if close else "allowed keys here: " + ", ".join(node.keys)
                raise SceneError(f"{where}: unknown key '{join(done, segment)}'; {hint}")
            child = node.keys[segment]
            if last:
                container[segment] = value
                return
            if not isinstance(child, (Key, ArrayOf)):
                nxt = container.setdefault(segment, {})
                if not isinstance(nxt, dict):
                    raise SceneError(f"{where}: '{join(done, segment)}' in the file is not a table")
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
                raise SceneError(f"{where}: '{join(done, segment)}' in the file is not a table")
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
    for key, value in normalise_overrides(overrides, file):
        set_path(result, key, value, file)
    return result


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
