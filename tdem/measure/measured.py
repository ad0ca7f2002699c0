"""Measured force-displacement data: test-machine exports and summary statistics.

:func:`read_measured` reads delimited text exports into :class:`Specimen`
curves (displacement in mm, force in N, time in s). What it understands:

* **Delimiters**: tab, semicolon, comma or runs of spaces, guessed from the
  data rows (tab first, then semicolon, then comma). With tab, semicolon or
  space delimiters, decimal commas (``12,5``) are accepted.
* **Header**: any number of lines before the first all-numeric row. The
  *column-name row* is the last header line that names a force/load or a
  distance column. Units are taken from the name (``Force (N)``,
  ``Load [gf]``, ``Load/kgf``, ``Force in kN``, ``force_N``) or, failing
  that, from a *units row* between the name row and the data (``N``,
  ``(mm)``, ``sec``).
* **Roles** by keyword: force (``force``, ``load``), distance
  (``distance``, ``displacement``, ``deformation``, ``deflection``,
  ``travel``, ``position``, ``extension``), time (``time``). Other columns
  (stress, strain, ...) are ignored.
* **Several specimens side by side** (Stable Micro Systems Exponent style):
  a new specimen starts wherever a role repeats, so columns
  ``Force, Distance, Time, Force, Distance, Time`` are two specimens. Their
  names come from the nearest header line above the column names that has
  at most one entry per specimen; shorter specimens end with empty cells.
* **Units**: force N, mN, kN, g, gf, kg, kgf, lbf (``g`` and ``kg`` are read
  as gram-force and kilogram-force, as texture analysers label them);
  distance mm, m, cm, um, in; time s, sec, ms, min.

Conventions applied to every curve, in this order (the *loading branch*
rule):

1. Orientation: if the displacement's largest excursion from the first row
   is negative (a crosshead *position* logged downwards) it is negated; if
   the force is mostly negative (compression logged negative) it is negated.
2. The loading branch ends at the **maximum travel** (the first row of the
   largest displacement): the hold and return stroke that instruments
   record after it are cut. Within the branch a displacement that runs
   backwards by more than ``max(0.005 mm, 1 % of its range)`` is an error.
3. It starts at **first contact** by the trigger rule of
   :func:`tdem.measure.curve.contact_zero`: after the last row before the
   peak force whose force lies below the trigger force (default 2 % of the
   specimen's peak force, or an absolute force), with displacement zero
   where the force crosses the trigger. The dwell before the stroke and
   the pre-contact travel are cut.

What was cut is kept per specimen (:class:`Specimen` ``cut``: rows, travel
and force at the trigger) and reported by ``tdem measured``.

``frame``: a run of the machine without a sample (force against machine
deflection), read by the same rule with its own trigger, so that its
pre-contact travel is never taken for deflection. Each specimen's
displacement at force F loses the machine's deflection at F (see
:func:`frame_deflection_mm`).

Summary statistics (mean +- sd instead of curves) come from a TOML/JSON file
(:func:`read_summary`) or strings like ``"62.92 +- 8.70 N"``
(:func:`parse_stat`).
"""
from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from tdem.errors import DataError
from tdem.measure.curve import (RUPTURE_DROP_FRACTION, TRIGGER_FRACTION, bin_curve, find_rupture,
                                first_contact, initial_stiffness)

G0 = 9.80665  # standard gravity, m/s^2: gram-force and kilogram-force

FORCE_UNITS_N = {
    "n": 1.0, "newton": 1.0, "newtons": 1.0, "mn": 1e-3, "kn": 1e3,
    "g": G0 * 1e-3, "gf": G0 * 1e-3, "grams": G0 * 1e-3, "gram": G0 * 1e-3,
    "kg": G0, "kgf": G0, "kp": G0, "lbf": 4.4482216152605, "lb": 4.4482216152605,
}
LENGTH_UNITS_MM = {
    "mm": 1.0, "m": 1e3, "cm": 10.0, "um": 1e-3, "µm": 1e-3, "μm": 1e-3,
    "micron": 1e-3, "microns": 1e-3, "in": 25.4, "inch": 25.4,
}
TIME_UNITS_S = {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
                "ms": 1e-3, "min": 60.0}
UNITS = {"force": FORCE_UNITS_N, "distance": LENGTH_UNITS_MM, "time": TIME_UNITS_S}
UNIT_OF_ROLE = {"force": "N", "distance": "mm", "time": "s"}

ROLE_WORDS = {
    "force": ("force", "load"),
    "distance": ("distance", "displacement", "deformation", "deflection", "travel",
                 "position", "extension", "elongation"),
    "time": ("time",),
}
# Key/value header lines that name a single specimen, most specific first.
_NAME_KEYS = ("sample", "sample name", "sample id", "specimen", "specimen name", "name",
              "test name", "batch")

