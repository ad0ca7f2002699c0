"""Typed scene description, and the one declaration of every scene key.

Every run is described by a :class:`Scene`. Each field carries its TOML key,
kind, SI unit, allowed range, default and a one-line doc (the helpers of
:mod:`tdem.scene.declare`); the loader (``tdem.scene.load``), ``--set``, the
hash, the DOE and loop key checks and ``docs/scene-keys.md`` are all read off
these fields. Rules that involve several fields of one table live on its class
(``problem()``); the loader reports them with file and key, and everything
downstream (builders, engine, outputs) trusts a loaded scene.

All quantities are SI. Field names carry their unit where it is not obvious.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Collection, Optional, Tuple, Union

from tdem.measure.curve import RUPTURE_DROP_FRACTION
from tdem.scene.declare import (
    AT_LEAST_ONE,
    AT_LEAST_THREE,
    BELOW_ONE,
    FRACTION_CLOSED,
    FRACTION_OPEN,
    FRACTION_UPPER,
    NON_NEGATIVE,
    POISSON,
    POSITIVE,
    SOLID_FRACTION,
    Group,
    array,
    choice,
    declared_problem,
    flag,
    integer,
    identifier,
    pair,
    quantities,
    quantity,
    raw,
    table,
    table_map,
    undeclared,
    vector,
    vectors,
)

Vec3 = Tuple[float, float, float]

# (TOML key relative to the table, what is wrong and how to fix it), or None
Problem = Optional[Tuple[str, str]]


@dataclass(frozen=True)
class SimulationConfig:
    backend: str = choice(("cpu", "cuda", "vulkan", "auto"), "where the kernels run; auto: CUDA, else Vulkan, "
                          "else CPU", "cpu")
    precision: str = choice(("f64", "f32"), "floating-point precision of the kernels", "f64")
    dt_s: Optional[float] = quantity("s", POSITIVE, "time step; unset: dt_fraction x the critical step", None,
                                     key="dt")
    dt_fraction: float = quantity("dimensionless", FRACTION_UPPER, "time step as a fraction of min(Rayleigh step, "
                                  "bond spring step)", 0.2)
    duration_s: Optional[float] = quantity("s", POSITIVE, "simulated time; unset: the loading wall's stop ends "
                                           "the run", None, key="duration")
    gravity_m_per_s2: Vec3 = vector("m/s^2", "gravitational acceleration", (0.0, 0.0, 0.0), key="gravity")
    seed: int = integer(NON_NEGATIVE, "random seed of the packing and the bond scatter", 1)
    output_interval_s: Optional[float] = quantity("s", POSITIVE, "time between curve rows; unset: 200 rows over "
                                                  "the run", None, key="output_interval")
    neighbour_skin_fraction: float = quantity("dimensionless", POSITIVE, "Verlet skin of the neighbour lists, "
                                              "as a fraction of the smallest radius", 0.3)
    adaptive_skin: bool = flag("widen the Verlet skin (up to 4x) while the neighbour tables are rebuilt every few "
                               "steps, as after rupture: the same results with fewer rebuilds", True)
    max_neighbours: int = integer(AT_LEAST_ONE, "width of the fixed per-particle neighbour tables (contacts j > i)",
                                  24)
    density_scale: float = quantity("dimensionless", AT_LEAST_ONE, "mass scaling for quasi-static runs: density "
                                    "x this factor (1 = off)", 1.0)
    steps_per_batch: int = integer(AT_LEAST_ONE, "`tdem view`: time steps between pictures when not chosen "
                                   "automatically", 50)
    threads: Optional[int] = integer(AT_LEAST_ONE, "CPU threads; unset: all cores", None)
    serial_below_particles: Optional[int] = integer(
        NON_NEGATIVE, "below this many particles (CPU only) steps run serially, many per kernel launch; unset: "
        "automatic (one thread, or fewer than 12,000 particles)", None)
    particle_order: str = choice(("as_built", "spatial"), "numbering of each body's particles: as the builder "
                                 "made them, or along a space-filling curve of their cells (faster on the CPU; "
                                 "changes the last bits of a run)", "as_built")
    cpu_workers: Optional[int] = integer(AT_LEAST_ONE, "split one run between this many CPU threads that meet at "
                                         "barriers (at most `threads`; needs the cores to itself: not in sweeps "
                                         "with several worker processes); unset: automatic kernel", None)
    local_damping: float = quantity("dimensionless", BELOW_ONE, "PFC-style local damping coefficient (0 = off); "
                                    "for quasi-static loading only", 0.0)
    settle_time_s: float = quantity("s", NON_NEGATIVE, "the specimen rests this long after the bonds form, every "
                                    "wall held still, before the walls move (0 = off)", 0.0, key="settle_time")
    settle_local_damping: float = quantity("dimensionless", BELOW_ONE, "local damping while the specimen settles",
                                           0.7)


@dataclass(frozen=True)
class Material:
    name: str = undeclared()     # the NAME of [materials.NAME]
    density_kg_m3: float = quantity("kg/m^3", POSITIVE, "solid density", key="density")
    poisson: float = quantity("dimensionless", POISSON, "Poisson's ratio")
    shear_modulus_Pa: float = quantity("Pa", POSITIVE, "shear modulus G (Young's modulus is 2 G (1 + poisson))",
                                       key="shear_modulus")

    @property
    def youngs_modulus_Pa(self) -> float:
        return 2.0 * self.shear_modulus_Pa * (1.0 + self.poisson)


@dataclass(frozen=True)
class Interaction:
    materials: Tuple[str, str] = pair("the two materials that meet, e.g. [\"glass\", \"steel\"]")
    restitution: float = quantity("dimensionless", FRACTION_UPPER, "coefficient of restitution")
    static_friction: float = quantity("dimensionless", NON_NEGATIVE, "coefficient of static (sliding) friction")
    rolling_friction: float = quantity("dimensionless", NON_NEGATIVE, "coefficient of rolling friction", 0.0)


_BODY_KINDS = ("particles", "stalk")


@dataclass(frozen=True)
class ParticleBody:
    """Explicit spheres, inline or from a CSV file (already read by the loader).

    Positions and radii are not required keys: they may come from ``file``
    instead (the loader's particles section checks that one of the two is given).
    """
    kind: str = choice(_BODY_KINDS, "kind of body")
    material: str = identifier("material of every sphere (or the default of the file's material column)",
                         required=False)
    positions_m: Tuple[Vec3, ...] = vectors("m", "sphere centres, or file", key="positions", required=False)
    radii_m: Tuple[float, ...] = quantities("m", POSITIVE, "sphere radii, one per position", key="radii",
                                            required=False)
    velocities_m_per_s: Optional[Tuple[Vec3, ...]] = vectors("m/s", "initial velocities, one per position", None,
                                                             key="velocities")
    angular_velocities_rad_per_s: Optional[Tuple[Vec3, ...]] = vectors(
        "rad/s", "initial angular velocities, one per position", None, key="angular_velocities")
    # per-particle material names when the file carries a material column
    materials: Optional[Tuple[str, ...]] = undeclared(None)
    # explicit bond list (zero-based row numbers); None: bonds found by search
    bonds: Optional[Tuple[Tuple[int, int], ...]] = raw(
        "explicit bonds: a CSV file with columns i,j or a list of [i, j] (zero-based rows); unset: bonds found "
        "by search", None)
    source_file: Optional[str] = raw("CSV file of the spheres (x,y,z,radius[,vx,vy,vz,wx,wy,wz,material]), "
                                     "relative to the scene, instead of positions and radii; settled spheres may "
                                     "overlap walls and each other by up to 1 % of a radius (resting contacts)",
                                     None, key="file")


@dataclass(frozen=True)
class PithMode:
    """One normal distribution of pith sphere radii.

    No key is required in the file: one left out keeps the value of the
    mode's default (``StalkBody.small`` or ``StalkBody.large``).
    """
    mean_radius_m: float = quantity("m", POSITIVE, "mean radius of this mode", key="mean_radius", required=False)
    sd_radius_m: float = quantity("m", NON_NEGATIVE, "standard deviation of the radius (drawn within mean +- 3 sd)",
                                  key="sd", required=False)
    fraction: float = quantity("dimensionless", FRACTION_CLOSED, "share of this mode among pith spheres, by "
                               "number or by solid volume (fraction_by)", required=False)
    count: Optional[int] = integer(AT_LEAST_ONE, "exact number of spheres of this mode (both modes or neither); "
                                   "unset: from the target volume", None)

    def problem(self) -> Problem:
        """Radii are drawn within mean +- 3 sd, so that range must stay positive; key relative to the mode."""
        if self.mean_radius_m - 3.0 * self.sd_radius_m <= 0.0:
            return "sd", (f"mean - 3 sd = {(self.mean_radius_m - 3 * self.sd_radius_m) * 1e3:g} mm; "
                          f"pith radii are drawn within mean +- 3 sd and must stay positive")
        return None


PITH = Group("pith", "[bodies.pith]", "the pith inside the cortex of a stalk body")


@dataclass(frozen=True)
class StalkBody:
    """The paper's stalk: ordered cortex rings plus a bimodal random pith."""
    kind: str = choice(_BODY_KINDS, "kind of body")
    material: str = identifier("material of cortex and pith unless cortex_material / pith_material are given")
    diameter_m: float = quantity("m", POSITIVE, "outer diameter of a round section", key="diameter")
    length_m: float = quantity("m", POSITIVE, "length along the axis", key="length")
    cortex_thickness_m: float = quantity("m", POSITIVE, "thickness of the cortex shell", key="cortex_thickness")
    cortex_spheres_per_ring: int = integer(AT_LEAST_THREE, "cortex spheres in one ring", 24)
    ring_spacing_m: float = quantity("m", POSITIVE, "distance between cortex rings along the axis", 1.8e-3,
                                     key="ring_spacing")
    cortex_radius_m: Optional[float] = quantity("m", POSITIVE, "cortex sphere radius; unset: half the cortex "
                                                "thickness", None, key="cortex_radius")
    axes_m: Optional[Tuple[float, float]] = vector("m", "elliptical section (2a, 2b) instead of a round one", None,
                                                   length=2, range_=POSITIVE, key="axes")
    center_m: Vec3 = vector("m", "centre of the stalk", (0.0, 0.0, 0.0), key="center")
    axis: str = choice(("x", "y", "z"), "direction of the stalk's axis", "x")
    cortex_material: Optional[str] = identifier("material of the cortex spheres; unset: material", None)
    pith_material: Optional[str] = identifier("material of the pith spheres; unset: material", None)
    overlap_tolerance: float = quantity("dimensionless", FRACTION_OPEN, "largest overlap allowed between built "
                                        "spheres, as a fraction of the smaller radius", 0.01)
    cache: bool = flag("keep built packings in the packing cache and reuse them", True)
    fraction_by: str = choice(("number", "volume"), "what the pith fractions count", "number", group=PITH)
    target_solid_fraction: float = quantity("dimensionless", SOLID_FRACTION, "pith solid volume over the "
                                            "cylinder inside the cortex (radius r1 - 2 r3)", 0.58, group=PITH)
    target_filling_rate: Optional[float] = quantity(
        "dimensionless", FRACTION_OPEN, "the paper's filling rate: pith solid volume over the whole stalk cylinder; "
        "replaces target_solid_fraction", None, group=PITH)
    packing: str = choice(("overlap_free", "compressed"), "overlap_free: the pith stays inside the cortex; "
                          "compressed: it fills up to and between the cortex spheres, grown past jamming",
                          "overlap_free", group=PITH)
    into_cortex: Optional[bool] = flag("pith centres may come up to the cortex ring's centre line (compressed "
                                       "only); unset: true for compressed", None, group=PITH)
    release_to_rest: bool = flag("compressed only: let the grown packing relax until no overlap is left, then "
                                 "scale it back, so it is at rest when the bonds form", False, group=PITH)
    small: PithMode = table(PithMode, "", "the small pith mode", PithMode(0.2e-3, 0.025e-3, 0.9), group=PITH)
    large: PithMode = table(PithMode, "", "the large pith mode", PithMode(0.3e-3, 0.025e-3, 0.1), group=PITH)

    def pith_fraction_error(self) -> Optional[str]:
        """Why the two pith fractions are not allowed, or None; key ``pith``.

        The fractions are the two modes' shares of one pith, so they must sum
        to 1 (a builder that renormalised any positive sum would accept a
        scene the loader refuses).
        """
        total = self.small.fraction + self.large.fraction
        if abs(total - 1.0) <= 1e-9:
            return None
        return (f"small.fraction + large.fraction = {total:g}; the two fractions must sum to 1 "
                f"(e.g. small.fraction = {self.small.fraction / total:.3g}, "
                f"large.fraction = {self.large.fraction / total:.3g})" if total > 0 else
                f"small.fraction + large.fraction = {total:g}; the two fractions must sum to 1")

    @property
    def semi_axes_m(self) -> Tuple[float, float]:
        """Half the section's axes (a, b): half the diameter twice for a round section."""
        if self.axes_m is not None:
            return 0.5 * float(self.axes_m[0]), 0.5 * float(self.axes_m[1])
        return 0.5 * float(self.diameter_m), 0.5 * float(self.diameter_m)

    @property
    def cortex_sphere_radius_m(self) -> float:
        """r3: cortex_radius, or half the cortex thickness when that is unset."""
        if self.cortex_radius_m is not None:
            return float(self.cortex_radius_m)
        return 0.5 * float(self.cortex_thickness_m)

    @property
    def pith_into_cortex(self) -> bool:
        """into_cortex, which defaults to true for a compressed pith."""
        return self.packing == "compressed" if self.into_cortex is None else bool(self.into_cortex)

    def problem(self) -> Problem:
        """The first rule this stalk breaks, as (key relative to the body, message), or None.

        The loader and the builder (tdem.specimen.stalk) both ask this, so they
        accept the same stalks: the declared ranges, then the geometry the
        builder needs (a pith left inside the cortex, room for a ring and for
        the largest pith spheres, a section round enough) and the options that
        only a compressed pith has.
        """
        for prefix, part in (("", self), ("pith.small.", self.small), ("pith.large.", self.large)):
            found = declared_problem(part) or (part.problem() if part is not self else None)
            if found:
                return prefix + found[0], found[1]
        return self._section_problem() or self._pith_problem() or self._packing_problem()

    def _section_problem(self) -> Problem:
        mm = 1e3
        a, b = self.semi_axes_m
        outer = min(a, b)
        what = "half the smaller of axes" if self.axes_m is not None else "half the diameter"
        if self.cortex_thickness_m >= outer:
            return "cortex_thickness", (f"{self.cortex_thickness_m * mm:g} mm leaves no pith; it must be less "
                                        f"than {what} ({outer * mm:g} mm)")
        r3 = self.cortex_sphere_radius_m
        if r3 >= outer:
            return "cortex_radius", f"{r3 * mm:g} mm must be less than {what} ({outer * mm:g} mm)"
        # rings sit every ring_spacing, the first half a spacing from the end
        if round(self.length_m / self.ring_spacing_m) < 1:
            return "ring_spacing", (f"{self.ring_spacing_m * mm:g} mm leaves no room for a cortex ring on a "
                                    f"{self.length_m * mm:g} mm stalk; shorten the spacing or lengthen the stalk")
        return None

    def _pith_problem(self) -> Problem:
        mm = 1e3
        counted = [mode_name for mode_name, mode in (("small", self.small), ("large", self.large))
                   if mode.count is not None]
        if len(counted) == 1:
            other = "large" if counted[0] == "small" else "small"
            return f"pith.{other}.count", "is missing: give count for both pith modes or for neither"
        problem = self.pith_fraction_error()
        if problem:
            return "pith", problem
        a, b = self.semi_axes_m
        outer = min(a, b)
        what = "half the smaller of axes" if self.axes_m is not None else "half the diameter"
        r3 = self.cortex_sphere_radius_m
        # the pith is the region farther than 2 r3 (one cortex sphere diameter) from the surface
        pith_half_width = outer - 2.0 * r3
        modes = (("small", self.small), ("large", self.large))
        for mode_name, mode in modes:
            largest = mode.mean_radius_m + 3.0 * mode.sd_radius_m
            if mode.fraction > 0 and (2.0 * largest > pith_half_width or 4.0 * largest > self.length_m):
                return f"pith.{mode_name}.mean_radius", (
                    f"pith spheres up to mean + 3 sd = {largest * mm:g} mm do not fit in the pith "
                    f"(half width {what} - 2 x cortex sphere radius = {pith_half_width * mm:g} mm, "
                    f"which must hold two of them; length {self.length_m * mm:g} mm, four); "
                    f"thin the cortex (cortex_thickness) or use smaller pith spheres")
        if a != b:
            sharpest = outer ** 2 / max(a, b)
            largest = max(m.mean_radius_m + 3.0 * m.sd_radius_m for _, m in modes)
            if 2.0 * r3 + largest >= sharpest:
                return "axes", (f"the ellipse is too flat: its sharpest curvature radius {sharpest * mm:g} mm is "
                                f"below a cortex sphere diameter plus a pith sphere "
                                f"({(2 * r3 + largest) * mm:g} mm); use rounder axes")
        return None

    def _packing_problem(self) -> Problem:
        if self.pith_into_cortex and self.packing != "compressed":
            return "pith.into_cortex", ("a pith that reaches into the cortex is built by packing = \"compressed\" "
                                        "only; set that too, or remove into_cortex")
        if self.release_to_rest and self.packing != "compressed":
            return "pith.release_to_rest", ("only a compressed pith is pre-loaded and needs releasing; set "
                                            "packing = \"compressed\" too, or remove release_to_rest")
        if self.release_to_rest and self.axes_m is not None and self.axes_m[0] != self.axes_m[1]:
            return "pith.release_to_rest", ("the released stalk is scaled back to a circle: it needs a round "
                                            "section; give diameter instead of axes, or remove release_to_rest")
        return None


Body = Union[ParticleBody, StalkBody]


@dataclass(frozen=True)
class BondConfig:
    normal_stiffness_per_area_N_per_m3: float = quantity("N/m^3", POSITIVE, "normal stiffness per unit area S_n",
                                                         key="normal_stiffness_per_area")
    shear_stiffness_per_area_N_per_m3: float = quantity("N/m^3", POSITIVE, "shear stiffness per unit area S_t",
                                                        key="shear_stiffness_per_area")
    critical_normal_stress_Pa: float = quantity("Pa", POSITIVE, "normal strength", key="critical_normal_stress")
    critical_shear_stress_Pa: float = quantity("Pa", POSITIVE, "shear strength", key="critical_shear_stress")
    disk_radius_m: Optional[float] = quantity("m", POSITIVE, "EDEM Bonding: a fixed bond disk radius R_B; give "
                                              "this or disk_radius_scale", None, key="disk_radius")
    disk_radius_scale: Optional[float] = quantity("dimensionless", POSITIVE, "EDEM Bonding V2: bond disk radius "
                                                  "= this x the smaller sphere radius", None)
    contact_radius_factor: float = quantity("dimensionless", AT_LEAST_ONE, "spheres closer than this x (r_i + r_j) "
                                            "bond at formation", 1.1)
    target_bonds_per_particle: Optional[float] = quantity(
        "dimensionless", POSITIVE, "bonds over particles (B/N, the paper's 4.60) to reach at formation; the "
        "contact radius factor is then chosen on the packing (not with contact_radius_factor)", None)
    formation_time_s: float = quantity("s", NON_NEGATIVE, "when the bonds form", 0.0, key="formation_time")
    break_on_separation: bool = flag("a bond also ends when its spheres move apart (separation_factor)", False)
    separation_factor: Optional[float] = quantity(
        "dimensionless", AT_LEAST_ONE, "with break_on_separation: a bond ends when the centre distance exceeds "
        "this x (r_i + r_j); unset: contact_radius_factor", None)
    damping_ratio: float = quantity("dimensionless", NON_NEGATIVE, "viscous damping of the bond springs, as a "
                                    "ratio of critical damping (0 = off)", 0.0)
    cortex_stiffness_factor: float = quantity("dimensionless", POSITIVE, "multiplies S_n and S_t of bonds between "
                                              "two cortex spheres", 1.0)
    cortex_strength_factor: float = quantity("dimensionless", POSITIVE, "multiplies the strengths (and the "
                                             "separation margin factor - 1) of bonds between two cortex spheres",
                                             1.0)
    strength_scatter: float = quantity("dimensionless", NON_NEGATIVE, "coefficient of variation of a per-bond "
                                       "strength multiplier (lognormal, mean 1)", 0.0)

    def problem(self, given: Optional[Collection[str]] = None) -> Problem:
        """The first rule between these keys that the bond breaks, as (key, message), or None.

        ``given``: the fields the scene file sets. contact_radius_factor has a
        default, so whether it was given as well as target_bonds_per_particle
        is known only from the file; None (a BondConfig built in Python) takes
        a value other than the default as given.
        """
        if given is None:
            default = type(self).contact_radius_factor   # the declared default (a dataclass class attribute)
            given = {"contact_radius_factor"} if self.contact_radius_factor != default else set()
        if (self.disk_radius_m is None) == (self.disk_radius_scale is None):
            return "", ("give exactly one of disk_radius (fixed, e.g. \"0.78 mm\") or "
                        "disk_radius_scale (times the smaller radius)")
        if "contact_radius_factor" in given and self.target_bonds_per_particle is not None:
            return "", ("give contact_radius_factor (the bonding range) or target_bonds_per_particle "
                        "(B/N, the range is then chosen on the packing), not both; remove one")
        if self.separation_factor is not None and not self.break_on_separation:
            return "separation_factor", ("has no effect without break_on_separation = true; "
                                         "set that too, or remove separation_factor")
        return None


@dataclass(frozen=True)
class Wall:
    name: str = identifier("unique name of the wall (in messages and outputs)")
    kind: str = choice(("plane",), "kind of wall")
    point_m: Vec3 = vector("m", "a point on the plane", key="point")
    normal: Vec3 = vector("dimensionless", "normal of the plane, pointing into the domain (normalised on load)")
    material: str = identifier("material of the wall")
    velocity_m_per_s: Vec3 = vector("m/s", "constant velocity", (0.0, 0.0, 0.0), key="velocity")
    size_m: Tuple[float, float] = vector("m", "extent of the drawn plane (viewer and VTK only)", (0.05, 0.05),
                                         length=2, range_=POSITIVE, key="size")
    role: Optional[str] = choice(("loading",), "loading: the platen whose force and travel are the curve, and "
                                 "whose stop ends the run", None)
    stop_displacement_m: Optional[float] = quantity("m", POSITIVE, "loading wall only: the travel that ends the "
                                                    "run", None, key="stop_displacement")
    stop_after_rupture_m: Optional[float] = quantity(
        "m", NON_NEGATIVE, "loading wall only: end the run early, once the curve has ruptured (output."
        "rupture_drop_fraction) and the platen has travelled this far past the rupture peak; none: the whole "
        "stop_displacement", None, key="stop_after_rupture")


@dataclass(frozen=True)
class OutputConfig:
    rupture_drop_fraction: float = quantity("dimensionless", FRACTION_OPEN, "a drop of at least this fraction of "
                                            "the peak force after a peak marks rupture", RUPTURE_DROP_FRACTION)
    quasi_static_warning_ratio: float = quantity("dimensionless", POSITIVE, "warn when peak kinetic energy / "
                                                 "platen work exceeds this", 0.05)
    snapshots: int = integer(NON_NEGATIVE, "snapshots saved over the run for `tdem view RUN_DIR` (--snapshots)", 0)
    vtk: int = integer(NON_NEGATIVE, "VTU snapshots and a .pvd series written over the run for ParaView (--vtk)", 0)


CALIBRATION = Group("calibration", "[calibration]", "what a calibration or `tdem loop` fits by default")


@dataclass(frozen=True)
class Scene:
    simulation: SimulationConfig = table(SimulationConfig, "[simulation]", "time stepping, backend, seed")
    materials: Tuple[Material, ...] = table_map(Material, "[materials.NAME]", "one table per material")
    interactions: Tuple[Interaction, ...] = array(Interaction, "[[interactions]]", "contact laws between two "
                                                  "materials; every pair that can meet needs one")
    bodies: Tuple[Body, ...] = array({"particles": ParticleBody, "stalk": StalkBody}, "[[bodies]]",
                                     "the specimens: explicit spheres or a built stalk")
    walls: Tuple[Wall, ...] = array(Wall, "[[walls]]", "planes", ())
    bond: Optional[BondConfig] = table(BondConfig, "[bond]", "the bond law; no table: no bonds", None)
    output: OutputConfig = table(OutputConfig, "[output]", "what is written and how the curve is read",
                                 factory=OutputConfig)
    calibration_free: Tuple[str, ...] = raw("scene keys a calibration or `tdem loop` fits when none are named",
                                            (), key="free", group=CALIBRATION)
    source_path: Optional[str] = undeclared(None)   # the TOML file, for messages and relative paths
    # the resolved document after overrides, kept for hashing and provenance
    document: Optional[dict] = undeclared(None)

    def material_index(self, name: str) -> int:
        for k, m in enumerate(self.materials):
            if m.name == name:
                return k
        raise KeyError(name)

    def interaction_for(self, a: str, b: str) -> Optional[Interaction]:
        for it in self.interactions:
            if set(it.materials) == {a, b} and (a == b or it.materials[0] != it.materials[1]):
                return it
        return None

    @property
    def loading_wall(self) -> Optional[Wall]:
        for w in self.walls:
            if w.role == "loading":
                return w
        return None
