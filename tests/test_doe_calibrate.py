"""`calibrate` end to end with a reduced study set and an analytic runner.

The runner is a deterministic analytic response, quadratic in the bond disk
radius and linear in friction, plus a small seed-dependent offset (packing
scatter stand-in). Because it is known in closed form, each stage is checked
against an independent calculation: the active factors, the best path step,
the coded CCD coefficients and the validated force at the chosen optimum.
"""
import math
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
    for heading in ("## 1. Screening", "## 2. Path", "## 3. Central composite", "## 4. Optimum", "## Validation"):
        assert heading in text
    for png in ("screening/analysis/pareto.png", "path/analysis/path.png", "ccd/analysis/residuals.png",
                "optimum/validation.png"):
        assert (out / png).stat().st_size > 0
    # rerun: everything is already finished, nothing is run twice
    res2 = calibrate([tmp_path], TARGET_N, out, runner=_must_not_run, progress=False, validate=3)
    assert res2["validation"].values == v.values


def _must_not_run(spec, out_dir):
    raise AssertionError("a finished run was run again")
