"""Stalk builder: cortex by the paper's equation (3), pith packing, mapping, cache.

Small stalks only (5.4 mm long, coarse pith spheres) so the file runs in
seconds; every property is checked by an independent computation.
"""
import math
from pathlib import Path
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from tdem.specimen.stalk import build_stalk, touching_cortex_radius
from tdem.errors import SceneError
from tdem.scene.schema import PithMode, StalkBody

R1 = 7.5e-3          # stalk radius, m
THICK = 1.8e-3       # cortex thickness, m
LENGTH = 5.4e-3      # three rings at the paper's 1.8 mm spacing
TOL = 0.01


def coarse_body(**kw):
    base = dict(
        kind="stalk",
        material="stalk",
        diameter_m=2 * R1,
        length_m=LENGTH,
        cortex_thickness_m=THICK,
        small=PithMode(0.45e-3, 0.05e-3, 0.9),
        large=PithMode(0.65e-3, 0.05e-3, 0.1),
        target_solid_fraction=0.55,
        axis="z",
        center_m=(0.0, 0.0, LENGTH / 2),   # global == local for axis z
        overlap_tolerance=TOL,
        cache=False,
    )
    base.update(kw)
    return StalkBody(**base)


@pytest.fixture(scope="module")
def coarse():
    return build_stalk(coarse_body(), seed=3, cache_dir=None)


def sphere_volume(r):
    return 4.0 / 3.0 * math.pi * r**3


def test_cortex_follows_equation_3(coarse):
    p = coarse
    cortex = p.region == 1
    r3 = THICK / 2
    r2 = R1 - r3
    n = 24
    theta = 2 * math.pi / n
    expected = []
    for k in range(3):
        z = 1.8e-3 * (k + 0.5)
        for i in range(1, n + 1):
            expected.append((r2 * math.sin(i * theta), r2 * math.cos(i * theta), z))
    expected = np.array(expected)
    assert cortex.sum() == 72
    np.testing.assert_allclose(p.position[cortex], expected, rtol=0, atol=1e-15)
    assert np.all(p.radius[cortex] == r3)
    assert np.all(p.mode[cortex] == 0)
    assert p.info["n_cortex"] == 72


def test_cortex_neighbour_overlap_reported_not_hidden(coarse):
    # 24 spheres of 0.9 mm on r2 = 6.6 mm: chord 2 r2 sin(pi/24) < 1.8 mm
    chord = 2 * 6.6e-3 * math.sin(math.pi / 24)
    assert coarse.info["cortex_neighbour_overlap_m"] == pytest.approx(1.8e-3 - chord, rel=1e-9)
    assert coarse.info["cortex_neighbour_overlap_m"] > 7e-5
    assert coarse.info["max_initial_overlap_m"] == pytest.approx(1.8e-3 - chord, rel=1e-9)
    assert coarse.info["max_initial_overlap_ratio"] == pytest.approx((1.8e-3 - chord) / 0.9e-3, rel=1e-9)


def test_touching_cortex_radius_makes_neighbours_touch():
    r3 = touching_cortex_radius(R1, 24)
    s = math.sin(math.pi / 24)
    assert 2 * (R1 - r3) * s == pytest.approx(2 * r3, rel=1e-12)
    p = build_stalk(coarse_body(cortex_radius_m=r3), seed=1, cache_dir=None)
    ring = p.position[(p.region == 1)][:24]
    gaps = np.linalg.norm(ring - np.roll(ring, 1, axis=0), axis=1)
    np.testing.assert_allclose(gaps, 2 * r3, rtol=1e-12)
    assert p.info["cortex_neighbour_overlap_m"] < 1e-15
    assert p.info["pith_radius_m"] == pytest.approx(R1 - 2 * r3)


def test_no_overlaps_beyond_tolerance_brute_force(coarse):
    p = coarse
    x, r = p.position, p.radius
    d = cdist(x, x)
    overlap = r[:, None] + r[None, :] - d
    ratio = overlap / np.minimum(r[:, None], r[None, :])
    np.fill_diagonal(ratio, -np.inf)
    pith = p.region == 2
    # pith-pith and pith-cortex
    assert ratio[np.ix_(pith, np.ones(len(r), bool))].max() <= TOL
    # the region ends where the cortex spheres end: no pith sphere even touches one
    assert overlap[np.ix_(pith, ~pith)].max() <= 1e-12
    assert p.info["max_pith_overlap_ratio"] <= TOL


