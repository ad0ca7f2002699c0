"""tdem loop on tdem's own mini compressions: what must hold on every draw.

Bond breaking is chaotic: a change of the engine's last bits (another CPU, another particle
order) is a new random draw of every packing, design run and "measured" specimen. So these
tests assert only what holds on every draw of the same physics: a complete report, plumbing
that reads and writes what it says, the chain's exact effect on a record (the toe's zero,
the importer's cut), the direction of a trade, and no confidently wrong effect. How often the
loop names a planted effect and how often its interval covers the size are rates, claimed over
independent draws against a stated binomial bound in tests/test_loop_analytic.py and measured
out of sample in docs/loop.md. tests/test_loop_last_bits.py runs every test here again with
the engine's last bits changed (the spheres numbered along a space-filling curve).

One session fixture simulates, once and in one parallel batch, the loop's surrogate design on
the mini scene (6 packing seeds at the centre; 2 levels of the base stiffness and one level per
in-specimen candidate, each with the first 2 seeds) and six "measured" packings (seeds 11-16,
never used by the model) with and without a 3x stiffer cortex: 30 runs. Each test then puts
those curves on the test rig of tests/planted.py (written from a rig's physics, not with the
loop's own chain code): diameter scatter (sd 0.2 mm), load-cell noise (sd 0.01 N, about 1 % of
the peak), and at most one planted effect the loop is not told about.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np
import pytest

import planted as planted_rig
from loop_claims import STIFFENING, assert_complete, assert_gain_answer, assert_not_confidently_wrong
from tdem.loop import catalogue as cat
from tdem.loop import effects as fx
from tdem.loop import loop as lp
from tdem.loop import report as rp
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
# the in-specimen plantings of docs/loop_cases (mini_cases.py simulates what it lacks); the
# fixture simulates the ones the tests read
PLANTED_SPECIMEN = {"none": [], "cortex_stiffness": ["bond.cortex_stiffness_factor=3"],
                    "strength_scatter": ["bond.strength_scatter=0.45"]}
TESTED_PLANTINGS = ("none", "cortex_stiffness")
# Overrides that change the engine's last bits and not its physics: none here;
# tests/test_loop_last_bits.py runs these tests with the spheres in space-filling-curve order.
LAST_BITS: tuple = ()


# Six centre packings, as many as the fit specimens and more: the model mean's error is
# sqrt(5 / 6) = 0.91 x the five fit specimens' mean's (with 3, 1.29 x; the loop asks for at
# least as many seeds as fit specimens).
CENTRE_SEEDS = (1, 2, 3, 4, 5, 6)
# The planted seating toe (the toe test, the CLI test and the instrument export). With 6 centre
# seeds and 60 replicates its gain on these specimens was 169-261 against the gate's threshold of
# 29-30 on two draws (rng 5 / 6, 2026-12-23): named on any draw by a margin of 5x and more.
PLANTED_TOE_MM = 1.2


@dataclasses.dataclass(frozen=True)
class Draw:
    """The simulations one session's tests read: where they are cached, and the overrides that
    set the engine's last bits (every run, design and "measured", gets them)."""
    cache_dir: str
    last_bits: tuple = ()


def _config(draw: Draw, **kw):
    # no simulated check (verify_runs 0): the planted cases were sized on the surrogate's verdict
    free = kw.pop("free", "bond.normal_stiffness_per_area=4.0e7:5.2e7")
    return lp.LoopConfig(SCENE, [lp.parse_free(free)], **{
        "candidates": CANDIDATES, "levels": LEVELS, "seeds": CENTRE_SEEDS, "level_seeds": 2, "holdout": 1,
        "cache_dir": str(draw.cache_dir), "base_overrides": (STOP, *draw.last_bits), "workers": 2,
        "null_replicates": 60, "verify_runs": 0, **kw})


def _measured_sets(planted, last_bits=()):
    return [[STOP, *last_bits, f"simulation.seed={s}"] + PLANTED_SPECIMEN[planted] for s in MEASURED_SEEDS]


def _run_batch(scene_path, out_dirs, override_sets):
    # in a spawned worker: one ti.init and one compilation for the whole batch
    from tdem.run import run_ensemble
    from tdem.scene import load_scene

    res = run_ensemble([load_scene(scene_path, list(o)) for o in override_sets], out_dirs)
    return [isinstance(r, dict) and r.get("complete") for r in res]


