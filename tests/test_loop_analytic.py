"""tdem loop on an analytic stand-in for the simulator: the statistics, gates and report.

The loop's decisions (the null gate, the bound flag, the simulated check,
the report when nothing is added) do not depend on the DEM: they depend on
curves, their scatter and the surrogate. Here the loop's own simulation
cache and executor get an injected runner: an analytic "simulator" whose
curve depends on the same scene keys the loop sets (bond stiffness, cortex
factors, strength scatter, seed), with packing scatter from the seed. The specimens come from the same analytic
model with other seeds (the loop's model never sees them), diameter
scatter, 0.7 % force noise, and at most one planted effect. Everything runs
in seconds and does not depend on the mini scene's force level (the lead
changes it); the scene file is read only for its geometry and stroke.
"""
from __future__ import annotations

import json
import math
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest

import planted as planted_rig
from loop_claims import assert_gain_answer, assert_not_confidently_wrong
from tdem.measure.measured import Specimen

from tdem import io as tio
from tdem.output.curve import write_curve
from tdem.loop import loop as lp
from tdem.loop import report as rp
from tdem.runs.summary import RunSummary

SCENE = "scenes/orss_mini.toml"
STOP = "walls.1.stop_displacement=6 mm"
K_REF = 4.61e7
CANDIDATES = ["frame_compliance", "seating_toe", "diameter_scaling", "cortex_stiffness", "strength_scatter"]
LEVELS = {"bond.cortex_stiffness_factor": (4.0,), "bond.strength_scatter": (0.6,)}


def _num(text):
    return float(re.match(r"\s*([-+0-9.eE]+)", text).group(1))


def analytic_curve(overrides):
    """(displacement mm, force N) of the stand-in simulator for these --set overrides."""
    ov = dict(o.split("=", 1) for o in overrides)
    seed = int(ov.get("simulation.seed", 1))
    z = np.random.default_rng(1000 + seed).standard_normal(4)
    kn = _num(ov.get("bond.normal_stiffness_per_area", str(K_REF))) / K_REF
    c = _num(ov.get("bond.cortex_stiffness_factor", "1"))
    sc = _num(ov.get("bond.strength_scatter", "0"))
    stop = _num(ov.get("walls.1.stop_displacement", "6 mm"))
    k = 0.6 * kn ** 0.9 * (1 + 0.05 * z[0])
    if "bodies.0.axes" in ov:   # elliptical section (catalogue override): transverse, loaded axis
        two_a, two_b = (_num(x.strip(' "')) for x in ov["bodies.0.axes"].strip("[]").split(","))
        k *= (two_b / two_a) ** -1.2      # loaded across the short axis: stiffer (catalogue: +23 % at 0.85)
    d_r = 2.8 * (1 + 0.06 * z[1]) * kn ** -0.3 * (1 - 0.4 * sc)
    u = np.arange(0.0, stop + 1e-9, 0.01)
    s = np.clip(u - 0.02, 0.0, None)                   # 0.02 mm gap to the top platen

    def loading(x):
        f = k * x * (1 - 0.5 * np.exp(-x / 0.4)) + 0.08 * k * (c - 1) * np.clip(x - 0.8, 0, None) ** 2
        f = f * (1 + 0.03 * np.sin(3 * x + z[2]))      # packing-specific waviness
        return f * (1 - 0.15 * sc * np.exp(-np.abs(d_r - x) / 0.3))

    p = loading(d_r)
    f = np.where(s <= d_r, loading(s),
                 np.where(s <= d_r + 0.1, p * (1 - 4.0 * (s - d_r)), 0.6 * p + 0.2 * k * (s - d_r - 0.1)))
    return u, f




def analytic_runner(spec, out_dir, force_scale=1.0):
    """The stand-in simulator as a run: the curve.csv and summary.json a real run writes."""
    d, f = analytic_curve(spec.overrides)
    f = force_scale * f
    write_curve(out_dir / "curve.csv", ((0.0, x, y, 0, 0.0) for x, y in zip(d, f)))
    summary = RunSummary(complete=True, scene_path=spec.scene_path, peak_force_N=float(f.max()))
    tio.write_json(out_dir / "summary.json", summary.to_dict())
    return summary


_FOLDER = []


def _cache_folder():
    """One cache folder per test session (the fixture sets it; a script gets a temporary one)."""
    if not _FOLDER:
        _FOLDER.append(tempfile.mkdtemp(prefix="tdem-analytic-cache-"))
    return _FOLDER[0]


@pytest.fixture(autouse=True)
def analytic_cache_folder(tmp_path_factory):
    if not _FOLDER:
        _FOLDER.append(str(tmp_path_factory.mktemp("analytic_cache")))


def specimens(planted=(), rig=None, seeds=range(11, 17), rng_seed=5, gain=None):
    """Stand-in curves of packings ``seeds`` (with the in-specimen ``planted`` overrides) put on
    the test rig of tests/planted.py: diameters N(15 mm, 0.2 mm), 0.01 N load-cell noise, and the
    rig's frame compliance and seating toe (``rig``: frame_mm_per_N, toe_mm) and load-cell gain
    (``gain``: F (1 + gain F / 1 N), not in the catalogue)."""
    rng = np.random.default_rng(rng_seed)
    out = []
    for s in seeds:
        d, f = analytic_curve([STOP, f"simulation.seed={s}", *planted])
        out.append(planted_rig.specimen(f"s{s}", d, f, rng, gain_per_N=gain or 0.0, **(rig or {})))
    return out


def config(free="bond.normal_stiffness_per_area=3.5e7:6.0e7", **kw):
    kw.setdefault("null_replicates", 40)
    kw.setdefault("runner", analytic_runner)       # the stand-in simulator, injected
    kw.setdefault("cache_dir", _cache_folder())
    kw.setdefault("workers", 1)
    kw.setdefault("levels", LEVELS)                # fewer design levels than the catalogue's: faster
    kw.setdefault("seeds", (1, 2, 3, 4, 5, 6))
    kw.setdefault("level_seeds", 2)
    return lp.LoopConfig(SCENE, [lp.parse_free(free)], candidates=CANDIDATES, holdout=1,
                         base_overrides=(STOP,), **{"verify_runs": 1, **kw})


def run(specs, **kw):
    return lp.run_loop(config(**kw), specs, log=lambda *a: None)


# --------------------------------------------------------------------------- never a traceback

def test_no_effect_writes_a_complete_report(tmp_path):
    # before: plot_curves(after=True) read res.final_fit.curve with final_fit None and raised
    # AttributeError, so report.md and loop_report.json were never written
    res = run(specimens())
    assert res.final_fit is None
    rep = rp.write_outputs(res, config(), tmp_path)
    assert rep["effect"] is None
    for name in ("report.md", "loop_report.json", "curves_before.png", "curves_after.png", "residual.png",
                 "fitted_scene.toml"):
        assert (tmp_path / name).stat().st_size > 0, name
    doc = json.loads((tmp_path / "loop_report.json").read_text())
    assert doc["effect"] is None and doc["leftover"]["verdict"]
    text = (tmp_path / "report.md").read_text()
    assert "no effect added" in text and "Null gate" in text and "trigger force" in text
    # every candidate's allowed sizes, in the JSON and as a table row each
    assert all(c["size_range"]["includes_absent"] for c in doc["candidates"])
    table = text.split("## Sizes the data allow", 1)[1]
    assert all(f"| {c['name']} |" in table for c in doc["candidates"])


# --------------------------------------------------------------------------- one zero