def test_all_pith_spheres_inside_region(coarse):
    p = coarse
    pith = p.region == 2
    x, r = p.position[pith], p.radius[pith]
    pith_radius = R1 - THICK
    rho = np.hypot(x[:, 0], x[:, 1])
    assert np.all(rho + r <= pith_radius * (1 + 1e-12))
    assert np.all(x[:, 2] - r >= -1e-15)
    assert np.all(x[:, 2] + r <= LENGTH * (1 + 1e-12))


def test_target_solid_fraction_reached(coarse):
    p = coarse
    pith = p.region == 2
    region_volume = math.pi * (R1 - THICK) ** 2 * LENGTH
    phi = sphere_volume(p.radius[pith]).sum() / region_volume
    # the sphere count is chosen to within one sphere of the target volume
    assert abs(phi - 0.55) <= sphere_volume(p.radius[pith].max()) / region_volume
    assert p.info["pith_solid_fraction"] == pytest.approx(phi, rel=1e-12)
    stalk_phi = sphere_volume(p.radius).sum() / (math.pi * R1**2 * LENGTH)
    assert p.info["stalk_solid_fraction"] == pytest.approx(stalk_phi, rel=1e-12)
    counts = (p.info["n_cortex"], p.info["n_pith_small"], p.info["n_pith_large"])
    assert sum(counts) == p.info["n_particles"] == len(p.radius)


def test_paper_fraction_058_reachable_on_full_length_coarse_stalk():
    # the paper's 19.8 mm stalk with coarse pith spheres (~2.7k spheres)
    length = 19.8e-3
    p = build_stalk(coarse_body(target_solid_fraction=0.58, length_m=length, center_m=(0, 0, length / 2)),
                    seed=5, cache_dir=None)
    pith = p.region == 2
    region_volume = math.pi * (R1 - THICK) ** 2 * length
    phi = sphere_volume(p.radius[pith]).sum() / region_volume
    assert abs(phi - 0.58) <= sphere_volume(p.radius[pith].max()) / region_volume
    assert p.info["n_cortex"] == 11 * 24
    x, r = p.position, p.radius
    d = cdist(x[pith], x)
    ov = (r[pith][:, None] + r[None, :] - d) / np.minimum(r[pith][:, None], r[None, :])
    ov[np.arange(pith.sum()), np.flatnonzero(pith)] = -np.inf
    assert ov.max() <= TOL


def test_radii_follow_truncated_normal_modes(coarse):
    p = coarse
    for mode, (mean, sd) in ((1, (0.45e-3, 0.05e-3)), (2, (0.65e-3, 0.05e-3))):
        r = p.radius[p.mode == mode]
        assert np.all(np.abs(r - mean) <= 3 * sd + 1e-18)
        # a normal truncated at 3 sd keeps its mean; sd of the mean is sd/sqrt(n)
        assert abs(r.mean() - mean) < 4 * sd / math.sqrt(len(r))


def test_number_mixing_fraction(coarse):
    p = coarse
    pith = p.region == 2
    n = int(pith.sum())
    share = np.mean(p.mode[pith] == 1)
    # binomial sampling: 4 standard deviations
    assert abs(share - 0.9) < 4 * math.sqrt(0.9 * 0.1 / n)


def test_volume_mixing_fraction():
    body = coarse_body(fraction_by="volume", small=PithMode(0.45e-3, 0.05e-3, 0.6),
                       large=PithMode(0.65e-3, 0.05e-3, 0.4))
    p = build_stalk(body, seed=2, cache_dir=None)
    pith = p.region == 2
    v = sphere_volume(p.radius)
    total_target = 0.55 * math.pi * (R1 - THICK) ** 2 * LENGTH
    for mode, frac in ((1, 0.6), (2, 0.4)):
        vm = v[pith & (p.mode == mode)].sum()
        # each mode gets its share of the target to within one of its spheres
        assert abs(vm - frac * total_target) <= v[pith & (p.mode == mode)].max()
    # the sizes are interleaved, not in mode blocks
    pm = p.mode[pith]
    assert np.count_nonzero(np.diff(pm)) > 10