def simulate_draw(tmp_path_factory, last_bits=()) -> Draw:
    """Simulate the design and the measured packings of one draw (the module docstring)."""
    # TDEM_LOOP_TEST_CACHE=DIR keeps the simulations between sessions (development only)
    cache_dir = os.environ.get("TDEM_LOOP_TEST_CACHE") or str(tmp_path_factory.mktemp("loop_sims"))
    draw = Draw(cache_dir, tuple(last_bits))
    cache = SimCache(cache_dir, workers=2)
    sets = lp.design_runs(_config(draw))
    for planted in TESTED_PLANTINGS:
        sets += _measured_sets(planted, draw.last_bits)
    # The runs go into the loop's cache as two batched ensembles (tdem doe run --batch), one per
    # worker process, instead of separate runs: each separate run compiles the kernels again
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
    return draw


@pytest.fixture(scope="session")
def sims(tmp_path_factory):
    return simulate_draw(tmp_path_factory, LAST_BITS)


def _specimens(draw: Draw, planted="none", rig=None, rng_seed=5, noise_sd_N=0.01, give_diameter=False, gain=0.0):
    curves = SimCache(draw.cache_dir).simulate(SCENE, _measured_sets(planted, draw.last_bits))
    return specimens_from(curves, planted, rig, rng_seed, noise_sd_N, give_diameter, gain)


def specimens_from(curves, name, rig=None, rng_seed=5, noise_sd_N=0.01, give_diameter=False, gain=0.0):
    """"Measured" specimens made from simulated curves as every planted case here makes them
    (also docs/loop_cases/specimen_count.py): the test rig of tests/planted.py, diameters from
    N(15 mm, 0.2 mm), load-cell noise; ``rig`` sets its frame_mm_per_N and toe_mm."""
    rng = np.random.default_rng(rng_seed)
    return [planted_rig.specimen(f"{name}{i}", c.displacement_mm, c.force_N, rng, noise_sd_N=noise_sd_N,
                                 give_diameter=give_diameter, gain_per_N=gain, **(rig or {}))
            for i, c in enumerate(curves)]


def _loop(draw: Draw, specimens, **kw):
    return lp.run_loop(_config(draw, **kw), specimens, log=lambda *a: None)


_REPORTS = {}   # loops that several tests read, run once per session (pytest-xdist: one worker a file)


def _once(name, draw, make):
    if (name, draw) not in _REPORTS:
        _REPORTS[name, draw] = make()
    return _REPORTS[name, draw]


def _size_range(rep, name):
    return next(c for c in rep["candidates"] if c["name"] == name)["size_range"]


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


def test_perturbed_surrogate_draws_each_level_as_a_t_about_its_mean():
    # three level seeds react to k = 1 by +1, +2 and +6 x grid: the response is their mean
    # (+3 x grid) and its standard error sd / sqrt(3), sd the seeds' sample sd (ddof 1), here
    # sqrt(7) x grid / sqrt(3). Three seeds know that error to 2 degrees of freedom, so a draw
    # is the mean plus a Student t with 2 of them times the standard error; the reference stays 0
    from scipy.stats import t as student_t

    grid = np.linspace(0.1, 1.0, 10)
    rows = [("k", 0.0, (1.0,), None)]
    react = np.array([1.0, 2.0, 6.0])
    curves = [(grid, grid)] * 3 + [(grid, (1.0 + r) * grid) for r in react]
    sur = build_surrogate(grid, curves, 3, rows, level_seeds=3)
    rng = np.random.default_rng(0)
    draws = np.array([sur.perturbed(rng).predict({"k": 1.0}) for _ in range(8000)])
    se = react.std(ddof=1) / np.sqrt(3) * grid
    z = (draws - sur.predict({"k": 1.0})) / se          # the same t at every grid point
    assert np.allclose(z, z[:, :1], atol=1e-9)
    q = np.quantile(z[:, 0], [0.1, 0.25, 0.5, 0.75, 0.9])
    # the t_2 quantiles -1.886, -0.816, 0, 0.816, 1.886; 8000 draws know them to about 0.05
    np.testing.assert_allclose(q, student_t.ppf([0.1, 0.25, 0.5, 0.75, 0.9], 2), atol=0.08)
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
    cfg = _config(Draw("unused"))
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