_UNIT_PATTERNS = (
    re.compile(r"^(?P<name>.*?)\s*\((?P<unit>[^()]*)\)\s*$"),
    re.compile(r"^(?P<name>.*?)\s*\[(?P<unit>[^\[\]]*)\]\s*$"),
    re.compile(r"^(?P<name>.*?\S)\s*/\s*(?P<unit>[^/\s]+)$"),
    re.compile(r"^(?P<name>.*?\S)\s+in\s+(?P<unit>\S+)$", re.IGNORECASE),
    # snake_case with a unit suffix: force_N, loading_force_N, second_moment_mm4
    re.compile(r"^(?P<name>[A-Za-z][A-Za-z0-9_ ]*?)_(?P<unit>[A-Za-zµμ][A-Za-z0-9µμ^]*)$"),
)


@dataclass(frozen=True)
class Specimen:
    """One measured curve, SI-adjacent units named in the fields."""

    name: str
    source_file: str
    displacement_mm: np.ndarray
    force_N: np.ndarray
    time_s: Optional[np.ndarray] = None
    first_line: int = 0            # file line of the first row kept (1-based)
    frame_corrected: bool = False
    cut: Optional[dict] = None     # what the loading-branch rule removed (see _loading_branch)
    geometry: Optional[dict] = None   # measured geometry given by the user: diameter_mm, axes_mm


@dataclass(frozen=True)
class Stat:
    """Mean, standard deviation and extremes of one measured quantity."""

    mean: float
    sd: Optional[float] = None
    n: Optional[int] = None
    min: Optional[float] = None
    max: Optional[float] = None


# Canonical summary quantities and the kind of unit each carries.
SUMMARY_QUANTITIES = {
    "peak_force_N": "force",
    "rupture_force_N": "force",
    "rupture_displacement_mm": "distance",
    "initial_stiffness_N_per_mm": "stiffness",
}
_SUMMARY_ALIASES = {
    "peak_force": "peak_force_N",
    "rupture_force": "rupture_force_N",
    "rupture_displacement": "rupture_displacement_mm",
    "rupture_deformation": "rupture_displacement_mm",
    "deformation_at_rupture": "rupture_displacement_mm",
    "displacement_at_rupture": "rupture_displacement_mm",
    "initial_stiffness": "initial_stiffness_N_per_mm",
    "stiffness": "initial_stiffness_N_per_mm",
}


# --------------------------------------------------------------------------- units

def split_name_unit(cell: str) -> Tuple[str, Optional[str]]:
    """``"Force (N)" -> ("Force", "N")``; the unit is None when there is none."""
    cell = cell.strip()
    for pat in _UNIT_PATTERNS:
        m = pat.match(cell)
        if m and m.group("unit").strip():
            return m.group("name").strip(), m.group("unit").strip()
    return cell, None


def role_of(name: str) -> Optional[str]:
    low = name.lower()
    for role, words in ROLE_WORDS.items():
        if any(w in low for w in words):
            return role
    return None


def unit_factor(unit: str, role: str, where: str) -> float:
    """Factor from ``unit`` to tdem's unit for ``role`` (N, mm, s)."""
    key = unit.strip().strip("()[]").strip().lower().replace(" ", "")
    table = UNITS[role]
    if key not in table:
        allowed = ", ".join(sorted({k for k in table if k.isascii()}))
        raise DataError(f"{where}: unknown {role} unit '{unit}' (allowed: {allowed})")
    return table[key]


def _is_unit_cell(cell: str) -> bool:
    key = cell.strip().strip("()[]").strip().lower()
    return any(key in t for t in UNITS.values())


# --------------------------------------------------------------------------- text

def _read_lines(path: Path) -> List[str]:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("cp1252", errors="replace")
    return text.splitlines()


_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_NUM_DECIMAL_COMMA = re.compile(r"^[+-]?(\d+,?\d*|,\d+)([eE][+-]?\d+)?$")


def _guess_delimiter(lines: Sequence[str]) -> Optional[str]:
    body = [ln for ln in lines if ln.strip()][-50:]
    for delim in ("\t", ";", ","):
        if sum(delim in ln for ln in body) >= 0.8 * len(body):
            return delim
    return None


def _split(lines: Sequence[str], delim: Optional[str]) -> List[List[str]]:
    if delim is None:
        return [ln.split() for ln in lines]
    return [[c.strip() for c in row] for row in csv.reader(lines, delimiter=delim)]


