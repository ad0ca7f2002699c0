"""Effect catalogue: what lies between a simulated curve and a recorded one.

This part holds the *measuring-chain* effects, which need no simulation:
each turns a simulated force-displacement curve (displacement in mm, force
in N) into what a test machine would record. Every effect has a ``name``,
``parameters`` (:class:`Parameter`: unit, bounds, default), an ``apply``
method, a docstring that states the *residual signature* (how
measured - simulated looks when the effect is present and not modelled),
and a ``fit`` helper that recovers its parameter from a simulated and a
measured curve.

Effects compose in order with :func:`apply_chain`. A sensible physical
order is specimen size -> seating toe -> frame compliance -> noise.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np
from scipy import optimize

from tdem.measure.curve import estimate_noise_sd, find_rupture, resample

Curve = Tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class Parameter:
    name: str
    unit: str
    lower: float
    upper: float
    default: float
    description: str


class Effect:
    """Base class: subclasses set ``name``/``parameters`` and implement ``_apply``."""

    name: str = ""
    parameters: Tuple[Parameter, ...] = ()

    def values(self, params: Optional[Mapping[str, float]] = None) -> Dict[str, float]:
        """Defaults overlaid with ``params``, checked against the bounds."""
        params = dict(params or {})
        known = {p.name: p for p in self.parameters}
        unknown = set(params) - set(known)
        if unknown:
            raise ValueError(f"effect '{self.name}': unknown parameter(s) {sorted(unknown)} "
                             f"(allowed: {', '.join(known)})")
        out = {}
        for p in self.parameters:
            v = float(params.get(p.name, p.default))
            if not p.lower <= v <= p.upper:
                raise ValueError(f"effect '{self.name}': {p.name} = {v:g} {p.unit} lies outside "
                                 f"[{p.lower:g}, {p.upper:g}] {p.unit}")
            out[p.name] = v
        return out

    def apply(self, displacement_mm, force_N, params: Optional[Mapping[str, float]] = None,
              rng: Optional[np.random.Generator] = None) -> Curve:
        d = np.asarray(displacement_mm, dtype=float).copy()
        f = np.asarray(force_N, dtype=float).copy()
        return self._apply(d, f, self.values(params), rng)

    def _apply(self, d, f, v, rng) -> Curve:  # pragma: no cover - abstract
        raise NotImplementedError

    def fit(self, sim: Curve, meas: Curve, fixed: Optional[Mapping[str, float]] = None) -> Dict[str, float]:
        """Generic fit of the first free parameter: see :func:`fit_effect`."""
        return fit_effect(self, sim, meas, fixed=fixed)


def _loading_branch(d, f) -> Curve:
    r = find_rupture(d, f)
    end = r.index if r is not None else int(np.argmax(f))
    return d[: end + 1], f[: end + 1]


def _displacement_at_force(d, f, force_grid) -> np.ndarray:
    """Displacement where the loading branch first reaches each force (monotone envelope)."""
    d, f = _loading_branch(np.asarray(d, float), np.asarray(f, float))
    keep = np.concatenate([[True], f[1:] > np.maximum.accumulate(f)[:-1]])
    d, f = d[keep], f[keep]
    out = np.interp(force_grid, f, d)
    out[(force_grid < f[0]) | (force_grid > f[-1])] = np.nan
    return out


def fit_effect(effect: Effect, sim: Curve, meas: Curve, name: Optional[str] = None,
               fixed: Optional[Mapping[str, float]] = None) -> Dict[str, float]:
    """Fit one parameter (``name``, default the first) by bounded 1-D minimisation.

    The objective is the mean squared force difference between the
    effect-applied simulated curve and the measured curve, on the measured
    displacements of its loading branch (up to its rupture, since the
    measuring chain does not change how a specimen breaks), over the
    displacement range both cover. Returns all parameter values.
    """
    name = name or effect.parameters[0].name
    par = next(p for p in effect.parameters if p.name == name)
    fixed = dict(fixed or {})
    md, mf = _loading_branch(np.asarray(meas[0], float), np.asarray(meas[1], float))

    def cost(x):
        d, f = effect.apply(sim[0], sim[1], {**fixed, name: x})
        pred = resample(d, f, md)
        ok = np.isfinite(pred)
        if np.count_nonzero(ok) < max(3, md.size // 2):
            return 1e300
        return float(np.mean((pred[ok] - mf[ok]) ** 2))

    res = optimize.minimize_scalar(cost, bounds=(par.lower, par.upper), method="bounded",
                                   options={"xatol": 1e-6 * max(1.0, abs(par.upper - par.lower))})
    return effect.values({**fixed, name: float(res.x)})


class FrameCompliance(Effect):
    """Machine and fixture compliance in series with the specimen.

    Model: recorded displacement = specimen displacement + F / k_frame (a
    linear spring; the platen travel includes the frame's deflection).

    Residual signature: at equal force the measured curve lies to the right
    of the simulated one by F / k_frame, a shift that grows linearly with
    force; the apparent initial stiffness is 1 / (1/k + 1/k_frame), lower
    than the model's; rupture force unchanged, rupture displacement larger
    by F_r / k_frame. The mapping is exact on the stable loading branch. At
    a drop it makes the displacement fall with the force, whereas a real
    crosshead keeps moving forward while the specimen snaps through (by
    about drop / k_frame), so compare curves after the rupture loosely.
    """

    name = "frame_compliance"
    parameters = (Parameter("k_frame_N_per_mm", "N/mm", 1e-3, 1e6, 1e4,
                            "stiffness of machine frame, load cell and fixtures in series"),)

    def _apply(self, d, f, v, rng):
        return d + f / v["k_frame_N_per_mm"], f

    def fit(self, sim: Curve, meas: Curve, fixed=None) -> Dict[str, float]:
        """Closed form: regress the displacement gap at equal force on force, through the origin.

        Both loading branches are inverted to displacement(force) on a grid
        between 10 % and 90 % of the smaller peak; the slope of the gap is
        the frame compliance 1 / k_frame.
        """
        fmax = min(np.max(sim[1]), np.max(meas[1]))
        grid = np.linspace(0.1 * fmax, 0.9 * fmax, 200)
        gap = _displacement_at_force(*meas, grid) - _displacement_at_force(*sim, grid)
        ok = np.isfinite(gap)
        compliance = float(np.dot(grid[ok], gap[ok]) / np.dot(grid[ok], grid[ok]))
        p = self.parameters[0]
        k = p.upper if compliance <= 1.0 / p.upper else min(p.upper, max(p.lower, 1.0 / compliance))
        return {p.name: k}


class SeatingToe(Effect):
    """Seating (toe) region at first contact: an initial soft zone of length d_toe.

    Model: the platen first flattens surface roughness and the out-of-round
    section before it loads the whole specimen. Simulated displacement s maps
    to recorded displacement

        u = sqrt(2 d_toe s)   for s < d_toe / 2
        u = s + d_toe / 2     otherwise,

    which depends on displacement only. Where the simulated curve starts
    linearly (F = k s) the recorded force ramps quadratically,
    F = k u^2 / (2 d_toe), and joins the line F = k (u - d_toe/2) tangentially
    at u = d_toe (value and slope match there).

    Residual signature: a concave-up start up to d_toe, then a constant shift
    of d_toe / 2 to the right (the linear stage extrapolates to zero force at
    u = d_toe / 2 instead of 0); stiffness measured above the toe unchanged;
    rupture force unchanged, rupture displacement larger by d_toe / 2.
    """

    name = "seating_toe"
    parameters = (Parameter("d_toe_mm", "mm", 0.0, 5.0, 0.0,
                            "length of the soft zone at first contact"),)

    def _apply(self, d, f, v, rng):
        toe = v["d_toe_mm"]
        if toe == 0.0:
            return d, f
        s = np.clip(d, 0.0, None)
        u = np.where(s < toe / 2, np.sqrt(2.0 * toe * s), s + toe / 2)
        return np.where(d < 0, d, u), f


class DiameterScaling(Effect):
    """Specimen size differing from the model's (diametral compression).

    Model: geometric similarity. At the same strain delta / D a cylinder of
    diameter D and length L carries the same stresses, so force scales with
    the loaded cross-section L x D:

        u = s x (D / D_model),   F_rec = F x (D / D_model) x (L / L_model).

    This holds for a linear elastic solid and for a material whose strength
    does not depend on size; it ignores size effects in breakage and the
    discreteness of a particle model (a larger model holds more bonds, not
    bigger ones), so it is a first-order correction.

    Residual signature: the whole curve is stretched along both axes from
    the origin; with equal lengths the initial stiffness F/delta is
    unchanged while rupture force and rupture displacement both scale by
    D / D_model. Normalised curves (F/F_r against delta/delta_r) coincide.
    """

    name = "diameter_scaling"

    def __init__(self, model_diameter_mm: float = 15.0):
        if not model_diameter_mm > 0:
            raise ValueError(f"model_diameter_mm must be positive, got {model_diameter_mm}")
        self.model_diameter_mm = float(model_diameter_mm)
        self.parameters = (
            Parameter("diameter_mm", "mm", 0.2 * model_diameter_mm, 5.0 * model_diameter_mm,
                      model_diameter_mm, "diameter of the measured specimen"),
            Parameter("length_ratio", "-", 0.1, 10.0, 1.0,
                      "specimen length / model length along the stalk axis"),
        )

    def _apply(self, d, f, v, rng):
        sd = v["diameter_mm"] / self.model_diameter_mm
        return d * sd, f * sd * v["length_ratio"]

    def fit(self, sim: Curve, meas: Curve, fixed=None) -> Dict[str, float]:
        """Closed form: D = D_model x (measured / simulated rupture displacement).

        The length ratio then follows from the rupture forces,
        (F_r,meas / F_r,sim) / (D / D_model), unless given in ``fixed``.
        Falls back to the peak when a curve has no rupture.
        """
        def point(c):
            r = find_rupture(*c)
            if r is not None:
                return r.displacement_mm, r.force_N
            k = int(np.argmax(c[1]))
            return float(c[0][k]), float(c[1][k])

        (ds, fs), (dm, fm) = point(sim), point(meas)
        ratio = dm / ds
        out = {"diameter_mm": self.model_diameter_mm * ratio,
               "length_ratio": (fm / fs) / ratio}
        out.update(dict(fixed or {}))
        return self.values(out)


class MeasurementNoise(Effect):
    """Load-cell and displacement-transducer noise: independent Gaussian samples.

    Model: F_rec = F + N(0, force_sd_N), u = d + N(0, displacement_sd_mm),
    drawn independently per sample (white noise; a real chain also has
    quantisation and mains hum, which this ignores).

    Residual signature: zero-mean scatter with constant variance, no trend
    with displacement or force and no correlation between neighbouring
    samples; it raises the NRMSE floor but moves no feature of the curve
    (it can add a small positive bias to the detected peak force, about
    one sd for a sharp peak).
    """

    name = "measurement_noise"
    parameters = (
        Parameter("force_sd_N", "N", 0.0, 10.0, 0.0, "standard deviation of the force noise"),
        Parameter("displacement_sd_mm", "mm", 0.0, 0.1, 0.0,
                  "standard deviation of the displacement noise"),
        Parameter("seed", "-", 0, 2 ** 31 - 1, 0, "random seed when no generator is passed"),
    )

    def _apply(self, d, f, v, rng):
        rng = rng if rng is not None else np.random.default_rng(int(v["seed"]))
        if v["force_sd_N"] > 0:
            f = f + rng.normal(0.0, v["force_sd_N"], f.shape)
        if v["displacement_sd_mm"] > 0:
            d = d + rng.normal(0.0, v["displacement_sd_mm"], d.shape)
        return d, f

    def fit(self, sim: Curve, meas: Curve, fixed=None) -> Dict[str, float]:
        """Force noise sd estimated from the measured curve alone (:func:`estimate_noise_sd`)."""
        out = {"force_sd_N": estimate_noise_sd(meas[1])}
        out.update(dict(fixed or {}))
        return self.values(out)


CATALOGUE: Dict[str, type] = {
    cls.name: cls for cls in (FrameCompliance, SeatingToe, DiameterScaling, MeasurementNoise)
}


def apply_chain(displacement_mm, force_N,
                chain: Sequence[Tuple[Effect, Mapping[str, float]]],
                rng: Optional[np.random.Generator] = None) -> Curve:
    """Apply effects in order; each entry is (effect, parameter values)."""
    d, f = np.asarray(displacement_mm, float), np.asarray(force_N, float)
    for effect, params in chain:
        d, f = effect.apply(d, f, params, rng=rng)
    return d, f
