"""`calibrate` end to end with a reduced study set and an analytic runner.

The runner is a deterministic analytic response, quadratic in the bond disk
radius and linear in friction, plus a small seed-dependent offset (packing
scatter stand-in). Because it is known in closed form, each stage is checked
against an independent calculation: the active factors, the best path step,
the coded CCD coefficients and the validated force at the chosen optimum.
"""
import math
import re
from pathlib import Path

import numpy as np
import pytest

from tdem.doe.calibrate import calibrate

TARGET_N = 62.92


def force_N(r_mm, mu, seed):
    return 10 + 150 * (r_mm - 0.6) + 40 * (mu - 0.2) - 120 * (r_mm - 0.8) ** 2 + 0.02 * math.sin(seed)


def analytic_runner(spec, out_dir):
    v = {}
    for o in spec.overrides:
        k, val = o.split("=", 1)
        v[k] = float(val.split()[0])        # radius comes as "0.8 mm": the value is in mm
    f = force_N(v["bond.disk_radius"], v["interactions.0.static_friction"], int(v["simulation.seed"]))
    return {"rupture_force_N": f, "rupture_displacement_mm": 3.0, "n_bonds": 10, "n_bonds_broken": 2,
            "wall_time_s": 0.0, "complete": True}


COMMON = """
scene = "scene.toml"
responses = ["rupture_force_N"]
seed = 1
"""

FACTORS = """
[[factor]]
code = "R"
name = "bonded disk radius"
key = "bond.disk_radius"
unit = "mm"
low = 0.6
high = 1.0
{extra_R}
[[factor]]
code = "M"
name = "static friction ORSS-ORSS"
key = "interactions.0.static_friction"
unit = "-"
low = 0.2
high = 0.8
{extra_M}
[[factor]]
code = "E"
name = "restitution ORSS-ORSS"
key = "interactions.0.restitution"
unit = "-"
low = 0.1
high = 0.5
{extra_E}
[[factor]]
code = "K"
name = "critical shear stress"
key = "bond.critical_shear_stress"
unit = "Pa"
low = 3e8
high = 1e9
{extra_E}
[[factor]]
code = "F"
name = "rolling friction ORSS-steel"
key = "interactions.1.rolling_friction"
unit = "-"
low = 0.1
high = 0.5
{extra_E}
"""


def write_studies(d: Path):
    (d / "scene.toml").write_text("# scene stand-in\n")
    (d / "screen.toml").write_text("[study]\nname = 'screen'" + COMMON + """
[design]
type = "plackett_burman"
runs = 8
centre_points = 3
""" + FACTORS.format(extra_R="", extra_M="", extra_E=""))
    (d / "path.toml").write_text("[study]\nname = 'path'" + COMMON + """
[design]
type = "path"
n_steps = 8
from_screening = true
key_step_coded = 0.25
""" + FACTORS.format(extra_R="step = 0.05", extra_M="step = 0.03", extra_E="vary = false"))
    (d / "ccd.toml").write_text("[study]\nname = 'ccd'" + COMMON + """
[design]
type = "central_composite"
alpha = "rotatable"
centre_points = 3
""" + FACTORS.format(extra_R="", extra_M="", extra_E="vary = false"))