class _Table:
    """A file split into cells, with the numeric data block located."""

    def __init__(self, path: Path):
        self.path = path
        lines = _read_lines(path)
        if not any(ln.strip() for ln in lines):
            raise DataError(f"{path}: file is empty (expected a header row naming the "
                            f"columns and at least two data rows)")
        self.delim = _guess_delimiter(lines)
        self.rows = _split(lines, self.delim)
        self.decimal_comma = False
        if self.delim != ",":
            self.decimal_comma = any(
                "," in c and _NUM_DECIMAL_COMMA.match(c)
                for row in self.rows[-50:] for c in row
            )
        self.data_start = next((i for i, row in enumerate(self.rows) if self._numeric_row(row)), None)
        if self.data_start is None:
            raise DataError(f"{path}: no numeric data rows (expected rows of numbers below "
                            f"a header naming the columns)")

    def number(self, cell: str) -> Optional[float]:
        c = cell.strip().strip('"')
        if self.decimal_comma:
            if not _NUM_DECIMAL_COMMA.match(c):
                return None
            c = c.replace(",", ".")
        elif not _NUM.match(c):
            return None
        return float(c)

    def _numeric_row(self, row: Sequence[str]) -> bool:
        cells = [c for c in row if c.strip()]
        return len(cells) >= 2 and all(self.number(c) is not None for c in cells)


@dataclass
class _Column:
    index: int
    role: str
    label: str
    factor: float


def _find_columns(tab: _Table) -> Tuple[int, List[_Column]]:
    header = tab.rows[: tab.data_start]
    name_row = None
    for i in range(len(header) - 1, -1, -1):
        if any(role_of(split_name_unit(c)[0]) in ("force", "distance") for c in header[i] if c):
            name_row = i
            break
    if name_row is None:
        raise DataError(
            f"{tab.path}: no force column: no header line above the data (line "
            f"{tab.data_start + 1}) names a force/load or distance column; name them, "
            f"e.g. 'Distance (mm),Force (N)'")
    units_row = None
    for i in range(name_row + 1, tab.data_start):
        cells = [c for c in header[i] if c.strip()]
        if cells and all(_is_unit_cell(c) for c in cells):
            units_row = header[i]
    cols = []
    problems: Dict[str, DataError] = {}
    for j, cell in enumerate(header[name_row]):
        if not cell.strip():
            continue
        name, unit = split_name_unit(cell)
        role = role_of(name)
        if role is None:
            continue
        if unit is None and units_row is not None and j < len(units_row) and units_row[j].strip():
            unit = units_row[j]
        where = f"{tab.path}, line {name_row + 1}, column '{cell}'"
        try:
            if unit is None:
                raise DataError(f"{where}: no unit; write it in the name, e.g. "
                                f"'{name} ({UNIT_OF_ROLE[role]})', or in a units row below the names")
            cols.append(_Column(j, role, cell, unit_factor(unit, role, where)))
        except DataError as err:
            problems.setdefault(role, err)
    # A column we cannot use (e.g. 'Deformation (%)' beside 'Distance (mm)', or a time
    # column without a unit) is skipped when the role is optional or covered otherwise.
    for role, err in problems.items():
        if role != "time" and not any(c.role == role for c in cols):
            raise err
    return name_row, cols


def _group(cols: List[_Column]) -> List[List[_Column]]:
    groups: List[List[_Column]] = []
    for c in cols:
        if not groups or any(g.role == c.role for g in groups[-1]):
            groups.append([])
        groups[-1].append(c)
    return groups


def _specimen_names(tab: _Table, name_row: int, groups: List[List[_Column]]) -> List[Optional[str]]:
    starts = [g[0].index for g in groups]
    if len(groups) == 1:
        found = {}
        for row in tab.rows[:name_row]:
            cells = [c for c in row if c.strip()]
            if len(cells) == 1 and re.match(r"^[^:=]+[:=].+$", cells[0]):  # 'Sample: stalk-A'
                cells = [part.strip() for part in re.split(r"[:=]", cells[0], maxsplit=1)]
            if len(cells) >= 2:
                found.setdefault(cells[0].strip().rstrip(":=").strip().lower(), cells[1].strip())
        return [next((found[k] for k in _NAME_KEYS if k in found), None)]
    # Side by side: the names row is the nearest header line above the column names (or
    # between them and the data, not the units row) that gives each specimen at most one
    # distinct name. Exponent writes a name over the first column of its group, or over every
    # column of it, and may lead the line with a label ('Test ID:'), which is skipped.
    ends = starts[1:] + [10 ** 9]
    candidates = list(range(name_row - 1, -1, -1)) + list(range(name_row + 1, tab.data_start))
    for i in candidates:
        row = tab.rows[i]
        cells = [(j, c.strip().strip('"').strip()) for j, c in enumerate(row) if c.strip().strip('"').strip()]
        if not cells or all(_is_unit_cell(c) for _, c in cells):
            continue
        if re.search(r"[:=]$", cells[0][1]):
            cells = cells[1:]
        found: Dict[int, set] = {}
        for j, cell in cells:
            k = max((n for n, st in enumerate(starts) if st <= j), default=0)
            if j >= ends[k]:
                continue
            found.setdefault(k, set()).add(cell)
        if len(found) >= 2 and all(len(v) == 1 for v in found.values()):
            return [next(iter(found[k])) if k in found else None for k in range(len(groups))]
    return [None] * len(groups)


