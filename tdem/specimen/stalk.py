"""The paper's stalk: ordered cortex rings around a bimodal random pith.

Section 2.4 of the paper builds the oilseed rape shoot stalk from two parts.

Cortex (ordered filling). Rings of n equal spheres of radius r3 with their
centres on the circle of radius r2 = r1 - r3 (r1 the stalk radius), at the
paper's equation (3)::

    x_i = r2 sin(i theta),  y_i = r2 cos(i theta),  i = 1..n,  theta = 2 pi / n

The rings repeat along the axis every ``ring_spacing`` (1.8 mm in the
paper), the first ring ``ring_spacing / 2`` from the end, so there are
``round(length / ring_spacing)`` rings (11 x 24 = 264 cortex spheres for the
paper's 19.8 mm, as it reports). r3 is ``cortex_radius`` when the scene
gives it, else half the cortex thickness.

Neighbours in a ring are 2 r2 sin(pi / n) apart, so they overlap unless::

    r3 <= r1 s / (1 + s),   s = sin(pi / n)

(equality: just touching). The paper's 1.8 mm cortex on a 15 mm stalk gives
r3 = 0.9 mm on r2 = 6.6 mm: 24 neighbours overlap by about 0.077 mm. The
builder keeps the scene's r3 and reports that overlap
(``cortex_neighbour_overlap_m``, ``max_initial_overlap_m``); a scene that wants
touching cortex spheres sets ``cortex_radius = 0.866 mm`` (r1 = 7.5 mm,
n = 24), which the info dict also gives as ``touching_cortex_radius_m``.

Elliptical section (``axes = (2a, 2b)``, a along local x; ``diameter`` is
then not used, and the stalk volume is pi a b L). The cortex centres
lie on the curve parallel to the stalk ellipse at depth r3 (each centre is
r3 from the surface along the surface normal; this curve is not itself an
ellipse), spaced at equal *arc length* along that curve, the i-th at arc
length i P / n clockwise from the top (0, b - r3), P the curve's length.
For a circle this is equation (3).

Pith (bimodal random filling). Two truncated-normal radius modes, in the
amount of ``target_filling_rate`` x the stalk cylinder's volume (the
paper's "filling rate", 43.3 %), or else ``target_solid_fraction`` x the
cylinder inside the cortex (radius r2 - r3). With ``count`` on both modes
the builder draws exactly those numbers and scales every radius by one
factor so the volume is the target (``pith_radius_scale`` in the info).
Two packings (see :mod:`tdem.specimen.pith`):

- ``packing = "overlap_free"``: inside the cortex (points farther than
  2 r3 from the surface), overlaps under ``overlap_tolerance``; no pith
  sphere touches the cortex, and random packings jam near 0.6 there.
- ``packing = "compressed"`` (the paper's): the pith may fill up to the
  cortex ring's centre line, into the pockets between the cortex spheres,
  and is grown among the fixed cortex spheres under Hertz relaxation,
  past jamming if the target asks for it (the spheres then overlap and
  the pith is pre-loaded when the bonds form). ``into_cortex = false``
  keeps it inside the cortex as above.

Coordinates. The stalk is built with its axis along local z in [0, length]
and its section centred on the axis, then mapped to global coordinates by a
cyclic permutation (keeping handedness): ``axis = "x"`` sends local
(x, y, z) to global (y, z, x), i.e. the axis along global x and the section's
first axis (2a) along global y; ``"y"`` sends local x, y, z to global z, x, y;
``"z"`` is the identity. The stalk's geometric centre goes to ``center``.

Packings are cached on disk (:mod:`tdem.specimen.cache`) in local coordinates,
so moving or turning a stalk reuses its packing.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np

from tdem.specimen.bonds import find_bond_pairs
from tdem.specimen.cache import cache_key, cached
from tdem.specimen.pith import (
    release_to_rest,
    PackingFailed,
    PithRegion,
    draw_bimodal_radii,
    ellipse_perimeter,
    pack_compressed,
    pack_region,
    truncated_normal,
)
from tdem.errors import SceneError
from tdem.regions import REGION_CORTEX, REGION_PITH
from tdem.scene.schema import StalkBody

MODE_CORTEX, MODE_SMALL, MODE_LARGE = 0, 1, 2


@dataclass
class StalkPacking:
    """Spheres of one stalk, global coordinates, SI units."""

    position: np.ndarray     # (N, 3) m
    radius: np.ndarray       # (N,) m
    region: np.ndarray       # (N,) int8: 1 cortex, 2 pith
    mode: np.ndarray         # (N,) int8: 0 cortex, 1 small pith, 2 large pith
    info: dict = field(default_factory=dict)


def touching_cortex_radius(stalk_radius_m: float, spheres_per_ring: int) -> float:
    """r3 for which neighbours in a ring just touch: r1 s / (1 + s), s = sin(pi / n)."""
    s = math.sin(math.pi / spheres_per_ring)
    return stalk_radius_m * s / (1.0 + s)


def _where(key: str) -> str:
    return f"stalk body, key '{key}'"


def _section_semi_axes(body: StalkBody):
    return body.semi_axes_m


def _cortex_radius(body: StalkBody) -> float:
    return body.cortex_sphere_radius_m


def cortex_ring_local(a: float, b: float, r3: float, n: int) -> np.ndarray:
    """(n, 2) centres of one cortex ring in the section plane."""
    if a == b:
        r2 = a - r3
        theta = 2.0 * math.pi / n
        i = np.arange(1, n + 1, dtype=np.float64)
        return np.stack([r2 * np.sin(i * theta), r2 * np.cos(i * theta)], axis=1)
    # parallel curve at depth r3, sampled densely and cut at equal arc length;
    # t runs clockwise from the top (t = pi/2) like equation (3)
    m = 20000 * max(1, n // 24)
    t = math.pi / 2.0 - np.linspace(0.0, 2.0 * math.pi, m + 1)
    c = _parallel_point(a, b, r3, t)
    seg = np.hypot(np.diff(c[:, 0]), np.diff(c[:, 1]))
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    goal = arc[-1] * np.arange(1, n + 1) / n
    goal[-1] = arc[-1]
    tk = np.interp(goal, arc, t)
    return _parallel_point(a, b, r3, tk)


def _parallel_point(a: float, b: float, depth: float, t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    px, py = a * np.cos(t), b * np.sin(t)
    nx, ny = b * np.cos(t), a * np.sin(t)
    nn = np.hypot(nx, ny)
    return np.stack([px - depth * nx / nn, py - depth * ny / nn], axis=1)


def _validate(body: StalkBody) -> None:
    """The stalk's own rules (:meth:`StalkBody.problem`), which the loader applies too, so a
    stalk built from Python is held to what a scene file is."""
    problem = body.problem()
    if problem:
        raise SceneError(f"{_where(problem[0])}: {problem[1]}")


def _key_inputs(body: StalkBody, seed: int) -> dict:
    a, b = _section_semi_axes(body)
    return {
        "builder": "stalk",
        "seed": int(seed),
        "semi_axes_m": [a, b],
        "length_m": float(body.length_m),
        "cortex_radius_m": _cortex_radius(body),
        "cortex_spheres_per_ring": int(body.cortex_spheres_per_ring),
        "ring_spacing_m": float(body.ring_spacing_m),
        "small": [body.small.mean_radius_m, body.small.sd_radius_m, body.small.fraction],
        "large": [body.large.mean_radius_m, body.large.sd_radius_m, body.large.fraction],
        "fraction_by": body.fraction_by,
        "target_solid_fraction": float(body.target_solid_fraction),
        "overlap_tolerance": float(body.overlap_tolerance),
        "target_filling_rate": body.target_filling_rate,
        "packing": body.packing,
        "into_cortex": _into_cortex(body),
        "counts": [body.small.count, body.large.count],
    }


def packing_key(body: StalkBody, seed: int) -> str:
    """The cache key of this body's packing for ``seed`` (without building it)."""
    return cache_key(_final_key_inputs(body, seed))