def test_same_seed_same_packing_other_seed_differs(coarse):
    again = build_stalk(coarse_body(), seed=3, cache_dir=None)
    assert np.array_equal(again.position, coarse.position)
    assert np.array_equal(again.radius, coarse.radius)
    assert np.array_equal(again.mode, coarse.mode)
    other = build_stalk(coarse_body(), seed=4, cache_dir=None)
    pith = other.region == 2
    n = min(pith.sum(), (coarse.region == 2).sum())
    assert not np.allclose(other.position[pith][:n], coarse.position[coarse.region == 2][:n])


def test_axis_mapping_and_centre(coarse):
    centre = (0.1, -0.02, 0.3)
    local = coarse.position - np.array([0.0, 0.0, LENGTH / 2])
    for axis, perm in (("x", (2, 0, 1)), ("y", (1, 2, 0))):
        p = build_stalk(coarse_body(axis=axis, center_m=centre), seed=3, cache_dir=None)
        expected = np.empty_like(local)
        # global axis component = local z; the other two follow cyclically
        expected[:, 0] = local[:, perm[0]]
        expected[:, 1] = local[:, perm[1]]
        expected[:, 2] = local[:, perm[2]]
        expected += np.array(centre)
        np.testing.assert_allclose(p.position, expected, rtol=0, atol=1e-15)
        ax = "xyz".index(axis)
        # the stalk axis runs along the chosen global axis, centred on centre
        span = p.position[:, ax]
        assert span.min() >= centre[ax] - LENGTH / 2 - 1e-15
        assert span.max() <= centre[ax] + LENGTH / 2 + 1e-15
        cortex = p.region == 1
        assert np.mean(p.position[cortex, ax]) == pytest.approx(centre[ax], abs=1e-12)
        others = [k for k in range(3) if k != ax]
        off = p.position[cortex][:, others] - np.array(centre)[others]
        np.testing.assert_allclose(np.hypot(off[:, 0], off[:, 1]), R1 - 0.9e-3, rtol=1e-12)


def _ellipse_depth(points_xy, a, b, samples=200000):
    """Distance to the ellipse (a cos t, b sin t) by dense sampling."""
    t = np.linspace(0, 2 * np.pi, samples, endpoint=False)
    e = np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
    out = np.empty(len(points_xy))
    for k in range(0, len(points_xy), 64):
        out[k:k + 64] = cdist(points_xy[k:k + 64], e).min(axis=1)
    return out


