"""On-disk cache of built packings.

Packing the paper's stalk takes about a minute, and every run, study point
and viewer session of the same geometry needs the same spheres. A build is
keyed by the sha256 of a canonical JSON of everything the builder reads plus
:data:`BUILDER_VERSION`; the arrays go to ``<key>.npz`` and the build's info
to ``<key>.json`` in the cache folder, both written atomically, the npz
first, so a json on disk means a complete entry.

Bump :data:`BUILDER_VERSION` whenever a builder change would give different
spheres for the same inputs.

Packings that take long to build (the paper's 34,054-sphere stalk grows past
jamming for about 25 minutes on one core) ship with the project in
``scenes/packings/``, keyed the same way: a key found there is read from it
and never written to it. ``benchmarks/prepare_packings.py --ship`` refreshes
them after a builder change.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Callable, Tuple

import numpy as np

from tdem.io import write_json, write_npz

# bump whenever the builder would place spheres differently for the same inputs:
# a packing cached by an older builder must never be served as this one's
BUILDER_VERSION = "stalk-4"


SHIPPED_DIR = Path(__file__).resolve().parents[2] / "scenes" / "packings"


def default_cache_dir() -> Path:
    env = os.environ.get("TDEM_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "tdem" / "packings"


def _canonical(obj):
    """Plain JSON types only, so the same inputs always hash the same."""
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if not math.isfinite(v):
            return repr(v)
        # repr round-trips, so 0.1 and 0.1000000001 get different keys
        return repr(v)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"cache key input of type {type(obj).__name__} is not JSON-like")


def cache_key(key_inputs: dict) -> str:
    doc = {"builder_version": BUILDER_VERSION, "inputs": _canonical(key_inputs)}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def _read_entry(folder: Path, key: str):
    npz_path, json_path = folder / f"{key}.npz", folder / f"{key}.json"
    if not (json_path.is_file() and npz_path.is_file()):
        return None
    try:
        with open(json_path, "r", encoding="utf-8") as fh:
            info = json.load(fh)
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        return arrays, info
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return None  # a damaged entry: build again


def cached(
    key_inputs: dict,
    builder: Callable[[], Tuple[dict, dict]],
    cache_dir=None,
) -> Tuple[dict, dict, bool, str]:
    """Load a build from the cache, or run ``builder()`` and store it.

    ``builder`` returns ``(arrays, info)``: a dict of numpy arrays and a
    JSON-serialisable dict. Returns ``(arrays, info, cache_hit, key)``.
    An unreadable entry is rebuilt and overwritten.
    """
    key = cache_key(key_inputs)
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    npz_path = folder / f"{key}.npz"
    json_path = folder / f"{key}.json"
    for where in (SHIPPED_DIR, folder):
        entry = _read_entry(where, key)
        if entry is not None:
            return entry[0], entry[1], True, key
    arrays, info = builder()
    try:
        write_npz(npz_path, **arrays)
        write_json(json_path, info)
    except OSError:
        # a read-only or full cache folder must not stop a run
        pass
    return arrays, info, False, key