def _final_key_inputs(body: StalkBody, seed: int) -> dict:
    # a released packing is keyed apart from the grown one it starts from (that keeps its key)
    inputs = _key_inputs(body, seed)
    return dict(inputs, release_to_rest=True) if body.release_to_rest else inputs


def _draw_counted(rng, body: StalkBody):
    """Exactly ``count`` radii of each mode, in random order, with their mode index."""
    parts_r, parts_m = [], []
    for k, m in enumerate((body.small, body.large)):
        parts_r.append(truncated_normal(rng, m.mean_radius_m, m.sd_radius_m, int(m.count)))
        parts_m.append(np.full(int(m.count), k + 1, dtype=np.int8))
    radii, mode = np.concatenate(parts_r), np.concatenate(parts_m)
    order = rng.permutation(len(radii))
    return radii[order], mode[order]


def _into_cortex(body: StalkBody) -> bool:
    return body.pith_into_cortex


def _target_pith_volume(body: StalkBody, a: float, b: float, inner: PithRegion) -> float:
    if body.target_filling_rate is not None:
        return float(body.target_filling_rate) * math.pi * a * b * float(body.length_m)
    return float(body.target_solid_fraction) * inner.volume_m3


def _build_local(body: StalkBody, seed: int, progress=None):
    """Build in local coordinates; returns (arrays, info) for the cache."""
    t0 = time.perf_counter()
    a, b = _section_semi_axes(body)
    r3 = _cortex_radius(body)
    n = int(body.cortex_spheres_per_ring)
    length = float(body.length_m)
    spacing = float(body.ring_spacing_m)
    n_rings = int(round(length / spacing))

    ring = cortex_ring_local(a, b, r3, n)
    z_rings = spacing * (np.arange(n_rings) + 0.5)
    cortex = np.empty((n_rings * n, 3))
    cortex[:, :2] = np.tile(ring, (n_rings, 1))
    cortex[:, 2] = np.repeat(z_rings, n)

    rng = np.random.default_rng(int(seed))
    inner = PithRegion(a, b, 2.0 * r3, length)
    modes = [
        (body.small.mean_radius_m, body.small.sd_radius_m, body.small.fraction),
        (body.large.mean_radius_m, body.large.sd_radius_m, body.large.fraction),
    ]
    target_volume = _target_pith_volume(body, a, b, inner)
    radius_scale = 1.0
    if body.small.count is not None:
        pith_r, pith_mode = _draw_counted(rng, body)
        # the counts and the volume are both the paper's, the radii give way
        radius_scale = float((target_volume / (4.0 / 3.0 * math.pi * np.sum(pith_r**3))) ** (1.0 / 3.0))
        pith_r = pith_r * radius_scale
    else:
        pith_r, pith_mode = draw_bimodal_radii(rng, modes, body.fraction_by, target_volume)
    what = ("target_filling_rate" if body.target_filling_rate is not None else "target_solid_fraction")
    try:
        if body.packing == "compressed":
            # into the cortex: each pith sphere stays inside the cortex ring's centre
            # line, so the pith reaches into the pockets between the cortex spheres and
            # presses on them; it starts inside the cortex
            region = PithRegion(a, b, r3, length) if _into_cortex(body) else inner
            pith_x, stats = pack_compressed(region, pith_r, rng, cortex, np.full(len(cortex), r3),
                                            start_inset=2.0 * r3, progress=progress)
        else:
            region = inner
            pith_x, stats = pack_region(region, pith_r, rng, float(body.overlap_tolerance), progress=progress)
    except PackingFailed as err:
        raise SceneError(
            f"{_where(what)}: cannot pack {len(pith_r)} pith spheres to {what} = "
            f"{getattr(body, what):g} with packing = {body.packing!r} ({err}); "
            + (f"lower {what}, or use packing = \"compressed\" (the spheres may then overlap)"
               if body.packing != "compressed" else f"lower {what} or use larger pith spheres")
        ) from None

    position = np.concatenate([cortex, pith_x])
    radius = np.concatenate([np.full(len(cortex), r3), pith_r])
    region_id = np.concatenate(
        [np.full(len(cortex), REGION_CORTEX, np.int8), np.full(len(pith_r), REGION_PITH, np.int8)]
    )
    mode = np.concatenate([np.full(len(cortex), MODE_CORTEX, np.int8), pith_mode.astype(np.int8)])

    info = _geometry_info(body, position, radius, region_id, mode, inner, a, b, r3, n_rings)
    info["packing"] = body.packing
    info["pith_into_cortex"] = _into_cortex(body)
    info["pith_radius_scale"] = radius_scale
    if "force_imbalance" in stats:
        info["pack_force_imbalance"] = float(stats["force_imbalance"])
    info["pack_iterations"] = int(stats.get("iterations", 0))
    info["pack_neighbour_rebuilds"] = int(stats.get("neighbour_rebuilds", 0))
    info["packing_time_s"] = time.perf_counter() - t0
    arrays = {"position": position, "radius": radius, "region": region_id, "mode": mode}
    return arrays, info


