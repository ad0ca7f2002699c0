"""The loop's base parameters: scene keys with bounds, their references and overrides.

A base parameter is a scene key the loop fits (``--free KEY=LO:HI``, the
scene's ``[calibration] free``, or :data:`DEFAULT_FREE`); its reference is
the scene's value, the surrogate's centre.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import List, Mapping, Optional, Sequence

from tdem.errors import DataError
from tdem.loop import catalogue as cat

CENTRE_MOVED = "base parameter (surrogate centre differs from the scene's value)"


def parse_free(text: str) -> cat.FreeParam:
    """``KEY=LO:HI`` or ``KEY=LO:MID:HI`` (plain numbers, SI / scene units of the key)."""
    key, sep, rng = text.partition("=")
    parts = rng.split(":")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if not sep or not key.strip() or len(vals) not in (2, 3) or not vals[0] < vals[-1]:
        raise DataError(f"--free {text!r}: expected KEY=LO:HI or KEY=LO:MID:HI with plain numbers, "
                        f"LO < HI, e.g. bond.normal_stiffness_per_area=3e7:7e7")
    from tdem.scene.keys import numeric_key_problem

    problem = numeric_key_problem(key.strip())
    if problem:   # checked against the scene declaration, as the DOE's factor keys are
        raise DataError(f"--free {text!r}: {problem}")
    return cat.FreeParam(key.strip(), "scene", vals[0], vals[-1], math.nan, tuple(vals), "base")


def _scene_value(scene_doc: dict, key: str):
    from tdem.scene.load import document_value

    return document_value(scene_doc, key)


def resolve_free(scene_path, free: Sequence[cat.FreeParam], base_overrides=()) -> List[cat.FreeParam]:
    """Give each base parameter its reference (the scene's value, or the bounds' middle) and levels."""
    import tomllib
    from tdem.scene.load import apply_overrides

    doc = apply_overrides(tomllib.loads(Path(scene_path).read_text()), list(base_overrides), str(scene_path))
    out = []
    for p in free:
        raw = _scene_value(doc, p.name)
        ref = None
        if isinstance(raw, (int, float)) and not isinstance(raw, bool):
            ref = float(raw)
        elif isinstance(raw, str):
            try:
                ref = float(raw.split()[0])
            except ValueError:
                ref = None
        if raw is None:
            raise DataError(f"--free {p.name}: {scene_path} has no key '{p.name}' to fit "
                            f"(write it in the scene first)")
        lo, hi = p.lower, p.upper
        moved = False
        if len(p.levels) == 3 and ref != p.levels[1]:
            ref, moved = p.levels[1], True
        elif ref is None or not lo <= ref <= hi:
            ref, moved = 0.5 * (lo + hi), True
        levels = tuple(v for v in (lo, hi) if v != ref)
        levels = tuple(sorted(set(levels) | set(interior_levels(sorted({lo, ref, hi})))))
        unit = raw.split(None, 1)[1] if isinstance(raw, str) and len(raw.split()) > 1 else "scene unit"
        out.append(cat.FreeParam(p.name, unit, lo, hi, ref, levels, CENTRE_MOVED if moved else "base parameter"))
    return out


# Largest ratio between neighbouring design values of a positive base parameter. The surrogate
# interpolates linearly between them, and a force curve is far from linear in a stiffness near
# its rupture (the drop moves): with levels at 4.61e7 and 8.0e7 N/m^3 the mini stalk's base
# alone at 6.4e7 scored chi2 135 on 20 specimens, with a level at 6.4e7 57, simulated 53
# (docs/loop.md). The ranges the tests use (4.0e7-5.2e7 about 4.61e7: ratios 1.15, 1.13) get none.
MAX_LEVEL_RATIO = 1.35


def interior_levels(points: Sequence[float]) -> List[float]:
    """Design values to add between sorted ``points`` (bounds and reference) of a positive
    parameter, evenly in ratio, so that no two neighbours differ by more than MAX_LEVEL_RATIO."""
    out: List[float] = []
    for a, b in zip(points[:-1], points[1:]):
        if a > 0 and b / a > MAX_LEVEL_RATIO:
            n = math.ceil(math.log(b / a) / math.log(MAX_LEVEL_RATIO) - 1e-9)
            out += [float(a * (b / a) ** (k / n)) for k in range(1, n)]
    return out


DEFAULT_FREE = ("bond.normal_stiffness_per_area", "bond.shear_stiffness_per_area",
                "bond.contact_radius_factor")


def default_free_keys(scene_doc: dict) -> tuple:
    """The keys of the scene's ``[calibration] free`` if it has one (the loader checked them);
    else DEFAULT_FREE, with the bonding range as the scene gives it: a scene that sets
    bond.target_bonds_per_particle (the range then follows from the count) frees that."""
    listed = scene_doc.get("calibration", {}).get("free")
    if listed:
        return tuple(listed)
    bond = scene_doc.get("bond", {})
    if "target_bonds_per_particle" in bond and "contact_radius_factor" not in bond:
        return tuple("bond.target_bonds_per_particle" if k == "bond.contact_radius_factor" else k
                     for k in DEFAULT_FREE)
    return DEFAULT_FREE


def scene_calibration_free(scene_path) -> tuple:
    """The scene's ``[calibration] free`` keys, () when it has none."""
    import tomllib

    return tuple(tomllib.loads(Path(scene_path).read_text()).get("calibration", {}).get("free", ()))