def test_no_planted_effect_writes_a_complete_report_and_names_nothing_confidently(sims):
    rep = _loop(sims, _specimens(sims)).report
    assert_complete(rep)
    assert_not_confidently_wrong(rep, {})
    k = rep["base"]["parameters"]["bond.normal_stiffness_per_area"]["value"]
    assert 4.0e7 <= k <= 5.2e7


def test_planted_seating_toe(sims):
    rep = _loop(sims, _specimens(sims, rig={"toe_mm": PLANTED_TOE_MM})).report
    assert_complete(rep)
    assert rep["effect"] == "seating_toe"        # a gain of 5x its threshold and more (PLANTED_TOE_MM)
    assert_not_confidently_wrong(rep, {"d_toe_mm": PLANTED_TOE_MM})
    # a chain effect's stated interval is its allowed sizes, closed (a cap that stopped them is
    # moved, as for the bootstrap: tdem.loop.gate.size_range_inside_caps)
    sr = _size_range(rep, "seating_toe")
    assert not sr["includes_absent"] and not sr["open_above"]
    assert rep["parameters"]["d_toe_mm"]["interval"]["range"] == sr["range"]
    # The toe moves first contact. On the same specimens without noise (packings, diameters),
    # the rig seats the platen as s = u^2 / (2 d_toe) below d_toe, so where the clean record
    # reaches the trigger at c, the toe record reaches it at sqrt(2 d_toe c). Up to 0.02 mm: a
    # record interpolates the simulation samples (0.05 mm apart) linearly in the crosshead's
    # travel, and those chords of the toe's convex start lie above it.
    f_t = rep["trigger_force_N"]
    zero = lambda s: lp.contact_zeroed(s.displacement_mm, s.force_N, f_t, zero_only=True)  # noqa: E731
    c = np.array([zero(s) for s in _specimens(sims, noise_sd_N=0.0)])
    z = np.array([zero(s) for s in _specimens(sims, rig={"toe_mm": PLANTED_TOE_MM}, noise_sd_N=0.0)])
    assert np.all(np.abs(z - np.sqrt(2 * PLANTED_TOE_MM * c)) < 0.02), (z, c)


def test_planted_frame_compliance(sims):
    rep = _loop(sims, _specimens(sims, rig={"frame_mm_per_N": 0.5})).report
    assert_complete(rep)
    assert_not_confidently_wrong(rep, {"compliance_mm_per_N": 0.5})
    # a gain of 74 against the gate's threshold of 15 (2026-12-24, AMD EPYC Zen 5): named by a
    # margin of 5x
    assert rep["effect"] == "frame_compliance"


def _cortex_report(sims):
    return _once("cortex", sims, lambda: _loop(sims, _specimens(sims, planted="cortex_stiffness",
                                                                 give_diameter=True)).report)


def _widened_cortex_report(sims):
    # the cortex x 3 with measured diameters and the base range widened as the withheld verdict asks
    return _once("widened_cortex", sims, lambda: _loop(
        sims, _specimens(sims, planted="cortex_stiffness", give_diameter=True),
        free="bond.normal_stiffness_per_area=4.0e7:6.4e7").report)



def test_planted_cortex_stiffness_with_measured_diameters(sims):
    # Cortex bonds 3x stiffer, every specimen's diameter given (as a --geometry file gives it):
    # diameter_scaling is not a candidate. Whether the base ends at its upper bound, whether the
    # cortex is then withheld or named, is a draw's (docs/loop.md: the curves fix a combination of
    # the base and the cortex, not the factor). What holds on every draw: no other kind of effect
    # is named, nothing named is confidently wrong, and a withheld effect says how to go on.
    rep = _cortex_report(sims)
    assert_complete(rep)
    assert rep["measured_diameters_mm"] is not None
    assert "diameter_scaling" not in {c["name"] for c in rep["candidates"]}
    assert rep["effect"] in STIFFENING | {None}
    assert_not_confidently_wrong(rep, {"bond.cortex_stiffness_factor": 3.0})
    if rep["withheld"] and "still sit at a bound" in rep["withheld"]:
        assert rep["at_bound_with_effect"] and "widen --free and run again (e.g. --free " in rep["withheld"]
    if rep["trading_effects"]:   # two effects inside the specimen explain the same curves: neither named
        assert rep["effect"] is None and "they trade" in rep["withheld"]
        assert "**They trade**" in rp.markdown(rep)