def _release_local(body: StalkBody, arrays: dict, info: dict, progress=None):
    """The grown packing let go to rest, recentred and scaled back to the stalk's diameter.

    Released, the pre-loaded stalk grows by its overlaps (the paper scene:
    about 1 % in diameter). Positions and radii are then scaled by one
    factor about the stalk's centre, so the outer surface is the scene's
    diameter again: a scaled packing has the same contacts, all at zero
    overlap, so it stays at rest; the radii and the filling rate shrink by
    that factor (cubed for the volume), which the info reports.
    """
    t0 = time.perf_counter()
    a, b = _section_semi_axes(body)
    length = float(body.length_m)
    position = np.asarray(arrays["position"], dtype=np.float64)
    radius = np.asarray(arrays["radius"], dtype=np.float64)
    region_id = np.asarray(arrays["region"], dtype=np.int8)
    mode = np.asarray(arrays["mode"], dtype=np.int8)
    try:
        x, stats = release_to_rest(position, radius, progress=progress)
    except PackingFailed as err:
        raise SceneError(f"{_where('pith.release_to_rest')}: {err}; lower target_filling_rate, "
                         "or remove release_to_rest") from None
    # the release pushes as much one way as the other: recentre the bounding box on the stalk's centre
    centre = np.array([0.0, 0.0, 0.5 * length])
    lo, hi = np.min(x - radius[:, None], axis=0), np.max(x + radius[:, None], axis=0)
    x -= 0.5 * (lo + hi) - centre
    released_radius = float(np.max(np.hypot(x[:, 0], x[:, 1]) + radius))
    scale = a / released_radius
    x = centre + (x - centre) * scale
    radius = radius * scale
    r3 = _cortex_radius(body) * scale
    n_rings = int(round(length / float(body.ring_spacing_m)))
    inner = PithRegion(a, b, 2.0 * r3, length)
    out = _geometry_info(body, x, radius, region_id, mode, inner, a, b, r3, n_rings)
    for k in ("packing", "pith_into_cortex", "pack_force_imbalance", "pack_iterations",
              "pack_neighbour_rebuilds"):
        if k in info:
            out[k] = info[k]
    out["released_to_rest"] = True
    out["grown_filling_rate"] = float(info["filling_rate"])
    out["grown_max_initial_overlap_m"] = float(info["max_initial_overlap_m"])
    out["grown_mean_initial_overlap_m"] = float(info["mean_initial_overlap_m"])
    out["released_diameter_m"] = 2.0 * released_radius
    out["released_length_m"] = float(hi[2] - lo[2])
    out["release_scale"] = float(scale)
    out["pith_radius_scale"] = float(info.get("pith_radius_scale", 1.0)) * scale
    out.update({k: float(v) for k, v in stats.items()})
    out["packing_time_s"] = float(info.get("packing_time_s", 0.0)) + time.perf_counter() - t0
    return {"position": x, "radius": radius, "region": region_id, "mode": mode}, out


