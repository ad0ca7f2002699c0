"""The run summary as a typed record: what ``summary.json`` holds, units in the names.

:class:`tdem.run.Recorder` writes ``summary.json`` as it always has (same
keys, same values: the bitwise curve and summary checks hold); the DOE
sweep and the loop read it as a :class:`RunSummary`, by attribute. Counts
drop the ``n_`` of their JSON key (``n_bonds_broken`` is
``bonds_broken``); every other field is named as its key, which already
carries its unit (``rupture_force_N``, ``wall_time_s``).

A key the record does not know (an injected runner may return any) is kept
in :attr:`RunSummary.extra`, and :meth:`RunSummary.to_dict` gives back the
dict it came from, keys in their order, so a summary read and written again
is the same file.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple

# field name -> summary.json key, where the two differ
_JSON_KEY = {"scene_path": "scene", "particles": "n_particles", "walls": "n_walls", "bonds": "n_bonds",
             "bonds_broken": "n_bonds_broken"}


@dataclass(frozen=True)
class RunSummary:
    """One run's summary (``summary.json``); None where the run has no such number."""

    complete: bool = True                   # False: interrupted or blew up (see error)
    error: Optional[str] = None
    scene_path: Optional[str] = None
    scene_hash: Optional[str] = None
    backend: Optional[str] = None            # what ran: cpu, cuda or vulkan
    arch: Optional[str] = None
    device: Optional[str] = None
    precision: Optional[str] = None
    particles: Optional[int] = None
    walls: Optional[int] = None
    steps: Optional[int] = None
    simulated_time_s: Optional[float] = None
    dt_s: Optional[float] = None
    rayleigh_dt_s: Optional[float] = None
    bond_dt_s: Optional[float] = None
    build_time_s: Optional[float] = None
    wall_time_s: Optional[float] = None
    particle_steps_per_s: Optional[float] = None
    neighbour_rebuilds: Optional[int] = None
    neighbour_skin_m: Optional[float] = None
    largest_neighbour_skin_m: Optional[float] = None
    stalk: Optional[Dict[str, Any]] = None
    solid_fraction: Optional[float] = None
    bonds: Optional[int] = None
    bonds_broken: Optional[int] = None
    bonds_per_particle: Optional[float] = None
    coordination_number: Optional[float] = None
    bonds_by_region: Optional[Dict[str, int]] = None
    contact_radius_factor: Optional[float] = None
    bonds_broken_by_mode: Optional[Dict[str, int]] = None
    initial_contacts: Optional[Any] = None
    rupture_force_N: Optional[float] = None
    rupture_displacement_mm: Optional[float] = None
    peak_force_N: Optional[float] = None
    rupture_drop_fraction: Optional[float] = None
    initial_stiffness_N_per_mm: Optional[float] = None
    yield_force_N: Optional[float] = None            # the knee of a curve that yields (measure.curve.find_yield)
    yield_displacement_mm: Optional[float] = None
    bonds_broken_before_contact: Optional[int] = None
    kinetic_energy_at_contact_J: Optional[float] = None
    contact_time_s: Optional[float] = None
    platen_work_J: Optional[float] = None
    peak_kinetic_energy_J: Optional[float] = None
    quasi_static_ratio: Optional[float] = None
    quasi_static_warning: Optional[str] = None
    batch: Optional[Dict[str, Any]] = None   # batched ensembles: size, index, particles, timings
    extra: Dict[str, Any] = field(default_factory=dict)
    # the JSON keys present, in their order: absent and null are told apart on the way back
    json_keys: Tuple[str, ...] = field(default=(), repr=False, compare=False)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "RunSummary":
        names = {_JSON_KEY.get(f.name, f.name): f.name for f in fields(RunSummary)
                 if f.name not in ("extra", "json_keys")}
        known = {names[k]: v for k, v in d.items() if k in names}
        extra = {k: v for k, v in d.items() if k not in names}
        return RunSummary(**known, extra=extra, json_keys=tuple(d))

    @staticmethod
    def read(folder) -> "RunSummary":
        """The ``summary.json`` in ``folder``."""
        return RunSummary.from_dict(json.loads((Path(folder) / "summary.json").read_text()))

    def to_dict(self) -> Dict[str, Any]:
        """The summary.json dict: the keys it was read with, in their order; a record built in
        code gives every field that is not None."""
        values = {_JSON_KEY.get(f.name, f.name): getattr(self, f.name) for f in fields(self)
                  if f.name not in ("extra", "json_keys")}
        values.update(self.extra)
        keys = self.json_keys or [k for k, v in values.items() if v is not None]
        return {k: values[k] for k in keys}

    def response(self, json_key: str):
        """The value a study names by its summary.json key (``rupture_force_N``); None if absent."""
        for f in fields(self):
            if _JSON_KEY.get(f.name, f.name) == json_key and f.name not in ("extra", "json_keys"):
                return getattr(self, f.name)
        return self.extra.get(json_key)