def _loading_branch(path, name, d, f, lines, trigger_N: Optional[float],
                    trigger_fraction: float):
    """Orient, cut at the maximum travel and at first contact (module docstring).

    Returns (row slice kept, displacement from contact in mm, force in N, cut record).
    """
    k = int(np.argmax(np.abs(d - d[0])))
    if d[k] < d[0]:
        d = -d
    if abs(f.min()) > abs(f.max()):
        f = -f
    span = float(d.max() - d.min())
    if span == 0.0:
        raise DataError(f"{path}: specimen '{name}': displacement never changes "
                        f"(lines {lines[0]}-{lines[-1]}); is the distance column right?")
    end = int(np.argmax(d))            # first row at the maximum travel
    db, fb = d[: end + 1], f[: end + 1]
    back = np.maximum.accumulate(db) - db
    tol = max(0.005, 0.01 * span)
    bad = np.nonzero(back > tol)[0]
    if bad.size:
        j = int(bad[0])
        raise DataError(
            f"{path}, line {lines[j]}: specimen '{name}': displacement runs backwards before the "
            f"maximum travel ({db[j] - d[0]:.4g} mm after {np.maximum.accumulate(db)[j] - d[0]:.4g} mm, "
            f"more than the {tol:.3g} mm noise allowance); the loading branch must advance "
            f"(a return stroke after the maximum travel is cut by itself)")
    peak = float(bin_curve(db, fb)[1].max())   # binned: the raw maximum is biased up by noise
    if not peak > 0:
        raise DataError(f"{path}: specimen '{name}': no compressive force on the loading branch "
                        f"(largest {peak:.4g} N, lines {lines[0]}-{lines[end]}); is the force column right?")
    f_t = float(trigger_N) if trigger_N is not None else trigger_fraction * peak
    if not f_t < peak:
        raise DataError(f"{path}: specimen '{name}': the trigger force {f_t:.4g} N is not below the "
                        f"peak force {peak:.4g} N; give a smaller trigger (--trigger)")
    start, zero = first_contact(db, fb, f_t)
    if end + 1 - start < 2:
        raise DataError(f"{path}, line {lines[min(start, end)]}: specimen '{name}': fewer than two rows "
                        f"from first contact (trigger {f_t:.4g} N) to the maximum travel; a curve needs "
                        f"at least two (give a smaller --trigger, or check the distance column)")
    cut = {
        "trigger_force_N": f_t,
        "rows_in_file": int(d.size),
        "rows_kept": int(end + 1 - start),
        "rows_before_contact": int(start),
        "pre_contact_travel_mm": float(zero - d[0]),
        "rows_after_max_travel": int(d.size - end - 1),
        "max_travel_mm": float(d[end] - zero),
        "return_stroke_mm": float(d[end] - d[-1]),
        "contact_line": int(lines[start]),
        "max_travel_line": int(lines[end]),
    }
    return slice(start, end + 1), db[start:] - zero, fb[start:], cut