def _geometry_info(body, position, radius, region_id, mode, region, a, b, r3, n_rings) -> dict:
    volume = (4.0 / 3.0) * math.pi * radius**3
    pith = region_id == REGION_PITH
    cortex = region_id == REGION_CORTEX
    n_ring = int(body.cortex_spheres_per_ring)
    # every touching or overlapping pair, each size class searched with its own cutoff
    pairs = find_bond_pairs(position, radius, 1.0)
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = radius[i] + radius[j] - np.linalg.norm(position[i] - position[j], axis=1)
    ratio = overlap / np.minimum(radius[i], radius[j])
    touches_pith = pith[i] | pith[j]
    both_cortex = cortex[i] & cortex[j]

    def _max(v):
        return float(max(0.0, v.max())) if v.size else 0.0

    ring = cortex_ring_local(a, b, r3, n_ring)
    gaps = np.hypot(*(ring - np.roll(ring, 1, axis=0)).T)
    info = {
        "n_cortex": int(cortex.sum()),
        "n_pith_small": int(np.count_nonzero(mode == MODE_SMALL)),
        "n_pith_large": int(np.count_nonzero(mode == MODE_LARGE)),
        "n_particles": int(len(radius)),
        "n_cortex_rings": int(n_rings),
        "length_m": float(body.length_m),
        "cortex_radius_m": float(r3),
        "cortex_ring_radius_m": float(a - r3) if a == b else None,
        "touching_cortex_radius_m": touching_cortex_radius(a, n_ring) if a == b else None,
        "cortex_neighbour_overlap_m": float(max(0.0, 2.0 * r3 - gaps.min())),
        "pith_radius_m": float(a - 2.0 * r3) if a == b else None,
        "pith_semi_axes_m": [float(a - 2.0 * r3), float(b - 2.0 * r3)],
        "pith_volume_m3": float(region.volume_m3),
        "pith_solid_fraction": float(volume[pith].sum() / region.volume_m3),
        "stalk_volume_m3": float(math.pi * a * b * body.length_m),
        "stalk_solid_fraction": float(volume.sum() / (math.pi * a * b * body.length_m)),
        # the paper's "filling rate" (43.3 %): pith solid over the whole stalk cylinder
        "filling_rate": float(volume[pith].sum() / (math.pi * a * b * body.length_m)),
        "pith_number_fraction_small": float(np.mean(mode[pith] == MODE_SMALL)) if pith.any() else 0.0,
        "pith_volume_fraction_small": (
            float(volume[pith & (mode == MODE_SMALL)].sum() / volume[pith].sum()) if pith.any() else 0.0
        ),
        "max_initial_overlap_m": _max(overlap),
        "mean_initial_overlap_m": float(overlap[overlap > 0].mean()) if np.any(overlap > 0) else 0.0,
        "n_overlapping_pairs": int(np.count_nonzero(overlap > 0)),
        "max_initial_overlap_ratio": _max(ratio),
        "max_pith_overlap_m": _max(overlap[touches_pith]),
        "max_pith_overlap_ratio": _max(ratio[touches_pith]),
        "max_cortex_overlap_m": _max(overlap[both_cortex]),
        "section_perimeter_m": ellipse_perimeter(a, b),
    }
    return info


