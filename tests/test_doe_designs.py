"""Designs against their definitions and the seed paper's Tables 4, 6 and 7."""
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tdem.doe import designs
from tdem.errors import DataError

PAPER = Path(__file__).resolve().parents[1] / "doe" / "paper"
CODES11 = list("ABCDEFGHJKL")


def quadratic_residue_generator(n_runs):
    """Paley's construction, independent of the stored strings: + at 0 and at the quadratic residues mod N-1."""
    p = n_runs - 1
    qr = {(i * i) % p for i in range(1, p)}
    return [1 if (i == 0 or i in qr) else -1 for i in range(p)]


@pytest.mark.parametrize("n", sorted(designs.PB_GENERATORS))
def test_pb_is_orthogonal_and_balanced(n):
    X = designs.plackett_burman(n)
    assert X.shape == (n, n - 1)
    np.testing.assert_array_equal(X.T @ X, n * np.eye(n - 1))
    np.testing.assert_array_equal(X.sum(axis=0), np.zeros(n - 1))


@pytest.mark.parametrize("n", [8, 12, 20, 24])
def test_pb_generators_are_the_1946_quadratic_residue_rows(n):
    assert list(designs.plackett_burman(n)[:-1, 0].astype(int)) == quadratic_residue_generator(n)


def test_pb24_first_11_columns_reproduce_table4_up_to_row_order():
    t = pd.read_csv(PAPER / "table4_plackett_burman.csv")
    fact = t[(t[CODES11] != 0).any(axis=1)][CODES11].values.astype(int)
    assert fact.shape == (24, 11)
    X = designs.plackett_burman(24, 11).astype(int)
    assert sorted(map(tuple, X)) == sorted(map(tuple, fact))
    # the other cyclic convention (generator as a row, rows shifted right) is a different design:
    g = np.array(quadratic_residue_generator(24))
    rows = np.vstack([np.roll(g, i) for i in range(23)] + [-np.ones(23, int)])[:, :11]
    assert sorted(map(tuple, rows)) != sorted(map(tuple, fact))
    # one centre point: Table 4 row 8
    assert ((t[CODES11] == 0).all(axis=1)).sum() == 1


def test_pb_errors():
    with pytest.raises(DataError, match="allowed runs"):
        designs.plackett_burman(28)
    with pytest.raises(DataError, match="holds 1 to 11"):
        designs.plackett_burman(12, 12)
    assert designs.smallest_pb_runs(11) == 12 and designs.smallest_pb_runs(12) == 16


def test_ccd_standard_order_is_table7():
    t = pd.read_csv(PAPER / "table7_central_composite.csv").sort_values("std")
    pts = designs.central_composite(4, alpha=2.0, n_centre=3)
    X = np.array([p.coded for p in pts])
    np.testing.assert_array_equal(X, t[list("LBHG")].values)
    assert [p.point_type for p in pts].count("axial") == 8


def test_ccd_variants():
    assert designs.rotatable_alpha(4) == pytest.approx(2.0)
    assert designs.rotatable_alpha(2) == pytest.approx(np.sqrt(2))
    rot = np.array([p.coded for p in designs.central_composite(3, "rotatable", n_centre=2)])
    assert rot.shape == (8 + 6 + 2, 3)
    assert np.abs(rot).max() == pytest.approx(8 ** 0.25)
    # rotatable: every non-centre point of a 2-factor rotatable CCD lies on the circle of radius sqrt(2)
    r2 = np.array([p.coded for p in designs.central_composite(2, "rotatable", n_centre=0)])
    np.testing.assert_allclose(np.linalg.norm(r2, axis=1), np.sqrt(2))
    ins = np.array([p.coded for p in designs.central_composite(2, "rotatable", "inscribed", 1)])
    assert np.abs(ins).max() == pytest.approx(1.0)
    assert np.abs(ins[:4]).max() == pytest.approx(1 / np.sqrt(2))
    face = np.array([p.coded for p in designs.central_composite(3, 2.0, "face_centred", 1)])
    assert set(np.unique(face)) == {-1.0, 0.0, 1.0}
    with pytest.raises(DataError, match="kind"):
        designs.central_composite(2, kind="spherical")


def test_steepest_ascent_steps_follow_the_gradient():
    b = [36.8, 13.6, 13.5, -11.4]
    s = designs.steepest_ascent_steps(b, 0, 0.25)
    np.testing.assert_allclose(s / s[0], np.array(b) / b[0])
    assert s[0] == pytest.approx(0.25)
    P = designs.path_points([0, 0, 0, 0], s, 3)
    np.testing.assert_allclose(P[3], 3 * s)


def test_relative_error_and_best_step_reproduce_table6():
    t = pd.read_csv(PAPER / "table6_steepest_ascent.csv")
    done = t.dropna(subset=["rupture_force_N"])
    re = designs.relative_error_pct(done["rupture_force_N"], 62.92)
    np.testing.assert_allclose(np.round(re, 2), done["relative_error_pct"], atol=1e-9)
    assert t["no"][designs.best_path_step(list(t["rupture_force_N"]), 62.92)] == 4


def test_ccd_one_factor_has_five_levels():
    X = np.array([p.coded for p in designs.central_composite(1, "rotatable", n_centre=2)])
    a = 2 ** 0.25
    np.testing.assert_allclose(sorted(set(X[:, 0].round(9))), [-a, -1.0, 0.0, 1.0, a])