def test_ellipse_cortex_on_parallel_curve_equal_arc_length():
    a, b = 16.12e-3 / 2, 15.64e-3 / 2
    body = coarse_body(axes_m=(2 * a, 2 * b))
    p = build_stalk(body, seed=1, cache_dir=None)
    cortex = p.region == 1
    ring = p.position[cortex][:24, :2]
    r3 = THICK / 2
    np.testing.assert_allclose(_ellipse_depth(ring, a, b), r3, rtol=0, atol=1e-9)
    inside = (ring[:, 0] / a) ** 2 + (ring[:, 1] / b) ** 2 < 1
    assert np.all(inside)
    # the last centre is at the top, and they go clockwise like equation (3)
    np.testing.assert_allclose(ring[-1], (0.0, b - r3), atol=1e-12)
    ang = np.unwrap(np.arctan2(ring[:, 0], ring[:, 1]))
    assert np.all(np.diff(ang) > 0)
    # equal arc length: measure the curve between centres on a dense
    # polyline of the parallel curve, built here from the normal offset
    t = np.linspace(0, 2 * np.pi, 400001)
    n_out = np.stack([b * np.cos(t), a * np.sin(t)], axis=1)
    n_out /= np.linalg.norm(n_out, axis=1)[:, None]
    curve = np.stack([a * np.cos(t), b * np.sin(t)], axis=1) - r3 * n_out
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    idx = cdist(ring, curve).argmin(axis=1)
    s = np.sort(arc[idx])
    steps = np.diff(np.concatenate([s, [s[0] + arc[-1]]]))
    np.testing.assert_allclose(steps, arc[-1] / 24, rtol=2e-4)
    # the pith region's volume: area inside the parallel curve at depth 2 r3
    # (shoelace on the dense polyline), times the length
    inner = np.stack([a * np.cos(t), b * np.sin(t)], axis=1) - 2 * r3 * n_out
    area = 0.5 * abs(np.sum(inner[:-1, 0] * inner[1:, 1] - inner[1:, 0] * inner[:-1, 1]))
    assert p.info["pith_volume_m3"] == pytest.approx(area * LENGTH, rel=1e-7)
    v_pith = sphere_volume(p.radius[p.region == 2]).sum()
    assert p.info["pith_solid_fraction"] == pytest.approx(v_pith / (area * LENGTH), rel=1e-6)
    assert abs(v_pith / (area * LENGTH) - 0.55) < sphere_volume(0.8e-3) / (area * LENGTH)
    # pith spheres keep clear of the cortex band
    pith = p.region == 2
    xy, r = p.position[pith, :2], p.radius[pith]
    near = (1 - np.sqrt((xy[:, 0] / a) ** 2 + (xy[:, 1] / b) ** 2)) * b < 2 * r3 + r + 1e-4
    assert near.sum() > 10
    depth = _ellipse_depth(xy[near], a, b)
    assert np.all(depth >= 2 * r3 + r[near] - 1e-9)
    d = cdist(p.position, p.position)
    ov = (p.radius[:, None] + p.radius[None, :] - d) / np.minimum(p.radius[:, None], p.radius[None, :])
    np.fill_diagonal(ov, -np.inf)
    assert ov[pith].max() <= TOL


def test_cache_hit_returns_identical_arrays(tmp_path):
    body = coarse_body(cache=True)
    first = build_stalk(body, seed=9, cache_dir=tmp_path)
    assert first.info["cache_hit"] is False
    assert len(list(tmp_path.glob("*.npz"))) == 1
    second = build_stalk(body, seed=9, cache_dir=tmp_path)
    assert second.info["cache_hit"] is True
    assert second.info["cache_key"] == first.info["cache_key"]
    for name in ("position", "radius", "region", "mode"):
        assert np.array_equal(getattr(first, name), getattr(second, name))
    # moving the stalk reuses the packing; another seed does not
    moved = build_stalk(replace(body, center_m=(1.0, 2.0, 3.0)), seed=9, cache_dir=tmp_path)
    assert moved.info["cache_hit"] is True
    shift = np.array([1.0, 2.0, 3.0 - LENGTH / 2])
    np.testing.assert_allclose(moved.position - first.position, np.broadcast_to(shift, first.position.shape),
                               atol=1e-15)
    other = build_stalk(body, seed=10, cache_dir=tmp_path)
    assert other.info["cache_hit"] is False
    assert other.info["cache_key"] != first.info["cache_key"]


def test_cache_disabled_writes_nothing(tmp_path):
    p = build_stalk(coarse_body(cache=False), seed=9, cache_dir=tmp_path)
    assert p.info["cache_hit"] is False
    assert list(tmp_path.iterdir()) == []


def test_unreachable_fraction_raises_scene_error():
    with pytest.raises(SceneError, match="target_solid_fraction") as err:
        build_stalk(coarse_body(target_solid_fraction=0.72), seed=1, cache_dir=None)
    assert "\n" not in str(err.value)
    assert "lower target_solid_fraction" in str(err.value)


