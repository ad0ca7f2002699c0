"""Study files: which scene, which factors, which design, which responses.

A study file is TOML::

    [study]
    name = "pb_screening"
    scene = "../scenes/orss_coarse.toml"   # relative to the study file
    responses = ["rupture_force_N", "rupture_displacement_mm"]
    seed = 1             # packing seed (simulation.seed) of every non-centre run
    target = 62.92       # optional: target of the first response, in its unit
    set = []             # optional fixed --set overrides for every run

    [design]
    type = "plackett_burman"   # | "central_composite" | "path" | "full_factorial"
    runs = 24                  # plackett_burman only
    centre_points = 1
    centre_seeds = [1]         # optional; default seed, seed+1, ...

    [[factor]]
    code = "A"                 # short name used in designs, models and reports
    name = "restitution ORSS-ORSS"
    key = "interactions.0.restitution"    # scene key the factor overrides
    unit = "-"                 # unit of low/centre/high ("-" = dimensionless)
    low = 0.1                  # actual value at coded -1
    centre = 0.3               # coded 0 (optional, checked to be the midpoint)
    high = 0.5                 # coded +1
    # instead of low/high: centre and step_coded = actual change per coded unit
    # vary = false             # hold at centre, not part of the design
    # step = 0.05              # path designs: actual change per path step

Centre points are replicated with different packing seeds so that pure
error measures the scatter caused by packing, not by nothing.
"""
from __future__ import annotations

import functools
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from tdem.doe import designs
from tdem.errors import DataError
from tdem.runs.spec import RunSpec

DESIGN_TYPES = ("plackett_burman", "central_composite", "path", "full_factorial")
_CODE_RE = re.compile(r"^[A-Za-z][A-Za-z0-9]*$")
_RESPONSE_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
RESERVED_KEYS = ("simulation.seed",)


@dataclass(frozen=True)
class Factor:
    code: str
    key: str
    unit: str
    centre: float
    half_range: float          # actual change per coded unit
    name: str = ""
    vary: bool = True
    step: Optional[float] = None   # path designs: actual change per step
    base: Optional[float] = None   # path designs: actual value of step 0
    minimum: Optional[float] = None   # physical limits (actual units): a computed path stops before them
    maximum: Optional[float] = None

    @property
    def low(self) -> float:
        return self.centre - self.half_range

    @property
    def high(self) -> float:
        return self.centre + self.half_range

    def actual(self, coded: float) -> float:
        return self.centre + coded * self.half_range

    def coded(self, actual: float) -> float:
        return (actual - self.centre) / self.half_range

    def label(self) -> str:
        u = unit_label(self.unit)
        return f"{self.code} ({self.name}{', ' + u if u else ''})" if self.name else self.code

    def to_dict(self) -> dict:
        return {"code": self.code, "name": self.name, "key": self.key, "unit": self.unit,
                "centre": self.centre, "half_range": self.half_range, "low": self.low,
                "high": self.high, "vary": self.vary, "step": self.step, "base": self.base,
                "min": self.minimum, "max": self.maximum}

    @staticmethod
    def from_dict(d: dict) -> "Factor":
        return Factor(code=d["code"], key=d.get("key", ""), unit=d.get("unit", "-"),
                      centre=float(d["centre"]), half_range=float(d["half_range"]),
                      name=d.get("name", ""), vary=bool(d.get("vary", True)),
                      step=d.get("step"), base=d.get("base"), minimum=d.get("min"), maximum=d.get("max"))


def factor_limits(*studies: "Study") -> Dict[str, Tuple[Optional[float], Optional[float]]]:
    """code -> (min, max) over the studies: a limit a later study gives replaces an earlier one."""
    limits: Dict[str, Tuple[Optional[float], Optional[float]]] = {}
    for st in studies:
        for f in st.factors:
            lo, hi = limits.get(f.code, (None, None))
            limits[f.code] = (lo if f.minimum is None else f.minimum, hi if f.maximum is None else f.maximum)
    return limits


def unit_label(unit: str) -> str:
    return "" if unit in ("", "-", "1") else unit


@dataclass(frozen=True)
class DesignRun:
    """One design point of a study as a run: its place in the design and its run spec."""

    run_id: str
    std_order: int
    point_type: str
    coded: Dict[str, float]
    actual: Dict[str, float]
    seed: int
    scene_path: str
    overrides: Tuple[str, ...]

    @property
    def spec(self) -> RunSpec:
        return RunSpec(self.run_id, self.scene_path, self.overrides, label=self.run_id)

    def spec_hash(self) -> str:
        """What this run computes (:meth:`tdem.runs.spec.RunSpec.key`), so a resumed sweep never
        mixes in results of another scene, data file or engine. A scene that does not load keys by
        its bytes: an injected runner's stand-in, or a scene the real runner will refuse, recording
        the run as failed (failed runs are retried)."""
        return self.spec.key(scene_must_load=False)