def test_calibrate_chain_with_analytic_runner(tmp_path):
    write_studies(tmp_path)
    out = tmp_path / "cal"
    res = calibrate([tmp_path], TARGET_N, out, runner=analytic_runner, progress=False, validate=3)
    # 1. only the two factors the response depends on are significant
    assert res["screening"].significant == ["R", "M"]
    # 2. path: R and M move from their low corner in proportion to their coded coefficients
    ps = res["path_study"]
    r_step = ps.factor("R").step
    m_step = ps.factor("M").step
    assert r_step == pytest.approx(0.25 * 0.2)                  # key factor: 0.25 coded = 0.05 mm
    # coded coefficients of the analytic response on the screening cube: R 30 N, M 12 N
    assert m_step / 0.3 == pytest.approx(0.25 * 12 / 30, rel=1e-3)
    steps = np.arange(9)
    f_path = [force_N(0.6 + i * r_step, 0.2 + i * m_step, 1) for i in steps]
    assert res["path"].best_step == int(np.argmin(np.abs(np.array(f_path) - TARGET_N)))
    # 3. CCD coefficients against the analytic expansion in the CCD's coded units
    cs = res["ccd_study"]
    cR, hR = cs.factor("R").centre, cs.factor("R").half_range
    hM = cs.factor("M").half_range
    assert hR == pytest.approx(r_step) and hM == pytest.approx(m_step)
    full = res["surface"].full_model
    coef = dict(zip([()] + [tuple(t) for t in full.terms], full.coefs))
    assert coef[(0,)] == pytest.approx(hR * (150 - 240 * (cR - 0.8)), abs=0.03)
    assert coef[(1,)] == pytest.approx(40 * hM, abs=0.03)
    assert coef[(0, 0)] == pytest.approx(-120 * hR ** 2, abs=0.03)
    assert abs(coef[(0, 1)]) < 0.03 and abs(coef[(1, 1)]) < 0.03
    # 4. optimum: predicted at target; the analytic response there (seed-free) is the target too
    best = res["solutions"][0]
    assert best.predicted == pytest.approx(TARGET_N, abs=1e-3)
    assert force_N(best.actual[0], best.actual[1], 0) == pytest.approx(TARGET_N, abs=0.05)
    v = res["validation"]
    assert len(v.values) == 3 and v.seeds == [1001, 1002, 1003]
    assert v.mean == pytest.approx(TARGET_N, abs=0.05)
    expect = [force_N(best.actual[0], best.actual[1], s) for s in v.seeds]
    np.testing.assert_allclose(v.values, expect, rtol=1e-9)
    text = (out / "report.md").read_text()
    for heading in ("## 1. Screening", "## 2. Path", "## 3. Central composite", "## 4. Optimum", "## 5. Validation", "Verdict: CALIBRATED"):
        assert heading in text
    for png in ("screening/analysis/pareto.png", "path/analysis/path.png", "ccd/analysis/residuals.png",
                "optimum/validation.png"):
        assert (out / png).stat().st_size > 0
    # rerun: everything is already finished, nothing is run twice
    res2 = calibrate([tmp_path], TARGET_N, out, runner=_must_not_run, progress=False, validate=3)
    assert res2["validation"].values == v.values


def _must_not_run(spec, out_dir):
    raise AssertionError("a finished run was run again")


# ----------------------------------------------------------------------------- tdem's own path, guard, two targets
# Study files on the real mini scene (so the guard's scene check is the loader's own) with an
# analytic runner: the responses are known in closed form, nothing is simulated.

MINI = (Path(__file__).resolve().parents[1] / "scenes" / "orss_mini.toml").as_posix()


def _overrides(spec):
    v = {}
    for o in spec.overrides:
        k, val = o.split("=", 1)
        try:
            v[k] = float(val.strip('"').split()[0])
        except ValueError:
            pass
    return v


def two_response_runner(spec, out_dir):
    """Force rises with disk radius R and friction M; the deformation with the separation factor S, falls with R."""
    v = _overrides(spec)
    r, mu, sf = v["bond.disk_radius"], v["interactions.0.static_friction"], v["bond.separation_factor"]
    seed = int(v["simulation.seed"])
    force = 10 + 100 * (r - 0.6) + 30 * mu + 0.01 * math.sin(seed)
    disp = 3.0 + 12 * (sf - 1.2) - 1.5 * (r - 0.8) + 0.005 * math.cos(seed)
    return {"rupture_force_N": force, "rupture_displacement_mm": disp, "n_bonds": 10, "n_bonds_broken": 2,
            "wall_time_s": 0.0, "complete": True}


def _mini_studies(d: Path, r_limits="", path_design="", screen_r=(0.6, 1.0), ccd_design=""):
    head = f'scene = "{MINI}"\nresponses = ["rupture_force_N", "rupture_displacement_mm"]\nseed = 1\n'
    factors = f"""
[[factor]]
code = "R"
key = "bond.disk_radius"
unit = "mm"
low = {screen_r[0]}
high = {screen_r[1]}
{r_limits}
[[factor]]
code = "M"
key = "interactions.0.static_friction"
unit = "-"
low = 0.2
high = 0.8
[[factor]]
code = "S"
key = "bond.separation_factor"
unit = "-"
low = 1.15
high = 1.35
[[factor]]
code = "E"
key = "interactions.0.restitution"
unit = "-"
low = 0.1
high = 0.5
"""
    (d / "screen.toml").write_text("[study]\nname = 'screen'\n" + head +
                                   "[design]\ntype = 'plackett_burman'\nruns = 8\ncentre_points = 3\n" + factors)
    (d / "path.toml").write_text("[study]\nname = 'path'\n" + head + "[design]\ntype = 'path'\n" + path_design +
                                 factors)
    (d / "ccd.toml").write_text("[study]\nname = 'ccd'\n" + head +
                                "[design]\ntype = 'central_composite'\nkind = 'face_centred'\ncentre_points = 2\n"
                                "max_factors = 3\n" + ccd_design + factors)