def _read_file(path: Path, trigger_N: Optional[float] = None,
               trigger_fraction: float = TRIGGER_FRACTION) -> List[Specimen]:
    tab = _Table(path)
    name_row, cols = _find_columns(tab)
    if not any(c.role == "force" for c in cols):
        raise DataError(f"{path}, line {name_row + 1}: no force column (a column named "
                        f"'Force' or 'Load' with a unit, e.g. 'Force (N)')")
    groups = _group(cols)
    names = _specimen_names(tab, name_row, groups)

    # Parse the data block once: every non-empty row must be numbers only.
    data: List[Tuple[int, List[Optional[float]]]] = []
    for i in range(tab.data_start, len(tab.rows)):
        row = tab.rows[i]
        if not any(c.strip() for c in row):
            continue
        values = []
        for j, cell in enumerate(row):
            if not cell.strip():
                values.append(None)
                continue
            v = tab.number(cell)
            if v is None:
                label = next((c.label for c in cols if c.index == j), f"column {j + 1}")
                raise DataError(f"{path}, line {i + 1}: non-numeric value '{cell}' in "
                                f"'{label}' (data rows must hold numbers only)")
            values.append(v)
        data.append((i + 1, values))

    out = []
    for k, group in enumerate(groups):
        roles = {c.role: c for c in group}
        gname = names[k] or (path.stem if len(groups) == 1 else f"{path.stem}#{k + 1}")
        if "force" not in roles:
            raise DataError(f"{path}, line {name_row + 1}: no force column for specimen "
                            f"'{gname}' (columns: {', '.join(c.label for c in group)})")
        if "distance" not in roles:
            raise DataError(f"{path}, line {name_row + 1}: no distance column for specimen "
                            f"'{gname}' (columns: {', '.join(c.label for c in group)})")
        rows, lines, ended = [], [], None
        for line, values in data:
            cells = [values[c.index] if c.index < len(values) else None for c in group]
            if all(v is None for v in cells):
                ended = ended or line
                continue
            missing = [c.label for c, v in zip(group, cells) if v is None]
            if missing or ended:
                raise DataError(f"{path}, line {line}: specimen '{gname}': missing value in "
                                f"'{(missing or [group[0].label])[0]}' (a specimen may only "
                                f"end with empty cells, not have gaps)")
            rows.append(cells)
            lines.append(line)
        if len(rows) < 2:
            raise DataError(f"{path}: specimen '{gname}' has {len(rows)} data row"
                            f"{'' if len(rows) == 1 else 's'}; a curve needs at least two")
        arr = np.array(rows, dtype=float)
        col = {c.role: arr[:, n] * c.factor for n, c in enumerate(group)}
        keep, d, f, cut = _loading_branch(path, gname, col["distance"], col["force"], lines,
                                          trigger_N, trigger_fraction)
        t = col.get("time")
        if t is not None:
            t = t[keep] - t[keep][0]
        out.append(Specimen(name=gname, source_file=str(path), displacement_mm=d, force_N=f,
                            time_s=t, first_line=lines[keep.start], cut=cut))
    return out


# --------------------------------------------------------------------------- frame

@dataclass(frozen=True)
class Frame:
    """Machine deflection against force, from a run without a sample."""

    source_file: str
    force_N: np.ndarray          # strictly increasing, starts at 0
    deflection_mm: np.ndarray
    tail_compliance_mm_per_N: float   # slope used above the largest measured force


def read_frame(path, trigger_N: Optional[float] = None,
               trigger_fraction: float = TRIGGER_FRACTION) -> Frame:
    """Read a frame-stiffness run (same formats and loading-branch rule as :func:`read_measured`).

    The branch runs from the frame run's *own* first contact (its trigger)
    to its maximum travel, so the platen's travel before it touches the
    anvil is never counted as deflection. Below the trigger force the
    deflection is linear from zero with the compliance just above it. The branch up to the largest force is
    reduced to rows where the force sets a new maximum, so that deflection
    is a function of force. Above the largest measured force the deflection
    is extrapolated with the compliance of the upper half of the run.
    """
    path = Path(path)
    specs = _read_file(path, trigger_N, trigger_fraction)
    if len(specs) != 1:
        raise DataError(f"{path}: a frame file must hold one curve, found {len(specs)}")
    d, f = specs[0].displacement_mm, specs[0].force_N
    top = int(np.argmax(f))
    d, f = d[: top + 1], f[: top + 1]
    keep = np.concatenate([[True], f[1:] > np.maximum.accumulate(f)[:-1]])
    d, f = d[keep], f[keep]
    if f.size < 2 or f[-1] <= 0:
        raise DataError(f"{path}: frame run has no rising force (largest {f.max():.4g} N)")
    # Below the trigger the frame's deflection is not measured: take it as linear from zero
    # force with the compliance just above the trigger (rows within the first 10 % of the
    # force range above it, or the first two rows), so that the specimen loses its share.
    f_t = specs[0].cut["trigger_force_N"]
    low = f <= f_t + 0.1 * (f[-1] - f_t)
    if np.count_nonzero(low) < 2:
        low = np.arange(f.size) < 2
    c0 = max(float(np.polyfit(f[low], d[low], 1)[0]), 0.0) if np.ptp(f[low]) > 0 else 0.0
    d = np.concatenate([[0.0], c0 * f_t + d])
    f = np.concatenate([[0.0], f])
    keep = np.concatenate([[True], np.diff(f) > 0])
    d, f = d[keep], f[keep]
    upper = f >= 0.5 * f[-1]
    if np.count_nonzero(upper) >= 2:
        tail = float(np.polyfit(f[upper], d[upper], 1)[0])
    else:
        tail = float((d[-1] - d[0]) / (f[-1] - f[0]))
    return Frame(str(path), f, d, max(tail, 0.0))