def test_builder_refuses_pith_fractions_the_loader_refuses():
    # issue 16: the builder used to renormalise any positive sum (0.6 + 0.6 -> 0.5 / 0.5)
    # where the loader asks for a sum of 1; both now ask StalkBody.pith_fraction_error
    body = coarse_body(small=PithMode(0.45e-3, 0.05e-3, 0.6), large=PithMode(0.65e-3, 0.05e-3, 0.6))
    with pytest.raises(SceneError, match=r"key 'pith'.*= 1\.2; the two fractions must sum to 1") as err:
        build_stalk(body, seed=1, cache_dir=None)
    assert "\n" not in str(err.value)
    assert "small.fraction = 0.5, large.fraction = 0.5" in str(err.value)   # the fix, spelled out
    assert body.pith_fraction_error() in str(err.value)
    assert coarse_body().pith_fraction_error() is None


def test_pith_too_small_raises_scene_error():
    with pytest.raises(SceneError, match="cortex_thickness"):
        build_stalk(coarse_body(diameter_m=6e-3), seed=1, cache_dir=None)


def test_cache_key_is_canonical_and_versioned(monkeypatch):
    from tdem.specimen import cache

    k1 = cache.cache_key({"a": 1.0, "b": [1, 2], "c": "x"})
    k2 = cache.cache_key({"c": "x", "b": (1, 2), "a": 1.0})
    assert k1 == k2 and len(k1) == 64
    assert cache.cache_key({"a": 1.0 + 1e-15, "b": [1, 2], "c": "x"}) != k1
    monkeypatch.setattr(cache, "BUILDER_VERSION", "other")
    assert cache.cache_key({"a": 1.0, "b": [1, 2], "c": "x"}) != k1


