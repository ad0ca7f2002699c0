"""Catalogue of candidate effects the base model lacks, for ``tdem loop``.

Every candidate is a named, documented extension with its own parameters
(:class:`FreeParam`: scene key or chain parameter, unit, bounds, the value at
which the effect is absent, and the surrogate's design levels). Two kinds:

* ``chain``: the measuring chain between specimen and record. They act on a
  simulated curve (:mod:`tdem.loop.effects`) and need no new simulation.
* ``specimen``: effects inside the specimen. They are engine scene keys, so
  the loop runs a few simulations at their design levels (a surrogate, see
  :mod:`tdem.loop.surrogate`) and the fitted model is an ordinary scene.

Each entry's ``signature`` says how measured - simulated force looks when the
effect is present in the specimens but absent from the model; the report
quotes it for the winner.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Tuple

from tdem.loop import effects as fx

KIND_CHAIN = "chain"
KIND_SPECIMEN = "specimen"
KIND_NOISE = "noise"


@dataclass(frozen=True)
class FreeParam:
    """One fitted parameter: a scene key (``specimen``/base) or a chain parameter."""

    name: str
    unit: str
    lower: float
    upper: float
    reference: float                 # effect absent (candidates) or the scene's value (base)
    levels: Tuple[float, ...] = ()   # surrogate design values besides ``reference`` (specimen only)
    description: str = ""
    # chain parameters: how far the loop may move ``upper`` when a fit reaches it (the cap
    # scales with the data; the limit is where the effect would explain the whole measurement)
    upper_limit: float = math.nan

    def bound_side(self, value: float, tol: float = 1e-3) -> Optional[str]:
        """'lower' or 'upper' when ``value`` lies within ``tol`` of the range at that end, else None."""
        span = self.upper - self.lower if self.upper > self.lower else 1.0
        if value <= self.lower + tol * span:
            return "lower"
        if value >= self.upper - tol * span:
            return "upper"
        return None

    def is_absent_at(self, value: float) -> bool:
        """Whether ``value`` is the reference, where a candidate's effect is absent."""
        return math.isclose(value, self.reference, rel_tol=1e-9, abs_tol=1e-12)

    def can_widen(self) -> bool:
        return math.isfinite(self.upper_limit) and self.upper < self.upper_limit * (1 - 1e-9)

    def with_levels(self, levels: Sequence[float]) -> "FreeParam":
        vals = sorted({float(v) for v in levels} - {self.reference})
        lo, hi = min(vals + [self.reference]), max(vals + [self.reference])
        return FreeParam(self.name, self.unit, lo, hi, self.reference, tuple(vals), self.description)


def widened(c: "Candidate", factor: float = 2.0) -> Tuple["Candidate", Dict[str, Tuple[float, float]]]:
    """``c`` with every widenable upper bound moved ``factor`` x further (up to its limit), and
    {parameter: (old upper, new upper)} of those moved."""
    moved, ps = {}, []
    for p in c.params:
        if p.can_widen():
            new = min(p.upper_limit, p.lower + factor * (p.upper - p.lower))
            moved[p.name] = (p.upper, new)
            p = replace(p, upper=new)
        ps.append(p)
    return replace(c, params=tuple(ps)), moved


@dataclass(frozen=True)
class Candidate:
    name: str
    kind: str
    summary: str
    signature: str
    params: Tuple[FreeParam, ...]
    # chain: parameter values -> [(Effect, values)] applied to the simulated curve
    chain: Optional[Callable[[Mapping[str, float]], list]] = None
    # specimen: parameter values -> extra --set overrides (beyond "name=value")
    overrides: Optional[Callable[[Mapping[str, float]], List[str]]] = None
    # what else leaves this signature (outside the catalogue, or not told apart from it on
    # the cases measured): the report names them beside the effect, so that it is checked
    look_alikes: str = ""

    def scene_overrides(self, values: Mapping[str, float]) -> List[str]:
        if self.kind != KIND_SPECIMEN:
            return []
        if self.overrides is not None:
            return self.overrides(values)
        return [f"{p.name}={_num(values[p.name])}" for p in self.params]


def _num(v: float) -> str:
    return repr(float(v))


@dataclass(frozen=True)
class SceneGeometry:
    """What the geometric effects need from the base scene."""

    diameter_mm: float
    center_mm: Tuple[float, float, float]
    loading_wall: int
    loading_wall_point_mm: Tuple[float, float, float]
    bottom_z_mm: float


