"""tdem.measure.bending and `tdem measured --bending`: paper eqs 4-6, Tables 1-2.

Published values: Table 1 (second moment mm^4, loading force N at 8 mm
deflection, span 75 mm, E in 1e6 Pa), Table 2 (G of ORSS 4.56e6 Pa with
nu = 0.4). The beam formula itself is checked against a numerical
unit-load (virtual work) integration of Euler-Bernoulli bending.
"""
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import integrate

from tdem.cli import main
from tdem.errors import DataError
from tdem.measure import bending as b

TABLE1 = Path(__file__).parents[1] / "doe" / "paper" / "table1_three_point_bending.csv"


def published_rows():
    with open(TABLE1) as fh:
        return list(csv.DictReader(fh))


def test_formula_matches_virtual_work_integration():
    # simply supported beam, central load F: M(x) = F x / 2, unit-load moment m(x) = x / 2
    F, L, E, I = 30.0, 0.075, 12e6, 2.7e-9
    half, _ = integrate.quad(lambda x: (F * x / 2) * (x / 2) / (E * I), 0, L / 2)
    delta = 2 * half
    assert b.bending_modulus_Pa(F, delta, L, I) == pytest.approx(E, rel=1e-10)


def test_second_moment_of_circle():
    # pi d^4 / 64 for d = 15 mm: 50625 pi / 64 mm^4
    assert b.second_moment_circle_m4(0.015) * 1e12 == pytest.approx(2485.0489, abs=1e-3)


def test_reproduces_table1_per_specimen():
    specs = b.read_bending_table(TABLE1, span_m=0.075, deflection_m=0.008)
    rows = published_rows()
    assert len(specs) == len(rows) == 10
    for s, row in zip(specs, rows):
        e_mpa = s.modulus_Pa() / 1e6
        # published E is rounded to 0.01 MPa, and it was computed from unrounded force and
        # second moment: allow half a digit of each input, propagated, plus the output rounding
        f, i2 = float(row["loading_force_N"]), float(row["second_moment_mm4"])
        tol = 0.005 + e_mpa * (0.005 / f + 0.005 / i2)
        assert e_mpa == pytest.approx(float(row["elastic_modulus_MPa"]), abs=tol), row["no"]
        assert s.table_modulus_Pa == pytest.approx(float(row["elastic_modulus_MPa"]) * 1e6)


def test_reproduces_table1_mean_and_table2_shear_modulus():
    doc = b.summarise(b.read_bending_table(TABLE1, span_m=0.075, deflection_m=0.008), poisson=0.4)
    mean_e = doc["overall"]["elastic_modulus_Pa"]["mean"]
    assert round(mean_e / 1e6, 2) == 12.76                    # Table 1 average
    g = doc["overall"]["shear_modulus_Pa"]
    assert g == pytest.approx(12.76e6 / (2 * 1.4), rel=1e-3)  # 4.557e6 Pa
    assert round(g / 1e6, 2) == 4.56                          # Table 2
    for r in doc["specimens"]:
        assert r["shear_modulus_Pa"] == pytest.approx(r["elastic_modulus_Pa"] / 2.8)


def test_diameter_column_and_units(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("specimen,diameter (mm),force (N),deflection (mm),span (cm)\nA,15,30,8,7.5\n")
    (s,) = b.read_bending_table(p)
    i2 = math.pi * 0.015 ** 4 / 64
    assert s.name == "A"
    assert s.modulus_Pa() == pytest.approx(30 * 0.075 ** 3 / (48 * 0.008 * i2))


def test_curve_mode_recovers_modulus(tmp_path):
    E, d, L = 12.76e6, 0.015, 0.075
    i2 = math.pi * d ** 4 / 64
    k = 48 * E * i2 / L ** 3                       # N/m
    defl = np.linspace(0, 10, 251)                  # mm; softening only beyond 8 mm
    force = k * defl * 1e-3 * np.where(defl > 8, 1 - 0.05 * (defl - 8), 1.0)
    p = tmp_path / "bend.csv"
    p.write_text("Deflection (mm),Force (N)\n" + "".join(f"{a:.4f},{f:.5f}\n" for a, f in zip(defl, force)))
    out = tmp_path / "out"
    assert main(["measured", "--bending", str(p), "--span", "75 mm", "--diameter", "15 mm",
                 "--out", str(out)]) == 0
    doc = json.loads((out / "bending_summary.json").read_text())
    assert doc["specimens"][0]["elastic_modulus_Pa"] == pytest.approx(E, rel=1e-4)
    assert doc["overall"]["shear_modulus_Pa"] == pytest.approx(E / 2.8, rel=1e-4)


def test_cli_table(tmp_path, capsys):
    assert main(["measured", "--bending", str(TABLE1), "--span", "75 mm", "--deflection", "8 mm",
                 "--poisson", "0.4", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "bending_summary.json").read_text())
    got = np.array([r["elastic_modulus_Pa"] / 1e6 for r in doc["specimens"]])
    published = np.array([float(r["elastic_modulus_MPa"]) for r in published_rows()])
    np.testing.assert_allclose(got, published, atol=0.008)  # per-row rounding, see above
    assert "MPa" in capsys.readouterr().out


@pytest.mark.parametrize("args, piece", [
    (["--span", "75 mm"], "--deflection"),
    (["--deflection", "8 mm"], "--span"),
    (["--span", "75", "--deflection", "8 mm"], "'75 mm'"),
    (["--span", "75 mm", "--deflection", "8 mm", "--poisson", "0.7"], "--poisson"),
])
def test_cli_errors(args, piece, capsys):
    assert main(["measured", "--bending", str(TABLE1), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdem: error:") and piece in err


def test_non_numeric_cell_names_line(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("no,second_moment_mm4,loading_force_N\n1,2714.59,28.38\n2,abc,30.8\n")
    with pytest.raises(DataError, match=r"line 3: non-numeric second moment 'abc'"):
        b.read_bending_table(p, span_m=0.075, deflection_m=0.008)