def test_default_centre_seeds_are_twice_the_fit_specimens():
    # issue 15: three centre seeds against five fit specimens gave false discoveries (the model
    # mean's error is shared by every comparison); without --seeds the loop takes 2 x 5 = 10
    from tdem.errors import DataError

    logs = []
    rep = lp.run_loop(config(seeds=None, null_replicates=20), specimens(), log=logs.append).report
    assert rep["seeds"] == list(range(1, 11))
    assert rep["null_gate"]["centre_seeds"] == 10 and rep["null_gate"]["fit_specimens"] == 5
    assert rep["null_gate"]["model_mean_error_over_data_mean_error"] == pytest.approx(np.sqrt(5 / 10))
    assert any("centre seeds 1-10: twice the 5 fit specimens" in str(m) for m in logs)
    assert lp.with_centre_seeds(config(seeds=None), 1, print).seeds == (1, 2, 3)   # at least 3
    with pytest.raises(DataError, match="level_seeds = 5: more than the 4 centre seeds"):
        lp.with_centre_seeds(config(seeds=None, level_seeds=5), 2, print)


def test_model_and_data_share_the_trigger_zero():
    # the same trigger force on both: a curve starts where it crosses it, whatever the platen
    # travel before contact. Sampled every 0.04 mm (151 rows, fewer than the 200 bins, so the
    # rule applies to the samples themselves)
    d, f = analytic_curve([STOP, "simulation.seed=1"])
    d, f = d[::4], f[::4]
    f_t = 0.05
    dz, fz = lp.contact_zeroed(d, f, f_t)
    # independent: the first sample at or above f_t, the crossing by linear interpolation
    j = int(np.nonzero(f >= f_t)[0][0])
    zero = d[j - 1] + (f_t - f[j - 1]) / (f[j] - f[j - 1]) * (d[j] - d[j - 1])
    assert dz[0] == pytest.approx(d[j] - zero, abs=1e-12)
    assert fz[0] == f[j]
    # 0.5 mm more pre-contact travel gives the same zeroed curve
    dz2, fz2 = lp.contact_zeroed(d + 0.5, f, f_t)
    np.testing.assert_allclose(dz2, dz, atol=1e-12)
    # the model's fast path inside the fits is the same rule
    dz3, fz3 = lp._zeroed_coarse(d, f, f_t)
    np.testing.assert_allclose(dz3, dz, atol=1e-12)
    np.testing.assert_allclose(fz3, fz)


# --------------------------------------------------------------------------- no discovery on the null

@pytest.mark.parametrize("rng_seed", [5, 6, 7])
def test_null_adds_nothing(rng_seed):
    # three datasets of the null (packings 11-16, 17-22, 23-28; their own diameters and noise)
    seeds = range(11 + 6 * (rng_seed - 5), 17 + 6 * (rng_seed - 5))
    rep = run(specimens(seeds=seeds, rng_seed=rng_seed)).report
    assert rep["effect"] is None, [(c["name"], c["delta_chi2"], c["verdict"]) for c in rep["candidates"]]
    assert rep["null_gate"]["threshold_delta_chi2"] > 0


def independent_repeat(k, plant=None, **run_kw):
    """Dataset k as a whole new experiment: packings 11 + 6k to 16 + 6k (diameters and noise from
    rng 100 + k) with ``plant`` (specimens()' planted / rig / gain), and a model of its own (centre
    seeds 1001 + 20k to 1006 + 20k) with the catalogue's design levels unless ``run_kw`` says;
    docs/loop_cases/analytic_cases.py's dataset k with --vary-model-seeds."""
    specs = specimens(seeds=range(11 + 6 * k, 17 + 6 * k), rng_seed=100 + k, **(plant or {}))
    return run(specs, **{"levels": {}, "seeds": tuple(s + 1000 + 20 * k for s in range(1, 7)), **run_kw}).report


def test_null_adds_nothing_in_independent_repeats():
    # issue 15: with nothing planted the loop adds nothing at its level, alpha = 0.05. Eleven
    # repeats of the whole experiment, docs/loop_cases/analytic_cases.py's datasets 0-10 with
    # --vary-model-seeds (new specimens, diameters, noise and the model's own 6 centre seeds
    # each; catalogue levels, 60 replicates); docs/loop.md has 20 and, out of sample, 40. A gate
    # that adds a false effect at the rate alpha adds 3 or more of 11 with probability 1.5 %
    # and 4 or more with 0.2 %: at most 3 (dataset 4 adds diameter_scaling, null p 0.033).
    added = []
    for k in range(11):
        rep = independent_repeat(k, null_replicates=60)
        if rep["effect"] is not None:
            added.append((k, rep["effect"]))
    assert len(added) <= 3, added


def _base_stage(specs, **kw):
    """The loop's stages up to the base fit: (measured set, design, base stage)."""
    cfg = config(**kw)
    stop_mm, geo, drop = lp.loop_scene(cfg.scene_path, cfg.base_overrides)
    meas = lp.prepare_measured(cfg, specs, stop_mm, geo, drop, lambda *a: None)
    des = lp.simulate_design(cfg, geo, meas.data.grid_mm, *meas.mean_rupture(), lambda *a: None)
    return meas, des, lp.fit_base(cfg, meas, des, lambda *a: None)


def test_a_refit_started_where_a_candidate_is_absent_leaves_the_bound():
    # the null's refits start each candidate at its absent value, compliance 0 at the lower
    # bound. scipy's diff_step is relative to |u|: there its step was 1e-13 of the range, the
    # Jacobian column 0, and the refit never moved, so the null's frame-compliance gain was
    # always 0 and its threshold too low wherever frame compliance would have gained most
    from tdem.loop.fit import Model, fit_model

    meas, des, bs = _base_stage(specimens(rig={"frame_mm_per_N": 0.3}))
    frame = next(c for c in des.candidates if c.name == "frame_compliance")
    model = Model(des.surrogate, des.base, frame, trigger_N=meas.trigger_N)
    full = fit_model(model, bs.objective)                 # the start grid
    from_absent = fit_model(model, bs.objective, starts=[{**bs.fit.values, "compliance_mm_per_N": 0.0}],
                            light=True)
    gain_full, gain_absent = bs.fit.chi2 - full.chi2, bs.fit.chi2 - from_absent.chi2
    assert gain_full > 20
    assert gain_absent == pytest.approx(gain_full, rel=0.02), (gain_absent, gain_full)
    assert from_absent.values["compliance_mm_per_N"] == pytest.approx(full.values["compliance_mm_per_N"], rel=0.05)


def test_null_replicates_have_the_pooled_scatter_and_their_own_sigma():
    from tdem.loop import gate
    from tdem.loop.curves import bin_means

    meas, _, bs = _base_stage(specimens())
    obj = bs.objective
    n_fit, n_seed = len(obj.fit_idx), obj.n_seed
    reps = gate.replicate_objectives(obj, bs.fit.curve, 4000, np.random.default_rng(1))
    truth = bin_means(bs.fit.curve[None, :], obj.n_bins)[0]
    dev = np.array([o.y_fit for o in reps]) - truth
    # independent: the pooled unbiased variance of the specimens about their mean and the
    # centre seeds about theirs (unsmoothed, no floor), over n_fit specimens and n_seed seeds
    y = bin_means(meas.data.on_grid, obj.n_bins)
    c = bin_means(bs.centre_runs, obj.n_bins)
    pooled = (((y - y.mean(0)) ** 2).sum(0) + ((c - c.mean(0)) ** 2).sum(0)) / (len(y) + len(c) - 2)
    ratio = dev.var(0).sum() / (pooled.sum() * (1 / n_fit + 1 / n_seed))
    assert ratio == pytest.approx(1.0, abs=0.05), ratio     # without the sqrt(N / dof): 0.83
    assert np.all(np.abs(dev.mean(0)) < 4 * dev.std(0) / np.sqrt(len(reps)) + 1e-12)
    # each replicate's sigma comes from its own draws (it varies), the observed one on average
    s2 = np.array([o.s2 for o in reps])
    above = obj.s2 > 2 * obj.s2_floor            # where the floor does not decide
    assert above.sum() >= 3
    assert np.all(s2.std(0)[above] > 0.1 * obj.s2[above])
    np.testing.assert_allclose(s2.mean(0)[above], obj.s2[above], rtol=0.1)
    np.testing.assert_allclose(reps[0].sig_fit, np.sqrt(reps[0].s2 * (1 / n_fit + 1 / n_seed)))


