"""Files a particles body names: its sphere CSV (with an optional units row) and its bond list."""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from tdem.errors import SceneError
from tdem.scene.convert import Context, is_int, suggest
from tdem.units import to_si


PARTICLE_COLUMNS = {
    "x": "m", "y": "m", "z": "m", "radius": "m",
    "vx": "m/s", "vy": "m/s", "vz": "m/s",
    "wx": "rad/s", "wy": "rad/s", "wz": "rad/s",
    "material": None,
}


@dataclass
class _Rows:
    header: List[str]
    rows: List[List[str]]
    lines: List[int]           # line number of each row in the file
    units: Optional[List[str]] = None


def read_csv(path: Path, dotted: str, ctx: Context) -> _Rows:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise ctx.fail(dotted, f"cannot read '{path}' ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise ctx.fail(dotted, f"'{path}' is not a UTF-8 text file") from None
    rows, lines = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        rows.append([cell.strip() for cell in next(csv.reader([line]))])
        lines.append(number)
    if not rows:
        raise ctx.fail(dotted, f"'{path}' is empty; expected a header row")
    return _Rows([h.lower() for h in rows[0]], rows[1:], lines[1:])


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def file_where(ctx: Context, dotted: str, path: Path, line: int) -> str:
    return f"{ctx.at(dotted)}, {path.name} line {line}"


def read_particle_file(path: Path, dotted: str, ctx: Context) -> Dict[str, object]:
    table = read_csv(path, dotted, ctx)
    header = table.header
    for name in header:
        if name not in PARTICLE_COLUMNS:
            close = suggest(name, PARTICLE_COLUMNS)
            hint = f"did you mean '{close}'?" if close else "allowed: " + ", ".join(PARTICLE_COLUMNS)
            raise ctx.fail(dotted, f"unknown column '{name}' in {path.name}; {hint}")
    if len(set(header)) != len(header):
        raise ctx.fail(dotted, f"{path.name} repeats a column name in its header {header}")
    for needed in ("x", "y", "z", "radius"):
        if needed not in header:
            raise ctx.fail(dotted, f"{path.name} has no '{needed}' column; the header needs x,y,z,radius")
    for group in (("vx", "vy", "vz"), ("wx", "wy", "wz")):
        present = [c for c in group if c in header]
        if present and len(present) != 3:
            raise ctx.fail(dotted, f"{path.name} has {present} but not all of {list(group)}")
    numeric = [c for c in header if PARTICLE_COLUMNS[c] is not None]
    scale = {c: 1.0 for c in numeric}
    rows, lines = table.rows, table.lines
    # an optional second header row gives each column's unit (empty: SI)
    if rows and not _is_number(rows[0][header.index("x")] if len(rows[0]) == len(header) else "0"):
        units_row, unit_line = rows[0], lines[0]
        if len(units_row) != len(header):
            raise SceneError(f"{file_where(ctx, dotted, path, unit_line)}: the units row has "
                             f"{len(units_row)} cells, the header {len(header)}")
        for column, unit in zip(header, units_row):
            if column in scale and unit and unit != "-":
                scale[column] = to_si(f"1 {unit}", PARTICLE_COLUMNS[column],
                                      f"{file_where(ctx, dotted, path, unit_line)}, unit of '{column}'")
        rows, lines = rows[1:], lines[1:]
    if not rows:
        raise ctx.fail(dotted, f"{path.name} has no particle rows")
    values = {c: np.empty(len(rows)) for c in numeric}
    materials = [] if "material" in header else None
    for k, (row, line) in enumerate(zip(rows, lines)):
        if len(row) != len(header):
            raise SceneError(f"{file_where(ctx, dotted, path, line)}: {len(row)} cells, "
                             f"the header has {len(header)} ({','.join(header)})")
        for column, cell in zip(header, row):
            if column == "material":
                materials.append(cell)
                continue
            try:
                number = float(cell)
            except ValueError:
                raise SceneError(f"{file_where(ctx, dotted, path, line)}: {column} {cell!r} "
                                 f"is not a number") from None
            if not math.isfinite(number):
                raise SceneError(f"{file_where(ctx, dotted, path, line)}: {column} {cell!r} is not finite")
            values[column][k] = number * scale[column]
    bad = np.flatnonzero(~(values["radius"] > 0))
    if bad.size:
        k = int(bad[0])
        raise SceneError(f"{file_where(ctx, dotted, path, lines[k])}: radius {rows[k][header.index('radius')]!r} "
                         f"is out of range; allowed: radius > 0")
    return {"values": values, "materials": materials, "lines": lines}


def read_bonds(value, n_particles: int, dotted: str, ctx: Context) -> Tuple[Tuple[int, int], ...]:
    """Bonds from a CSV file with columns i,j or an inline list of [i, j]."""
    pairs: List[Tuple[int, int]] = []
    wheres: List[str] = []
    if isinstance(value, str):
        path = ctx.base_dir / value
        table = read_csv(path, dotted, ctx)
        if table.header != ["i", "j"]:
            raise ctx.fail(dotted, f"{path.name} header is {','.join(table.header)}; expected i,j")
        for row, line in zip(table.rows, table.lines):
            where = file_where(ctx, dotted, path, line)
            if len(row) != 2:
                raise SceneError(f"{where}: expected 2 cells i,j, got {len(row)}")
            try:
                pairs.append((int(row[0]), int(row[1])))
            except ValueError:
                raise SceneError(f"{where}: {row} are not whole numbers (zero-based particle rows)") from None
            wheres.append(where)
    elif isinstance(value, (list, tuple)):
        for k, item in enumerate(value):
            where = ctx.at(f"{dotted}[{k}]")
            if not (isinstance(item, (list, tuple)) and len(item) == 2 and all(is_int(v) for v in item)):
                raise SceneError(f"{where}: {item!r} is not a pair of whole numbers [i, j]")
            pairs.append((int(item[0]), int(item[1])))
            wheres.append(where)
    else:
        raise ctx.fail(dotted, f"{value!r}: expected a file name such as \"bonds.csv\" or a list of [i, j]")
    seen = set()
    for (i, j), where in zip(pairs, wheres):
        for index in (i, j):
            if not 0 <= index < n_particles:
                raise SceneError(f"{where}: particle {index} does not exist; rows are numbered 0..{n_particles - 1}")
        if i == j:
            raise SceneError(f"{where}: bond {i}-{j} joins a particle to itself")
        if (min(i, j), max(i, j)) in seen:
            raise SceneError(f"{where}: bond {i}-{j} is listed twice")
        seen.add((min(i, j), max(i, j)))
    return tuple(pairs)
