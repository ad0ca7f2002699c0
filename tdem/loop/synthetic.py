"""Synthetic "measured" specimens made by tdem itself, for testing the loop.

A synthetic specimen is a simulated curve (any packing seed, any planted
in-specimen effect, chosen by the caller through the simulation's
overrides) passed through what a test would add on top:

1. specimen size scatter: a diameter drawn from N(D_model, diameter_sd),
   applied by geometric similarity (:class:`~tdem.loop.effects.DiameterScaling`);
2. a planted measuring-chain effect, if any (a list of (Effect, values));
3. what a displacement-driven machine records (:func:`tdem.loop.loop.recorded`:
   the crosshead never moves back);
4. sampling on an even displacement grid and white force noise
   (:class:`~tdem.loop.effects.MeasurementNoise`).

The diameter is one draw from ``rng`` and the noise comes from a stream of its
own spawned from ``rng``, so a set of specimens made with one generator gets
the same diameters and the same noise whatever chain is planted (common random
numbers). Before 2026-12-22 the noise was drawn from ``rng`` itself: a planted
toe or frame lengthens the record and with it the noise draw, so every later
specimen of the set had other diameters and other noise, and a detection
table over toe sizes compared different datasets.

The loop under test is never told which effect was planted.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence, Tuple

import numpy as np

from tdem.loop import effects as fx
from tdem.loop.curves import recorded
from tdem.measure.curve import resample
from tdem.measure.measured import Specimen


def make_specimen(name: str, displacement_mm, force_N, rng: np.random.Generator,
                  model_diameter_mm: float, diameter_sd_mm: float = 0.0,
                  chain: Sequence[Tuple[fx.Effect, dict]] = (), noise_sd_N: float = 0.0,
                  step_mm: float = 0.01, give_diameter: bool = False) -> Specimen:
    """A "measured" specimen (module docstring); ``give_diameter`` records the drawn diameter
    as the specimen's measured geometry, as a user's --geometry file would give it."""
    d = np.asarray(displacement_mm, float)
    f = np.asarray(force_N, float)
    if d.min() > 0:
        d, f = np.concatenate([[0.0], d]), np.concatenate([[0.0], f])
    diameter = float(rng.normal(model_diameter_mm, diameter_sd_mm)) if diameter_sd_mm > 0 else model_diameter_mm
    full = [(fx.DiameterScaling(model_diameter_mm), {"diameter_mm": diameter, "length_ratio": 1.0})]
    d, f = fx.apply_chain(d, f, full + list(chain))
    d, f = recorded(d, f)
    grid = np.arange(0.0, d.max(), step_mm)
    f = resample(d, f, grid)
    ok = np.isfinite(f)
    grid, f = grid[ok], f[ok]
    noise_rng = rng.spawn(1)[0]
    if noise_sd_N > 0:
        f = f + noise_rng.normal(0.0, noise_sd_N, f.shape)
    return Specimen(name=name, source_file="<synthetic>", displacement_mm=grid, force_N=f,
                    geometry={"diameter_mm": diameter} if give_diameter else None)


def write_exponent_tab(path, records, repeated_names: bool = False) -> Path:
    """Records side by side as a Stable Micro Systems Exponent export, which
    :func:`tdem.measure.measured.read_measured` reads: force in grams, distance in mm, time in
    s, tab-separated, CRLF, cp1252. ``records`` maps each specimen's name to its (force N,
    distance mm, time s) columns; a shorter record leaves its cells empty. The names head
    their triple of columns after a ``Test ID:`` label, or (``repeated_names``) each name
    heads all three of its columns, as other Exponent versions write them."""
    from tdem.measure.measured import G0

    names = list(records)
    if repeated_names:
        head = ["\t".join(f"{n}\t{n}\t{n}" for n in names)]
    else:
        head = ["Test ID:\t" + "\t\t\t".join(names) + "\t\t"]
    head.append("\t".join("Force (g)\tDistance (mm)\tTime (sec)" for _ in names))
    rows = []
    for i in range(max(len(r[0]) for r in records.values())):
        cells = []
        for n in names:
            f, u, t = records[n]
            cells += ([f"{f[i] / G0 * 1000:.3f}", f"{u[i]:.4f}", f"{t[i]:.3f}"] if i < len(t) else ["", "", ""])
        rows.append("\t".join(cells))
    Path(path).write_bytes(("\r\n".join(head + rows) + "\r\n").encode("cp1252"))
    return Path(path)


def write_csv(path, spec: Specimen) -> Path:
    """One specimen as a two-column CSV that :func:`tdem.measure.measured.read_measured` reads."""
    from tdem.io import write_text

    lines = ["Distance (mm),Force (N)"]
    lines += [f"{d:.6f},{f:.6f}" for d, f in zip(spec.displacement_mm, spec.force_N)]
    write_text(path, "\n".join(lines) + "\n")
    return Path(path)