def scene_geometry(scene) -> SceneGeometry:
    from tdem.scene.schema import StalkBody

    body = scene.bodies[0]
    if not isinstance(body, StalkBody):
        raise ValueError("the loop's geometric effects need bodies.0 to be a stalk")
    loading = scene.loading_wall
    if loading is None:
        raise ValueError("the scene has no loading wall (role = \"loading\")")
    iw = next(i for i, w in enumerate(scene.walls) if w is loading)
    c = tuple(1e3 * x for x in body.center_m)
    return SceneGeometry(1e3 * body.diameter_m, c, iw, tuple(1e3 * x for x in scene.walls[iw].point_m),
                         c[2] - 0.5e3 * body.diameter_m)


def _ellipse_overrides(geo: SceneGeometry):
    """Equal-area ellipse with loaded axis 2b = D sqrt(r), the other 2a = D / sqrt(r).

    The specimen keeps resting on the bottom platen and the loading platen
    keeps its initial gap above the new top.
    """
    def make(values):
        r = float(values["section_aspect"])
        two_a, two_b = geo.diameter_mm / math.sqrt(r), geo.diameter_mm * math.sqrt(r)
        gap = geo.loading_wall_point_mm[2] - (geo.bottom_z_mm + geo.diameter_mm)
        cx, cy, _ = geo.center_mm
        wx, wy, _ = geo.loading_wall_point_mm
        # 1e-9 mm of clearance: written out and read back in metres, a section resting exactly
        # on the platen can round to a hair inside it, which the scene loader refuses
        cz = geo.bottom_z_mm + 0.5 * two_b + 1e-9
        wz = geo.bottom_z_mm + two_b + gap
        return [f'bodies.0.axes=["{two_a:.17g} mm", "{two_b:.17g} mm"]',
                f'bodies.0.center=["{cx:.17g} mm", "{cy:.17g} mm", "{cz:.17g} mm"]',
                f'walls.{geo.loading_wall}.point=["{wx:.17g} mm", "{wy:.17g} mm", "{wz:.17g} mm"]']
    return make


def build_catalogue(geo: SceneGeometry, rupture_displacement_mm: float,
                    rupture_force_N: float) -> Dict[str, Candidate]:
    """All candidates; chain-parameter bounds scale with the measured rupture point."""
    cands = (_chain_candidates(geo, float(rupture_displacement_mm), float(rupture_force_N))
             + _specimen_candidates(geo) + [_noise_candidate()])
    return {c.name: c for c in cands}


def _chain_candidates(geo: SceneGeometry, d_ref: float, f_ref: float) -> List[Candidate]:
    """The measuring chain's effects, applied to the simulated curve (bounds from the rupture point)."""
    c_max = 0.5 * d_ref / f_ref
    D = geo.diameter_mm

    def frame_chain(v):
        c = v["compliance_mm_per_N"]
        return [] if c <= 1e-6 else [(fx.FrameCompliance(), {"k_frame_N_per_mm": 1.0 / c})]

    def toe_chain(v):
        return [] if v["d_toe_mm"] <= 0 else [(fx.SeatingToe(), {"d_toe_mm": v["d_toe_mm"]})]

    def diameter_chain(v):
        return [(fx.DiameterScaling(D), {"diameter_mm": v["diameter_mm"], "length_ratio": 1.0})]

    return [
        Candidate(
            "frame_compliance", KIND_CHAIN,
            "machine frame, load cell and fixtures in series with the specimen (linear spring)",
            "measured curve lies right of the simulated one by F x compliance: the gap grows "
            "with force; lower apparent stiffness; rupture displacement larger by F_r x compliance, "
            "rupture force unchanged",
            # limit: the frame would take the whole measured rupture displacement
            (FreeParam("compliance_mm_per_N", "mm/N", 0.0, c_max, 0.0, (),
                       "1 / k_frame", upper_limit=2 * c_max),),
            chain=frame_chain,
            look_alikes="this compliance with a small seating toe beside it (mini scene, frame 0.3 mm/N "
                        "+ toe 0.3 mm: the frame is named, the toe's share in its size); measure the frame "
                        "alone (--frame) to separate them"),
        Candidate(
            "seating_toe", KIND_CHAIN,
            "soft seating zone at first contact (roughness, out-of-round section)",
            "concave-up start up to d_toe, then a constant shift d_toe / 2 to the right; slope "
            "above the toe and rupture force unchanged",
            # limit: a toe as long as the measured rupture displacement (it then shifts it by half)
            (FreeParam("d_toe_mm", "mm", 0.0, 0.5 * d_ref, 0.0, (), "length of the soft zone",
                       upper_limit=d_ref),),
            chain=toe_chain,
            look_alikes="this toe with a frame compliance beside it (mini scene, frame 0.3 mm/N + toe "
                        "1.2 mm: the toe is named 1.6 mm, the frame's share in its size); measure the "
                        "frame alone (--frame) to separate them"),
        Candidate(
            "diameter_scaling", KIND_CHAIN,
            "specimen diameter differing from the model's (geometric similarity, equal length)",
            "curve stretched along both axes from the origin: rupture force and deformation both "
            "scale by D / D_model, initial slope unchanged",
            (FreeParam("diameter_mm", "mm", 0.85 * D, 1.15 * D, D, (), "specimen diameter"),),
            chain=diameter_chain),
    ]