@pytest.mark.parametrize("report", [_cortex_report, _widened_cortex_report], ids=["range", "widened"])
def test_the_cortex_sizes_the_data_allow_are_reported_with_what_trades_along_them(sims, report):
    # Where the cortex factor is fixed only in combination with the base, the report says which
    # base values go with the ends of the factor's allowed range, and those lie in the base's
    # range; a factor the data do not exclude from "no effect" is named in "Not excluded either".
    # (Whether the 3x cortex is named, and how wide its range is, is a draw's: docs/loop.md.)
    rep = report(sims)
    assert_complete(rep)
    assert_not_confidently_wrong(rep, {"bond.cortex_stiffness_factor": 3.0})
    sr = _size_range(rep, "cortex_stiffness")
    assert 1.0 <= sr["range"][0] <= sr["range"][1]
    free = rep["base"]["parameters"]
    for key in sr["trades_with"]:
        lo, hi = free[key]["bounds"]
        assert all(lo <= v <= hi for v in sr["others_at_ends"][key]), (key, sr["others_at_ends"][key])
    if rep["effect"] is None and sr["includes_absent"]:
        text = rp.markdown(rep)
        assert "**Not excluded either**" in text and "cortex_stiffness (bond.cortex_stiffness_factor 1 to" in text


def _cli_argv(draw: Draw, measured, out):
    """`tdem loop` on these files as the CLI tests run it: the toe's candidates, the draw's
    simulations and last bits."""
    return ["loop", "--scene", SCENE, "--measured", *measured, "--out", str(out), "--set", STOP,
            *[a for o in draw.last_bits for a in ("--set", o)],
            "--free", "bond.normal_stiffness_per_area=4.0e7:5.2e7",
            "--effects", "seating_toe,frame_compliance,cortex_stiffness",
            "--levels", "bond.cortex_stiffness_factor=4", "--seeds", ",".join(map(str, CENTRE_SEEDS)),
            "--level-seeds", "2", "--cache", str(draw.cache_dir), "--verify-runs", "0", "--null-replicates", "60"]


def test_cli_writes_report_plots_and_a_loadable_scene(sims, tmp_path):
    from tdem.cli import main
    from tdem.scene import load_scene

    files = [str(planted_rig.write_csv(tmp_path / f"toe{i}.csv", s)) for i, s in
             enumerate(_specimens(sims, rig={"toe_mm": PLANTED_TOE_MM}))]
    out = tmp_path / "out"
    assert main(_cli_argv(sims, files, out)) == 0
    rep = json.loads((out / "loop_report.json").read_text())
    assert_complete(rep)
    assert rep["effect"] == "seating_toe"
    assert_not_confidently_wrong(rep, {"d_toe_mm": PLANTED_TOE_MM})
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
    assert "residual" in rep and {c["name"] for c in rep["candidates"]} >= {"seating_toe", "frame_compliance"}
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
    planted_rig.write_exponent_tab(path, records)