@dataclass(frozen=True)
class Study:
    name: str
    scene_path: str
    factors: Tuple[Factor, ...]
    design: dict
    responses: Tuple[str, ...]
    seed: int = 1
    target: Optional[float] = None
    fixed_overrides: Tuple[str, ...] = ()
    source: Optional[str] = None
    response_units: Dict[str, str] = field(default_factory=dict)

    @property
    def varied(self) -> Tuple[Factor, ...]:
        return tuple(f for f in self.factors if f.vary)

    @property
    def held(self) -> Tuple[Factor, ...]:
        return tuple(f for f in self.factors if not f.vary)

    @property
    def design_type(self) -> str:
        return self.design["type"]

    def factor(self, code: str) -> Factor:
        for f in self.factors:
            if f.code == code:
                return f
        raise DataError(f"study {self.name!r} has no factor {code!r}; factors: {', '.join(f.code for f in self.factors)}")

    def coded_points(self) -> List[designs.DesignPoint]:
        d = self.design
        k = len(self.varied)
        if k == 0:
            raise DataError(f"{self._where()}: no factor is varied; give at least one [[factor]] without vary = false")
        t = d["type"]
        nc = int(d.get("centre_points", 0))
        if t == "plackett_burman":
            runs = int(d.get("runs") or designs.smallest_pb_runs(k))
            return designs.with_centre_points(designs.plackett_burman(runs, k), nc)
        if t == "full_factorial":
            return designs.with_centre_points(designs.full_factorial_2level(k), nc)
        if t == "central_composite":
            return designs.central_composite(k, d.get("alpha", "rotatable"), d.get("kind", "circumscribed"), nc)
        if t == "path":
            n = int(d.get("n_steps", 0))
            pts = []
            for i in range(n + 1):
                coded = []
                for f in self.varied:
                    base = f.low if f.base is None else f.base
                    coded.append(f.coded(base + i * f.step))
                pts.append(designs.DesignPoint(tuple(coded), "path", i))
            return pts
        raise DataError(f"{self._where()}: [design] type {t!r} is unknown; allowed: {', '.join(DESIGN_TYPES)}")

    def runs(self) -> List[DesignRun]:
        prefix = {"plackett_burman": "pb", "central_composite": "ccd", "path": "path",
                  "full_factorial": "ff"}[self.design_type]
        pts = self.coded_points()
        centre_seeds = self.design.get("centre_seeds")
        specs = []
        for i, p in enumerate(pts):
            if p.point_type == "centre":
                if centre_seeds is not None:
                    if p.replicate >= len(centre_seeds):
                        raise DataError(f"{self._where()}: [design] centre_seeds has {len(centre_seeds)} seeds "
                                        f"but centre_points is {self.design.get('centre_points')}; give one seed per centre point")
                    seed = int(centre_seeds[p.replicate])
                else:
                    seed = self.seed + p.replicate
            else:
                seed = self.seed
            if self.design_type == "path":
                run_id = f"{prefix}-{p.replicate:02d}"
            else:
                run_id = f"{prefix}-{i + 1:03d}"
            coded = {f.code: float(c) for f, c in zip(self.varied, p.coded)}
            actual = {f.code: f.actual(coded[f.code]) for f in self.varied}
            ov = list(self.fixed_overrides)
            ov += [format_override(f.key, f.centre, f.unit) for f in self.held]
            ov += [format_override(f.key, actual[f.code], f.unit) for f in self.varied]
            ov.append(f"simulation.seed={seed}")
            specs.append(DesignRun(run_id, i + 1, p.point_type, coded, actual, seed, self.scene_path, tuple(ov)))
        return specs

    def response_unit(self, name: str) -> str:
        return self.response_units.get(name) or response_unit(name)

    def to_dict(self) -> dict:
        return {"name": self.name, "scene": self.scene_path, "factors": [f.to_dict() for f in self.factors],
                "design": dict(self.design), "responses": list(self.responses), "seed": self.seed,
                "target": self.target, "set": list(self.fixed_overrides), "source": self.source,
                "response_units": dict(self.response_units)}

    @staticmethod
    def from_dict(d: dict) -> "Study":
        return Study(name=d["name"], scene_path=d["scene"], factors=tuple(Factor.from_dict(f) for f in d["factors"]),
                     design=dict(d["design"]), responses=tuple(d["responses"]), seed=int(d.get("seed", 1)),
                     target=d.get("target"), fixed_overrides=tuple(d.get("set", ())), source=d.get("source"),
                     response_units=dict(d.get("response_units") or {}))

    def _where(self) -> str:
        return self.source or f"study {self.name!r}"