@pytest.mark.parametrize("n_rep", [19, 20, 39, 60, 200])
@pytest.mark.parametrize("alpha", [0.01, 0.05, 0.1])
def test_null_threshold_is_the_exact_monte_carlo_test(n_rep, alpha):
    # a gain passes exactly when its p-value (the observation counted, _p_value) is <= alpha; the
    # (1 - alpha) quantile it replaces passed gains with p up to alpha + 1/n (0.066 at 0.05 and 60)
    from tdem.loop import gate

    null = np.random.default_rng(n_rep).exponential(3.0, n_rep)
    thr = gate.null_threshold(null, alpha)
    for g in np.concatenate([null, null + 1e-9, null - 1e-9, [0.0, 1e3]]):
        assert (g > thr) == (gate._p_value(null, g) <= alpha + 1e-12), (g, thr)


# --------------------------------------------------------------------------- rates over independent draws

def binomial_floor(n, rate, risk=0.01):
    """The count of n that a method succeeding at ``rate`` falls below with probability under ``risk``:
    the largest k with P(X < k) < risk for X ~ Binomial(n, rate)."""
    from scipy.stats import binom

    return max(k for k in range(n + 1) if binom.cdf(k - 1, n, rate) < risk)


def test_binomial_floor_is_the_stated_risk():
    from scipy.stats import binom

    k = binomial_floor(10, 0.95)
    assert k == 7 and binom.cdf(k - 1, 10, 0.95) < 0.01 <= binom.cdf(k, 10, 0.95)
    assert binomial_floor(10, 0.8) == 5      # P(X <= 4) = 0.64 %, P(X <= 5) = 3.3 %
    assert binomial_floor(10, 0.75) == 4     # P(X <= 3) = 0.35 %, P(X <= 4) = 2.0 %
    assert binomial_floor(10, 0.85) == 6     # P(X <= 5) = 0.99 %, P(X <= 6) = 5.0 %
    assert binomial_floor(11, 0.95) == 8   # P(X <= 7) = 0.16 %, P(X <= 8) = 1.5 %


# Datasets 200-209: new packings, diameters and noise, and a model with centre seeds of its own
# each (independent repeats of the whole experiment), with the catalogue's design levels. Not
# the datasets the stated-interval rule was chosen on (0-29, docs/loop.md), nor the ones its
# coverage is reported on (100-139).
RATE_DATASETS = range(200, 210)


# The rates are the ones measured out of sample (docs/loop.md, "Coverage out of sample":
# datasets 100-139, 10 centre seeds, 60 replicates, the level responses drawn as a t): none
# reaches the intervals' nominal 95 % (issue 33, item 4, open). A repeat where the effect is not
# named counts as a miss.
@pytest.mark.parametrize("effect, key, truth, plant, rate", [
    # 32 of 40 (80 %, 95 % CI 64-91 %)
    ("frame_compliance", "compliance_mm_per_N", 0.3, {"rig": {"frame_mm_per_N": 0.3}}, 0.80),
    # 30 of 40 (75 %, 59-87 %); 28 with the level responses drawn as a normal
    ("cortex_stiffness", "bond.cortex_stiffness_factor", 3.0, {"planted": ["bond.cortex_stiffness_factor=3"]}, 0.75),
    # 34 of 40 (85 %, 70-94 %); 26 with the level responses drawn as a normal
    ("strength_scatter", "bond.strength_scatter", 0.3, {"planted": ["bond.strength_scatter=0.3"]}, 0.85),
])
def test_a_planted_effect_is_named_and_covered_at_its_rate(effect, key, truth, plant, rate):
    # The claim: a planted effect of this size is named and its stated interval holds the planted
    # size in at least ``rate`` of independent repeats. Over 10 repeats a method with that rate
    # names and covers fewer than binomial_floor(10, rate) (5 at 80 %, 4 at 75 %, 6 at 85 %) with
    # probability under 1 %.
    hits, log = 0, []
    for k in RATE_DATASETS:
        rep = independent_repeat(k, plant)
        ok = rep["effect"] == effect and rp.covers(rep["parameters"][key]["interval"]["range"], truth)
        hits += ok
        log.append((k, rep["effect"], rep["parameters"].get(key, {}).get("interval")))
    assert hits >= binomial_floor(len(RATE_DATASETS), rate), log


# --------------------------------------------------------------------------- planted effects

_FRAME_REPORTS = {}   # the planted frame's loop, read by two tests (pytest-xdist: one worker a file)


def _frame_report(c_true):
    if c_true not in _FRAME_REPORTS:
        _FRAME_REPORTS[c_true] = run(specimens(rig={"frame_mm_per_N": c_true})).report
    return _FRAME_REPORTS[c_true]


def test_planted_frame_compliance_is_named_and_covered():
    c_true = 0.3      # mm/N
    rep = _frame_report(c_true)
    assert rep["effect"] == "frame_compliance"
    p = rep["parameters"]["compliance_mm_per_N"]
    lo, hi = p["bootstrap"]["interval"]
    assert lo <= c_true <= hi, (p["value"], lo, hi)
    assert p["bootstrap"]["sd"] > 0
    # a chain effect's stated interval is the sizes the data allow (they held their level on
    # the stand-in where the bootstrap interval did not); the report says so and why
    sr = next(c for c in rep["candidates"] if c["name"] == "frame_compliance")["size_range"]
    a, b = sr["range"]
    assert a <= c_true <= b
    assert p["interval"] == {"range": [a, b], "source": "allowed sizes", "level": 0.95}
    md = rp.markdown(rep)
    assert f"| compliance_mm_per_N | {p['value']:.4g} | {a:.4g} - {b:.4g} | allowed sizes, 95 % |" in md
    why = md.split("**The interval of compliance_mm_per_N is the sizes the curves allow**")[1].split("\n")[0]
    assert f"not its bootstrap interval ({lo:.4g} - {hi:.4g} mm/N)" in why


def test_planted_cortex_stiffness_is_named():
    # Two verification seeds: with one (seed 1) the simulated check withdrew the correct factor
    # (2.99 against the planted 3) on this draw: that one packing's improved simulation fitted
    # worse than its base (chi2 95.1 against 93.7) where the surrogate predicted 49.5 against
    # 86.4 for the same packing. With two seeds it is kept on draws 5, 6 and 7 (2026-12-22).
    rep = run(specimens(planted=["bond.cortex_stiffness_factor=3"]), verify_runs=2).report
    assert rep["effect"] == "cortex_stiffness"
    p = rep["parameters"]["bond.cortex_stiffness_factor"]
    lo, hi = p["bootstrap"]["interval"]
    # whether it covers the planted 3 is a rate (test_a_planted_effect_is_named_and_covered_at_its_rate);
    # on every draw it is not confidently wrong
    assert_not_confidently_wrong(rep, {"bond.cortex_stiffness_factor": 3.0})
    # an in-specimen effect's stated interval is its bootstrap's
    assert p["interval"] == {"range": [lo, hi], "source": "bootstrap", "level": 0.95}
    md = rp.markdown(rep)
    assert f"| {rp.interval_text([lo, hi])} | bootstrap, 95 % |" in md and "is the sizes the curves allow" not in md


