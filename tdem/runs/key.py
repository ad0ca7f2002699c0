"""What a run computes, as one key: the canonical scene, the files it names, the code.

Every store of finished runs asks this module (through
:meth:`tdem.runs.spec.RunSpec.key`), so none serves a result that another
scene, another data file or another engine computed:

* the DOE sweep: a resumed sweep refuses an output folder whose finished
  runs have another key;
* the loop's simulation cache (:class:`tdem.runs.store.FolderStore`): one
  folder per key.

The scene part is :func:`tdem.scene.scene_digest`: the validated scene in SI
units, so ``3.2e7`` and ``"32000000 N/m^3"`` give one key, plus the bytes
of the CSV files it names. The code part is :func:`code_hash`.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Optional, Sequence

_CODE_HASH: Optional[str] = None

# the sources that turn a scene into a curve and its summary.json: the scene loader and
# units, the specimen builder, the scene-to-model set-up, the engine, the runner and the curve rules
_CODE_GLOBS = ("engine/*.py", "specimen/*.py", "scene/*.py", "measure/*.py", "output/*.py", "prepare.py", "run.py",
               "units.py")


def code_hash() -> str:
    """Hash (8 hex digits) of the sources that turn a scene into a curve and its summary.

    Part of every run key, so a changed engine never serves curves it did
    not compute. Computed once per process.
    """
    global _CODE_HASH
    if _CODE_HASH is None:
        root = Path(__file__).resolve().parent.parent   # the tdem package
        files = sorted({f for pattern in _CODE_GLOBS for f in root.glob(pattern)})
        h = hashlib.sha256()
        for f in files:
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
        _CODE_HASH = h.hexdigest()[:8]
    return _CODE_HASH


def run_key(scene_path, overrides: Sequence[str] = ()) -> str:
    """sha256 (64 hex digits) of the canonical scene after ``overrides`` and the code hash.

    Raises :class:`tdem.errors.SceneError` when the scene does not load: a
    scene that cannot run has no result to find.
    """
    from tdem.scene import load_scene, scene_digest

    scene = load_scene(scene_path, list(overrides))
    return hashlib.sha256(f"scene {scene_digest(scene)}\0code {code_hash()}".encode()).hexdigest()


def file_run_key(scene_path, overrides: Sequence[str] = ()) -> str:
    """Key of a run whose scene file is not a tdem scene: its bytes, the overrides, the code.

    For the DOE sweep's custom runners, whose "scene" may be anything they
    read; a real scene goes through :func:`run_key`.
    """
    h = hashlib.sha256(b"file\0")
    try:
        h.update(Path(scene_path).read_bytes())
    except OSError:
        h.update(str(scene_path).encode())
    for o in overrides:
        h.update(b"\0" + str(o).encode())
    h.update(f"\0code {code_hash()}".encode())
    return h.hexdigest()


def runner_key(key: str, runner) -> str:
    """``key`` for the runs an injected runner makes: the runner's qualified name mixed in.

    A stand-in (the tests' analytic curves) writes into the same kind of
    folder as the simulation; keyed apart, its curves never answer for a
    real run in a shared cache.
    """
    name = getattr(runner, "__qualname__", type(runner).__qualname__)
    return hashlib.sha256(f"{key}\0runner {getattr(runner, '__module__', '')}.{name}".encode()).hexdigest()
