"""Surrogate of the simulated force-displacement curve for the loop's fits.

A curve is represented by its force on a fixed displacement grid (mm). The
surrogate is a *main-effects response surface*:

    F(g; theta) = mean_s F(g; theta_0, seed s) + sum_p dF_p(g; theta_p)

* the centre theta_0 (base parameters at the scene's values, every
  candidate effect absent) is run with several packing seeds; their mean
  is the centre curve and their spread the model's seed scatter;
* each parameter p is run alone at its design levels with the first
  ``level_seeds`` seeds; dF_p(theta_p) is the mean over those seeds of the
  difference from the same seed's centre curve (common random numbers: the
  same packing, so a difference is the parameter's and not the packing's),
  interpolated piecewise-linearly between levels and zero at the reference
  value. No extrapolation in a fit: fits stay within the design range. Only
  the parameters' bootstrap extends a response past its last level
  (:meth:`ParamResponse.extended`), so that replicates of a fit near the end
  of the range are not stopped there.

Why more than one seed for the levels: a packing's breakage is erratic
(where the first bonds fail, whether the force recovers), so near and
after rupture the paired difference of *one* packing is that packing's
reaction to the parameter, not the mean reaction; its scatter there is of
the order of the effect. Averaging over n seeds cuts it by sqrt(n).

Interactions between parameters are ignored (first order). The loop checks
the fitted model afterwards with a real simulation when asked
(``--verify-runs``), which measures that error.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from tdem.measure.curve import resample


def curve_on_grid(displacement_mm, force_N, grid_mm) -> np.ndarray:
    """Force on the grid; a curve starting after 0 mm is extended by the origin (no force)."""
    d = np.asarray(displacement_mm, float)
    f = np.asarray(force_N, float)
    if d.size and d.min() > 0:
        d, f = np.concatenate([[0.0], d]), np.concatenate([[0.0], f])
    return resample(d, f, grid_mm)


@dataclass
class ParamResponse:
    name: str
    values: np.ndarray        # sorted design values including the reference
    deltas: np.ndarray        # (n_values, n_grid) force change from the centre, 0 at the reference
    reference: float
    # (n_values, level_seeds, n_grid): each level seed's paired difference minus their mean
    # (zero at the reference, None with one level seed): what the mean's own error is drawn from
    deviations: Optional[np.ndarray] = None
    # past the last level, the last segment's slope continues up to here (None: held flat)
    extrapolate_to: Optional[float] = None

    def extended(self, upper: float) -> "ParamResponse":
        """This response continued linearly past its last level up to ``upper``."""
        return replace(self, extrapolate_to=float(upper))

    def perturbed(self, rng: np.random.Generator) -> "ParamResponse":
        """A draw of this response within its own error: each level's mean difference plus a
        random combination of its seeds' deviations with the mean's covariance, sum_i w_i e_i,
        w_i ~ N(0, 1 / (m (m - 1))), times a scale drawn per level, sqrt(nu / chi2_nu) with
        nu = m - 1. The deviations keep their shape along the curve (a packing that breaks
        early moves the whole post-peak part of its difference).

        Why the scale: m seeds estimate the mean's error with m - 1 degrees of freedom, and the
        error itself is a t with m - 1 of them, not a normal of the estimated size. Drawn as a
        normal, a 95 % interval held the planted cortex factor of the analytic stand-in in 28 of
        40 independent repeats with 2 level seeds (P(|t_1| < 1.96) = 0.70) and 17 of 20 with 5
        (docs/loop.md, "Coverage out of sample")."""
        if self.deviations is None:
            return self
        n, m, _ = self.deviations.shape
        w = rng.standard_normal((n, m)) / np.sqrt(m * (m - 1))
        w *= np.sqrt((m - 1) / rng.chisquare(m - 1, size=(n, 1)))
        return replace(self, deltas=self.deltas + np.einsum("nm,nmg->ng", w, self.deviations))

    def delta(self, x: float) -> np.ndarray:
        v = self.values
        top = v[-1] if self.extrapolate_to is None else max(v[-1], self.extrapolate_to)
        x = float(np.clip(x, v[0], top))
        i = int(np.clip(np.searchsorted(v, x) - 1, 0, v.size - 2))
        w = (x - v[i]) / (v[i + 1] - v[i])
        return (1.0 - w) * self.deltas[i] + w * self.deltas[i + 1]


@dataclass
class CurveSurrogate:
    grid_mm: np.ndarray
    centre_runs: np.ndarray               # (n_seeds, n_grid)
    responses: Dict[str, ParamResponse] = field(default_factory=dict)

    @property
    def centre(self) -> np.ndarray:
        return self.centre_runs.mean(axis=0)

    @property
    def seed_sd(self) -> np.ndarray:
        if self.centre_runs.shape[0] < 2:
            return np.zeros(self.grid_mm.size)
        return self.centre_runs.std(axis=0, ddof=1)

    @property
    def n_seeds(self) -> int:
        return int(self.centre_runs.shape[0])

    def _delta(self, values: Mapping[str, float]) -> np.ndarray:
        f = np.zeros(self.grid_mm.size)
        for name, x in values.items():
            r = self.responses.get(name)
            if r is None:
                raise KeyError(f"the surrogate has no response for '{name}'")
            f += r.delta(x)
        return f

    def predict(self, values: Mapping[str, float]) -> np.ndarray:
        """The mean curve over the packing seeds at ``values``."""
        return self.centre + self._delta(values)

    def perturbed(self, rng: np.random.Generator) -> "CurveSurrogate":
        """The surrogate with every parameter response drawn within its level seeds' error
        (:meth:`ParamResponse.perturbed`); the centre runs are the same."""
        return CurveSurrogate(self.grid_mm, self.centre_runs,
                              {k: r.perturbed(rng) for k, r in self.responses.items()})

    def extended(self, uppers: Mapping[str, float]) -> "CurveSurrogate":
        """The surrogate with the named responses continued past their last level
        (:meth:`ParamResponse.extended`)."""
        return CurveSurrogate(self.grid_mm, self.centre_runs,
                              {k: r.extended(uppers[k]) if k in uppers else r for k, r in self.responses.items()})

    def predict_runs(self, values: Mapping[str, float]) -> np.ndarray:
        """One curve per packing seed at ``values`` (n_seeds, n_grid): each seed's centre run
        plus the same mean parameter response. Their mean is :meth:`predict`."""
        return self.centre_runs + self._delta(values)[None, :]


def design_overrides(base_overrides: Sequence[str], seeds: Sequence[int],
                     params: Sequence[Tuple[str, float, Sequence[float], object]],
                     level_seeds: int = 1) -> List[List[str]]:
    """Override sets of every design run: centre per seed, then each level of each parameter
    with each of the first ``level_seeds`` seeds.

    ``params`` rows are (name, reference, levels, to_overrides) where
    ``to_overrides(value) -> list of --set strings``.
    """
    if not 1 <= level_seeds <= len(seeds):
        raise ValueError(f"level_seeds must lie in 1..{len(seeds)}, got {level_seeds}")
    base = list(base_overrides)
    sets = [base + [f"simulation.seed={s}"] for s in seeds]
    for name, ref, levels, to_ov in params:
        for v in levels:
            for s in seeds[:level_seeds]:
                sets.append(base + [f"simulation.seed={s}"] + list(to_ov(v)))
    return sets


def build_surrogate(grid_mm, curves: Sequence[Tuple[np.ndarray, np.ndarray]], n_seeds: int,
                    params: Sequence[Tuple[str, float, Sequence[float], object]],
                    level_seeds: int = 1) -> CurveSurrogate:
    """Assemble from the curves of :func:`design_overrides`, in the same order."""
    grid = np.asarray(grid_mm, float)
    on_grid = [curve_on_grid(d, f, grid) for d, f in curves]
    for k, c in enumerate(on_grid):
        if not np.all(np.isfinite(c)):
            raise ValueError(f"design run {k} does not reach {grid[-1]:.3g} mm")
    centre = np.array(on_grid[:n_seeds])
    sur = CurveSurrogate(grid, centre)
    k = n_seeds
    m = level_seeds
    for name, ref, levels, _ in params:
        vals = [float(ref)] + [float(v) for v in levels]
        # paired differences, seed by seed, then their mean
        diffs = np.array([[on_grid[k + m * j + i] - centre[i] for i in range(m)] for j in range(len(levels))])
        diffs = diffs.reshape(len(levels), m, grid.size)
        rows = np.concatenate([np.zeros((1, grid.size)), diffs.mean(axis=1)])
        dev = np.concatenate([np.zeros((1, m, grid.size)), diffs - diffs.mean(axis=1, keepdims=True)])
        k += m * len(levels)
        order = np.argsort(vals)
        sur.responses[name] = ParamResponse(name, np.array(vals)[order], rows[order], float(ref),
                                            dev[order] if m > 1 else None)
    return sur