def test_damaged_cache_entry_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("TDEM_CACHE_DIR", str(tmp_path))
    body = coarse_body(cache=True)
    first = build_stalk(body, seed=11, cache_dir=None)   # default folder from the environment
    npz = tmp_path / f"{first.info['cache_key']}.npz"
    assert npz.is_file()
    npz.write_bytes(npz.read_bytes()[: npz.stat().st_size // 2])  # as if cut off
    again = build_stalk(body, seed=11, cache_dir=None)
    assert again.info["cache_hit"] is False
    assert np.array_equal(again.position, first.position)
    assert build_stalk(body, seed=11, cache_dir=None).info["cache_hit"] is True


# --------------------------------------------------------------------------- compressed pith


def compressed_body(**kw):
    base = dict(packing="compressed", target_filling_rate=0.33, target_solid_fraction=0.58,
                small=PithMode(0.45e-3, 0.025e-3, 0.896), large=PithMode(0.65e-3, 0.025e-3, 0.104))
    base.update(kw)
    return coarse_body(**base)


@pytest.fixture(scope="module")
def compressed():
    return build_stalk(compressed_body(), seed=3, cache_dir=None)


def test_compressed_pith_reaches_the_filling_rate(compressed):
    p = compressed
    pith = p.region == 2
    # the paper's definition: pith solid over the whole stalk cylinder, computed here from the radii
    rate = sphere_volume(p.radius[pith]).sum() / (math.pi * R1**2 * LENGTH)
    assert rate == pytest.approx(0.33, abs=0.004)   # within one sphere of the target
    assert p.info["filling_rate"] == pytest.approx(rate, rel=1e-12)


def test_compressed_pith_fills_between_the_cortex_spheres_and_stays_inside(compressed):
    p = compressed
    pith = p.region == 2
    rho = np.hypot(p.position[pith, 0], p.position[pith, 1])
    r3 = THICK / 2
    # every pith sphere inside the cortex centre line and the stalk's ends; the bound is a
    # soft (Hertz) wall, so a sphere may press past it by a contact overlap, here below 1e-3 r
    r = p.radius[pith]
    assert np.all(rho + r <= R1 - r3 + 1e-3 * r)
    z = p.position[pith, 2]
    assert np.all(z - r >= -1e-3 * r) and np.all(z + r <= LENGTH + 1e-3 * r)
    # some reach past the inner face of the cortex (the overlap-free pith stops at R1 - 2 r3)
    assert np.any(rho + p.radius[pith] > R1 - 2 * r3 + 0.1 * r3)
    # and touch a cortex sphere: brute force over all cortex-pith pairs
    d = cdist(p.position[pith], p.position[p.region == 1])
    gap = d - p.radius[pith][:, None] - r3
    assert np.count_nonzero(gap.min(axis=1) < 0.01 * r3) > 20


def test_compressed_pith_in_an_elliptical_section_stays_inside_and_balances():
    # the loop's elliptical_section candidate simulates the scene's own (compressed) pith at
    # another aspect: the soft wall follows the ellipse's inward normal
    a, b = 16.27e-3 / 2, 13.83e-3 / 2          # equal area with the 15 mm stalk, aspect 0.85
    p = build_stalk(compressed_body(axes_m=(2 * a, 2 * b)), seed=3, cache_dir=None)
    pith = p.region == 2
    r, r3 = p.radius[pith], THICK / 2
    # independent depth: dense sampling of the stalk ellipse; each sphere stays inside the
    # cortex centre line (depth r3 from the surface) up to a contact overlap
    depth = _ellipse_depth(p.position[pith, :2], a, b)
    inside = (p.position[pith, 0] / a) ** 2 + (p.position[pith, 1] / b) ** 2 < 1
    assert np.all(inside)
    assert np.all(depth - r >= r3 - 1e-3 * r - 1e-9)
    # it fills the whole section, the flat sides and the ends of the long axis: as in the round
    # stalk, spheres there reach past the inner face of the cortex (depth 2 r3)
    past = depth - r < 2 * r3 - 0.1 * r3
    x, y = p.position[pith, 0], p.position[pith, 1]
    assert np.any(past & (np.abs(y) > np.abs(x)))
    assert np.any(past & (np.abs(x) > 2 * np.abs(y)))
    assert p.info["pack_force_imbalance"] <= 0.01
    section = math.pi * a * b
    rate = sphere_volume(r).sum() / (section * LENGTH)
    assert rate == pytest.approx(0.33, abs=0.004)


def test_compressed_pith_is_balanced_with_small_overlaps(compressed):
    p = compressed
    d = cdist(p.position, p.position)
    np.fill_diagonal(d, np.inf)
    overlap = p.radius[:, None] + p.radius[None, :] - d
    ratio = overlap / np.minimum(p.radius[:, None], p.radius[None, :])
    cortex = p.region == 1
    ratio[np.ix_(cortex, cortex)] = -np.inf   # this body's 0.9 mm cortex spheres overlap by design
    # below the jamming point the Hertz quench leaves (almost) no overlap
    assert ratio.max() < 1e-3
    assert p.info["max_pith_overlap_ratio"] == pytest.approx(max(0.0, ratio.max()), rel=1e-9, abs=1e-12)
    assert p.info["pack_force_imbalance"] <= 0.01 or p.info["max_initial_overlap_ratio"] < 1e-3


def test_compressed_pith_deterministic_per_seed(compressed):
    again = build_stalk(compressed_body(), seed=3, cache_dir=None)
    np.testing.assert_array_equal(again.position, compressed.position)
    np.testing.assert_array_equal(again.radius, compressed.radius)
    other = build_stalk(compressed_body(), seed=4, cache_dir=None)
    pith = compressed.region == 2
    assert not np.array_equal(other.position[other.region == 2][:50], compressed.position[pith][:50])


def test_past_jamming_the_pith_overlaps_and_reports_it():
    dense = build_stalk(compressed_body(target_filling_rate=0.42), seed=3, cache_dir=None)
    # above the jamming point the spheres cannot all fit: they overlap, and the info says so
    assert dense.info["filling_rate"] == pytest.approx(0.42, abs=0.004)
    assert dense.info["max_initial_overlap_ratio"] > 0.01
    assert dense.info["mean_initial_overlap_m"] > 0.0


def test_released_stalk_is_free_of_overlaps_at_the_stalks_size():
    grown = build_stalk(compressed_body(target_filling_rate=0.42), seed=3, cache_dir=None)
    rest = build_stalk(compressed_body(target_filling_rate=0.42, release_to_rest=True), seed=3, cache_dir=None)
    assert grown.info["max_initial_overlap_ratio"] > 0.01   # pre-loaded before the release
    d = cdist(rest.position, rest.position)
    np.fill_diagonal(d, np.inf)
    ratio = (rest.radius[:, None] + rest.radius[None, :] - d) / np.minimum(rest.radius[:, None], rest.radius[None, :])
    assert ratio.max() < 1e-4                                 # brute force: no pair left pressing
    # the released stalk grew by its overlaps, and was scaled back to the scene's diameter
    assert rest.info["released_diameter_m"] > 2 * R1
    rho = np.hypot(rest.position[:, 0], rest.position[:, 1])
    assert np.max(rho + rest.radius) == pytest.approx(R1, rel=1e-12)
    z = rest.position[:, 2]
    assert 0.5 * (np.min(z - rest.radius) + np.max(z + rest.radius)) == pytest.approx(LENGTH / 2, abs=1e-12)
    # one scale for every radius, so the same spheres, smaller by it; the filling rate by its cube
    scale = rest.info["release_scale"]
    assert scale < 1.0
    np.testing.assert_allclose(rest.radius, grown.radius * scale, rtol=1e-12)
    assert rest.info["filling_rate"] == pytest.approx(0.42 * scale**3, abs=0.004)
    assert rest.info["grown_filling_rate"] == pytest.approx(grown.info["filling_rate"], rel=1e-12)
    np.testing.assert_array_equal(rest.region, grown.region)


def test_release_needs_the_compressed_packing():
    with pytest.raises(SceneError, match="release_to_rest"):
        build_stalk(coarse_body(release_to_rest=True), seed=3, cache_dir=None)


def test_counts_mode_draws_exact_counts_and_scales_radii_to_the_rate():
    body = compressed_body(small=PithMode(0.45e-3, 0.025e-3, 0.896, count=300),
                           large=PithMode(0.65e-3, 0.025e-3, 0.104, count=35))
    p = build_stalk(body, seed=3, cache_dir=None)
    assert (p.info["n_pith_small"], p.info["n_pith_large"]) == (300, 35)
    pith = p.region == 2
    assert sphere_volume(p.radius[pith]).sum() / (math.pi * R1**2 * LENGTH) == pytest.approx(0.33, rel=1e-9)
    scale = p.info["pith_radius_scale"]
    small = p.radius[pith][p.mode[pith] == 1] / scale
    # unscaled, the radii are the mode's truncated normal
    assert np.all(np.abs(small - 0.45e-3) <= 3 * 0.025e-3 + 1e-12)


def test_into_cortex_needs_the_compressed_packing():
    with pytest.raises(SceneError, match="into_cortex"):
        build_stalk(coarse_body(into_cortex=True), seed=3, cache_dir=None)


def test_initial_pith_pressure_is_the_virial_of_the_hertz_forces():
    from types import SimpleNamespace

    from tdem.prepare import initial_contact_state
    from tdem.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "scenes" / "orss_mini.toml")
    r = np.array([0.4e-3, 0.5e-3, 0.3e-3])
    delta = 2e-6
    x = np.array([[0.0, 0.0, 0.0], [0.9e-3 - delta, 0.0, 0.0], [0.0, 5e-3, 0.0]])
    a = SimpleNamespace(radius=r, position=x, material=np.zeros(3, np.int32), region=np.full(3, 2, np.int8),
                        info={"stalk": {"pith_semi_axes_m": [5e-3, 5e-3], "cortex_radius_m": 1e-3, "length_m": 4e-3}})
    got = initial_contact_state(scene, a)
    # Hertz by hand: E* of two ORSS spheres (E = 2 G (1 + nu)), R* of the pair
    e = 2 * 4.56e6 * 1.4
    e_star = 1.0 / (2 * (1 - 0.4**2) / e)
    r_star = 0.4e-3 * 0.5e-3 / 0.9e-3
    force = 4.0 / 3.0 * e_star * math.sqrt(r_star) * delta**1.5
    volume = math.pi * 6e-3 * 6e-3 * 4e-3      # the cylinder the cortex centres enclose
    assert got["n_overlapping_pairs"] == 1
    assert got["max_initial_overlap_m"] == pytest.approx(delta, rel=1e-9)
    assert got["pith_pressure_Pa"] == pytest.approx(force * (0.9e-3 - delta) / (3 * volume), rel=1e-9)