def frame_deflection_mm(frame: Frame, force_N) -> np.ndarray:
    """Machine deflection at each force (0 at and below zero force)."""
    force = np.clip(np.asarray(force_N, dtype=float), 0.0, None)
    out = np.interp(force, frame.force_N, frame.deflection_mm)
    over = force > frame.force_N[-1]
    out[over] = frame.deflection_mm[-1] + frame.tail_compliance_mm_per_N * (force[over] - frame.force_N[-1])
    return out


def subtract_frame(spec: Specimen, frame: Frame) -> Specimen:
    """The specimen's displacement less the machine's deflection, zero kept at first contact.

    The specimen's zero is where its force crossed the trigger; the machine
    had deflected by its deflection at that force already, so only the
    deflection beyond it is subtracted.
    """
    f_t = spec.cut["trigger_force_N"] if spec.cut else 0.0
    d = spec.displacement_mm - (frame_deflection_mm(frame, spec.force_N) - frame_deflection_mm(frame, [f_t])[0])
    return replace(spec, displacement_mm=d, frame_corrected=True)


# --------------------------------------------------------------------------- public

def read_measured(paths: Iterable, frame=None, trigger_N: Optional[float] = None,
                  trigger_fraction: float = TRIGGER_FRACTION) -> List[Specimen]:
    """Read measured curves from ``paths``; ``frame`` is a frame-stiffness file or :class:`Frame`.

    Every curve is cut to its loading branch (module docstring) with the
    trigger force ``trigger_N`` (N) or, when None, ``trigger_fraction`` x
    its own peak force. The frame run uses its own trigger by the same rule.
    """
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if not paths:
        raise DataError("no measured files given")
    fr = None
    if frame is not None:
        fr = frame if isinstance(frame, Frame) else read_frame(frame, trigger_fraction=trigger_fraction)
    out: List[Specimen] = []
    for p in paths:
        for s in _read_file(p, trigger_N, trigger_fraction):
            out.append(subtract_frame(s, fr) if fr is not None else s)
    return out


def analyse(spec: Specimen, drop_fraction: float = RUPTURE_DROP_FRACTION) -> dict:
    """Per-specimen figures for ``measured_summary.json``.

    Rupture and initial stiffness are found on the binned curve
    (:func:`tdem.measure.curve.bin_curve`), so that noise on densely
    sampled records moves neither.
    """
    d, f = bin_curve(spec.displacement_mm, spec.force_N)
    r = find_rupture(d, f, drop_fraction=drop_fraction)
    k = initial_stiffness(d, f, up_to=r.force_N if r is not None else "peak", drop_fraction=drop_fraction)
    return {
        "name": spec.name,
        "source_file": spec.source_file,
        "n_points": int(spec.force_N.size),
        "peak_force_N": float(f.max()),
        "rupture_force_N": None if r is None else r.force_N,
        "rupture_displacement_mm": None if r is None else r.displacement_mm,
        "initial_stiffness_N_per_mm": float(k) if np.isfinite(k) else None,
        "frame_corrected": spec.frame_corrected,
        "cut": spec.cut,
        "geometry": spec.geometry,
    }


def overall(rows: Sequence[dict]) -> Dict[str, Optional[dict]]:
    """Mean, sample sd (ddof 1), min, max and n of each quantity over specimens with a value."""
    out: Dict[str, Optional[dict]] = {}
    for q in SUMMARY_QUANTITIES:
        vals = np.array([r[q] for r in rows if r.get(q) is not None], dtype=float)
        if vals.size == 0:
            out[q] = None
            continue
        out[q] = {
            "mean": float(vals.mean()),
            "sd": float(vals.std(ddof=1)) if vals.size > 1 else None,
            "min": float(vals.min()),
            "max": float(vals.max()),
            "n": int(vals.size),
        }
    return out


# --------------------------------------------------------------------------- summary stats

_STAT = re.compile(
    r"^\s*(?P<mean>[+-]?[\d.]+(?:[eE][+-]?\d+)?)\s*"
    r"(?:(?:\+-|\+/-|±)\s*(?P<sd>[\d.]+(?:[eE][+-]?\d+)?))?\s*(?P<unit>[^\d\s].*?)?\s*$")


def _factor_for(kind: str, unit: Optional[str], where: str) -> float:
    if kind == "stiffness":
        if unit is None:
            raise DataError(f"{where}: stiffness needs a unit (N/mm or N/m)")
        u = unit.replace(" ", "").lower()
        table = {"n/mm": 1.0, "n/m": 1e-3, "kn/m": 1.0, "kn/mm": 1e3}
        if u not in table:
            raise DataError(f"{where}: unknown stiffness unit '{unit}' (allowed: N/mm, N/m, kN/m, kN/mm)")
        return table[u]
    if unit is None:
        raise DataError(f"{where}: no unit; write e.g. '62.92 +- 8.70 {UNIT_OF_ROLE[kind]}'")
    return unit_factor(unit, kind, where)