def test_computed_path_leaves_the_screening_region_until_it_brackets_the_target(tmp_path):
    _mini_studies(tmp_path)
    target = 80.0      # the screening cube reaches 10 + 40 + 24 = 74 N at most
    res = calibrate([tmp_path], target, tmp_path / "cal", runner=two_response_runner, progress=False, validate=0)
    walk = res["walk"]
    assert walk.stop == "bracketed"
    assert walk.values[-1] >= target > walk.values[-2]
    # the steps follow the screening: R moves 0.25 coded per step and M in proportion (100*0.2 : 30*0.3)
    ps = res["path_study"]
    assert ps.factor("R").step == pytest.approx(0.05)
    assert ps.factor("M").step / 0.3 == pytest.approx(0.25 * 9 / 20, rel=1e-3)
    r_last = ps.factor("R").base + (len(walk.values) - 1) * ps.factor("R").step
    assert r_last > 1.0                                   # beyond the screening's high level
    # the step that brackets it is the independent calculation's first step at or above the target
    f = [10 + 100 * (0.6 + i * 0.05 - 0.6) + 30 * (0.2 + i * ps.factor("M").step) for i in range(30)]
    assert len(walk.values) - 1 == next(i for i, x in enumerate(f) if x >= target)
    assert "reached the target" in walk.reason


def test_guard_stops_the_path_at_a_study_limit_and_names_it(tmp_path):
    _mini_studies(tmp_path, r_limits="max = 1.1")
    res = calibrate([tmp_path], 150.0, tmp_path / "cal", runner=two_response_runner, progress=False, validate=0)
    walk = res["walk"]
    assert walk.stop == "guard"
    assert "R (bond.disk_radius)" in walk.reason and "above its limit 1.1 mm" in walk.reason
    r = [res["path_study"].factor("R").base + i * 0.05 for i in range(len(walk.values))]
    assert r[-1] <= 1.1 + 1e-12 < r[-1] + 0.05
    # the central composite around the last step is moved inside the limit, keeping its width
    f = res["ccd_study"].factor("R")
    assert f.high == pytest.approx(1.1) and f.half_range == pytest.approx(0.05)
    assert "inside the factors' physical limits" in (tmp_path / "cal" / "report.md").read_text()


def test_guard_stops_the_path_where_the_scene_refuses_a_value(tmp_path):
    # a target below the whole cube: the path descends in friction until the scene's declared range refuses it
    def runner(spec, out_dir):
        v = _overrides(spec)
        force = 30 + 100 * v["interactions.0.static_friction"] + 2 * v["bond.disk_radius"]
        return {"rupture_force_N": force, "rupture_displacement_mm": 3.0, "complete": True, "wall_time_s": 0.0}
    _mini_studies(tmp_path)
    res = calibrate([tmp_path], 5.0, tmp_path / "cal", runner=runner, progress=False, validate=0, alpha=0.2)
    walk = res["walk"]
    assert not walk.ascent and walk.stop == "guard"
    assert "scene refuses" in walk.reason and "static_friction" in walk.reason


def test_two_target_optimum_moves_with_the_deformation_target(tmp_path):
    _mini_studies(tmp_path, screen_r=(0.7, 0.9))
    found = {}
    for disp in (2.8, 3.4):
        targets = [f"rupture_force_N=40+-4", f"rupture_displacement_mm={disp}+-0.3"]
        res = calibrate([tmp_path], targets, tmp_path / f"cal{disp}", runner=two_response_runner, progress=False,
                        validate=2)
        assert "S" in res["ccd_codes"]             # the deformation's own factor is in the surface
        best = res["solutions"][0]
        codes = res["surfaces"]["rupture_force_N"].model.codes
        x = dict(zip(codes, best.actual))
        held = {f.code: f.centre for f in res["ccd_study"].held}
        p = {**held, **x}
        # the optimum hits both targets in the analytic responses themselves
        assert 10 + 100 * (p["R"] - 0.6) + 30 * p["M"] == pytest.approx(40, abs=0.2)
        assert 3.0 + 12 * (p["S"] - 1.2) - 1.5 * (p["R"] - 0.8) == pytest.approx(disp, abs=0.02)
        assert best.desirability > 0.95
        val = res["validations"]["rupture_displacement_mm"]
        assert val.mean == pytest.approx(disp, abs=0.05) and len(val.values) == 2
        found[disp] = p["S"]
    # a deformation target 0.6 mm higher needs a separation factor about 0.6 / 12 higher
    assert found[3.4] - found[2.8] == pytest.approx(0.05, abs=0.01)
    report = (tmp_path / "cal3.4" / "report.md").read_text()
    assert "rupture_displacement_mm = 3.4 mm ± 0.3 mm" in report and "Verdict:" in report


