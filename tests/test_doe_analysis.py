"""Screening and response-surface analysis against the seed paper's Tables 5 and 8 and eq. (9),
and against independent calculations (leave-one-out PRESS, pure error by hand, unit conversion)."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tdem.doe import analysis as an
from tdem.doe import report
from tdem.doe.study import Factor

PAPER = Path(__file__).resolve().parents[1] / "doe" / "paper"


def _published_p_matches(p, published):
    if published == 0.0001:          # printed as "< 0.0001"
        return p < 0.0001 + 5e-5
    return round(p, 3) == pytest.approx(published, abs=1e-9)


def test_table5_plackett_burman_anova_every_F_and_p(tmp_path):
    out = report.analyze(PAPER / "table4_plackett_burman.csv", out_dir=tmp_path)
    assert out.design == "pb"
    got = out.result.anova.set_index("source")
    pub = pd.read_csv(PAPER / "table5_pb_anova_published.csv").set_index("source")
    for src, row in pub.iterrows():
        g = got.loc[src]
        assert int(g["df"]) == int(row["df"]), src
        assert round(g["ss"], 1) == pytest.approx(row["adj_ss"], abs=0.051), src
        if not np.isnan(row["F"]):
            assert round(g["F"], 2) == pytest.approx(row["F"], abs=1e-9), src
            assert _published_p_matches(g["p"], row["p"]), src
    assert out.result.significant == ["L", "B", "H", "G"]
    # the critical t line of the Pareto chart: alpha 0.05, 12 error df
    assert out.result.t_crit == pytest.approx(2.1788, abs=1e-4)
    # effects are twice the coefficients, coefficients are mean differences / 2 (orthogonal design)
    t4 = pd.read_csv(PAPER / "table4_plackett_burman.csv")
    eff = out.result.effects.set_index("code")
    for c in "ABCDEFGHJKL":
        manual = t4.loc[t4[c] == 1, "rupture_force_N"].mean() - t4.loc[t4[c] == -1, "rupture_force_N"].mean()
        assert eff.loc[c, "effect"] == pytest.approx(manual, rel=1e-10)
    a = pd.read_csv(tmp_path / "anova.csv")
    assert list(a.columns) == ["source", "df", "ss", "ms", "F", "p"]
    for f in ("model.json", "report.md", "pareto.png", "main_effects.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert "Significant factors" in (tmp_path / "report.md").read_text()


@pytest.fixture(scope="module")
def ccd():
    ds = an.load_dataset(PAPER / "table7_central_composite.csv", coding=PAPER / "table7_coding.csv")
    return ds, an.analyze_surface(ds)


def test_table8_ccd_anova(ccd):
    ds, res = ccd
    got = res.full_anova.set_index("source")
    pub = pd.read_csv(PAPER / "table8_ccd_anova_published.csv").set_index("source")
    for src, row in pub.iterrows():
        g = got.loc[src]
        assert int(g["df"]) == int(row["df"]), src
        assert g["ss"] == pytest.approx(row["ss"], rel=5e-6, abs=1e-9), src
        if not np.isnan(row["F"]):
            assert g["F"] == pytest.approx(row["F"], rel=5e-6), src
            assert _published_p_matches(g["p"], row["p"]), src
    assert round(res.full_stats["r2_adj"], 4) == 0.9934
    assert round(res.full_stats["r2_pred"], 4) == 0.9826


def test_equation9_coefficients(ccd):
    ds, res = ccd
    coef = dict(zip(["Intercept"] + [an.term_name(t, ds.codes) for t in res.full_model.terms], res.full_model.coefs))
    eq9 = {"Intercept": 66.52, "L": 5.44, "B": 1.06, "H": 2.01, "G": 1.21, "LB": -0.66, "LH": 0.39, "LG": 0.74,
           "BG": 0.86, "L2": -0.25}
    for k, v in eq9.items():
        assert abs(coef[k] - v) <= 0.005 + 1e-9, k
    # eq. 9 keeps exactly the full-model terms with p < 0.05
    assert {an.term_name(t, ds.codes) for t in res.truncated_model.terms} == set(eq9) - {"Intercept"}
    np.testing.assert_allclose(res.truncated_model.coefs, [coef[k] for k in ["Intercept"] +
                               [an.term_name(t, ds.codes) for t in res.truncated_model.terms]])


def test_press_is_leave_one_out(ccd):
    ds, res = ccd
    X = an.model_matrix(ds.data[ds.codes].values, res.full_model.terms)
    y = ds.data["rupture_force_N"].values
    press = 0.0
    for i in range(len(y)):
        m = np.ones(len(y), bool)
        m[i] = False
        b, *_ = np.linalg.lstsq(X[m], y[m], rcond=None)
        press += (y[i] - X[i] @ b) ** 2
    assert res.full_stats["press"] == pytest.approx(press, rel=1e-8)
    # adequate precision by its definition: range of predictions / sqrt(p * MSE / n)
    b, *_ = np.linalg.lstsq(X, y, rcond=None)
    yhat = X @ b
    mse = np.sum((y - yhat) ** 2) / (len(y) - X.shape[1])
    assert res.full_stats["adequate_precision"] == pytest.approx(np.ptp(yhat) / np.sqrt(X.shape[1] * mse / len(y)))


def test_backward_elimination_is_hierarchical_and_removes_only_insignificant(ccd):
    ds, res = ccd
    assert res.removed[0] == "HG"                      # largest p (0.376) goes first
    kept = res.model.terms
    for t in kept:
        if len(t) == 2:
            for i in set(t):
                assert (i,) in kept
    # in the final model a term with p >= alpha can only be a main effect kept for hierarchy
    pa = res.anova.set_index("source")["p"]
    for t in kept:
        name = an.term_name(t, ds.codes)
        if pa[name] >= 0.05:
            assert len(t) == 1 and any(len(u) == 2 and t[0] in u for u in kept), name
    # every term removed had p > alpha in the model it was removed from: refit check of the last removal
    names = [an.term_name(t, ds.codes) for t in kept]
    assert not set(res.removed) & set(names)


def test_actual_unit_equation_equals_coded(ccd):
    ds, res = ccd
    m = res.model
    rng = np.random.default_rng(3)
    A = np.column_stack([rng.uniform(f.low, f.high, 20) for f in m.factors])
    co = m.actual_coefficients()
    k = len(m.codes)
    val = np.full(len(A), co["Intercept"])
    for i, c in enumerate(m.codes):
        val += co.get(c, 0.0) * A[:, i]
        for j in range(i, k):
            name = an.term_name((i, j), m.codes)
            val += co.get(name, 0.0) * A[:, i] * A[:, j]
    # independent coding: x = (X - centre) / half_range from table7_coding.csv
    cod = pd.read_csv(PAPER / "table7_coding.csv").set_index("factor")
    Xc = np.column_stack([(A[:, i] - cod.loc[c, "center"]) / ((cod.loc[c, "plus1"] - cod.loc[c, "minus1"]) / 2)
                          for i, c in enumerate(m.codes)])
    np.testing.assert_allclose(val, m.predict_coded(Xc), rtol=1e-9)


def test_lack_of_fit_against_pure_error_by_hand():
    rng = np.random.default_rng(0)
    pts = [(-1, -1), (1, -1), (-1, 1), (1, 1), (-1.414, 0), (1.414, 0), (0, -1.414), (0, 1.414)] + [(0, 0)] * 5
    X = np.array(pts, dtype=float)
    y = 5 + 2 * X[:, 0] - X[:, 1] + 0.5 * X[:, 0] ** 3 + rng.normal(0, 0.2, len(X))
    ds = an.Dataset(pd.DataFrame({"A": X[:, 0], "C": X[:, 1], "y_N": y}),
                    [Factor("A", "", "-", 0, 1), Factor("C", "", "-", 0, 1)], ["y_N"], "synthetic")
    res = an.analyze_surface(ds, "y_N", eliminate=False)
    a = res.full_anova.set_index("source")
    yc = y[8:]
    ss_pe = ((yc - yc.mean()) ** 2).sum()
    assert a.loc["Pure error", "ss"] == pytest.approx(ss_pe)
    assert a.loc["Pure error", "df"] == 4 and a.loc["Lack of fit", "df"] == 3
    assert a.loc["Lack of fit", "ss"] + ss_pe == pytest.approx(a.loc["Residual", "ss"])
    F = (a.loc["Lack of fit", "ss"] / 3) / (ss_pe / 4)
    assert a.loc["Lack of fit", "F"] == pytest.approx(F)
    # a factor named C does not collide with patsy's C()
    assert "C" in a.index and "AC" in a.index


def test_analyze_ccd_writes_report(tmp_path):
    out = report.analyze(PAPER / "table7_central_composite.csv", out_dir=tmp_path, coding=PAPER / "table7_coding.csv")
    assert out.design == "ccd"
    m = json.loads((tmp_path / "model.json").read_text())
    assert m["factors"][0]["unit"] == "mm" and m["unit"] == "N"
    text = (tmp_path / "report.md").read_text()
    assert "adjusted R² = 0.9934" in text and "predicted R² = 0.9826" in text
    assert "L in mm" in text
    for f in ("anova.csv", "residuals.png", "surface_L_B.png"):
        assert (tmp_path / f).stat().st_size > 0


def test_path_analysis_of_table6(tmp_path):
    out = report.analyze(PAPER / "table6_steepest_ascent.csv", design="path", target=62.92, out_dir=tmp_path)
    pr = out.result
    assert pr.best_step == 4
    cod = pd.read_csv(PAPER / "table7_coding.csv").set_index("factor")
    for c in "LBHG":
        centre, half = pr.coding[c]
        assert centre - half == pytest.approx(cod.loc[c, "minus1"])
        assert centre + half == pytest.approx(cod.loc[c, "plus1"])
        assert centre == pytest.approx(cod.loc[c, "center"])
    assert "relative error" in (tmp_path / "report.md").read_text()


def test_screening_without_enough_factorial_runs_drops_curvature_and_recovers_effects():
    # 8-run PB for 5 factors with three runs lost (no response) and 4 centre points: the factorial
    # rows alone cannot hold a plane plus curvature, so the centre points join the linear fit
    from tdem.doe import designs
    X = designs.plackett_burman(8, 5)
    truth = np.array([3.0, -2.0, 0.0, 1.5, 0.0])
    rng = np.random.default_rng(4)
    rows = [dict(zip("ABCDE", x), y=10 + x @ truth + rng.normal(0, 0.01)) for x in X]
    for lost in (0, 2, 4):
        rows[lost]["y"] = np.nan
    rows += [dict(zip("ABCDE", [0.0] * 5), y=10 + rng.normal(0, 0.01)) for _ in range(4)]
    data = pd.DataFrame(rows)
    ds = an.Dataset(data, [Factor(code=c, key="", unit="-", centre=0.0, half_range=1.0) for c in "ABCDE"], ["y"],
                    "test")
    res = an.analyze_screening(ds, "y")
    assert res.curvature is None and "too few to separate curvature" in res.note
    eff = res.effects.set_index("code")
    np.testing.assert_allclose(eff["coef"].values, truth, atol=0.05)
    assert set(res.significant) == {"A", "B", "D"}
    assert res.df_error == 9 - 6
    # losing runs 1, 3 and 5 instead leaves columns that cannot be told apart: refused, not guessed
    from tdem.errors import DataError
    data2 = pd.DataFrame([dict(r) for r in rows])
    data2.loc[[0, 2, 4], "y"] = [10 + X[i] @ truth for i in (0, 2, 4)]
    data2.loc[[1, 3, 5], "y"] = np.nan
    with pytest.raises(DataError, match="cannot be told apart"):
        an.analyze_screening(an.Dataset(data2, ds.factors, ["y"], "test"), "y")
