"""The scene as plain data for hashing: what it computes, not how the file spells it."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import List

from tdem.scene.schema import Scene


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