def _specimen_candidates(geo: SceneGeometry) -> List[Candidate]:
    """Effects inside the specimen: scene keys the surrogate's design runs vary."""
    return [
        Candidate(
            "elliptical_section", KIND_SPECIMEN,
            "elliptical cross-section of equal area: loaded axis D sqrt(r), the other D / sqrt(r)",
            "r < 1 (loaded across the short axis, flatter crowns under the platens): stiffer "
            "loading branch and higher rupture force; r > 1 (taller than wide): softer, earlier "
            "and lower rupture (coarse scene, r = 0.85 / 1.15: +23 % / -14 % force at 1 mm, "
            "rupture 8.0 / 5.2 N against 6.1 N)",
            (FreeParam("section_aspect", "-", 0.85, 1.15, 1.0, (0.85, 1.15),
                       "loaded axis / transverse axis"),),
            overrides=_ellipse_overrides(geo)),
        Candidate(
            "cortex_stiffness", KIND_SPECIMEN,
            "cortex bonds stiffer than pith bonds (bond.cortex_stiffness_factor)",
            "steeper loading branch once the cortex ring bends (above ~0.5 mm), earlier rupture "
            "at a slightly higher force; the first contact stage unchanged",
            (FreeParam("bond.cortex_stiffness_factor", "-", 1.0, 4.0, 1.0, (2.0, 4.0),
                       "cortex-cortex bond stiffness / pith bond stiffness"),),
            look_alikes="a load cell whose gain grows with force (not in the catalogue; on the analytic "
                        "stand-in F (1 + 0.15 F / 1 N) was named cortex_stiffness in 6 of 10 datasets); "
                        "check the load cell's calibration at several loads before taking the factor"),
        Candidate(
            "cortex_strength", KIND_SPECIMEN,
            "cortex bonds stronger than pith bonds (bond.cortex_strength_factor)",
            "same loading branch, rupture later and higher; post-peak drop deeper",
            (FreeParam("bond.cortex_strength_factor", "-", 1.0, 3.0, 1.0, (2.0, 3.0),
                       "cortex-cortex bond strength / pith bond strength"),)),
        Candidate(
            "bond_damping", KIND_SPECIMEN,
            "rate-dependent (viscous) bond damping (bond.damping_ratio)",
            "little change before the peak, higher rupture force, smoother and shallower "
            "post-peak drop (energy released at breakage is dissipated)",
            (FreeParam("bond.damping_ratio", "-", 0.0, 0.5, 0.0, (0.25, 0.5),
                       "ratio of critical damping of the bond springs"),)),
        Candidate(
            "strength_scatter", KIND_SPECIMEN,
            "scatter of bond strength between bonds (bond.strength_scatter, lognormal CV)",
            "weak bonds break early: a softer, rounded approach to the peak, more gradual "
            "post-peak decline",
            (FreeParam("bond.strength_scatter", "-", 0.0, 0.6, 0.0, (0.3, 0.6),
                       "coefficient of variation of the per-bond strength multiplier"),)),
    ]


def _noise_candidate() -> Candidate:
    return Candidate(
        "measurement_noise", KIND_NOISE,
        "load-cell noise (white, Gaussian); estimated from the measured curves, not fitted",
        "zero-mean scatter with no trend; raises the NRMSE floor, moves no feature",
        (FreeParam("force_sd_N", "N", 0.0, math.inf, 0.0, (), "force noise sd"),))


def describe(catalogue: Mapping[str, Candidate]) -> str:
    """The text ``tdem loop --list-effects`` prints."""
    lines = []
    for c in catalogue.values():
        lines.append(f"{c.name}  [{c.kind}]")
        lines.append(f"    {c.summary}")
        lines.append(f"    residual signature: {c.signature}")
        if c.look_alikes:
            lines.append(f"    also leaves it: {c.look_alikes}")
        for p in c.params:
            lv = f"; design levels {', '.join(f'{x:g}' for x in p.levels)}" if p.levels else ""
            up = "data" if not math.isfinite(p.upper) else f"{p.upper:.4g}"
            lines.append(f"    {p.name} ({p.unit}): absent at {p.reference:g}, bounds "
                         f"[{p.lower:.4g}, {up}]{lv} - {p.description}")
    return "\n".join(lines)