def parse_stat(text: str, kind: str, where: str = "value") -> Stat:
    """``"62.92 +- 8.70 N"`` (or ``±``, ``+/-``; sd optional) into a :class:`Stat` in tdem units."""
    m = _STAT.match(str(text))
    if not m:
        raise DataError(f"{where}: cannot read '{text}'; write 'MEAN +- SD UNIT', e.g. "
                        f"'62.92 +- 8.70 N'")
    try:
        mean = float(m.group("mean"))
        sd = float(m.group("sd")) if m.group("sd") else None
    except ValueError:
        raise DataError(f"{where}: cannot read the numbers in '{text}'") from None
    fac = _factor_for(kind, m.group("unit"), where)
    return Stat(mean=mean * fac, sd=None if sd is None else sd * fac)


def _stat_from_value(value, kind: str, unit_hint: Optional[str], where: str) -> Stat:
    if isinstance(value, str):
        if unit_hint is not None and not re.search(r"[A-Za-zµμ]", value.split("+-")[-1]):
            value = f"{value} {unit_hint}"
        return parse_stat(value, kind, where)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        fac = _factor_for(kind, unit_hint, where)
        return Stat(mean=float(value) * fac)
    if isinstance(value, dict):
        unit = value.get("unit", unit_hint)
        if "mean" not in value:
            raise DataError(f"{where}: needs a 'mean' (keys allowed: mean, sd, min, max, n, unit)")
        fac = _factor_for(kind, unit, where)

        def num(key):
            v = value.get(key)
            if v is None:
                return None
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise DataError(f"{where}.{key}: must be a number, got {v!r}")
            return float(v) * fac

        n = value.get("n")
        return Stat(mean=num("mean"), sd=num("sd"), min=num("min"), max=num("max"),
                    n=None if n is None else int(n))
    raise DataError(f"{where}: must be 'MEAN +- SD UNIT', a number or a table, got {value!r}")


@dataclass(frozen=True)
class MeasuredSummary:
    """Summary statistics of measured specimens, keyed like measured_summary.json."""

    source: str
    n: Optional[int]
    quantities: Dict[str, Stat] = field(default_factory=dict)

    def overall(self) -> Dict[str, Optional[dict]]:
        out: Dict[str, Optional[dict]] = {}
        for q in SUMMARY_QUANTITIES:
            s = self.quantities.get(q)
            out[q] = None if s is None else {"mean": s.mean, "sd": s.sd, "min": s.min,
                                             "max": s.max, "n": s.n if s.n is not None else self.n}
        return out


def _canonical(key: str) -> Tuple[Optional[str], Optional[str]]:
    """Map a summary key to (canonical quantity, unit hint from a suffix)."""
    if key in SUMMARY_QUANTITIES:
        return key, {"force": "N", "distance": "mm", "stiffness": "N/mm"}[SUMMARY_QUANTITIES[key]]
    if key in _SUMMARY_ALIASES:
        return _SUMMARY_ALIASES[key], None
    base, _, suffix = key.rpartition("_")
    if base in _SUMMARY_ALIASES:
        return _SUMMARY_ALIASES[base], suffix
    return None, None


def summary_from_mapping(doc: dict, source: str) -> MeasuredSummary:
    """Build a summary from a parsed TOML/JSON document.

    Keys: ``rupture_force``, ``rupture_displacement`` (alias
    ``deformation_at_rupture``), ``peak_force``, ``initial_stiffness``, each
    optionally with a unit suffix (``rupture_force_N``), valued as
    ``"62.92 +- 8.70 N"``, a number (with a suffix unit) or a table
    ``{mean, sd, min, max, n, unit}``; plus ``n``. They may sit at the top
    level or in a ``[diametral_compression]`` table (the layout of
    doe/paper/physical_tests.json).
    """
    if isinstance(doc.get("diametral_compression"), dict):
        doc = {**doc["diametral_compression"], **{k: v for k, v in doc.items() if k == "n"}}
    n = doc.get("n")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise DataError(f"{source}: 'n' must be a positive whole number, got {n!r}")
    qs: Dict[str, Stat] = {}
    for key, value in doc.items():
        q, hint = _canonical(key)
        if q is None:
            continue
        qs[q] = _stat_from_value(value, SUMMARY_QUANTITIES[q], hint, f"{source}, key '{key}'")
    if not qs:
        allowed = ", ".join(list(_SUMMARY_ALIASES)[:5])
        raise DataError(f"{source}: no summary quantity found (keys allowed: {allowed}, n)")
    return MeasuredSummary(source=source, n=n, quantities=qs)