_UNIT_SUFFIX = {"N": "N", "mm": "mm", "m": "m", "s": "s", "Pa": "Pa", "J": "J", "pct": "%", "N_per_m": "N/m",
                "N_per_mm": "N/mm", "MPa": "MPa"}


def response_unit(name: str) -> str:
    """Unit of a summary key from its suffix (rupture_force_N -> N); '-' for counts and flags."""
    for suf in sorted(_UNIT_SUFFIX, key=len, reverse=True):
        if name.endswith("_" + suf):
            return _UNIT_SUFFIX[suf]
    return "-"


@functools.lru_cache(maxsize=None)
def _si_factor(unit: str) -> Optional[float]:
    """Factor from ``unit`` to SI base units, or None when pint cannot parse it."""
    if unit in ("", "-", "1"):
        return 1.0
    try:
        ureg = _ureg()
        q = ureg.Quantity(1.0, unit.replace("^", "**")).to_base_units()
        return float(q.magnitude)
    except Exception:
        return None


_UREG = None


def _ureg():
    global _UREG
    if _UREG is None:
        import pint
        _UREG = pint.UnitRegistry()
    return _UREG


def format_override(key: str, value: float, unit: str) -> str:
    """A --set string. Values already in SI go as bare numbers; others carry their unit ("0.78 mm")."""
    v = float(value)
    num = repr(round(v, 12)) if v != 0 else "0.0"
    f = _si_factor(unit)
    if f is not None and math.isclose(f, 1.0, rel_tol=1e-12):
        return f"{key}={num}"
    return f"{key}={num} {unit}"


def _num(where: str, tbl: dict, key: str, default=None, required=False):
    if key not in tbl:
        if required:
            raise DataError(f"{where}: missing key {key!r}")
        return default
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DataError(f"{where}: key {key!r} must be a number, got {v!r}")
    return float(v)


def load_study(path) -> Study:
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"study file {path} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise DataError(f"{path}: not valid TOML: {err}") from None
    return study_from_doc(doc, path)


# The study file's keys, declared once: the unknown-key checks and their messages read these.
STUDY_KEYS = {
    "name": "study name (default: the file's stem)",
    "scene": "scene file, relative to the study file",
    "responses": "summary.json keys to model, e.g. rupture_force_N",
    "seed": "packing seed (simulation.seed) of every non-centre run",
    "target": "target of the first response, in its unit",
    "set": "fixed --set overrides for every run",
    "response_units": "units of responses whose name has no unit suffix, name = unit",
}
DESIGN_KEYS = {
    "type": "one of " + ", ".join(DESIGN_TYPES),
    "runs": "plackett_burman: number of runs (default: the smallest for the factors)",
    "centre_points": "replicated centre runs, each with its own packing seed",
    "centre_seeds": "packing seeds of the centre points (default seed, seed + 1, ...)",
    "n_steps": "path as written: steps after the base point",
    "max_steps": "computed path (tdem calibrate): most steps after the base point (default 12)",
    "alpha": "central_composite: axial distance, a number, 'rotatable' (default) or 'face'",
    "kind": "central_composite: circumscribed (default), inscribed or face_centred",
    "max_factors": "central_composite in tdem calibrate: most factors taken from the screening (default: all significant)",
    "max_rounds": "central_composite in tdem calibrate: designs in sequence, the next centred on a boundary optimum "
                  "that misses the targets (default 1)",
    "from_screening": "path (tdem calibrate): compute the path from the screening (default: true when no factor "
                      "gives a step)",
    "key_factor": "path from screening: the factor that moves key_step_coded per step (default: largest |t|)",
    "key_step_coded": "path from screening: coded step of the key factor (default 0.25)",
}
FACTOR_KEYS = {
    "code": "short name used in designs, models and reports (letters and digits, a letter first)",
    "name": "long name for reports",
    "key": "scene key the factor overrides (docs/scene-keys.md), e.g. bond.disk_radius",
    "unit": "unit of low, centre, high, step and base ('-' = dimensionless)",
    "low": "actual value at coded -1",
    "centre": "actual value at coded 0 (checked to be the midpoint of low and high)",
    "high": "actual value at coded +1",
    "step_coded": "with centre, instead of low and high: actual change per coded unit",
    "vary": "false: held at centre, not part of the design",
    "step": "path designs: actual change per path step",
    "base": "path designs: actual value of step 0 (default low)",
    "min": "physical lower limit (actual units): a computed path stops before crossing it",
    "max": "physical upper limit (actual units): a computed path stops before crossing it",
}
_FACTOR_ALIASES = {"center": "centre"}