def test_targets_parse_with_and_without_sd():
    from tdem.doe.targets import parse_target, parse_targets
    from tdem.errors import DataError
    t = parse_target("rupture_force_N=62.92+-8.70", "x")
    assert (t.response, t.value, t.sd) == ("rupture_force_N", 62.92, 8.70)
    assert t.limits() == pytest.approx((62.92 - 17.4, 62.92 + 17.4))
    assert parse_target("3.63±0.73", "rupture_displacement_mm").sd == 0.73
    assert parse_target("62.92", "rupture_force_N").sd is None
    with pytest.raises(DataError, match="not a number"):
        parse_target("rupture_force_N=abc", "x")
    with pytest.raises(DataError, match="name one of them"):
        parse_targets(["peak_N=3"], ["rupture_force_N"])


def test_a_second_response_surface_follows_a_boundary_optimum(tmp_path):
    # the deformation target lies beyond the first design's separation factors: the first optimum sits on the
    # boundary with D < 1, the second design is centred there and reaches both targets
    _mini_studies(tmp_path, screen_r=(0.7, 0.9), ccd_design="max_rounds = 2\n")
    targets = ["rupture_force_N=40+-4", "rupture_displacement_mm=5.2+-0.1"]
    res = calibrate([tmp_path], targets, tmp_path / "cal", runner=two_response_runner, progress=False, validate=0)
    first, second = res["rounds"]
    assert first["desirability"] < 0.9 and max(abs(c) for c in first["coded"]) > 0.97
    assert second["folder"] == "ccd2" and second["desirability"] > 0.95
    s_centre = res["ccd_study"].factor("S").centre
    assert s_centre == pytest.approx(1.35, abs=0.01)          # centred on the first design's edge
    best = dict(zip(res["surfaces"]["rupture_force_N"].model.codes, res["solutions"][0].actual))
    p = {**{f.code: f.centre for f in res["ccd_study"].held}, **best}
    assert 3.0 + 12 * (p["S"] - 1.2) - 1.5 * (p["R"] - 0.8) == pytest.approx(5.2, abs=0.03)
    assert "Sequential response surface" in (tmp_path / "cal" / "report.md").read_text()


def test_validation_offset_is_corrected_on_the_next_seeds(tmp_path):
    # fresh packings (seeds above 1000) carry 3 N more than the design's: the first validation misses the force
    # target by that much, the correction shifts the surface by the measured offset and the next seeds hit it
    def runner(spec, out_dir):
        summary = two_response_runner(spec, out_dir)
        if int(_overrides(spec)["simulation.seed"]) > 1000:
            summary["rupture_force_N"] += 3.0
        return summary
    _mini_studies(tmp_path, screen_r=(0.7, 0.9))
    targets = ["rupture_force_N=40+-4", "rupture_displacement_mm=3.0+-0.3"]
    res = calibrate([tmp_path], targets, tmp_path / "cal", runner=runner, progress=False, validate=3)
    first = res["validations"]["rupture_force_N"]
    assert first.mean == pytest.approx(43.0, abs=0.05) and first.seeds == [1001, 1002, 1003]
    corr = res["correction"]
    assert corr["offsets"]["rupture_force_N"] == pytest.approx(3.0, abs=0.05)
    again = corr["validations"]["rupture_force_N"]
    assert again.seeds == [1004, 1005, 1006]
    assert again.mean == pytest.approx(40.0, abs=0.05)
    assert corr["validations"]["rupture_displacement_mm"].mean == pytest.approx(3.0, abs=0.03)
    assert res["verdict"].startswith("Verdict: CALIBRATED (after the correction")
    text = (tmp_path / "cal" / "report.md").read_text()
    assert "## 6. Correction for the design's packings" in text
    # without the correction the verdict says what is missed, by how much
    res2 = calibrate([tmp_path], targets, tmp_path / "cal", runner=runner, progress=False, validate=3, correct=False)
    assert res2["correction"] is None and res2["verdict"].startswith("Verdict: NOT CALIBRATED")
    assert re.search(r"missed: rupture_force_N: validated mean 4[23]\.\d+ N \(\+7\.[45]\d %", res2["verdict"])