def test_planted_strength_scatter_rarely_leaves_a_false_second_effect_with_the_catalogues_levels():
    # docs/loop.md's one false second effect (frame compliance after strength scatter, packings
    # 11-16, draw 100): with one design level (0.6) the surrogate is linear in the scatter, the
    # rupture's shift with it is not, and the leftover of that misfit passed for a second effect.
    # The catalogue's levels (0.3, 0.6) bend the surrogate. The claim, over 10 independent
    # repeats (datasets 200-209): a second effect is added where strength scatter alone is in
    # the specimens at most at the leftover test's level, alpha = 0.05; more than 3 of 10 has
    # probability 0.1 % for a test that holds its level (on draw 100 the leftover's p is now
    # 0.049, a coin at the level, where with one level it was far below).
    second = []
    for k in RATE_DATASETS:
        rep = independent_repeat(k, {"planted": ["bond.strength_scatter=0.3"]},
                                 levels={"bond.cortex_stiffness_factor": (4.0,)})
        if rep["second_effect"]:
            second.append((k, rep["second_effect"]["name"]))
    assert len(second) <= 3, second


def test_a_second_effect_the_held_out_specimens_do_not_prefer_is_not_added():
    from tdem.loop import gate

    class Judge:   # the held-out test says no
        def prefers_second(self, pair, pair_fit, single, single_fit):
            return False, 12.0, 10.0

    class Fit:
        def __init__(self, chi2):
            self.chi2, self.values, self.sd = chi2, {"a": 1.0}, {}

    class Cand:
        name, params = "frame_compliance", ()

    cfg = lp.LoopConfig(SCENE, [], alpha=0.05)
    thr2 = gate.null_threshold(np.zeros(20), cfg.alpha)      # 0: a gain of 5 passes it
    leftover = {}
    second = gate._second_effect(cfg, ("single", Fit(10.0)), ["pair"], [Cand()], [Fit(5.0)], thr2,
                                 Judge(), leftover)
    assert second is None
    assert leftover["verdict"] == gate.NOT_EXPLAINED
    assert "held-out specimens do not prefer it" in leftover["second_rejected"]


def test_two_effects_inside_the_specimen_with_comparable_support_trade_and_neither_is_named():
    # issue 33: a 3x stiffer cortex was named cortex_strength (3.0) on data made outside the
    # project, where cortex stiffness 2.5-3.5 fitted as well. Within 2 AIC units two effects
    # inside the specimen explain the same curves: the loop names neither and says they trade
    from tdem.loop import gate

    class Cand:
        def __init__(self, name, kind):
            self.name, self.kind = name, kind

    class Fit:
        values, at_bound = {}, ()

    def row(name, aic, cv):
        return {"name": name, "significant": True, "aic": aic, "cv_chi2": cv, "holdout_chi2": cv}

    cands = [Cand("cortex_stiffness", "specimen"), Cand("cortex_strength", "specimen"),
             Cand("frame_compliance", "chain")]
    fits = {c.name: Fit() for c in cands}
    logs = []
    tie = gate.choose_winner([row("cortex_strength", 10.0, 5.0), row("cortex_stiffness", 11.5, 6.0)],
                             cands, fits, [], [], True, logs.append)
    assert tie.winner is None and tie.trading == ["cortex_strength", "cortex_stiffness"]
    assert "explain the same curves" in tie.withheld and "they trade" in tie.withheld
    # 2 AIC units or more apart: the better supported one is named
    apart = gate.choose_winner([row("cortex_strength", 10.0, 5.0), row("cortex_stiffness", 12.5, 6.0)],
                               cands, fits, [], [], True, logs.append)
    assert apart.winner.name == "cortex_strength" and apart.trading == []
    # a measuring-chain effect tied with one inside the specimen: the held-out specimens decide
    mixed = gate.choose_winner([row("cortex_stiffness", 10.0, 6.0), row("frame_compliance", 11.0, 5.0)],
                               cands, fits, [], [], True, logs.append)
    assert mixed.winner.name == "frame_compliance" and mixed.tied == ["cortex_stiffness"] and mixed.trading == []
    # the report gives each trading effect's allowed sizes
    sr = {"parameter": "bond.cortex_strength_factor", "range": [2.2, 3.4], "open_above": False, "open_below": False, "unit": "-",
          "includes_absent": False, "trades_with": []}
    rep = {"effect": None, "withheld": tie.withheld, "trading_effects": tie.trading,
           "candidates": [{"name": "cortex_strength", "size_range": sr},
                          {"name": "cortex_stiffness", "size_range": {**sr, "parameter": "bond.cortex_stiffness_factor",
                                                                      "range": [2.5, 3.5]}}]}
    text = "\n".join(rp._md_result(rep))
    assert "**They trade**" in text
    assert "cortex_strength (bond.cortex_strength_factor 2.2 to 3.4)" in text, text
    assert "cortex_stiffness (bond.cortex_stiffness_factor 2.5 to 3.5)" in text


def test_uncatalogued_gain_gets_the_documented_answer():
    # F (1 + 0.15 F / 1 N): nothing in the catalogue; the one answer of every loop test
    # (tests/loop_claims.py, assert_gain_answer; docs/loop.md)
    res = run(specimens(gain=0.15))
    rep = res.report
    assert_gain_answer(rep)
    assert "null_p_value" in rep["leftover"]


# --------------------------------------------------------------------------- a stuck fit

def test_base_parameter_at_its_bound_blocks_attribution():
    # the specimens are made at 4.61e7; a range that ends at 4.0e7 pins the fit to its upper
    # bound, and the frame compliance the stuck fit would want is not attributed
    c_true = 0.3
    rep = run(specimens(rig={"frame_mm_per_N": c_true}),
              free="bond.normal_stiffness_per_area=2.5e7:3.5e7").report
    assert rep["at_bound"] == ["bond.normal_stiffness_per_area"]
    assert rep["base"]["parameters"]["bond.normal_stiffness_per_area"]["at_bound"]
    assert rep["effect"] is None
    # Two rules can stop it. Every candidate refitted with the base still at a bound is
    # withheld; on this draw cortex_stiffness brings the base inside the range (a stiffer
    # cortex stands in for the missing stiffness), passes the gate, and the simulated check
    # withdraws it (2026-12-22: simulated chi2 107 against the base's 57).
    assert ("sit at a bound" in rep["withheld"]) or ("simulated check disagrees" in rep["withheld"]), rep["withheld"]


def test_a_base_parameter_at_its_bound_gets_a_range_to_paste_back():
    from tdem.loop import catalogue as cat
    from tdem.loop.free import CENTRE_MOVED, widen_suggestion

    kn = cat.FreeParam("bond.normal_stiffness_per_area", "N/m^3", 4.0e7, 5.2e7, 4.61e7, (4.0e7, 5.2e7), "base")
    # the bound it sits at moves out by the range's width, the other stays
    assert widen_suggestion(kn, 5.2e7) == "bond.normal_stiffness_per_area=4e+07:6.4e+07"
    assert widen_suggestion(kn, 4.0e7) == "bond.normal_stiffness_per_area=2.8e+07:5.2e+07"
    # a positive lower bound is at most halved: a stiffness stays positive
    wide = cat.FreeParam("bond.normal_stiffness_per_area", "N/m^3", 1e7, 5e7, 2e7, (1e7, 5e7), "base")
    assert widen_suggestion(wide, 1e7) == "bond.normal_stiffness_per_area=5e+06:5e+07"
    # a centre the user moved (LO:MID:HI) is kept, so the centre runs are the same
    moved = cat.FreeParam("bond.contact_radius_factor", "-", 1.05, 1.2, 1.1, (1.05, 1.2), CENTRE_MOVED)
    assert widen_suggestion(moved, 1.2) == "bond.contact_radius_factor=1.05:1.1:1.35"
    back = lp.parse_free(widen_suggestion(kn, 5.2e7))
    assert (back.lower, back.upper) == (4.0e7, 6.4e7)


