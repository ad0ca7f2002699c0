"""The path of steepest ascent that tdem computes from its own screening, walked until it brackets the target.

Montgomery's rule (equation 7 of the seed paper picks the best step): each
significant factor moves in proportion to its coded screening coefficient,
the key factor (largest |t| unless ``key_factor`` is given) by
``key_step_coded`` coded units per step, starting from the corner of lowest
predicted response (or highest, when the target lies below the screening
centre). The path is not bounded by the screening region: it is run a few
steps at a time and stops at the first of

- **bracketed**: a step's response reaches the target (ascent: at or above;
  descent: at or below);
- **no response**: a step has no value of the response (for the rupture force:
  no 15 % drop within the stroke, the curve only hardens), or its run failed;
- **no progress**: the relative error to the target grew at two steps in a row;
- **guard**: the next step would set a factor beyond what it can physically be,
  either the scene's own declared range (a friction coefficient below 0, a
  restitution above 1, a stiffness <= 0: the scene loader's message names it)
  or the factor's ``min``/``max`` in the study file (for example a bond disk
  radius larger than the spheres allow);
- **cap**: ``max_steps`` steps after the base point (default 12).

The reason is recorded and goes into the report.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np

from tdem.doe import analysis as an
from tdem.doe import designs
from tdem.doe.study import DesignRun, Study, factor_limits, unit_label
from tdem.errors import DataError, SceneError

DEFAULT_MAX_STEPS = 12


@dataclass
class PathWalk:
    study: Study                 # the path as run (n_steps = its last step)
    values: List[Optional[float]]   # response per step, None where none came
    stop: str                    # bracketed | no_response | no_progress | guard | cap | written
    reason: str                  # one sentence, units named
    ascent: bool


def computed_path_study(screen_study: Study, screen: an.ScreeningResult, template: Study, target: float,
                        n_steps: int) -> Study:
    """The path study whose steps come from the screening coefficients, ``n_steps`` steps long."""
    d = template.design
    sig = list(screen.significant)
    eff = screen.effects.set_index("code")
    key = d.get("key_factor") or max(sig, key=lambda c: abs(float(eff.loc[c, "t"])))
    if key not in sig:
        raise DataError(f"{template.source}: key_factor {key!r} is not a significant screening factor ({', '.join(sig)})")
    key_step = float(d.get("key_step_coded", 0.25))
    coefs = np.array([float(eff.loc[c, "coef"]) for c in sig])
    # the predicted response at the design centre tells whether the target lies up or down the surface
    sign = 1 if target >= screen.intercept else -1
    steps_coded = designs.steepest_ascent_steps(coefs, sig.index(key), key_step, sign)
    base_coded = -np.sign(coefs) * sign          # corner of lowest (ascent) / highest (descent) prediction
    limits = factor_limits(screen_study, template)
    factors = []
    for f in screen_study.factors:
        f = replace(f, minimum=limits[f.code][0], maximum=limits[f.code][1])
        if f.code in sig:
            i = sig.index(f.code)
            factors.append(replace(f, vary=True, step=float(steps_coded[i] * f.half_range),
                                   base=float(f.actual(base_coded[i]))))
        else:
            factors.append(replace(f, vary=False, step=None, base=None))
    design = {"type": "path", "n_steps": int(n_steps), "from_screening": True, "key_factor": key,
              "key_step_coded": key_step, "max_steps": int(d.get("max_steps", DEFAULT_MAX_STEPS))}
    return replace(template, factors=tuple(factors), design=design, name=template.name)


def guard_problem(run: DesignRun, study: Study) -> Optional[str]:
    """Why this path step cannot be run (a phrase naming the factor, its value and the limit), or None."""
    for f in study.varied:
        v = run.actual[f.code]
        u = unit_label(f.unit)
        u = f" {u}" if u else ""
        slack = 1e-9 * f.half_range          # a step that lands on the limit, up to rounding, is allowed
        if f.minimum is not None and v < f.minimum - slack:
            return f"{f.code} ({f.name or f.key}) would be {v:.4g}{u}, below its limit {f.minimum:g}{u} (study file min)"
        if f.maximum is not None and v > f.maximum + slack:
            return f"{f.code} ({f.name or f.key}) would be {v:.4g}{u}, above its limit {f.maximum:g}{u} (study file max)"
    if not _scene_loads(run.scene_path):
        return None        # a stand-in scene of an injected runner: only the study's limits apply
    from tdem.scene.load import load_scene
    try:
        load_scene(run.scene_path, run.overrides)
    except SceneError as err:
        return f"the scene refuses it: {err}"
    return None


@functools.lru_cache(maxsize=None)
def _scene_loads(scene_path: str) -> bool:
    from tdem.scene.load import load_scene
    try:
        load_scene(scene_path)
    except SceneError:
        return False
    return True


def _values(out: Path, response: str, n_steps: int) -> List[Optional[float]]:
    ds = an.load_dataset(out)
    vals: List[Optional[float]] = [None] * (n_steps + 1)
    if response not in ds.data.columns:
        return vals
    for order, v in zip(ds.data["std_order"].astype(int), ds.data[response]):
        if 1 <= order <= n_steps + 1 and v is not None and not (isinstance(v, float) and math.isnan(v)):
            vals[order - 1] = float(v)
    return vals


def _verdict(vals: List[Optional[float]], target: float, ascent: bool, unit: str, response: str):
    """(stop, reason) from the steps run so far, or None to go on."""
    u = f" {unit}" if unit not in ("", "-") else ""
    errors = []
    for i, v in enumerate(vals):
        if v is None:
            return "no_response", (f"step {i} has no {response} (no rupture by the drop rule within the stroke, "
                                   f"or the run failed; see path/runs.csv): the path goes no further")
        if (v >= target) if ascent else (v <= target):
            return "bracketed", f"step {i} reached the target ({response} {v:.4g}{u} against {target:g}{u})"
        errors.append(abs(v - target))
        if len(errors) >= 3 and errors[-1] > errors[-2] > errors[-3]:
            return "no_progress", (f"the relative error to the target grew at steps {i - 1} and {i} "
                                   f"({response} {vals[i - 2]:.4g}, {vals[i - 1]:.4g}, {v:.4g}{u})")
    return None


def walk_path(screen_study: Study, screen: an.ScreeningResult, template: Study, target: float, response: str,
              unit: str, out: Path, sweep: Callable[[Study], object], chunk: int = 2) -> PathWalk:
    """Run the computed path ``chunk`` steps at a time until it stops; ``sweep(study)`` runs a study into ``out``."""
    max_steps = int(template.design.get("max_steps", DEFAULT_MAX_STEPS))
    ascent = target >= screen.intercept
    n_done = -1
    while True:
        n = min(n_done + max(1, chunk), max_steps)
        study = computed_path_study(screen_study, screen, template, target, n)
        runs = study.runs()
        guard = None
        for step in range(n_done + 1, n + 1):
            problem = guard_problem(runs[step], study)
            if problem:
                guard = f"step {step} stopped by the guard: {problem}"
                n = step - 1
                break
        if n < 0:
            raise DataError(f"the path's base point cannot be run: {guard}")
        if guard:
            study = computed_path_study(screen_study, screen, template, target, n)
        if n > n_done:
            sweep(study)
            n_done = n
        vals = _values(out, response, n_done)
        verdict = _verdict(vals, target, ascent, unit, response)
        if verdict:
            return PathWalk(study, vals, verdict[0], verdict[1], ascent)
        if guard:
            return PathWalk(study, vals, "guard", guard, ascent)
        if n_done >= max_steps:
            return PathWalk(study, vals, "cap", f"the cap of {max_steps} steps (max_steps) was reached without "
                                                f"reaching the target", ascent)