def read_summary(path) -> MeasuredSummary:
    """Summary statistics from a ``.toml`` or ``.json`` file (see :func:`summary_from_mapping`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    if path.suffix.lower() == ".toml":
        import tomllib
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise DataError(f"{path}: not valid TOML ({err})") from None
    else:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise DataError(f"{path}, line {err.lineno}: not valid JSON ({err.msg})") from None
    if not isinstance(doc, dict):
        raise DataError(f"{path}: expected a table of quantities at the top level")
    return summary_from_mapping(doc, str(path))


def summary_from_options(rupture_force: Optional[str] = None,
                         rupture_displacement: Optional[str] = None,
                         peak_force: Optional[str] = None,
                         initial_stiffness: Optional[str] = None,
                         n: Optional[int] = None) -> MeasuredSummary:
    """Summary from command-line strings such as ``"62.92 +- 8.70 N"``."""
    given = {"rupture_force_N": (rupture_force, "--rupture-force"),
             "rupture_displacement_mm": (rupture_displacement, "--rupture-displacement"),
             "peak_force_N": (peak_force, "--peak-force"),
             "initial_stiffness_N_per_mm": (initial_stiffness, "--initial-stiffness")}
    qs = {q: parse_stat(text, SUMMARY_QUANTITIES[q], opt)
          for q, (text, opt) in given.items() if text is not None}
    if not qs:
        raise DataError("no summary given: pass --rupture-force 'MEAN +- SD N' and/or "
                        "--rupture-displacement 'MEAN +- SD mm'")
    if n is not None and n < 1:
        raise DataError(f"--n must be a positive whole number, got {n}")
    return MeasuredSummary(source="command line", n=n, quantities=qs)


# --------------------------------------------------------------------------- geometry

def read_geometry(path) -> Dict[str, dict]:
    """Measured specimen geometry from a CSV/TSV: a ``specimen`` column and a ``diameter``
    column with its unit in the name (``diameter (mm)``); optional ``axis_a`` and ``axis_b``
    columns (the axes of an elliptical section, loaded axis first): with them tdem loop scales
    by the equal-area diameter sqrt(a b) and gives the model each specimen's aspect a / b.
    Returns {name: {"diameter_mm": ..., "axes_mm": [...]}}."""
    path = Path(path)
    lines = [ln for ln in _read_lines(path) if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) < 2:
        raise DataError(f"{path}: expected a header (specimen, diameter (mm)) and one row per specimen")
    rows = _split(lines, _guess_delimiter(lines))
    head = [split_name_unit(c) for c in rows[0]]
    low = [n.lower() for n, _ in head]
    try:
        i_name = next(i for i, n in enumerate(low) if n in ("specimen", "sample", "name", "test id"))
        i_d = next(i for i, n in enumerate(low) if n.startswith("diameter"))
    except StopIteration:
        raise DataError(f"{path}, line 1: needs a 'specimen' column and a 'diameter (mm)' column") from None
    axes = [i for i, n in enumerate(low) if n.replace(" ", "_") in ("axis_a", "axis_b")]
    out: Dict[str, dict] = {}
    for k, row in enumerate(rows[1:], start=2):
        def length(i):
            unit = head[i][1]
            if unit is None:
                raise DataError(f"{path}, line 1: column '{rows[0][i]}' has no unit; write e.g. "
                                f"'{head[i][0]} (mm)'")
            fac = unit_factor(unit, "distance", f"{path}, line 1, column '{rows[0][i]}'")
            try:
                v = float(row[i].replace(",", ".")) * fac
            except (ValueError, IndexError):
                raise DataError(f"{path}, line {k}: '{rows[0][i]}' is not a number") from None
            if not v > 0:
                raise DataError(f"{path}, line {k}: '{rows[0][i]}' must be positive, got {v:g} mm")
            return v
        entry = {"diameter_mm": length(i_d)}
        if len(axes) == 2:
            entry["axes_mm"] = [length(axes[0]), length(axes[1])]
        out[row[i_name].strip()] = entry
    return out


def apply_geometry(specimens: Sequence[Specimen], geometry: Dict[str, dict]) -> List[Specimen]:
    """Attach measured geometry to each specimen by name; every specimen must be listed."""
    missing = [s.name for s in specimens if s.name not in geometry]
    if missing:
        raise DataError(f"no measured geometry for specimen(s) {', '.join(missing)} (listed: "
                        f"{', '.join(sorted(geometry)) or 'none'}); add a row for each")
    return [replace(s, geometry=geometry[s.name]) for s in specimens]