def test_a_chain_effect_fitted_at_its_cap_is_refitted_in_a_wider_range():
    # A seating toe's range is capped at half the mean measured rupture displacement (here
    # 1.62 mm). A 2.4 mm toe was fitted at the cap, 1.62 mm, with the cap as its size
    # (2026-12-22, with the widening switched off); the loop doubles the cap before the
    # null gate and the refit recovers the toe.
    d_toe = 2.4
    rep = run(specimens(rig={"toe_mm": d_toe})).report
    assert rep["effect"] == "seating_toe"
    old, new = rep["widened_bounds"]["d_toe_mm"]
    assert new > d_toe > old
    p = rep["parameters"]["d_toe_mm"]
    assert p["bounds"][1] == new and p["at_bound"] is None
    assert abs(p["value"] - d_toe) <= 0.1 * d_toe
    lo, hi = p["bootstrap"]["interval"]
    assert lo <= d_toe <= hi, (p["value"], lo, hi)


def test_an_interval_stopped_by_a_chain_cap_is_redrawn_in_a_wider_range():
    # A 1.35 mm toe is fitted 1.37 mm, inside its cap of 1.45 mm, but its replicates reached
    # the cap and the interval ended there (fresh mini packings: 1.16 mm, interval 1.09-1.225,
    # the cap). The fit stays; the replicates are drawn again with the cap doubled.
    d_toe = 1.35
    rep = run(specimens(rig={"toe_mm": d_toe})).report
    p = rep["parameters"]["d_toe_mm"]
    assert not rep["widened_bounds"] and p["at_bound"] is None
    cap = p["bounds"][1]
    assert p["bootstrap"]["widened_to"] > cap
    lo, hi = p["bootstrap"]["interval"]
    assert hi > cap and lo <= d_toe <= hi, (p["value"], lo, hi, cap)
    # the sizes the data allow, the interval stated for a chain effect, stopped at the cap the
    # same way (mini scene: a 1.2 mm toe allowed from 1.12 mm up to the cap 1.42 mm, open
    # above): searched again with the cap moved, they close inside it
    sr = next(c for c in rep["candidates"] if c["name"] == "seating_toe")["size_range"]
    assert sr["widened_to"] > cap and not sr["open_above"] and sr["range"][1] > cap, sr["range"]
    assert p["interval"]["source"] == "allowed sizes" and p["interval"]["range"] == sr["range"]
    assert sr["range"][0] <= d_toe <= sr["range"][1]
    assert f"seating_toe up to {sr['widened_to']:.4g} mm" in rp.markdown(rep)


def test_an_effect_at_the_end_of_its_design_range_is_a_limit_with_an_open_interval(tmp_path):
    # Cortex bonds 5 x stiffer with design levels 1 and 4: the factor is fitted at 4, the end
    # of what the surrogate knows. Its basic-bootstrap interval used to collapse onto the
    # bound (replicates lie below it, 2 x est - q lands above and is clipped); now the
    # interval is the replicates' lower percentile and open above, and the report says the
    # size is a lower limit and how to widen the design.
    res = run(specimens(planted=["bond.cortex_stiffness_factor=5"]))
    rep = rp.write_outputs(res, config(), tmp_path)
    assert rep["effect"] == "cortex_stiffness"
    p = rep["parameters"]["bond.cortex_stiffness_factor"]
    assert p["at_bound"] == "upper" and p["value"] == pytest.approx(4.0)
    lo, hi = p["bootstrap"]["interval"]
    assert hi is None and 1.0 < lo < 4.0
    md = (tmp_path / "report.md").read_text()
    assert "bond.cortex_stiffness_factor is at the upper bound of its range (4 -)" in md
    assert "--levels bond.cortex_stiffness_factor=" in md and ">= " in md
    json.loads((tmp_path / "loop_report.json").read_text())   # strict JSON with the open end


def test_a_fit_near_the_end_of_its_design_range_has_replicates_that_go_past_it(tmp_path):
    # Cortex x 3 on one of the coverage study's datasets (docs/loop_cases/analytic_cases.py,
    # dataset 6 with its own model seeds): fitted 3.73 of a design range 1-4. Its replicates
    # were stopped at 4, so 2 x est - q_hi put the interval at 3.46-4, which misses 3. Now they
    # may go past the last level along its slope; the lower end comes from their real spread
    # and the upper end, past any simulated level, is open.
    specs = specimens(planted=["bond.cortex_stiffness_factor=3"], seeds=range(47, 53), rng_seed=106)
    cfg = config(null_replicates=60, levels={}, seeds=tuple(range(1121, 1131)))
    res = lp.run_loop(cfg, specs, log=lambda *a: None)
    rep = rp.write_outputs(res, cfg, tmp_path)
    assert_gain_answer(rep)
    assert rep["effect"] == "cortex_stiffness"
    p = rep["parameters"]["bond.cortex_stiffness_factor"]
    assert p["at_bound"] is None and 3.3 < p["value"] < 4.0
    b = p["bootstrap"]
    assert b["past_range"] == "upper" and b["interval"][1] is None
    assert b["interval"][0] < 3.0 < 2 * p["value"] - 4.0      # the old lower end would miss 3
    assert "reaches past the last design level" in (tmp_path / "report.md").read_text()


def test_a_named_effect_says_what_else_leaves_its_signature(tmp_path):
    # The uncatalogued load-cell gain F (1 + 0.15 F / 1 N) on the stand-in, dataset 0 of
    # docs/loop_cases/analytic_cases.py with its own model seeds: cortex_stiffness passes every
    # test (the stand-in's cortex term adds force growing as the square of the displacement, as
    # the gain does), the simulated check with two seeds agrees. The loop cannot tell them
    # apart, so the report names the look-alike beside the effect.
    specs = specimens(gain=0.15, seeds=range(11, 17), rng_seed=100)
    cfg = config(null_replicates=60, levels={}, seeds=tuple(range(1001, 1011)), verify_runs=2)
    res = lp.run_loop(cfg, specs, log=lambda *a: None)
    rep = rp.write_outputs(res, cfg, tmp_path)
    assert_gain_answer(rep)
    assert rep["effect"] == "cortex_stiffness"
    assert "load cell whose gain grows with force" in rep["effect_look_alikes"]
    md = (tmp_path / "report.md").read_text()
    assert "**The same signature can come from** a load cell whose gain grows with force" in md


# --------------------------------------------------------------------------- the simulated check

