"""Study files: the shipped ones against the paper's tables, and one-line errors for bad input."""
from pathlib import Path

import pandas as pd
import pytest

from tdem.doe.study import format_override, load_study, response_unit
from tdem.errors import DataError

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "doe" / "paper"


def test_pb_study_levels_are_table3():
    s = load_study(ROOT / "doe" / "pb_screening.toml")
    t3 = pd.read_csv(PAPER / "table3_factor_levels.csv").set_index("code")
    assert [f.code for f in s.varied] == list(t3.index)
    for f in s.factors:
        assert f.low == pytest.approx(t3.loc[f.code, "low"])
        assert f.centre == pytest.approx(t3.loc[f.code, "center"])
        assert f.high == pytest.approx(t3.loc[f.code, "high"])
    runs = s.runs()
    assert len(runs) == 25 and runs[-1].point_type == "centre"
    assert s.scene_path.endswith("scenes/orss_coarse.toml")
    r1 = runs[0]
    # standard-order row 1 is the generator's first entries; check overrides carry units correctly
    assert "bond.disk_radius=1.0 mm" in r1.overrides and "simulation.seed=1" in r1.overrides
    assert any(o.startswith("bond.normal_stiffness_per_area=32000000") for o in r1.overrides)


def test_path_study_reproduces_table6_to_print_precision():
    s = load_study(ROOT / "doe" / "steepest_ascent.toml")
    t6 = pd.read_csv(PAPER / "table6_steepest_ascent.csv")
    runs = s.runs()
    assert len(runs) == len(t6) == 8
    for r, (_, row) in zip(runs, t6.iterrows()):
        assert round(r.actual["B"], 2) == pytest.approx(row["B"])
        assert round(r.actual["L"], 2) == pytest.approx(row["L_mm"])
        assert round(r.actual["G"] / 1e7, 2) == pytest.approx(row["G_N_per_m3"] / 1e7)
        assert round(r.actual["H"] / 1e7, 2) == pytest.approx(row["H_N_per_m3"] / 1e7)
    # held factors at Table 3 centre values in every run
    assert "interactions.0.restitution=0.3" in runs[3].overrides
    assert "bond.critical_shear_stress=650000000.0" in runs[3].overrides


def test_ccd_study_is_table7_in_actual_units():
    s = load_study(ROOT / "doe" / "ccd.toml")
    t7 = pd.read_csv(PAPER / "table7_central_composite.csv").sort_values("std")
    cod = pd.read_csv(PAPER / "table7_coding.csv").set_index("factor")
    runs = s.runs()
    assert len(runs) == 27
    for r, (_, row) in zip(runs, t7.iterrows()):
        for c in "LBHG":
            expect = cod.loc[c, "center"] + row[c] * (cod.loc[c, "plus1"] - cod.loc[c, "minus1"]) / 2
            assert r.actual[c] == pytest.approx(expect, rel=1e-9)
    centre = [r for r in runs if r.point_type == "centre"]
    assert [r.seed for r in centre] == [1, 2, 3]
    assert [r.run_id for r in centre] == ["ccd-025", "ccd-026", "ccd-027"]


def test_format_override_units():
    assert format_override("bond.disk_radius", 0.78, "mm") == "bond.disk_radius=0.78 mm"
    assert format_override("bond.critical_normal_stress", 3e8, "Pa") == "bond.critical_normal_stress=300000000.0"
    assert format_override("interactions.0.static_friction", 0.47, "-") == "interactions.0.static_friction=0.47"
    assert response_unit("rupture_force_N") == "N" and response_unit("rupture_displacement_mm") == "mm"
    assert response_unit("n_bonds_broken") == "-"


GOOD = """
[study]
scene = "s.toml"
[design]
type = "plackett_burman"
runs = 8
[[factor]]
code = "A"
key = "bond.disk_radius"
unit = "mm"
low = 0.6
high = 1.0
"""


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace('low = 0.6', ''), "give low and high"),
    (lambda s: s.replace('unit = "mm"', 'unit = "furlongs/fortnight^q"'), "unit"),
    (lambda s: s.replace('high = 1.0', 'high = 0.5'), "must be greater than low"),
    (lambda s: s.replace('low = 0.6', 'low = 0.6\ncentre = 0.7'), "not the midpoint"),
    (lambda s: s.replace('key = "bond.disk_radius"', 'key = "simulation.seed"'), "packing seed"),
    (lambda s: s.replace('type = "plackett_burman"', 'type = "taguchi"'), "allowed"),
    (lambda s: s.replace('runs = 8', 'runs = 28'), "allowed runs"),
    (lambda s: s + s[s.index("[[factor]]"):], "used twice"),
    (lambda s: s.replace('low = 0.6', 'low = "big"'), "must be a number"),
    (lambda s: s.replace("[design]", "[design\n"), "not valid TOML"),
])
def test_bad_study_files_give_one_line_errors_naming_the_file(tmp_path, edit, match):
    p = tmp_path / "bad.toml"
    p.write_text(edit(GOOD))
    with pytest.raises(DataError, match=match) as e:
        load_study(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert "bad.toml" in msg or "28" in msg


def test_good_minimal_study(tmp_path):
    p = tmp_path / "ok.toml"
    p.write_text(GOOD)
    s = load_study(p)
    assert len(s.runs()) == 8 and s.responses == ("rupture_force_N",)


@pytest.mark.parametrize("key, match", [
    ("bond.disk_radiuss", r"'bond.disk_radiuss' is not a scene key"),
    ("simulation.backend", "does not take a number"),
])
def test_factor_keys_are_checked_against_the_scene_declaration(tmp_path, key, match):
    # issue 16: the factor's key is read off the same declaration as the loader and --set
    p = tmp_path / "bad.toml"
    p.write_text(GOOD.replace('key = "bond.disk_radius"', f'key = "{key}"'))
    with pytest.raises(DataError, match=match) as e:
        load_study(p)
    assert "bad.toml" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace('scene = "s.toml"', 'scene = "s.toml"\nresponse = "peak_N"'),
     r"\[study\]: unknown key 'response'"),
    (lambda s: s.replace('runs = 8', 'runs = 8\ncentre_point = 2'), r"\[design\]: unknown key 'centre_point'"),
])
def test_misspelt_study_and_design_keys_are_refused(tmp_path, edit, match):
    # they were silently ignored: a [design] centre_point = 2 ran no centre points
    p = tmp_path / "bad.toml"
    p.write_text(edit(GOOD))
    with pytest.raises(DataError, match=match):
        load_study(p)