def _to_global(local: np.ndarray, body: StalkBody) -> np.ndarray:
    centred = local - np.array([0.0, 0.0, 0.5 * body.length_m])
    # the axis is one of the three (StalkBody.problem, asked by _validate)
    g = centred[:, {"z": [0, 1, 2], "x": [2, 0, 1], "y": [1, 2, 0]}[body.axis]]
    return np.ascontiguousarray(g + np.asarray(body.center_m, dtype=np.float64))


def build_stalk(
    body: StalkBody,
    seed: int,
    cache_dir: Optional[Union[str, Path]] = None,
    *,
    progress=None,
) -> StalkPacking:
    """Cortex rings plus packed pith for ``body``; deterministic for ``seed``.

    ``cache_dir`` None uses $TDEM_CACHE_DIR or ~/.cache/tdem/packings;
    ``body.cache = False`` builds without reading or writing the cache.
    ``progress(iteration, radius_scale, overlap_ratio)`` is called now and
    then while packing.
    """
    t0 = time.perf_counter()
    _validate(body)
    def grow():
        return _build_local(body, seed, progress)

    def grow_and_release():
        # the grown packing keeps its own key, so a released build reuses a shipped or cached one
        grown = cached(_key_inputs(body, seed), grow, cache_dir)[:2] if body.cache else grow()
        return _release_local(body, *grown, progress)

    inputs = _final_key_inputs(body, seed)
    build = grow_and_release if body.release_to_rest else grow
    if body.cache:
        arrays, info, hit, key = cached(inputs, build, cache_dir)
    else:
        arrays, info = build()
        hit, key = False, cache_key(inputs)
    info = dict(info)
    info["cache_hit"] = bool(hit)
    info["cache_key"] = key
    info["seed"] = int(seed)
    info["axis"] = body.axis
    info["center_m"] = [float(c) for c in body.center_m]
    position = _to_global(np.asarray(arrays["position"], dtype=np.float64), body)
    info["build_time_s"] = time.perf_counter() - t0
    return StalkPacking(
        position=position,
        radius=np.asarray(arrays["radius"], dtype=np.float64),
        region=np.asarray(arrays["region"], dtype=np.int8),
        mode=np.asarray(arrays["mode"], dtype=np.int8),
        info=info,
    )