def test_effect_is_withdrawn_when_the_simulated_check_disagrees(monkeypatch, tmp_path):
    # a simulator whose improved model (any cortex factor) comes out far too stiff when it is
    # really simulated: the surrogate says better, the simulation says worse
    def lying_runner(spec, out_dir):
        # the design's cortex level (4) is simulated honestly; the fitted factor of the check is not
        cortex = [o for o in spec.overrides if o.startswith("bond.cortex_stiffness_factor=")]
        lie = cortex and _num(cortex[0].split("=", 1)[1]) != LEVELS["bond.cortex_stiffness_factor"][0]
        return analytic_runner(spec, out_dir, force_scale=3.0 if lie else 1.0)

    res = run(specimens(planted=["bond.cortex_stiffness_factor=3"]), runner=lying_runner)
    rep = res.report
    assert rep["effect"] is None
    assert rep["withheld_effect"] == "cortex_stiffness"
    assert "simulated check disagrees" in rep["withheld"]
    assert rep["verified"]["improved"]["chi2"] > rep["verified"]["base"]["chi2"]
    # what is left is the base model's residual, tested against the base model's null
    assert rep["leftover"]["chi2"] == rep["base"]["chi2"]
    assert rep["leftover"]["null_p_value"] == rep["null_gate"]["base_residual_p_value"]
    rp.write_outputs(res, config(), tmp_path)
    assert "simulated check disagrees" in (tmp_path / "report.md").read_text()


# --------------------------------------------------------------------------- defaults, geometry, CLI

def test_default_free_parameters_are_the_bond_stiffnesses_and_bonding_range():
    free = lp.default_free(SCENE)
    kn, ks, r = free
    # independent: the mini scene's values are 4.61e7 and 5.21e7 N/m^3 and 1.1, or whatever
    # the scene says now; the rule is x0.75 - x1.33 and a bonding gap half to twice as wide
    import tomllib
    doc = tomllib.loads(open(SCENE).read())["bond"]
    k0 = float(doc["normal_stiffness_per_area"].split()[0])
    assert (kn.lower, kn.upper) == pytest.approx((0.75 * k0, k0 / 0.75))
    if "contact_radius_factor" in doc:
        assert [p.name for p in free] == list(lp.DEFAULT_FREE)
        r0 = float(doc["contact_radius_factor"])
        assert (r.lower, r.upper) == pytest.approx((1 + 0.5 * (r0 - 1), 1 + 2 * (r0 - 1)))
    else:
        # the scene gives the bonding range as a count (B/N): that count is freed, 0.8x - 1.25x
        assert r.name == "bond.target_bonds_per_particle"
        n0 = float(doc["target_bonds_per_particle"])
        assert (r.lower, r.upper) == pytest.approx((0.8 * n0, 1.25 * n0))
    assert ks.levels[1] == pytest.approx(float(doc["shear_stiffness_per_area"].split()[0]))


def _write_specs(tmp_path, specs):
    return [str(planted_rig.write_csv(tmp_path / f"{s.name}.csv", s)) for s in specs]


def test_cli_without_free_prints_defaults_and_writes_a_complete_report(tmp_path, capsys, monkeypatch):
    from tdem.cli import main

    real_config = lp.LoopConfig

    def analytic_config(*args, **kw):
        # the command line cannot name a Python runner: the loop it builds gets the stand-in
        kw.update(runner=analytic_runner, workers=1)
        return real_config(*args, **kw)

    monkeypatch.setattr(lp, "LoopConfig", analytic_config)

    files = _write_specs(tmp_path, specimens())
    out = tmp_path / "out"
    argv = ["loop", "--scene", SCENE, "--measured", *files, "--out", str(out), "--set", STOP,
            "--effects", "frame_compliance,seating_toe", "--seeds", "1,2,3,4,5,6", "--null-replicates", "20",
            "--verify-runs", "1"]
    assert main(argv) == 0
    screen = capsys.readouterr().out
    assert "no --free given: fitting the default base parameters bond.normal_stiffness_per_area" in screen
    import tomllib
    keys = lp.default_free_keys(tomllib.loads(open(SCENE).read()))
    assert keys[-1] in screen and "effect added: none" in screen
    rep = json.loads((out / "loop_report.json").read_text())
    assert set(rep["base"]["parameters"]) == set(keys)
    assert (out / "report.md").stat().st_size > 0 and (out / "curves_after.png").stat().st_size > 0
    # a [calibration] table in the loop configuration chooses the keys instead
    conf = tmp_path / "loop.toml"
    conf.write_text('[calibration]\nfree = ["bond.normal_stiffness_per_area"]\n')
    assert main(argv + ["--config", str(conf)]) == 0
    rep = json.loads((out / "loop_report.json").read_text())
    assert list(rep["base"]["parameters"]) == ["bond.normal_stiffness_per_area"]
    conf.write_text('[calibration]\nfree = ["bond.no_such_key"]\n')
    assert main(argv + ["--config", str(conf)]) == 2
    assert "bond.no_such_key" in capsys.readouterr().err


def test_measured_diameters_are_used_not_fitted(tmp_path):
    from tdem.measure import measured as m

    # cortex bonds 3x stiffer, diameters 14.9 - 15.35 mm given per specimen
    diam = [14.9, 15.35, 15.1, 15.0, 15.25, 14.95]
    rng = np.random.default_rng(9)
    specs = []
    for s, D in zip(range(11, 17), diam):
        d, f = analytic_curve([STOP, f"simulation.seed={s}", "bond.cortex_stiffness_factor=3"])
        specs.append(planted_rig.specimen(f"s{s}", d * D / 15.0, f * D / 15.0, rng, diameter_sd_mm=0.0))
    geo = tmp_path / "geometry.csv"
    geo.write_text("specimen,diameter (mm)\n" + "".join(f"s{s},{D}\n" for s, D in zip(range(11, 17), diam)))
    specs = m.apply_geometry(specs, m.read_geometry(geo))
    rep = run(specs).report
    assert rep["measured_diameters_mm"]["s12"] == 15.35
    assert "diameter_scaling" not in {c["name"] for c in rep["candidates"]}
    assert rep["effect"] == "cortex_stiffness"
    assert_not_confidently_wrong(rep, {"bond.cortex_stiffness_factor": 3.0})
    with pytest.raises(lp.DataError, match="no measured geometry for specimen.*s16"):
        m.apply_geometry(specs + [Specimen("s16", "", np.arange(3.0), np.arange(3.0))],
                         {"s11": {"diameter_mm": 15.0}})