def _check_keys(table: dict, declared: Dict[str, str], where: str, aliases=()) -> None:
    for k in table:
        if k not in declared and k not in aliases:
            raise DataError(f"{where}: unknown key {k!r}; allowed: {', '.join(declared)}")


def _study_table(doc: dict, path: Path, src: str) -> dict:
    """The [study] table's values, checked; the scene path resolved against the study file."""
    st = doc.get("study")
    if not isinstance(st, dict):
        raise DataError(f"{src}: missing [study] table (with scene, responses)")
    allowed_top = {"study", "design", "factor"}
    for k in doc:
        if k not in allowed_top:
            raise DataError(f"{src}: unknown top-level key {k!r}; allowed: [study], [design], [[factor]]")
    _check_keys(st, STUDY_KEYS, f"{src}: [study]")
    scene = st.get("scene")
    if not isinstance(scene, str) or not scene:
        raise DataError(f"{src}: [study] scene must be the path of a scene file (relative to the study file)")
    scene_path = Path(scene)
    if not scene_path.is_absolute():
        scene_path = (path.parent / scene_path).resolve()
    responses = st.get("responses", ["rupture_force_N"])
    if isinstance(responses, str):
        responses = [responses]
    if not responses or not all(isinstance(r, str) and _RESPONSE_RE.match(r) for r in responses):
        raise DataError(f"{src}: [study] responses must be a list of summary.json keys such as 'rupture_force_N'")
    seed = st.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise DataError(f"{src}: [study] seed must be an integer, got {seed!r}")
    target = _num(f"{src}: [study]", st, "target")
    fixed = st.get("set", [])
    if not isinstance(fixed, list) or not all(isinstance(s, str) and "=" in s for s in fixed):
        raise DataError(f"{src}: [study] set must be a list of 'key=value' strings")
    runits = st.get("response_units", {})
    if not isinstance(runits, dict):
        raise DataError(f"{src}: [study] response_units must be a table name = unit")
    return {"name": str(st.get("name", path.stem)), "scene_path": str(scene_path), "responses": tuple(responses),
            "seed": int(seed), "target": target, "fixed_overrides": tuple(fixed),
            "response_units": {str(k): str(v) for k, v in runits.items()}}


def _design_table(doc: dict, src: str) -> dict:
    design = doc.get("design")
    if not isinstance(design, dict) or "type" not in design:
        raise DataError(f"{src}: missing [design] table with type = one of {', '.join(DESIGN_TYPES)}")
    if design["type"] not in DESIGN_TYPES:
        raise DataError(f"{src}: [design] type {design['type']!r} is unknown; allowed: {', '.join(DESIGN_TYPES)}")
    _check_keys(design, DESIGN_KEYS, f"{src}: [design]")
    design = dict(design)
    for k in ("runs", "centre_points", "n_steps", "max_steps", "max_factors", "max_rounds"):
        if k in design and (isinstance(design[k], bool) or not isinstance(design[k], int) or design[k] < 0):
            raise DataError(f"{src}: [design] {k} must be a non-negative integer, got {design[k]!r}")
    if design["type"] == "path":
        if "from_screening" in design and not isinstance(design["from_screening"], bool):
            raise DataError(f"{src}: [design] from_screening must be true or false")
    if "centre_seeds" in design:
        cs = design["centre_seeds"]
        if not isinstance(cs, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in cs):
            raise DataError(f"{src}: [design] centre_seeds must be a list of integers")
    return design


def _factor_key(ft: dict, where: str) -> str:
    """The scene key a factor overrides: declared in the scene schema, taking a number, not per-run."""
    from tdem.scene.keys import numeric_key_problem

    key = ft.get("key")
    if not isinstance(key, str) or "." not in key:
        raise DataError(f"{where}: key must be the scene key it overrides, e.g. 'bond.disk_radius'")
    if key in RESERVED_KEYS:
        raise DataError(f"{where}: key {key!r} is set per run by the study (packing seed); it cannot be a factor")
    problem = numeric_key_problem(key)
    if problem:
        raise DataError(f"{where}: key {problem}")
    return key


