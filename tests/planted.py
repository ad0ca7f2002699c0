"""Planted "measured" specimens for the loop tests, written here from the physics of a test rig.

The loop is tested against curves it did not make: this module does not import
``tdem.loop`` (neither its synthetic specimens nor its catalogue's effect classes), so a
planted effect is what a texture analyser does to a specimen, derived here, and not the
law the loop fits applied by the loop's own code.

A specimen is one simulated curve (specimen deformation s, force F) put on the rig:

1. **Size.** A stalk of diameter D instead of the model's D0 carries, at the same strain
   s / D, the same stresses over a section D / D0 times as deep: s and F both scale by
   D / D0 (geometric similarity at equal length). D is drawn from N(D0, sd).
2. **Seating.** At first contact the platen flattens roughness and the out-of-round
   section; the part of the section in contact grows in proportion to the crosshead's
   travel u until the seating length d_toe is taken up. So ds/du = u / d_toe below
   d_toe and 1 above: s = u^2 / (2 d_toe) below, s = u - d_toe / 2 above.
3. **Frame.** Load cell, frame and fixtures are a spring of compliance c in series:
   the crosshead travels c F further than the seated platen.
4. **Crosshead.** The crosshead moves forward at constant speed and is sampled at a
   fixed rate. Its travel for a specimen state s is U(s) = seat(s) + c F(s); where a snap
   makes U fall, the crosshead does not go back: at travel u the specimen sits at the
   first state with U(s) >= u, interpolated on the segment that crosses u.
5. **Load cell.** It reads F (1 + g F / 1 N) (a gain that grows with the load: not a
   catalogue effect) plus white noise of sd sigma, drawn from a stream of its own, so
   one generator gives the same diameters and noise whatever else is planted.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tdem.measure.measured import Specimen

G0 = 9.80665   # m/s^2: an Exponent export gives force in grams-force (not the reader's constant: it is under test)


def seated_travel_mm(s_mm, toe_mm):
    """Crosshead travel that takes the seated platen to deformation s (inverse of item 2)."""
    s = np.asarray(s_mm, float)
    if toe_mm <= 0:
        return s.copy()
    return np.where(s < toe_mm / 2, np.sqrt(2.0 * toe_mm * np.clip(s, 0.0, None)), s + toe_mm / 2)


def on_the_rig(s_mm, f_N, *, frame_mm_per_N=0.0, toe_mm=0.0, step_mm=0.01):
    """(crosshead travel, specimen force) sampled every ``step_mm`` of crosshead travel."""
    s, f = np.asarray(s_mm, float), np.asarray(f_N, float)
    travel = seated_travel_mm(s, toe_mm) + frame_mm_per_N * f
    reached = np.maximum.accumulate(travel)
    u = np.arange(0.0, reached[-1], step_mm)
    j = np.clip(np.searchsorted(reached, u, side="left"), 1, len(s) - 1)   # first state with U >= u
    t0, t1 = travel[j - 1], travel[j]
    w = np.where(t1 > t0, (u - t0) / np.where(t1 > t0, t1 - t0, 1.0), 1.0)
    w = np.clip(w, 0.0, 1.0)
    return u, f[j - 1] + w * (f[j] - f[j - 1])


def specimen(name, s_mm, f_N, rng: np.random.Generator, *, model_diameter_mm=15.0, diameter_sd_mm=0.2,
             frame_mm_per_N=0.0, toe_mm=0.0, gain_per_N=0.0, noise_sd_N=0.01, step_mm=0.01,
             give_diameter=False) -> Specimen:
    """One "measured" specimen of a simulated curve (the module docstring, items 1-5)."""
    s, f = np.asarray(s_mm, float), np.asarray(f_N, float)
    if s[0] > 0:
        s, f = np.concatenate([[0.0], s]), np.concatenate([[0.0], f])
    diameter = float(rng.normal(model_diameter_mm, diameter_sd_mm)) if diameter_sd_mm > 0 else model_diameter_mm
    scale = diameter / model_diameter_mm
    u, force = on_the_rig(s * scale, f * scale, frame_mm_per_N=frame_mm_per_N, toe_mm=toe_mm, step_mm=step_mm)
    reading = force * (1.0 + gain_per_N * force)
    noise = rng.spawn(1)[0]
    if noise_sd_N > 0:
        reading = reading + noise.normal(0.0, noise_sd_N, reading.shape)
    return Specimen(name=name, source_file="<planted>", displacement_mm=u, force_N=reading,
                    geometry={"diameter_mm": diameter} if give_diameter else None)


def write_csv(path, spec: Specimen) -> Path:
    """Two columns with a header, as a plain texture-analyser CSV export."""
    rows = ["Distance (mm),Force (N)"] + [f"{d:.6f},{f:.6f}" for d, f in zip(spec.displacement_mm, spec.force_N)]
    Path(path).write_text("\n".join(rows) + "\n")
    return Path(path)


def write_exponent_tab(path, records) -> Path:
    """Records side by side as Stable Micro Systems Exponent writes them: a ``Test ID:`` row of
    names over triples of columns, force in grams-force, distance in mm, time in s, tab-separated,
    CRLF, cp1252; a shorter record leaves its cells empty. ``records``: name -> (force N,
    distance mm, time s)."""
    names = list(records)
    head = ["Test ID:\t" + "\t\t\t".join(names) + "\t\t",
            "\t".join("Force (g)\tDistance (mm)\tTime (sec)" for _ in names)]
    rows = []
    for i in range(max(len(r[2]) for r in records.values())):
        cells = []
        for n in names:
            f, u, t = records[n]
            cells += [f"{f[i] / G0 * 1000:.3f}", f"{u[i]:.4f}", f"{t[i]:.3f}"] if i < len(t) else ["", "", ""]
        rows.append("\t".join(cells))
    Path(path).write_bytes(("\r\n".join(head + rows) + "\r\n").encode("cp1252"))
    return Path(path)
