"""Typed scene description.

Every run is described by a :class:`Scene`. The loader (``tdem.scene.load``)
turns a TOML document into these dataclasses, converting units to SI and
validating every value once; everything downstream (builders, engine, outputs)
trusts them and never re-validates.

All quantities are SI. Field names carry their unit where it is not obvious.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Tuple, Union

from tdem.measure.curve import RUPTURE_DROP_FRACTION

Vec3 = Tuple[float, float, float]


@dataclass(frozen=True)
class SimulationConfig:
    backend: str = "cpu"                 # "cpu" | "cuda" | "vulkan" | "auto" (CUDA, else Vulkan, else CPU)
    precision: str = "f64"               # "f64" | "f32"
    dt_s: Optional[float] = None         # None: dt_fraction x critical step
    dt_fraction: float = 0.2             # of min(Rayleigh step, bond spring step)
    duration_s: Optional[float] = None   # None: the loading wall's stop ends the run
    gravity_m_per_s2: Vec3 = (0.0, 0.0, 0.0)
    seed: int = 1
    output_interval_s: Optional[float] = None  # None: 200 rows over the run
    # Verlet skin of the neighbour lists, as a fraction of the smallest radius.
    neighbour_skin_fraction: float = 0.3
    # Width of the fixed per-particle neighbour tables (contacts j > i).
    max_neighbours: int = 24
    # Mass scaling for quasi-static runs: density x this factor (1 = off).
    density_scale: float = 1.0
    # `tdem view`: time steps between pictures when not chosen automatically
    steps_per_batch: int = 50
    threads: Optional[int] = None        # CPU threads (None: all cores)
    # below this many particles (CPU only) steps run serially, many per kernel launch;
    # None: automatic (one thread, or fewer than 12,000 particles: tdem.engine.engine)
    serial_below_particles: Optional[int] = None
    # PFC-style local damping coefficient (0 = off); for quasi-static loading only
    local_damping: float = 0.0
    # the specimen rests this long after the bonds form, every wall held still and the
    # local damping at settle_local_damping, before the walls start to move (0 = off)
    settle_time_s: float = 0.0
    settle_local_damping: float = 0.7


@dataclass(frozen=True)
class Material:
    name: str
    density_kg_m3: float
    poisson: float
    shear_modulus_Pa: float

    @property
    def youngs_modulus_Pa(self) -> float:
        return 2.0 * self.shear_modulus_Pa * (1.0 + self.poisson)


@dataclass(frozen=True)
class Interaction:
    materials: Tuple[str, str]
    restitution: float
    static_friction: float
    rolling_friction: float = 0.0


@dataclass(frozen=True)
class ParticleBody:
    """Explicit spheres, inline or from a CSV file (already read by the loader)."""
    kind: str                            # "particles"
    material: str
    positions_m: Tuple[Vec3, ...]
    radii_m: Tuple[float, ...]
    velocities_m_per_s: Optional[Tuple[Vec3, ...]] = None
    angular_velocities_rad_per_s: Optional[Tuple[Vec3, ...]] = None
    # per-particle material names when the file carries a material column
    materials: Optional[Tuple[str, ...]] = None
    # explicit bond list (zero-based row numbers); None: bonds found by search
    bonds: Optional[Tuple[Tuple[int, int], ...]] = None
    source_file: Optional[str] = None


@dataclass(frozen=True)
class PithMode:
    """One normal distribution of pith sphere radii."""
    mean_radius_m: float
    sd_radius_m: float
    # share of this mode among pith spheres, by number or by solid volume
    fraction: float
    # exact number of spheres of this mode (both modes or neither); None: from the target volume
    count: Optional[int] = None


@dataclass(frozen=True)
class StalkBody:
    """The paper's stalk: ordered cortex rings plus a bimodal random pith."""
    kind: str                            # "stalk"
    material: str                        # cortex and pith share it unless overridden
    diameter_m: float
    length_m: float
    cortex_thickness_m: float
    cortex_spheres_per_ring: int = 24
    ring_spacing_m: float = 1.8e-3
    # cortex sphere radius; None: half the cortex thickness
    cortex_radius_m: Optional[float] = None
    small: PithMode = PithMode(0.2e-3, 0.025e-3, 0.9)
    large: PithMode = PithMode(0.3e-3, 0.025e-3, 0.1)
    fraction_by: str = "number"          # "number" | "volume"
    target_solid_fraction: float = 0.58  # of the cylinder inside the cortex (radius r1 - 2 r3)
    # the paper's "filling rate": pith solid volume over the whole stalk cylinder; replaces
    # target_solid_fraction when given
    target_filling_rate: Optional[float] = None
    # "overlap_free": the pith stays inside the cortex, overlaps below overlap_tolerance;
    # "compressed": it fills up to and between the cortex spheres and is grown past
    # jamming under Hertz relaxation (the paper's dense pith)
    packing: str = "overlap_free"
    # pith centres may come up to the cortex ring's centre line, so the pith fills the
    # pockets between cortex spheres and bonds to them; None: True for "compressed"
    into_cortex: Optional[bool] = None
    # "compressed" only: after growing, let every sphere go (no cortex held, no moulds)
    # until no overlap is left, then scale the stalk back to its size, so it is at rest
    # when the bonds form (tdem.build.pith.release_to_rest)
    release_to_rest: bool = False
    axes_m: Optional[Tuple[float, float]] = None   # elliptical section (2a, 2b)
    center_m: Vec3 = (0.0, 0.0, 0.0)
    axis: str = "x"                      # stalk axis direction: "x" | "y" | "z"
    cortex_material: Optional[str] = None
    pith_material: Optional[str] = None
    # largest overlap allowed between built spheres, fraction of the smaller radius
    overlap_tolerance: float = 0.01
    cache: bool = True

    def pith_fraction_error(self) -> Optional[str]:
        """Why the two pith fractions are not allowed, or None; key ``pith``.

        The loader and the builder both ask this one rule: the fractions are
        the two modes' shares of one pith, so they must sum to 1 (a builder
        that renormalised any positive sum would accept a scene the loader
        refuses).
        """
        total = self.small.fraction + self.large.fraction
        if abs(total - 1.0) <= 1e-9:
            return None
        return (f"small.fraction + large.fraction = {total:g}; the two fractions must sum to 1 "
                f"(e.g. small.fraction = {self.small.fraction / total:.3g}, "
                f"large.fraction = {self.large.fraction / total:.3g})" if total > 0 else
                f"small.fraction + large.fraction = {total:g}; the two fractions must sum to 1")


