"""Desirability optimisation on the paper's Table 7 model; the gap between eq. 9 and the target."""
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from tdem.doe import analysis as an
from tdem.doe import optimize as opt
from tdem.doe import report
from tdem.errors import DataError

PAPER = Path(__file__).resolve().parents[1] / "doe" / "paper"
PAPER_OPTIMUM = "L=0.78,B=0.47,H=5.21e7,G=4.61e7"


@pytest.fixture(scope="module")
def surface():
    ds = an.load_dataset(PAPER / "table7_central_composite.csv", coding=PAPER / "table7_coding.csv")
    return an.analyze_surface(ds)


def test_desirability_target_shape():
    d = opt.desirability_target([40, 50, 62.92, 70, 80, 90], 50, 62.92, 80)
    np.testing.assert_allclose(d, [0, 0, 1, (80 - 70) / (80 - 62.92), 0, 0])
    assert opt.desirability_target([56.46], 50, 62.92, 80)[0] == pytest.approx(0.5)


def test_solutions_hit_the_target_inside_the_region(surface):
    sols = opt.optimize_target(surface.model, 62.92, n_starts=60, n_solutions=5)
    assert len(sols) == 5
    for s in sols:
        assert s.predicted == pytest.approx(62.92, abs=1e-3)
        assert s.desirability > 0.999
        assert np.all(np.abs(s.coded) <= 1 + 1e-9)
        # independent evaluation of the reduced model in actual units
        assert surface.model.predict_actual(s.actual[None, :])[0] == pytest.approx(s.predicted)
    # distinct solutions
    C = np.array([s.coded for s in sols])
    d = np.linalg.norm(C[:, None] - C[None], axis=2) + np.eye(len(C)) * 9
    assert d.min() >= 0.1


def test_paper_optimum_predicts_about_64_1_N_not_the_target(surface, tmp_path):
    eq9 = surface.truncated_model
    at = opt.parse_at(PAPER_OPTIMUM, eq9)
    # hand evaluation of eq. (9) in Table 7's coded units
    A, B, C, D = (0.78 - 0.80) / 0.05, (0.47 - 0.53) / 0.08, (5.21 - 4.96) / 0.44, (4.61 - 5.00) / 0.45
    hand = 66.52 + 5.44 * A + 1.06 * B + 2.01 * C + 1.21 * D - 0.66 * A * B + 0.39 * A * C + 0.74 * A * D \
        + 0.86 * B * D - 0.25 * A ** 2
    pred = eq9.predict_actual(at[None, :])[0]
    assert pred == pytest.approx(hand, abs=0.02)
    assert round(pred, 1) == 64.1
    sols = opt.optimize_target(eq9, 62.92, n_starts=40, n_solutions=3)
    path = opt.write_optimize_report(tmp_path, eq9, 62.92, sols, at)
    text = path.read_text()
    assert f"model prediction {pred:.4g} N vs target 62.92 N: gap +{pred - 62.92:.3g} N" in text
    assert (tmp_path / "solutions.csv").exists() and (tmp_path / "optimum.json").exists()


def test_validation_statistics_are_t_intervals():
    vals = [58.1, 61.0, 63.4, 60.2, 59.9]
    v = opt.validation_stats(vals, 62.92, 64.1)
    m, s, n = np.mean(vals), np.std(vals, ddof=1), len(vals)
    h = stats.t.ppf(0.975, n - 1) * s / np.sqrt(n)
    assert v.ci95 == pytest.approx((m - h, m + h))
    assert v.relative_error_pct == pytest.approx(abs(m - 62.92) / 62.92 * 100)
    with pytest.raises(DataError):
        opt.validation_stats([], 62.92, 64.1)


def test_validation_needs_a_study_model(surface):
    with pytest.raises(DataError, match="fitted to a sweep"):
        opt.validate(surface.model, np.array([0.8, 0.5, 5e7, 5e7]), 3, "/tmp/never", 62.92)


def test_load_model_from_analysis_folder(tmp_path):
    report.analyze(PAPER / "table7_central_composite.csv", out_dir=tmp_path, coding=PAPER / "table7_coding.csv")
    for which in ("reduced", "full", "truncated"):
        m = opt.load_model(tmp_path, which)
        assert m.unit == "N" and m.codes == ["L", "B", "H", "G"]
    full = opt.load_model(tmp_path, "full")
    assert full.predict_coded(np.zeros((1, 4)))[0] == pytest.approx(66.52)
    with pytest.raises(DataError, match="--at"):
        opt.parse_at("L=0.78", full)
