"""The scene's TOML tables, generated from the declarations on the dataclasses.

Nothing here is written by hand: each table is :func:`tdem.scene.declare.table_of`
of its dataclass in :mod:`tdem.scene.schema`. The loader, ``--set``, the DOE
and loop key checks and ``docs/scene-keys.md`` read these.
"""
from __future__ import annotations

from typing import List, Optional

from tdem.scene.declare import ArrayOf, Key, MapOf, Node, Table, Variants, table_of
from tdem.scene.schema import Scene

SCENE = table_of(Scene)
SIMULATION: Table = SCENE.keys["simulation"]
MATERIAL: Table = SCENE.keys["materials"].item
INTERACTION: Table = SCENE.keys["interactions"].item
PARTICLES: Table = SCENE.keys["bodies"].item.by_kind["particles"]
STALK: Table = SCENE.keys["bodies"].item.by_kind["stalk"]
PITH: Table = STALK.keys["pith"]
PITH_MODE: Table = PITH.keys["small"]
BOND: Table = SCENE.keys["bond"]
WALL: Table = SCENE.keys["walls"].item
OUTPUT: Table = SCENE.keys["output"]
CALIBRATION: Table = SCENE.keys["calibration"]


def _children(node: Node, segment: str) -> List[Node]:
    """The nodes ``segment`` may name below ``node`` (a body's kind is not known from its key alone)."""
    if isinstance(node, Table):
        return [node.keys[segment]] if segment in node.keys else []
    if isinstance(node, MapOf):
        return [node.item]
    if isinstance(node, ArrayOf):
        if not segment.isdigit():
            return []
        item = node.item
        return list(item.by_kind.values()) if isinstance(item, Variants) else [item]
    return []


def scene_key(dotted: str) -> Optional[Key]:
    """The declared key a dotted scene key (``bond.disk_radius``, ``bodies.0.pith.small.sd``) names, or None.

    Indices of arrays and names of materials are not looked up in any file:
    this is the schema's answer, for study and loop files that name keys
    before a scene is loaded.
    """
    nodes: List[Node] = [SCENE]
    for segment in dotted.split("."):
        nodes = [child for node in nodes for child in _children(node, segment)]
    keys = [node for node in nodes if isinstance(node, Key)]
    return keys[0] if keys else None


def numeric_key_problem(dotted: str) -> Optional[str]:
    """Why ``dotted`` is not a scene key that takes a number, or None (DOE factors, loop free keys)."""
    key = scene_key(dotted)
    if key is None:
        return (f"{dotted!r} is not a scene key; write a dotted key such as 'bond.disk_radius' or "
                f"'interactions.0.restitution' (docs/scene-keys.md lists them)")
    if key.kind not in ("quantity", "int"):
        return f"{dotted!r} does not take a number; name a key with a number or a quantity (docs/scene-keys.md)"
    return None