Body = Union[ParticleBody, StalkBody]


@dataclass(frozen=True)
class BondConfig:
    normal_stiffness_per_area_N_per_m3: float
    shear_stiffness_per_area_N_per_m3: float
    critical_normal_stress_Pa: float
    critical_shear_stress_Pa: float
    disk_radius_m: Optional[float] = None        # EDEM Bonding: fixed R_B
    disk_radius_scale: Optional[float] = None    # EDEM Bonding V2: scale x min radius
    contact_radius_factor: float = 1.1
    # bonds over particles (B/N, the paper's 4.60) to reach at formation; when given, the
    # contact radius factor is chosen on the packing and contact_radius_factor is not used
    target_bonds_per_particle: Optional[float] = None
    formation_time_s: float = 0.0
    break_on_separation: bool = False
    # with break_on_separation: a bond ends when the centre distance exceeds this x (r_i + r_j).
    # None: contact_radius_factor, the bonding range, so the breaking strain can be
    # calibrated apart from which spheres bond
    separation_factor: Optional[float] = None
    # viscous damping of the bond springs, as a ratio of critical damping (0 = off)
    damping_ratio: float = 0.0
    # bonds between two cortex spheres: stiffness (S_n, S_t) and strength (critical
    # stresses and the separation margin factor - 1) multiplied by these
    cortex_stiffness_factor: float = 1.0
    cortex_strength_factor: float = 1.0
    # coefficient of variation of a per-bond strength multiplier (lognormal, mean 1)
    strength_scatter: float = 0.0


@dataclass(frozen=True)
class Wall:
    name: str
    kind: str                            # "plane"
    point_m: Vec3
    normal: Vec3                         # unit, points into the domain
    material: str
    velocity_m_per_s: Vec3 = (0.0, 0.0, 0.0)
    size_m: Tuple[float, float] = (0.05, 0.05)
    role: Optional[str] = None           # "loading" marks the platen that ends the run
    stop_displacement_m: Optional[float] = None


@dataclass(frozen=True)
class OutputConfig:
    # a drop of at least this fraction of the peak force after a peak marks rupture
    rupture_drop_fraction: float = RUPTURE_DROP_FRACTION
    # warn when peak kinetic energy / platen work exceeds this
    quasi_static_warning_ratio: float = 0.05
    snapshots: int = 0
    vtk: int = 0


@dataclass(frozen=True)
class Scene:
    simulation: SimulationConfig
    materials: Tuple[Material, ...]
    interactions: Tuple[Interaction, ...]
    bodies: Tuple[Body, ...]
    walls: Tuple[Wall, ...] = ()
    bond: Optional[BondConfig] = None
    output: OutputConfig = field(default_factory=OutputConfig)
    # [calibration] free: scene keys a calibration or `tdem loop` fits when none are named
    calibration_free: Tuple[str, ...] = ()
    source_path: Optional[str] = None    # the TOML file, for messages and relative paths
    # the resolved document after overrides, kept for hashing and provenance
    document: Optional[dict] = None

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