def test_loop_reads_an_instrument_export_with_dwell_pre_travel_and_return_stroke(sims, tmp_path):
    # the toe case of the CLI test, written as one Exponent .tab as the texture analyser saves
    # it: the loop cuts each record to its loading branch by itself, keeps the specimens' names
    # and names the toe as it does on the trimmed CSV curves
    import dataclasses as dc

    specs = _specimens(sims, rig={"toe_mm": PLANTED_TOE_MM}, noise_sd_N=0.0)
    specs = [dc.replace(s, name=f"ORSS {i + 1}") for i, s in enumerate(specs)]
    tab = tmp_path / "orss.tab"
    _write_exponent_tab(tab, specs, np.random.default_rng(7))
    out = tmp_path / "out"
    from tdem.cli import main

    assert main(_cli_argv(sims, [str(tab)], out)) == 0
    rep = json.loads((out / "loop_report.json").read_text())
    assert sorted(rep["contact_zero_mm"]) == [f"ORSS {i}" for i in range(1, 7)]
    # What the import cut: first contact lies the 1 mm of pre-travel plus that record's own
    # first contact into it. Independently: where the noise-free record first reaches its own
    # 2 % trigger (2 % of its largest force), by linear interpolation; the 0.01 N of noise
    # moves the rule's zero by ~0.03 mm on the toe's slow start (tests/test_curve.py bounds
    # the rule's noise error), so within 0.06 mm. The whole return stroke goes.
    from tdem.measure.measured import read_measured

    read = read_measured([tab])
    assert [sp.name for sp in read] == [sp.name for sp in specs]
    for sp, made in zip(read, specs):
        f, d = made.force_N, made.displacement_mm
        j = int(np.nonzero(f >= 0.02 * f.max())[0][0])
        own = d[j - 1] + (0.02 * f.max() - f[j - 1]) / (f[j] - f[j - 1]) * (d[j] - d[j - 1])
        assert sp.cut["pre_contact_travel_mm"] == pytest.approx(1.0 + own, abs=0.06), (sp.name, sp.cut, own)
        # the return stroke runs back to within one row (0.01 mm) of the start position
        assert sp.cut["return_stroke_mm"] == pytest.approx(1.0 + made.displacement_mm[-1], abs=0.02), (sp.name, sp.cut)
    assert_complete(rep)
    assert rep["effect"] == "seating_toe"
    assert_not_confidently_wrong(rep, {"d_toe_mm": PLANTED_TOE_MM})
    assert "ORSS 6" in (out / "report.md").read_text()


def test_uncatalogued_load_cell_gain_gets_the_documented_answer(sims):
    # F (1 + 0.15 F / 1 N) on the clean specimens (common random numbers: the same diameters and
    # noise). The readings grow faster than the force, so the base fit is at least as stiff as
    # on the same specimens without the gain (strictly, where neither fit is at a bound).
    clean = _loop(sims, _specimens(sims)).report
    rep = _loop(sims, _specimens(sims, gain=0.15)).report
    assert_gain_answer(rep)
    key = "bond.normal_stiffness_per_area"
    k_gain, k_clean = (r["base"]["parameters"][key] for r in (rep, clean))
    assert k_gain["value"] >= k_clean["value"]
    if not (k_gain["at_bound"] or k_clean["at_bound"]):
        assert k_gain["value"] > k_clean["value"]


def _frame_and_toe_report(sims):
    return _once("frame_and_toe", sims, lambda: _loop(
        sims, _specimens(sims, rig={"toe_mm": PLANTED_TOE_MM, "frame_mm_per_N": 0.3})).report)


def test_two_chain_effects_at_once_name_no_wrong_effect(sims):
    # frame 0.3 mm/N and a 1.2 mm toe together: whatever is named is one of the two (whether
    # the second is named too is a rate: 0 of 6 draws with five fit specimens, docs/loop.md)
    rep = _frame_and_toe_report(sims)
    assert_complete(rep)
    pair = {"seating_toe", "frame_compliance"}
    assert rep["effect"] in pair
    assert rep["second_effect"] is None or rep["second_effect"]["name"] in pair - {rep["effect"]}


def test_two_chain_effects_at_once_the_second_trades_against_the_first(sims):
    # Physics, on every draw: beside the toe, more frame compliance needs less toe for the same
    # curves, so where the toe moves along the frame sizes the data allow it falls along them
    rep = _frame_and_toe_report(sims)
    if rep["effect"] != "seating_toe":
        pytest.skip("the frame was named first on this draw; the toe-first trade does not apply")
    sr = rep["leftover"]["second_size_ranges"]["frame_compliance"]
    toe_alone, toe_with_most_frame = sr["others_at_ends"]["d_toe_mm"]
    assert toe_alone == pytest.approx(rep["parameters"]["d_toe_mm"]["value"], rel=0.02)
    if sr["range"][1] - sr["range"][0] > 0.05 and "d_toe_mm" in sr["trades_with"]:
        assert toe_with_most_frame < toe_alone
    assert "Beside seating_toe, the sizes of a second effect the data allow" in rp.markdown(rep)
