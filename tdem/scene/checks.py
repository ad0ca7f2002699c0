"""Checks across tables, after every table is read: materials defined, pairs that meet, bodies clear of walls."""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np

from tdem.errors import SceneError
from tdem.scene.convert import Context, suggest
from tdem.scene.schema import ParticleBody, StalkBody

_TOUCH_TOLERANCE = 1e-9
# A packing settled in another code (LIGGGHTS, EDEM, LAMMPS) rests on its walls and on itself with
# Hertz overlaps of about 0.1 % of a radius: those are contacts, and the run starts from them.
# Deeper than this share of the (smaller) radius is interpenetration, which the contact law would
# fire apart in the first steps: refused. summary.json reports the largest overlaps found.
RESTING_OVERLAP_FRACTION = 0.01


_STALK_FRAME = {
    "x": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),
    "y": ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "z": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
}


def stalk_materials(s: StalkBody) -> Tuple[str, ...]:
    cortex = s.cortex_material or s.material
    pith = s.pith_material or s.material
    return tuple(dict.fromkeys((cortex, pith)))


def _where_rows(ctx: Context, body_path: str, lines, file_name, rows) -> str:
    """Where particles ``rows`` are written: the scene's positions entry, or the file's lines."""
    if lines is None:
        return ctx.at(f"{body_path}.positions[{rows[-1]}]")
    listed = " and ".join(str(lines[k]) for k in rows)
    return f"{ctx.at(body_path + '.file')}, {file_name} line{'s' if len(rows) > 1 else ''} {listed}"


def check_particles_clear_of_walls(body_path: str, positions, radii, lines, file_name, walls,
                                    ctx: Context) -> None:
    for wall in walls:
        distance = (positions - np.asarray(wall.point_m)) @ np.asarray(wall.normal)
        inside = np.flatnonzero(distance < radii * (1.0 - RESTING_OVERLAP_FRACTION))
        if inside.size:
            k = int(inside[0])
            where = _where_rows(ctx, body_path, lines, file_name, (k,))
            raise SceneError(
                f"{where}: particle {k} at {tuple(round(float(v), 9) for v in positions[k])} m with radius "
                f"{radii[k]:g} m overlaps wall '{wall.name}' by {radii[k] - distance[k]:g} m, more than "
                f"{RESTING_OVERLAP_FRACTION:.0%} of its radius (a resting contact); move the particle or the wall"
            )


def check_particles_apart(body_path: str, positions, radii, lines, file_name, ctx: Context) -> None:
    """Refuse two particles of a body that interpenetrate by more than a resting contact does."""
    from scipy.spatial import cKDTree

    if len(radii) < 2:
        return
    pairs = cKDTree(positions).query_pairs(2.0 * float(np.max(radii)), output_type="ndarray")
    if not len(pairs):
        return
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = radii[i] + radii[j] - np.linalg.norm(positions[j] - positions[i], axis=1)
    ratio = overlap / np.minimum(radii[i], radii[j])
    bad = np.flatnonzero(ratio > RESTING_OVERLAP_FRACTION)
    if bad.size:
        k = int(bad[np.argmax(ratio[bad])])
        a, b = sorted((int(i[k]), int(j[k])))
        where = _where_rows(ctx, body_path, lines, file_name, (a, b))
        raise SceneError(
            f"{where}: particles {a} and {b} overlap by {overlap[k]:g} m, {ratio[k]:.1%} of the smaller radius "
            f"({bad.size} pair(s) above {RESTING_OVERLAP_FRACTION:.0%}, the most a resting contact has); "
            f"move them apart or settle the packing first"
        )


def check_stalk_clear_of_walls(body_path: str, s: StalkBody, walls, ctx: Context) -> None:
    # The stalk's spheres are built later; its bounding (elliptic) cylinder is a cheap stand-in.
    first, second, axis = (np.asarray(v) for v in _STALK_FRAME[s.axis])
    a, b = s.semi_axes_m
    for wall in walls:
        n = np.asarray(wall.normal)
        # largest extent of the cylinder towards the wall: half its length along the axis
        # plus the section ellipse's support in the normal's direction
        reach = (0.5 * s.length_m * abs(float(n @ axis))
                 + math.hypot(a * float(n @ first), b * float(n @ second)))
        distance = float((np.asarray(s.center_m) - np.asarray(wall.point_m)) @ n)
        if distance - reach < -_TOUCH_TOLERANCE * s.diameter_m:
            raise ctx.fail(
                body_path,
                f"the stalk (centre {s.center_m} m, section {2 * a:g} x {2 * b:g} m, length {s.length_m:g} m "
                f"along {s.axis}) crosses wall '{wall.name}' (centre {distance:g} m from its plane, needs "
                f">= {reach:g} m); move the stalk's center or the wall",
            )


def check_interactions(materials, interactions, bodies, walls, ctx: Context) -> None:
    defined = {m.name for m in materials}
    seen = {}
    for k, it in enumerate(interactions):
        for name in it.materials:
            if name not in defined:
                raise ctx.fail(f"interactions.{k}.materials", _undefined(name, defined))
        pair = frozenset(it.materials)
        if pair in seen:
            raise ctx.fail(f"interactions.{k}.materials",
                           f"{list(it.materials)} repeats interactions.{seen[pair]}; give each pair once")
        seen[pair] = k
    # which materials can meet: every particle material with every other and with every wall
    particle = {}   # material -> where it is used
    for k, body in enumerate(bodies):
        if isinstance(body, StalkBody):
            names = stalk_materials(body)
        else:
            names = tuple(dict.fromkeys(body.materials)) if body.materials is not None else (body.material,)
        for name in names:
            particle.setdefault(name, f"bodies.{k}")
    wall_materials = {}
    for w in walls:
        wall_materials.setdefault(w.material, f"wall '{w.name}'")
    names = list(particle)
    needed = []
    for a_index, a in enumerate(names):
        for b in names[a_index:]:
            needed.append((a, b, f"particles of {particle[a]} and {particle[b]}"))
        for b, where in wall_materials.items():
            needed.append((a, b, f"particles of {particle[a]} and {where}"))
    for a, b, why in needed:
        if frozenset((a, b)) not in seen:
            raise SceneError(
                f"interactions in {ctx.file}: no entry for materials '{a}' and '{b}', which can meet "
                f"({why}); add [[interactions]] with materials = [\"{a}\", \"{b}\"], restitution and "
                f"static_friction"
            )


def _undefined(name: str, defined) -> str:
    close = suggest(name, sorted(defined))
    hint = f"; did you mean '{close}'?" if close else ""
    listed = ", ".join(sorted(defined)) or "none"
    return f"material '{name}' is not defined in [materials] (defined: {listed}){hint}"


def check_material_names(scene_bodies, walls, defined, ctx: Context) -> None:
    for k, body in enumerate(scene_bodies):
        for key in ("material", "cortex_material", "pith_material"):
            name = getattr(body, key, None)
            if name is not None and name not in defined:
                raise ctx.fail(f"bodies.{k}.{key}", _undefined(name, defined))
        if isinstance(body, ParticleBody) and body.materials is not None:
            for row, name in enumerate(body.materials):
                if name not in defined:
                    raise ctx.fail(f"bodies.{k}.file", f"row {row}: " + _undefined(name, defined))
    for k, wall in enumerate(walls):
        if wall.material not in defined:
            raise ctx.fail(f"walls.{k}.material", _undefined(wall.material, defined))
