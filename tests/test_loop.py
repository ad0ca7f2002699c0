"""tdem loop: planted-effect recovery on synthetic specimens made by tdem itself.

One session fixture simulates, once and in one parallel batch, the loop's
surrogate design on the mini scene (6 packing seeds at the centre; 2 levels
of the base stiffness and one level per in-specimen candidate, each with
the first 2 seeds) and six "measured" packings (seeds 11-16, never used by
the model) with and without two planted in-specimen effects: 36 runs. Each
test then builds specimens from those curves with diameter scatter (sd
0.2 mm) and load-cell noise (sd 0.01 N, about 1 % of the peak), plants at
most one effect the loop is not told about, and checks that the loop names
it, recovers its parameter within the stated tolerance with a 95 % interval
that covers it and cuts the error, adds nothing when nothing was planted,
uses measured diameters instead of fitting one, and names no wrong effect
where it cannot find the planted one.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from tdem.loop import catalogue as cat
from tdem.loop import effects as fx
from tdem.loop import loop as lp
from tdem.loop import report as rp
from tdem.loop import synthetic as syn
from tdem.loop.simcache import SimCache
from tdem.loop.surrogate import build_surrogate

SCENE = "tests/data/loop_mini.toml"   # the earlier mini specimen: see its header
# Long enough that every measured rupture and its 15 % fall, shifted by a planted chain effect,
# lie inside the compared window (0.84 x 7 = 5.88 mm): the loop refuses a shorter one. With
# 6 mm (5.04 mm) the window held them by 0.1-0.2 mm, and any change of the engine's last bits
# moved some packings' falls out of it (the premultiplied bond kernel: a planted toe's rupture
# at 4.71 mm falling at 5.12 mm, a stiff cortex's at 4.55 mm falling at 5.14 mm); with 6.5 mm
# (5.46 mm), the partner-ordered pair tables (2026-12-22): a stiff cortex's rupture at 3.29 mm
# falling slowly, by 15 % only at 5.5 mm.
STOP = "walls.1.stop_displacement=7 mm"
# six packings: five fit, one held out. Packing scatter is large (deformation at rupture sd
# ~0.5 mm between seeds), so four specimens cannot separate softening effects reliably.
MEASURED_SEEDS = (11, 12, 13, 14, 15, 16)
CANDIDATES = ["frame_compliance", "seating_toe", "diameter_scaling", "cortex_stiffness",
              "cortex_strength", "bond_damping", "strength_scatter"]
LEVELS = {"bond.cortex_stiffness_factor": (4.0,), "bond.cortex_strength_factor": (2.0,),
          "bond.damping_ratio": (0.3,), "bond.strength_scatter": (0.6,)}
PLANTED_SPECIMEN = {"none": [], "cortex_stiffness": ["bond.cortex_stiffness_factor=3"],
                    "strength_scatter": ["bond.strength_scatter=0.45"]}


# Six centre packings, as many as the fit specimens and more: the model mean's error is
# sqrt(5 / 6) = 0.91 x the five fit specimens' mean's (with 3, 1.29 x; the loop asks for at
# least as many seeds as fit specimens). With 3, the centre packings 1-3 reach the trigger
# 0.01 mm later than the specimens' packings 11-16, a toe maps that to ~0.03 mm, and the
# planted toe was fitted 0.15-0.22 mm large with intervals that missed it in 6 of 11 cases
# (docs/loop.md, "The trigger zero and the toe"); with 6 the intervals cover it.
CENTRE_SEEDS = (1, 2, 3, 4, 5, 6)
# The planted seating toe (test_planted_seating_toe and the CLI test). With 6 centre seeds
# and 60 replicates, toe gain against the gate's threshold on these specimens (rng 5 / 6):
# 0.6 mm 36.4 / 25.8 named, 17.9 / 18.2 not (p 0.066); 1.0 mm 214 / 17.4 and 93 / 22.5;
# 1.2 mm 261 / 30.1 and 169 / 29.0, sized 1.30 (1.10-1.47) and 1.27 (1.08-1.44) mm.
PLANTED_TOE_MM = 1.2


def _config(cache_dir, **kw):
    # no simulated check (verify_runs 0): the planted cases were sized on the surrogate's verdict
    free = kw.pop("free", "bond.normal_stiffness_per_area=4.0e7:5.2e7")
    return lp.LoopConfig(SCENE, [lp.parse_free(free)], **{
        "candidates": CANDIDATES, "levels": LEVELS, "seeds": CENTRE_SEEDS, "level_seeds": 2, "holdout": 1,
        "cache_dir": str(cache_dir), "base_overrides": (STOP,), "workers": 2,
        "null_replicates": 60, "verify_runs": 0, **kw})


def _measured_sets(planted):
    return [[STOP, f"simulation.seed={s}"] + PLANTED_SPECIMEN[planted] for s in MEASURED_SEEDS]


def _run_batch(scene_path, out_dirs, override_sets):
    # in a spawned worker: one ti.init and one compilation for the whole batch
    from tdem.run import run_ensemble
    from tdem.scene import load_scene

    res = run_ensemble([load_scene(scene_path, list(o)) for o in override_sets], out_dirs)
    return [isinstance(r, dict) and r.get("complete") for r in res]


@pytest.fixture(scope="session")
def sims(tmp_path_factory):
    # TDEM_LOOP_TEST_CACHE=DIR keeps the simulations between sessions (development only)
    cache_dir = os.environ.get("TDEM_LOOP_TEST_CACHE") or tmp_path_factory.mktemp("loop_sims")
    cache = SimCache(cache_dir, workers=2)
    sets = lp.design_runs(_config(cache_dir))
    for planted in PLANTED_SPECIMEN:
        sets += _measured_sets(planted)
    # The runs go into the loop's cache as two batched ensembles (tdem doe run --batch), one per
    # worker process, instead of 33 separate runs: each separate run compiles the kernels again
    # (about half its CPU time on this small segment). On the CPU in f64 a batch member writes
    # bitwise the curve and summary numbers of a separate run (tests/test_ensemble.py), so the
    # loop reads the same curves. The last two runs are left to the cache's own worker pool,
    # and one of them is also run in a batch: its curve must be the pool's, digit for digit.
    import concurrent.futures as cf
    import multiprocessing

    todo = [o for o in dict.fromkeys(map(tuple, sets)) if cache.store.get(cache.key(SCENE, o)) is None]
    batched, pooled = todo[:-2], todo[-2:]
    check = tmp_path_factory.mktemp("loop_batch_check")
    halves = [batched[0::2], batched[1::2]]
    dirs = [[str(cache.store.folder(cache.key(SCENE, o))) for o in h] for h in halves]
    if pooled:
        halves[0] = halves[0] + [pooled[-1]]
        dirs[0] = dirs[0] + [str(check)]
    with cf.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        futs = [pool.submit(_run_batch, SCENE, d, h) for d, h in zip(dirs, halves) if h]
        for f in futs:
            assert all(f.result())
    cache.simulate(SCENE, sets)
    assert cache.runs_done == len(pooled)
    if pooled:
        entry = cache.store.folder(cache.key(SCENE, pooled[-1]))
        assert (check / "curve.csv").read_text() == (entry / "curve.csv").read_text()
    return cache_dir


def _specimens(cache_dir, planted="none", chain=(), rng_seed=5, noise_sd_N=0.01, give_diameter=False):
    curves = SimCache(cache_dir).simulate(SCENE, _measured_sets(planted))
    return specimens_from(curves, planted, chain, rng_seed, noise_sd_N, give_diameter)


def specimens_from(curves, name, chain=(), rng_seed=5, noise_sd_N=0.01, give_diameter=False):
    """"Measured" specimens made from simulated curves as every planted case here makes them
    (also docs/loop_cases/specimen_count.py): diameters from N(15 mm, 0.2 mm), load-cell noise."""
    rng = np.random.default_rng(rng_seed)
    return [syn.make_specimen(f"{name}{i}", c.displacement_mm, c.force_N, rng, 15.0,
                              diameter_sd_mm=0.2, chain=list(chain), noise_sd_N=noise_sd_N,
                              give_diameter=give_diameter)
            for i, c in enumerate(curves)]


def _loop(cache_dir, specimens):
    return lp.run_loop(_config(cache_dir), specimens, log=lambda *a: None)


_REPORTS = {}   # loops that several tests read, run once per session (pytest-xdist: one worker a file)


def _widened_cortex_report(sims):
    # the cortex x 3 with measured diameters and the base range widened as the withheld verdict asks
    if ("widened_cortex", sims) not in _REPORTS:
        cfg = _config(sims, free="bond.normal_stiffness_per_area=4.0e7:6.4e7")
        _REPORTS["widened_cortex", sims] = lp.run_loop(
            cfg, _specimens(sims, planted="cortex_stiffness", give_diameter=True), log=lambda *a: None).report
    return _REPORTS["widened_cortex", sims]


def _assert_error_cut(rep):
    before, after = rep["error_before"], rep["error_after"]
    assert after["fit"]["curve_nrmse"] < before["fit"]["curve_nrmse"]
    # Held out: the loop's standardised chi2 of the held-out specimen. (Its curve NRMSE is
    # dominated by the one packing's own breakage after the peak, and since both curves start
    # at the trigger force the toe's start no longer weighs in: 0.186 before and after.)
    win = next(c for c in rep["candidates"] if c["name"] == rep["effect"])
    assert win["holdout_chi2"] < rep["base"]["holdout_chi2"]
    # The rupture force after agrees with the measured within twice its 1-sd uncertainty (the
    # specimens' and the centre seeds' scatter). Not "no worse than before": a measuring-chain
    # effect leaves the rupture force as it is, but it frees the base stiffness from the lower
    # bound the base fit pinned it to (the toe softens the start), and at the freed stiffness
    # the six centre packings rupture 0.028 N (3 %) above the specimens' packings, where the
    # pinned base model happened to match them (-0.0001 N); the uncertainty is 0.04 N.
    r = rep["residual_after"]["scalars_fit"]["rupture_force_N"]
    assert abs(r["residual"]) <= 2 * r["uncertainty"], r


def _assert_covers(rep, key, truth):
    lo, hi = rep["parameters"][key]["bootstrap"]["interval"]
    # an open end is a parameter fitted at a bound of its range: a limit, not a size
    assert None not in (lo, hi) and lo <= truth <= hi, (rep["parameters"][key]["value"], lo, hi)


def _size_range(rep, name):
    return next(c for c in rep["candidates"] if c["name"] == name)["size_range"]


def _assert_range_covers(rep, name, truth):
    # the sizes the data allow (a profile with the base refitted, at the null gate's threshold)
    sr = _size_range(rep, name)
    assert sr["range"][0] <= truth <= sr["range"][1] and not sr["includes_absent"], sr["range"]
    if rep["effect"] == name:   # a chain effect added: its stated interval is this range, closed
        # (a cap that stopped it is moved, as for the bootstrap: tdem.loop.gate.size_range_inside_caps)
        assert not sr["open_above"] and rep["parameters"][sr["parameter"]]["interval"]["range"] == sr["range"]


# --------------------------------------------------------------------------- cheap parts

def test_catalogue_has_every_required_effect(capsys):
    from tdem.cli import main

    assert main(["loop", "--list-effects"]) == 0
    text = capsys.readouterr().out
    for name in ("frame_compliance", "seating_toe", "diameter_scaling", "elliptical_section",
                 "cortex_stiffness", "cortex_strength", "bond_damping", "strength_scatter"):
        assert f"{name}  [" in text
    assert "residual signature" in text


def test_ellipse_keeps_area_and_platen_gap():
    geo = cat.SceneGeometry(15.0, (0.0, 0.0, 7.5), 1, (0.0, 0.0, 15.02), 0.0)
    c = cat.build_catalogue(geo, 2.0, 1.0)["elliptical_section"]
    ov = c.scene_overrides({"section_aspect": 1.21})
    # 2a = 15 / 1.1, 2b = 15 x 1.1: area pi a b unchanged; top platen 0.02 mm above the new top
    import re

    def mm(o, key):
        assert o.startswith(key + "=")
        return [float(v) for v in re.findall(r'"([-+0-9.eE]+) mm"', o)]

    assert mm(ov[0], "bodies.0.axes") == pytest.approx([15 / 1.1, 16.5], rel=1e-15)
    # resting on the bottom platen (with a 1e-9 mm clearance against rounding)
    assert mm(ov[1], "bodies.0.center") == pytest.approx([0.0, 0.0, 8.25], abs=2e-9)
    assert mm(ov[1], "bodies.0.center")[2] > 8.25
    assert mm(ov[2], "walls.1.point") == pytest.approx([0.0, 0.0, 16.52], abs=1e-12)


@pytest.mark.parametrize("aspect", [0.85, 1.15])
def test_ellipse_overrides_load_on_the_shipped_scenes(aspect):
    # written to 6 digits they put the stalk a rounding error inside the bottom platen, and the
    # compressed pith refused an ellipse: the candidate stopped every default loop
    from tdem.scene import load_scene

    for scene in ("scenes/orss_mini.toml", "scenes/orss_coarse.toml"):
        _, geo = lp.loading_stop_mm(scene, [])
        c = cat.build_catalogue(geo, 2.0, 1.0)["elliptical_section"]
        body = load_scene(scene, overrides=c.scene_overrides({"section_aspect": aspect})).bodies[0]
        a2, b2 = body.axes_m
        assert a2 * b2 == pytest.approx((geo.diameter_mm * 1e-3) ** 2, rel=1e-12)


def test_surrogate_interpolates_between_levels_without_extrapolating():
    grid = np.linspace(0.1, 1.0, 10)
    # force = k x d with k = 1 at the reference 0 and k = 3 at the level 1: linear in between
    curves = [(grid, grid), (grid, 1.1 * grid), (grid, 3.0 * grid)]
    sur = build_surrogate(grid, curves, 2, [("k", 0.0, (1.0,), None)])
    assert np.allclose(sur.centre, 1.05 * grid)
    assert np.allclose(sur.seed_sd, np.std([grid, 1.1 * grid], axis=0, ddof=1))
    assert np.allclose(sur.predict({"k": 0.5}), 1.05 * grid + 1.0 * grid)
    assert np.allclose(sur.predict({"k": 2.0}), sur.predict({"k": 1.0}))   # clipped to the design range


def test_surrogate_averages_paired_differences_over_level_seeds():
    from tdem.loop.surrogate import design_overrides

    grid = np.linspace(0.1, 1.0, 10)
    rows = [("k", 0.0, (1.0,), lambda v: [f"k={v}"])]
    sets = design_overrides(["base"], (1, 2), rows, level_seeds=2)
    assert sets == [["base", "simulation.seed=1"], ["base", "simulation.seed=2"],
                    ["base", "simulation.seed=1", "k=1.0"], ["base", "simulation.seed=2", "k=1.0"]]
    # seed 1 reacts to k = 1 by +1 x grid, seed 2 by +3 x grid: the response is their mean, +2 x grid
    curves = [(grid, grid), (grid, 1.2 * grid), (grid, 2.0 * grid), (grid, 4.2 * grid)]
    sur = build_surrogate(grid, curves, 2, rows, level_seeds=2)
    assert np.allclose(sur.predict({"k": 1.0}), 1.1 * grid + 2.0 * grid)
    # one curve per seed: each seed's centre plus the same mean response
    assert np.allclose(sur.predict_runs({"k": 0.5}), [2.0 * grid, 2.2 * grid])


def test_perturbed_surrogate_draws_each_level_within_the_standard_error_of_its_mean():
    # three level seeds react to k = 1 by +1, +2 and +6 x grid: the response is their mean
    # (+3 x grid) and its error the standard error of a mean of three, sd / sqrt(3) with
    # sd the seeds' sample sd (ddof 1), here sqrt(7) x grid / sqrt(3); the reference stays 0
    grid = np.linspace(0.1, 1.0, 10)
    rows = [("k", 0.0, (1.0,), None)]
    react = np.array([1.0, 2.0, 6.0])
    curves = [(grid, grid)] * 3 + [(grid, (1.0 + r) * grid) for r in react]
    sur = build_surrogate(grid, curves, 3, rows, level_seeds=3)
    rng = np.random.default_rng(0)
    draws = np.array([sur.perturbed(rng).predict({"k": 1.0}) for _ in range(4000)])
    se = react.std(ddof=1) / np.sqrt(3) * grid
    assert np.allclose(draws.mean(0), sur.predict({"k": 1.0}), atol=4 * se.max() / np.sqrt(4000))
    assert np.allclose(draws.std(0), se, rtol=0.05)
    assert np.allclose(sur.perturbed(rng).predict({"k": 0.0}), sur.centre)
    # one level seed: no estimate of the error, the response is left as it is
    one = build_surrogate(grid, curves[:4], 3, rows, level_seeds=1)
    assert np.array_equal(one.perturbed(rng).predict({"k": 1.0}), one.predict({"k": 1.0}))


def test_an_extended_response_continues_its_last_segment_and_a_fit_holds_it_flat():
    # levels 0 (reference), 1 and 3 with reactions 0, +2 and +3 x grid: past 3 the last
    # segment's slope (0.5 per unit) continues, so 4 gives +3.5 and 5 (the extension's end)
    # +4 x grid, beyond it the response holds; without the extension 4 reads as 3
    grid = np.linspace(0.1, 1.0, 10)
    rows = [("k", 0.0, (1.0, 3.0), None)]
    curves = [(grid, grid)] + [(grid, (1.0 + r) * grid) for r in (2.0, 3.0)]
    sur = build_surrogate(grid, curves, 1, rows)
    wide = sur.extended({"k": 5.0})
    assert np.allclose(wide.predict({"k": 4.0}) - sur.centre, 3.5 * grid)
    assert np.allclose(wide.predict({"k": 6.0}) - sur.centre, 4.0 * grid)
    assert np.allclose(wide.predict({"k": 2.0}), sur.predict({"k": 2.0}))
    assert np.allclose(sur.predict({"k": 4.0}) - sur.centre, 3.0 * grid)


def test_rupture_window_needs_the_fall_not_only_the_peak():
    from tdem.errors import DataError

    geo = cat.SceneGeometry(15.0, (0.0, 0.0, 7.5), 1, (0.0, 0.0, 15.02), 0.0)
    cfg = _config("unused")
    d = np.arange(0.0, 6.0, 0.05)   # fewer rows than the 200 bins: the rupture rule sees these samples
    # peak 1 N at 3.9 mm, 50 % fall by 4.0 mm: inside a 5 mm stroke's window (0.84 x 5 = 4.2 mm)
    sharp = np.where(d <= 3.9, d / 3.9, np.maximum(0.5, 1.0 - 5.0 * (d - 3.9)))
    # peak 1 N at 3.0 mm, then a slow decline that reaches the 15 % fall only at 4.5 mm
    slow = np.where(d <= 3.0, d / 3.0, 1.0 - 0.1 * (d - 3.0))
    curves = [(d, sharp), (d, slow)]
    drop = 0.15   # the mini scene's output.rupture_drop_fraction
    sc = [lp.scalars(*c, drop) for c in curves]
    assert sc[0]["rupture_displacement_mm"] == pytest.approx(3.9) and sc[1]["rupture_found"]
    lp._check_rupture_in_range(curves[:1], sc[:1], 4.2, 5.0, cfg, geo, drop)
    with pytest.raises(DataError, match="falls by 15 % only at 4.5 mm.*at least 5.5 mm"):
        lp._check_rupture_in_range(curves, sc, 4.2, 5.0, cfg, geo, drop)
    lp._check_rupture_in_range(curves, sc, 0.84 * 6.0, 6.0, cfg, geo, drop)


def test_recorded_curve_never_moves_back():
    # specimen snaps from 1 N to 0.2 N at s = 1 mm; a 1 N/mm frame in series
    s = np.array([0.0, 0.5, 1.0, 1.01, 1.5])
    f = np.array([0.0, 0.5, 1.0, 0.2, 0.7])
    d, fr = lp.recorded(*fx.apply_chain(s, f, [(fx.FrameCompliance(), {"k_frame_N_per_mm": 1.0})]))
    # u = s + F: 0, 1, 2, 1.21 (crosshead cannot go back: dropped), 2.2
    assert np.allclose(d, [0.0, 1.0, 2.0, 2.2])
    assert np.allclose(fr, [0.0, 0.5, 1.0, 0.7])


def test_improved_scene_writer_round_trips(tmp_path):
    from tdem.scene import load_scene, scene_hash

    ov = [STOP, "bond.cortex_stiffness_factor=2.5", 'bodies.0.axes=["15.5 mm", "14.5 mm"]']
    path = rp.write_scene(SCENE, ov, tmp_path / "s.toml", ["a comment"])
    assert path.read_text().startswith("# a comment")
    assert scene_hash(load_scene(path)) == scene_hash(load_scene(SCENE, ov))


def test_parse_free_rejects_bad_ranges():
    from tdem.errors import DataError

    p = lp.parse_free("bond.normal_stiffness_per_area=3e7:7e7")
    assert (p.lower, p.upper) == (3e7, 7e7)
    for bad in ("bond.normal_stiffness_per_area", "k=7:3", "k=a:b", "k=1"):
        with pytest.raises(DataError):
            lp.parse_free(bad)


# --------------------------------------------------------------------------- planted effects

def test_no_planted_effect_adds_nothing(sims):
    rep = _loop(sims, _specimens(sims)).report
    assert rep["effect"] is None
    assert rep["error_after"] is None
    assert not any(c["significant"] for c in rep["candidates"])
    # the base fit stays near the calibrated stiffness the specimens were made with
    k = rep["base"]["parameters"]["bond.normal_stiffness_per_area"]["value"]
    assert k == pytest.approx(4.61e7, rel=0.1)


def test_planted_seating_toe(sims):
    d_toe = PLANTED_TOE_MM
    chain = [(fx.SeatingToe(), {"d_toe_mm": d_toe})]
    rep = _loop(sims, _specimens(sims, chain=chain)).report
    assert rep["effect"] == "seating_toe"
    assert rep["parameters"]["d_toe_mm"]["value"] == pytest.approx(d_toe, rel=0.2)   # stated tolerance 20 %
    _assert_covers(rep, "d_toe_mm", d_toe)
    _assert_range_covers(rep, "seating_toe", d_toe)
    _assert_error_cut(rep)
    # The toe moves first contact. On the same specimens without noise (packings, diameters),
    # the toe maps a simulated s to sqrt(2 d_toe s) below d_toe / 2, so where the clean record
    # reaches the trigger at c, the toe record reaches it at sqrt(2 d_toe c). Up to 0.02 mm:
    # a "measured" record interpolates the toe-mapped simulation samples (0.05 mm apart)
    # linearly in the recorded displacement, and those chords of the toe's convex start lie
    # above it (0.005-0.011 mm early at 0.6-1.2 mm). With noise the zeros scatter by ~0.03 mm
    # (tests/test_curve.py bounds the rule's noise error).
    f_t = rep["trigger_force_N"]
    zero = lambda s: lp.contact_zeroed(s.displacement_mm, s.force_N, f_t, zero_only=True)  # noqa: E731
    c = np.array([zero(s) for s in _specimens(sims, noise_sd_N=0.0)])
    z = np.array([zero(s) for s in _specimens(sims, chain=chain, noise_sd_N=0.0)])
    assert np.all(np.abs(z - np.sqrt(2 * d_toe * c)) < 0.02), (z, c)


def test_planted_frame_compliance(sims):
    chain = [(fx.FrameCompliance(), {"k_frame_N_per_mm": 2.0})]       # 0.5 mm/N
    rep = _loop(sims, _specimens(sims, chain=chain)).report
    assert rep["effect"] == "frame_compliance"
    assert rep["parameters"]["compliance_mm_per_N"]["value"] == pytest.approx(0.5, rel=0.25)
    _assert_covers(rep, "compliance_mm_per_N", 0.5)
    _assert_range_covers(rep, "frame_compliance", 0.5)
    _assert_error_cut(rep)


def test_planted_cortex_stiffness_with_measured_diameters(sims):
    # Cortex bonds 3x stiffer, every specimen's diameter given (as a --geometry file gives it):
    # diameter_scaling is not a candidate (the issue: D = 16.43 mm was added where the stalks
    # measured 14.9-15.35 mm). Without the effect the base stiffness goes to the upper bound of
    # 4.0e7-5.2e7 N/m^3 and is flagged. cortex_stiffness passes the gate; whether it is added
    # depends on where the joint fit puts the base: inside (5.1e7 with the engine before
    # 2026-12-22), or still at the bound (5.2e7 with the partner-ordered tables and the 7 mm
    # stroke), and then the effect is withheld and the report asks for a wider range, which is
    # the rule (issue 15, item 5). Either way no other effect is named (next test: why it is
    # not named with the range widened).
    rep = _loop(sims, _specimens(sims, planted="cortex_stiffness", give_diameter=True)).report
    assert rep["measured_diameters_mm"] is not None
    assert "diameter_scaling" not in {c["name"] for c in rep["candidates"]}
    assert rep["at_bound"] == ["bond.normal_stiffness_per_area"]
    passed = [c["name"] for c in rep["candidates"] if c["verdict"] == "significant" and c["adequate"]]
    assert passed == ["cortex_stiffness"]
    if rep["effect"] is None:
        assert rep["withheld"].startswith("cortex_stiffness passes the gate, but with it base parameter(s) "
                                          "bond.normal_stiffness_per_area still sit at a bound")
        assert "widen --free and run again (e.g. --free bond.normal_stiffness_per_area=4e+07:6.4e+07)" in rep["withheld"]
    else:
        assert rep["effect"] == "cortex_stiffness" and rep["at_bound_with_effect"] == []
        _assert_error_cut(rep)


def test_planted_cortex_stiffness_is_not_excluded_and_trades_against_the_base(sims):
    # What these curves can say of a 3x stiffer cortex (the next test: they cannot name it): with
    # the base range widened as the withheld verdict asks, nothing is added, and the report says
    # that the cortex factor is not excluded from no effect up to past the planted 3, the base
    # stiffness falling along it from where the base fit put it to the range's lower end. On 20
    # specimens simulated directly the truth scores as a 1.39x base with the cortex 1.48x does
    # (docs/loop_cases/specimen_count.py cortex), so a range this wide is the honest answer.
    rep = _widened_cortex_report(sims)
    assert rep["effect"] is None
    sr = _size_range(rep, "cortex_stiffness")
    assert sr["includes_absent"] and sr["range"][0] == 1.0 and sr["range"][1] >= 3.0, sr["range"]
    key = "bond.normal_stiffness_per_area"
    assert sr["trades_with"] == [key]
    at_one, at_top = sr["others_at_ends"][key]
    assert at_one == pytest.approx(rep["base"]["parameters"][key]["value"], rel=0.02) and at_top < 0.8 * at_one
    text = rp.markdown(rep)
    assert "**Not excluded either**" in text and "cortex_stiffness (bond.cortex_stiffness_factor 1 to" in text
    # on the clean specimens the same table is an upper limit: the 3x cortex is excluded there
    clean = _loop(sims, _specimens(sims, give_diameter=True)).report
    assert _size_range(clean, "cortex_stiffness")["range"][1] < 3.0


@pytest.mark.xfail(strict=True, reason="issue 15, blocked on this (the curves do not identify it): on the mini scene a 3x stiffer cortex and a stiffer base "
                   "leave the same curve. With the base range widened to 4.0e7-6.4e7 N/m^3, as the withheld "
                   "verdict asks, the base alone fits 6.39e7 and the residual is within its null (p 0.16). "
                   "Simulated directly with 20 fit specimens and scored by the loop's objective, the truth "
                   "scores chi2 9.4 on 12 bins, the base 1.63x stiffer with the cortex unchanged 13.2 and the "
                   "base 1.39x stiffer with the cortex 1.48x 9.0: the curves fix a combination, not the factor "
                   "(docs/loop_cases/specimen_count.py cortex; docs/loop.md)")
def test_planted_cortex_stiffness_is_named_once_the_base_range_is_widened(sims):
    assert _widened_cortex_report(sims)["effect"] == "cortex_stiffness"


@pytest.mark.xfail(strict=True, reason="issue 15, blocked on this (the curves do not identify it): since 2026-12-22 not named on this draw (the test above). Before, "
                   "the cortex factor was fitted 2.12 against the planted 3. "
                   "With the surrogate's level error in the bootstrap its interval is 1.03-2.95 (before 1.29-2.84); "
                   "on the rng-6 draw it covers (1.18-3.07). Simulated with 6 seeds, points 0.1 apart in the "
                   "factor score chi2 1.8 and 8.1, so the data do not pin it; a local design around the fit "
                   "chased that noise and was not kept (docs/loop.md)")
def test_planted_cortex_stiffness_interval_covers_the_truth(sims):
    rep = _loop(sims, _specimens(sims, planted="cortex_stiffness", give_diameter=True)).report
    _assert_covers(rep, "bond.cortex_stiffness_factor", 3.0)


def test_planted_strength_scatter_is_not_misattributed(sims):
    # CV 0.45 on five specimens: the base fit (stiffness at 4.0e7) already fits within the
    # null (chi2 ~9 on 12 bins, strength scatter's gain ~5 against a null threshold ~11), so
    # the calibrated gate adds nothing; what it must not do is name another effect.
    rep = _loop(sims, _specimens(sims, planted="strength_scatter")).report
    assert rep["effect"] in (None, "strength_scatter")
    if rep["effect"] is None:
        assert rep["leftover"]["verdict"] == "the residual is within its null"
    else:
        _assert_covers(rep, "bond.strength_scatter", 0.45)


def test_cli_writes_report_plots_and_a_loadable_scene(sims, tmp_path):
    from tdem.cli import main
    from tdem.scene import load_scene

    files = [str(syn.write_csv(tmp_path / f"toe{i}.csv", s)) for i, s in
             enumerate(_specimens(sims, chain=[(fx.SeatingToe(), {"d_toe_mm": PLANTED_TOE_MM})]))]
    out = tmp_path / "out"
    argv = ["loop", "--scene", SCENE, "--measured", *files, "--out", str(out), "--set", STOP,
            "--free", "bond.normal_stiffness_per_area=4.0e7:5.2e7",
            "--effects", "seating_toe,frame_compliance,cortex_stiffness",
            "--levels", "bond.cortex_stiffness_factor=4", "--seeds", ",".join(map(str, CENTRE_SEEDS)), "--level-seeds", "2",
            "--cache", str(sims), "--verify-runs", "0", "--null-replicates", "60"]
    assert main(argv) == 0
    rep = json.loads((out / "loop_report.json").read_text())
    for key in ("effect", "parameters", "error_before", "error_after", "candidates"):
        assert key in rep
    assert rep["effect"] == "seating_toe"
    assert {c["name"] for c in rep["candidates"]} == {"seating_toe", "frame_compliance", "cortex_stiffness"}
    for png in ("curves_before.png", "curves_after.png", "residual.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "seating_toe" in (out / "report.md").read_text()
    scene = load_scene(out / "improved_scene.toml")
    k = rep["refit_base_parameters"]["bond.normal_stiffness_per_area"]
    assert scene.bond.normal_stiffness_per_area_N_per_m3 == pytest.approx(k, rel=1e-6)
    assert not math.isnan(k)


def test_cli_errors_are_one_line(tmp_path, capsys):
    from tdem.cli import main

    assert main(["loop", "--scene", SCENE]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdem: error: tdem loop needs --measured, --out")
    assert err.count("\n") == 1


def test_summary_statistics_loop(sims):
    from tdem.measure.measured import MeasuredSummary, Stat

    specs = _specimens(sims)
    sc = [lp.scalars(s.displacement_mm, s.force_N) for s in specs]
    f = [s["rupture_force_N"] for s in sc]
    d = [s["rupture_displacement_mm"] for s in sc]

    def summary(shift_mm, sd_mm, n):
        return MeasuredSummary("test", n, {
            "rupture_force_N": Stat(float(np.mean(f)), float(np.std(f, ddof=1))),
            "rupture_displacement_mm": Stat(float(np.mean(d)) + shift_mm, sd_mm)})

    quiet = lambda *a: None  # noqa: E731
    rep = lp.run_summary_loop(_config(sims), summary(0.0, float(np.std(d, ddof=1)), len(specs)), log=quiet)
    assert rep["effect"] is None and rep["explaining_candidates"] == []
    # deformation at rupture 0.8 mm *smaller* than the model's, as in the paper: the measuring
    # chain only adds displacement (toe: d_toe / 2, frame: F / k), so it cannot explain it
    rep = lp.run_summary_loop(_config(sims), summary(-0.8, 0.3, 10), log=quiet)
    assert rep["residual"]["rupture_displacement_mm"] < 0
    for name, key in (("seating_toe", "d_toe_mm"), ("frame_compliance", "compliance_mm_per_N")):
        c = next(c for c in rep["candidates"] if c["name"] == name)
        assert c["parameters"][key]["value"] == pytest.approx(0.0, abs=1e-3)
        assert name not in rep["explaining_candidates"]


def _write_exponent_tab(path, specimens, rng, speed_mm_s=0.5, rate_hz=200.0, pre_travel_mm=1.0, dwell_s=1.0):
    """The specimens side by side as a Stable Micro Systems Exponent export: a dwell at the
    start position, travel before the platen touches, and the return stroke; 0.01 N of
    load-cell noise on every row (the specimens themselves are noise-free)."""
    records = {}
    for sp in specimens:
        step = speed_mm_s / rate_hz
        down = np.arange(0.0, pre_travel_mm + sp.displacement_mm[-1], step)
        back = down[-1] - 4 * step * np.arange(1, int(down[-1] / (4 * step)) + 1)     # 4x faster up
        u = np.concatenate([np.zeros(int(dwell_s * rate_hz)), down, back])
        f = np.interp(u - pre_travel_mm, sp.displacement_mm, sp.force_N, left=0.0)
        f[u.size - back.size:] *= np.clip(1 - np.arange(1, back.size + 1) / 20, 0, 1)   # unloads at once
        records[sp.name] = (f + rng.normal(0.0, 0.01, f.size), u, np.arange(u.size) / rate_hz)
    syn.write_exponent_tab(path, records)


def test_loop_reads_an_instrument_export_with_dwell_pre_travel_and_return_stroke(sims, tmp_path):
    # the toe case of the CLI test, written as one Exponent .tab as the texture analyser saves
    # it: the loop cuts each record to its loading branch by itself, keeps the specimens' names
    # and names and sizes the toe as it does on the trimmed CSV curves
    specs = _specimens(sims, chain=[(fx.SeatingToe(), {"d_toe_mm": PLANTED_TOE_MM})], noise_sd_N=0.0)
    specs = [syn.Specimen(f"ORSS {i + 1}", s.source_file, s.displacement_mm, s.force_N) for i, s in enumerate(specs)]
    tab = tmp_path / "orss.tab"
    _write_exponent_tab(tab, specs, np.random.default_rng(7))
    out = tmp_path / "out"
    from tdem.cli import main

    argv = ["loop", "--scene", SCENE, "--measured", str(tab), "--out", str(out), "--set", STOP,
            "--free", "bond.normal_stiffness_per_area=4.0e7:5.2e7",
            "--effects", "seating_toe,frame_compliance,cortex_stiffness",
            "--levels", "bond.cortex_stiffness_factor=4", "--seeds", ",".join(map(str, CENTRE_SEEDS)),
            "--level-seeds", "2", "--cache", str(sims), "--verify-runs", "0", "--null-replicates", "60"]
    assert main(argv) == 0
    rep = json.loads((out / "loop_report.json").read_text())
    assert sorted(rep["contact_zero_mm"]) == [f"ORSS {i}" for i in range(1, 7)]
    # what the import cut: first contact lies the 1 mm of pre-travel plus the toe's own delay
    # into each record (sqrt(2 d_toe c) for a clean zero c of 0.05-0.07 mm at that specimen's 2 %
    # trigger: 0.35-0.41 mm), and the whole return stroke goes
    from tdem.measure.measured import read_measured

    read = read_measured([tab])
    assert [sp.name for sp in read] == [sp.name for sp in specs]
    for sp, made in zip(read, specs):
        cut = sp.cut
        assert 1.3 < cut["pre_contact_travel_mm"] < 1.45, (sp.name, cut)
        # the return stroke runs back to within one row (0.01 mm) of the start position
        assert cut["return_stroke_mm"] == pytest.approx(1.0 + made.displacement_mm[-1], abs=0.02), (sp.name, cut)
    assert rep["effect"] == "seating_toe"
    assert rep["parameters"]["d_toe_mm"]["value"] == pytest.approx(PLANTED_TOE_MM, rel=0.2)
    _assert_covers(rep, "d_toe_mm", PLANTED_TOE_MM)
    assert "ORSS 6" in (out / "report.md").read_text()


def test_uncatalogued_load_cell_gain_is_not_given_a_catalogue_name(sims):
    # a load cell that reads F (1 + 0.15 F / 1 N), an effect the catalogue does not hold: the
    # loop must not pass it off as one that it does. The base fit takes it up as a stiffer
    # stalk (the readings grow faster than the force), so the fitted stiffness lies above the
    # same specimens' without the gain. (The residual after it is within its null, p 0.13-0.14
    # on draws 5 and 6: at 1 % noise on five specimens the curvature of the gain is not
    # resolved; docs/loop.md.)
    import dataclasses

    clean = _specimens(sims)
    gained = [dataclasses.replace(s, force_N=s.force_N * (1 + 0.15 * s.force_N)) for s in clean]
    rep = _loop(sims, gained).report
    assert rep["effect"] is None and rep["withheld"] is None, (rep["effect"], rep["withheld"])
    key = "bond.normal_stiffness_per_area"
    k_clean = _loop(sims, clean).report["base"]["parameters"][key]["value"]
    assert rep["base"]["parameters"][key]["value"] > k_clean


def _frame_and_toe_report(sims):
    # one loop for the three tests that read it (the report is only read)
    if ("frame_and_toe", sims) not in _REPORTS:
        chain = [(fx.SeatingToe(), {"d_toe_mm": PLANTED_TOE_MM}), (fx.FrameCompliance(), {"k_frame_N_per_mm": 1 / 0.3})]
        _REPORTS["frame_and_toe", sims] = _loop(sims, _specimens(sims, chain=chain)).report
    return _REPORTS["frame_and_toe", sims]


def test_two_chain_effects_at_once_name_no_wrong_effect(sims):
    # frame 0.3 mm/N and a 1.2 mm toe together: whatever is named is one of the two
    rep = _frame_and_toe_report(sims)
    pair = {"seating_toe", "frame_compliance"}
    assert rep["effect"] in pair
    assert rep["second_effect"] is None or rep["second_effect"]["name"] in pair - {rep["effect"]}


def test_two_chain_effects_at_once_the_second_is_not_excluded_beside_the_first(sims):
    # What five specimens can say of the frame beside the toe (the next test: they cannot name
    # it): the sizes of a second effect the data allow beside the toe reach past the planted
    # 0.3 mm/N from no frame at all, the toe falling along them from the size that holds the
    # frame's share towards the planted 1.2 mm
    rep = _frame_and_toe_report(sims)
    assert rep["effect"] == "seating_toe"
    sr = rep["leftover"]["second_size_ranges"]["frame_compliance"]
    assert sr["includes_absent"] and sr["range"][1] >= 0.3, sr["range"]
    assert "d_toe_mm" in sr["trades_with"]
    toe_alone, toe_with_most_frame = sr["others_at_ends"]["d_toe_mm"]
    assert toe_alone == pytest.approx(rep["parameters"]["d_toe_mm"]["value"], rel=0.02)
    assert toe_with_most_frame < PLANTED_TOE_MM < toe_alone
    assert "Beside seating_toe, the sizes of a second effect the data allow" in rp.markdown(rep)


@pytest.mark.xfail(strict=True, reason="issue 15, blocked on this (the curves do not identify it): on five specimens the pair is not told apart from a "
                   "larger toe: the toe is named (1.6 mm, the frame's share in its size). On fresh packings the "
                   "frame is added as the second effect, sized within its sd of 0.3 mm/N, in 0 of 6 draws with 5 "
                   "fit specimens, 2 of 6 with 10, and 0-3 of 3 with 12-20 depending on the centre packings "
                   "(docs/loop_cases/specimen_count.py pair; docs/loop.md)")
def test_two_chain_effects_at_once_are_both_named(sims):
    rep = _frame_and_toe_report(sims)
    assert {rep["effect"], (rep["second_effect"] or {}).get("name")} == {"seating_toe", "frame_compliance"}