def test_measured_section_axes_are_used_not_fitted(tmp_path):
    from tdem.loop import catalogue as cat
    from tdem.measure import measured as m

    # equal-area sections loaded across their short axis (aspect 0.88-0.94): stiffer than the
    # model's round stalk. The stand-in's curve at each aspect comes from the catalogue's own
    # ellipse overrides, so the specimens are what the model would simulate at that section
    aspects = [0.9, 0.93, 0.88, 0.91, 0.94, 0.9]
    _, geo_scene = lp.loading_stop_mm(SCENE, [STOP])
    ellipse = cat.build_catalogue(geo_scene, 3.0, 1.5)["elliptical_section"]

    def made(section):
        rng = np.random.default_rng(4)      # the same noise for every section
        out = []
        for s, r in zip(range(11, 17), aspects):
            d, f = analytic_curve([STOP, f"simulation.seed={s}", *section(r)])
            out.append(planted_rig.specimen(f"s{s}", d, f, rng, diameter_sd_mm=0.0))
        return out

    specs = made(lambda r: ellipse.scene_overrides({"section_aspect": r}))
    geo = tmp_path / "geometry.csv"
    geo.write_text("specimen,diameter (mm),axis_a (mm),axis_b (mm)\n" + "".join(
        f"s{s},15.0,{15.0 * np.sqrt(r):.6f},{15.0 / np.sqrt(r):.6f}\n" for s, r in zip(range(11, 17), aspects)))
    with_axes = m.apply_geometry(specs, m.read_geometry(geo))
    rep = run(with_axes).report
    assert rep["measured_section_aspects"]["s13"] == pytest.approx(0.88, rel=1e-6)
    assert rep["measured_diameters_mm"]["s13"] == pytest.approx(15.0, rel=1e-6)   # equal-area
    assert "elliptical_section" not in {c["name"] for c in rep["candidates"]}
    assert rep["effect"] is None
    assert "section aspects (loaded / transverse axis) s11 0.9" in rp.markdown(rep)
    key = "bond.normal_stiffness_per_area"
    k_axes = rep["base"]["parameters"][key]["value"]
    # the reference: the same packings and noise with round sections, diameters given
    diameters = {f"s{s}": {"diameter_mm": 15.0} for s in range(11, 17)}
    k_round = run(m.apply_geometry(made(lambda r: []), diameters)).report["base"]["parameters"][key]["value"]
    # the elliptical curves with only their (equal-area) diameters: the stiffer sections pull
    # the base stiffness up, since nothing else in the model makes the curve stiffer
    k_diam = run(m.apply_geometry(specs, diameters)).report["base"]["parameters"][key]["value"]
    # with the axes the fit finds the round stalks' stiffness, up to the surrogate's linear
    # interpolation between aspects 0.85 and 1 of a response that goes as aspect^-1.2 (~1 %)
    assert abs(k_axes / k_round - 1) < 0.02, (k_axes, k_round)
    assert k_diam / k_round - 1 > 0.06, (k_diam, k_round)
    with pytest.raises(lp.DataError, match="section aspect.*outside"):
        far = {f"s{s}": {"diameter_mm": 15.0, "axes_mm": [15.0 * 1.3, 15.0]} for s in range(11, 17)}
        run(m.apply_geometry(specs, far))


# --------------------------------------------------------------------------- the scene's rupture rule

def two_stage_curve(force_scale=1.0, travel_scale=1.0):
    """A first peak at 1.2 N that falls by 20 %, a higher one at 1.56 N that falls by 40 %.

    With a rupture drop fraction of 0.15 the rupture is the first peak, with
    0.25 the second (mm, N; 151 rows, fewer than the 200 bins, so the loop
    sees the samples themselves)."""
    u = np.arange(0.0, 6.0 + 1e-9, 0.04)
    s = np.clip(u - 0.02, 0.0, None) / travel_scale
    f = np.select([s <= 2.0, s <= 2.08, s <= 3.7467, s <= 3.8667],
                  [0.6 * s, 1.2 - 3.0 * (s - 2.0), 0.96 + 0.36 * (s - 2.08), 1.56 - 5.2 * (s - 3.7467)],
                  0.936 + 0.06 * (s - 3.8667))
    return u, force_scale * f


def summary_rupture(scene, d, f):
    """The rupture that tdem run writes to summary.json for this platen curve and scene."""
    from types import SimpleNamespace

    from tdem.run import Recorder

    rows = [(0.0, di, fi, 0, 0.0) for di, fi in zip(d, f)]
    stub = SimpleNamespace(sim=SimpleNamespace(scene=scene, n_bonds=0), curve_rows=rows,
                           ke_max=0.0, work_J=1.0)
    s = Recorder._curve_summary(stub)
    return s["rupture_force_N"], s["rupture_displacement_mm"]


def test_loop_finds_the_rupture_of_the_scenes_drop_fraction(tmp_path):
    # issue 16: a scene with output.rupture_drop_fraction = 0.25 reported one rupture in
    # summary.json while the loop fitted another (its own 0.15)
    from dataclasses import replace

    from tdem.scene import load_scene

    text = open(SCENE).read()
    assert "rupture_drop_fraction = 0.15" in text
    path = tmp_path / "mini_drop25.toml"
    path.write_text(text.replace("rupture_drop_fraction = 0.15", "rupture_drop_fraction = 0.25"))
    scene = load_scene(path, [STOP])
    default_scene = load_scene(SCENE, [STOP])
    specs = []
    for i in range(6):
        d, f = two_stage_curve(1.0 + 0.02 * i, 1.0 + 0.01 * i)
        specs.append(Specimen(f"two-stage-{i}", None, d, f))
    res = lp.run_loop(replace(config(), scene_path=str(path)), specs, log=lambda *a: None)
    rep = res.report
    assert rep["rupture_drop_fraction"] == 0.25
    for sp in specs:
        f_sum, d_sum = summary_rupture(scene, sp.displacement_mm, sp.force_N)
        f_old, d_old = summary_rupture(default_scene, sp.displacement_mm, sp.force_N)
        assert f_sum > 1.2 * f_old and d_sum > d_old + 1.0    # the rule decides which peak it is
        got = rep["measured_scalars"][sp.name]
        assert got["rupture_found"]
        assert got["rupture_force_N"] == pytest.approx(f_sum, rel=1e-9)
        # the loop counts displacement from first contact, summary.json from the platen's start
        assert got["rupture_displacement_mm"] + rep["contact_zero_mm"][sp.name] == pytest.approx(d_sum, abs=1e-9)
    # the model's curves are judged by the same rule (the loop's own scalars of a model curve)
    d, f = two_stage_curve()
    assert lp.scalars(d, f, res.rupture_drop_fraction)["rupture_force_N"] == pytest.approx(
        summary_rupture(scene, d, f)[0], rel=1e-12)


# --------------------------------------------------------------------------- one set of defaults

