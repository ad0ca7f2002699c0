"""One run to make: a scene file, the ``--set`` overrides on it, and a name.

Its :meth:`RunSpec.key` is what the run computes (:mod:`tdem.runs.key`):
two specs with one key are one run, whatever their names.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple


@dataclass(frozen=True)
class RunSpec:
    """A scene, its overrides and the run's id (its folder's name in a sweep)."""

    run_id: str
    scene_path: str
    overrides: Tuple[str, ...] = ()
    label: str = ""            # what progress lines call it; default: the overrides

    def __post_init__(self):
        # specs travel to worker processes and into keys: one spelling of each field
        object.__setattr__(self, "scene_path", str(self.scene_path))
        object.__setattr__(self, "overrides", tuple(str(o) for o in self.overrides))

    def key(self, scene_must_load: bool = True) -> str:
        """The run key (:func:`tdem.runs.key.run_key`): canonical scene, the files it names, the code.

        A scene that does not load raises :class:`tdem.errors.SceneError`;
        with ``scene_must_load=False`` it keys by its bytes instead
        (:func:`tdem.runs.key.file_run_key`): the stand-in "scene" of an
        injected runner, or a scene the real runner will refuse, so the run
        is recorded as failed rather than the whole sweep stopping.
        """
        from tdem.errors import SceneError
        from tdem.runs.key import file_run_key, run_key

        if scene_must_load:
            return run_key(self.scene_path, self.overrides)
        try:
            return run_key(self.scene_path, self.overrides)
        except SceneError:
            return file_run_key(self.scene_path, self.overrides)

    def describe(self) -> str:
        return self.label or " ".join(self.overrides) or "scene as written"