def _coding(ft: dict, where: str, unit: str) -> Tuple[float, float]:
    """(centre, actual change per coded unit) from low and high, or from centre and step_coded."""
    low = _num(where, ft, "low")
    high = _num(where, ft, "high")
    centre = _num(where, ft, "centre", _num(where, ft, "center"))
    step_coded = _num(where, ft, "step_coded")
    if low is not None and high is not None:
        if not high > low:
            raise DataError(f"{where}: high ({high} {unit}) must be greater than low ({low} {unit})")
        mid = 0.5 * (low + high)
        if centre is not None and not math.isclose(centre, mid, rel_tol=1e-6, abs_tol=1e-9 * (high - low)):
            raise DataError(f"{where}: centre {centre} {unit} is not the midpoint {mid:g} {unit} of low and "
                            f"high; the linear coding needs a symmetric range")
        return mid, 0.5 * (high - low)
    if centre is not None and step_coded is not None:
        if not step_coded > 0:
            raise DataError(f"{where}: step_coded must be > 0 (actual change per coded unit)")
        return centre, step_coded
    raise DataError(f"{where}: give low and high (actual values at coded -1 and +1), "
                    f"or centre and step_coded")


def _factor(ft: dict, i: int, src: str) -> Factor:
    where = f"{src}: [[factor]] #{i + 1}"
    code = ft.get("code")
    if not isinstance(code, str) or not _CODE_RE.match(code):
        raise DataError(f"{where}: code must be letters/digits starting with a letter (e.g. 'A'), got {code!r}")
    where += f" (code {code!r})"
    key = _factor_key(ft, where)
    unit = ft.get("unit", "-")
    if not isinstance(unit, str):
        raise DataError(f"{where}: unit must be a string such as 'mm' or '-'")
    if _si_factor(unit) is None:
        raise DataError(f"{where}: unit {unit!r} is not understood; use e.g. '-', 'mm', 'Pa', 'N/m^3'")
    _check_keys(ft, FACTOR_KEYS, where, _FACTOR_ALIASES)
    centre, half = _coding(ft, where, unit)
    vary = ft.get("vary", True)
    if not isinstance(vary, bool):
        raise DataError(f"{where}: vary must be true or false")
    lo, hi = _num(where, ft, "min"), _num(where, ft, "max")
    if lo is not None and hi is not None and not hi > lo:
        raise DataError(f"{where}: max ({hi} {unit}) must be greater than min ({lo} {unit})")
    if not (-math.inf if lo is None else lo) <= centre <= (math.inf if hi is None else hi):
        raise DataError(f"{where}: the centre {centre:g} {unit} lies outside min/max; the limits are physical "
                        f"bounds and must contain the design's centre")
    return Factor(code=code, key=key, unit=unit, centre=centre, half_range=half, name=str(ft.get("name", "")),
                  vary=vary, step=_num(where, ft, "step"), base=_num(where, ft, "base"), minimum=lo, maximum=hi)


def _check_factors(factors: Sequence[Factor], design: dict, src: str) -> None:
    codes = [f.code for f in factors]
    for c in codes:
        if codes.count(c) > 1:
            raise DataError(f"{src}: factor code {c!r} is used twice; codes must be unique")
    keys = [f.key for f in factors]
    for k in keys:
        if keys.count(k) > 1:
            raise DataError(f"{src}: scene key {k!r} is overridden by two factors; each key belongs to one factor")
    if design["type"] == "path" and not design["from_screening"]:
        if not design.get("n_steps"):
            raise DataError(f"{src}: [design] a path as written needs n_steps (number of steps after the base "
                            f"point); or set from_screening = true to compute it")
        for f in factors:
            if f.vary and f.step is None:
                raise DataError(f"{src}: factor {f.code!r} varies along the path but has no step; give step "
                                f"(actual change per path step, in {f.unit}) or vary = false")


def study_from_doc(doc: dict, path: Path) -> Study:
    src = str(path)
    study = _study_table(doc, path, src)
    design = _design_table(doc, src)
    raw = doc.get("factor")
    if not isinstance(raw, list) or not raw:
        raise DataError(f"{src}: no [[factor]] tables; give at least one factor with code, key, unit, low, high")
    factors = tuple(_factor(ft, i, src) for i, ft in enumerate(raw))
    if design["type"] == "path" and "from_screening" not in design:
        # a path that writes no steps is computed from the screening by tdem calibrate
        design["from_screening"] = not any(f.step is not None for f in factors if f.vary)
    _check_factors(factors, design, src)
    result = Study(factors=factors, design=design, source=src, **study)
    if not (design["type"] == "path" and design.get("from_screening") and any(f.step is None for f in result.varied)):
        result.runs()   # surfaces design errors (too many factors, bad alpha) at load time
    return result