def test_cli_and_api_share_the_loop_defaults_and_a_loop_file_sets_workers(tmp_path, monkeypatch, capsys):
    # issue 16: `workers` in a [loop] file was ignored (--workers's own default 2 won), and
    # LoopConfig's defaults (verify runs 0, workers 1, cache ./tdem_loop_cache) were not the
    # command line's (1, 2, DIR/sim_cache)
    import dataclasses

    from tdem.cli import main

    class Captured(Exception):
        pass

    seen = []

    def capture(cfg, specimens, log=print):
        seen.append(cfg)
        raise Captured

    monkeypatch.setattr(lp, "run_loop", capture)
    files = []
    for s in (11, 12, 13):
        d, f = analytic_curve([STOP, f"simulation.seed={s}"])
        path = tmp_path / f"s{s}.csv"
        path.write_text("Time (s),Distance (mm),Force (N)\n"
                        + "".join(f"{di * 6:.3f},{di:.3f},{fi:.5f}\n" for di, fi in zip(d, f)))
        files.append(str(path))
    out = tmp_path / "out"
    args = ["loop", "--scene", SCENE, "--measured", *files, "--out", str(out), "--set", STOP,
            "--free", "bond.normal_stiffness_per_area=3.5e7:6.0e7"]

    def cli_config(*extra):
        with pytest.raises(Captured):
            main(args + list(extra))
        return seen[-1]

    cli = cli_config()
    api = lp.LoopConfig(SCENE, cli.free)
    given = {"scene_path", "free", "base_overrides", "cache_dir", "trigger_N"}
    for f in dataclasses.fields(lp.LoopConfig):
        if f.name not in given:
            assert getattr(cli, f.name) == getattr(api, f.name), f.name
    assert (api.workers, api.verify_runs) == (2, 2)
    # the cache: sim_cache in the output folder (the API, without one, in the working folder)
    assert Path(cli.cache_dir) == out / lp.CACHE_FOLDER == lp.default_cache_dir(out)
    assert api.cache_dir is None and lp.default_cache_dir() == Path(lp.CACHE_FOLDER)

    conf = tmp_path / "loop.toml"
    conf.write_text("[loop]\nworkers = 3\nverify_runs = 0\nholdout = 2\n")
    cfg = cli_config("--config", str(conf))
    assert (cfg.workers, cfg.verify_runs, cfg.holdout) == (3, 0, 2)
    assert cli_config("--config", str(conf), "--workers", "1").workers == 1   # the command line wins
    for bad, message in (('workers = "two"', "[loop] workers = 'two': expected an integer"),
                         ("workers = 0", "workers = 0: give at least 1")):
        conf.write_text(f"[loop]\n{bad}\n")
        capsys.readouterr()
        assert main(args + ["--config", str(conf)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err and str(conf) in err


def test_free_keys_and_levels_are_checked_against_the_scene_declaration():
    from tdem.errors import DataError

    assert lp.parse_free("bond.shear_stiffness_per_area=3e7:7e7").name == "bond.shear_stiffness_per_area"
    with pytest.raises(DataError, match="'bond.normal_stifness_per_area' is not a scene key"):
        lp.parse_free("bond.normal_stifness_per_area=3e7:7e7")
    with pytest.raises(DataError, match="does not take a number"):
        lp.parse_free("simulation.backend=1:2")


# --------------------------------------------------------------------------- the sizes the data allow

def test_size_range_is_the_profile_within_the_threshold(monkeypatch):
    # size_range on a profile known in closed form: chi2(theta) = 2 + ((theta - 2.4) / 0.5)^2 with
    # a base parameter that falls linearly with theta; the allowed sizes are 2.4 +- 0.5 sqrt(thr),
    # clipped to the range 1-4, found to a 16th of the 17-point grid's step
    from tdem.loop import catalogue as cat
    from tdem.loop import gate as gt
    from tdem.loop.fit import Fit

    base = cat.FreeParam("bond.normal_stiffness_per_area", "N/m^3", 4.0e7, 8.0e7, 4.61e7)
    eff = cat.FreeParam("bond.cortex_stiffness_factor", "-", 1.0, 4.0, 1.0, (4.0,))
    cand = cat.Candidate("cortex_stiffness", cat.KIND_SPECIMEN, "", "", (eff,))

    class FakeModel:
        def __init__(self):
            self.base, self.candidates = [base], (cand,)

    def base_at(theta):
        return 7.0e7 - 1.0e7 * (theta - 1.0)

    def fake_fit(model, obj, starts=None, light=False, fixed=None):
        theta = fixed[eff.name]
        return Fit({base.name: base_at(theta), eff.name: theta}, {}, 2.0 + ((theta - 2.4) / 0.5) ** 2, 1, None)

    monkeypatch.setattr(gt, "fit_model", fake_fit)
    best = Fit({base.name: base_at(2.4), eff.name: 2.4}, {}, 2.0, 2, None)
    step = 3.0 / 16
    for thr, lo, hi, absent in ((1.0, 1.9, 2.9, False), (4.0, 1.4, 3.4, False), (9.0, 1.0, 3.9, True),
                                (16.0, 1.0, 4.0, True)):
        sr = gt.size_range(None, FakeModel(), best, thr)
        assert sr["range"][0] == pytest.approx(lo, abs=step / 16) and sr["range"][1] == pytest.approx(hi, abs=step / 16)
        # every size reported allowed is allowed (the ends are refined from inside)
        assert 2.0 + ((sr["range"][0] - 2.4) / 0.5) ** 2 - 2.0 <= thr + 1e-12
        assert sr["includes_absent"] is absent
        assert sr["open_above"] is (hi == 4.0) and sr["open_below"] is False
        assert sr["others_at_ends"][base.name] == pytest.approx([base_at(sr["range"][0]), base_at(sr["range"][1])])
        # the base moves (hi - lo) x 1e7 of its 4e7 range: a trade from a tenth of it
        assert sr["trades_with"] == ([base.name] if (hi - lo) * 1.0e7 >= 0.1 * 4.0e7 else [])


def test_size_ranges_agree_with_the_gate_and_cover_a_planted_size():
    # The range includes "no effect" exactly where the gate turns the candidate down (the same
    # chi2 difference against the same threshold), and a planted frame compliance lies in its range
    c_true = 0.3      # mm/N
    rep = _frame_report(c_true)
    thr = rep["null_gate"]["threshold_delta_chi2"]
    for c in rep["candidates"]:
        sr = c["size_range"]
        assert sr["threshold"] == thr
        if abs(c["delta_chi2"] - thr) > 0.5:     # away from the edge, where the two fits' optimisers differ
            assert sr["includes_absent"] is (c["delta_chi2"] <= thr), (c["name"], c["delta_chi2"], thr)
        lo, hi = sr["range"]
        assert lo <= c["parameters"][sr["parameter"]]["value"] <= hi
    frame = next(c for c in rep["candidates"] if c["name"] == "frame_compliance")["size_range"]
    assert frame["range"][0] <= c_true <= frame["range"][1] and not frame["includes_absent"], frame["range"]


# --------------------------------------------------------------------------- the base design

def test_a_wide_base_range_gets_interior_levels_that_the_surrogate_follows(monkeypatch):
    from tdem.loop import free as fr
    from tdem.loop.surrogate import curve_on_grid

    # the rule: no two neighbouring design values more than MAX_LEVEL_RATIO apart, evenly in ratio
    assert fr.interior_levels([4.0e7, 4.61e7, 5.2e7]) == []
    assert fr.interior_levels([4.61e7, 6.4e7]) == pytest.approx([(4.61e7 * 6.4e7) ** 0.5])
    assert fr.interior_levels([4.61e7, 8.0e7]) == pytest.approx([4.61e7 * (8.0e7 / 4.61e7) ** 0.5])
    assert fr.interior_levels([2.0e7, 4.61e7]) == pytest.approx([2.0e7 * 2.305 ** (1 / 3), 2.0e7 * 2.305 ** (2 / 3)])
    assert fr.interior_levels([0.0, 0.5]) == []           # only for positive values

    # the stand-in's curve against the base stiffness is far from linear near its rupture; the
    # surrogate's mean curve at an interior stiffness against the stand-in's own mean over the
    # same seeds there (every seed at every level: only the interpolation differs)
    key, k_mid = "bond.normal_stiffness_per_area", 6.6e7
    seeds = (1, 2, 3, 4, 5, 6)
    stop_mm, geo, _ = lp.loop_scene(SCENE, (STOP,))
    grid = np.linspace(0.0, 5.0, 501)

    def surrogate_error():
        cfg = config(free=f"{key}=4.0e7:9.0e7", seeds=seeds, level_seeds=len(seeds))
        des = lp.simulate_design(cfg, geo, grid, 3.0, 1.7, lambda *a: None)
        truth = np.mean([curve_on_grid(*analytic_curve([STOP, f"simulation.seed={s}", f"{key}={k_mid}"]), grid)
                         for s in seeds], axis=0)
        return des.base[0].levels, float(np.sqrt(np.mean((des.surrogate.predict({key: k_mid}) - truth) ** 2)))

    levels, err = surrogate_error()
    monkeypatch.setattr(fr, "MAX_LEVEL_RATIO", math.inf)
    levels_ends, err_ends = surrogate_error()
    assert levels_ends == (4.0e7, 9.0e7)
    ratio = 9.0e7 / 4.61e7     # 1.95: three steps of at most 1.35
    assert levels == pytest.approx((4.0e7, 4.61e7 * ratio ** (1 / 3), 4.61e7 * ratio ** (2 / 3), 9.0e7))
    # the interval about 6.6e7 is 3x narrower (5.78e7-7.22e7 against 4.61e7-9.0e7); at a moving
    # drop the error falls about as the interval (0.034 against 0.075 N rms, 2026-12-23)
    assert err < 0.6 * err_ends, (err, err_ends)