def default_free(scene_path, keys: Optional[Sequence[str]] = None, base_overrides=()) -> List[cat.FreeParam]:
    """Base parameters to fit when none are declared: the bond stiffnesses and the bonding
    range (or ``keys``), each about the scene's value.

    Ranges: a stiffness from 0.75 x to 1.33 x its value (a third either way on a log
    scale); the bonding range r (contact_radius_factor, spheres bond within r x their radii)
    from a gap half as wide to twice as wide, 1 + (r - 1) / 2 to 1 + 2 (r - 1); any other key
    0.8 x to 1.25 x. The scene's value is the surrogate centre.
    """
    import tomllib
    from tdem.scene.load import apply_overrides

    doc = apply_overrides(tomllib.loads(Path(scene_path).read_text()), list(base_overrides), str(scene_path))
    out = []
    for key in (keys if keys is not None else default_free_keys(doc)):
        raw = _scene_value(doc, key)
        try:
            ref = float(raw.split()[0]) if isinstance(raw, str) else float(raw)
        except (TypeError, ValueError, AttributeError):
            raise DataError(f"{scene_path}: no numeric value for '{key}' to fit by default; give "
                            f"--free KEY=LO:HI for the parameters to fit") from None
        if isinstance(raw, bool) or not ref > 0:
            raise DataError(f"{scene_path}: '{key}' = {raw!r} cannot be fitted by default (needs a "
                            f"positive number); give --free {key}=LO:HI")
        if key.endswith("contact_radius_factor") and ref > 1:
            lo, hi = 1 + 0.5 * (ref - 1), 1 + 2 * (ref - 1)
        elif "stiffness" in key:
            lo, hi = 0.75 * ref, ref / 0.75
        else:
            lo, hi = 0.8 * ref, 1.25 * ref
        out.append(cat.FreeParam(key, "scene", lo, hi, math.nan, (lo, ref, hi), "base"))
    return out


def widen_suggestion(p: cat.FreeParam, value: float) -> str:
    """``KEY=LO:HI`` for ``--free`` when base parameter ``p`` was fitted at a bound of its range:
    that bound moved out by the range's width (a positive lower bound at most halved, so a
    stiffness stays positive); the other bound, and a moved centre, kept."""
    width = p.upper - p.lower
    lo, hi = p.lower, p.upper
    if p.bound_side(value) == "upper":
        hi = p.upper + width
    elif p.lower > 0 and p.lower - width <= 0:
        lo = 0.5 * p.lower
    else:
        lo = p.lower - width
    mid = f"{p.reference:.4g}:" if p.description == CENTRE_MOVED else ""
    return f"{p.name}={lo:.4g}:{mid}{hi:.4g}"


def override_value(p: cat.FreeParam, v: float) -> str:
    return repr(float(v)) if p.unit in ("scene unit", "-", "scene") else f"{float(v)!r} {p.unit}"


def scene_overrides_for(base: Sequence[cat.FreeParam], values: Mapping[str, float],
                        winner: Optional[cat.Candidate]) -> List[str]:
    ov = [f"{p.name}={override_value(p, values[p.name])}" for p in base]
    if winner is not None and winner.kind == cat.KIND_SPECIMEN:
        ov += winner.scene_overrides({p.name: values[p.name] for p in winner.params})
    return ov
