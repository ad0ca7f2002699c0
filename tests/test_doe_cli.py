"""`tdem doe ...` and `tdem calibrate` through the real command line entry point."""
from pathlib import Path

import pytest

from tdem.cli import main

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "doe" / "paper"


def test_doe_analyze_pb_table(tmp_path, capsys):
    assert main(["doe", "analyze", str(PAPER / "table4_plackett_burman.csv"), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "anova.csv").exists() and (tmp_path / "pareto.png").exists()
    assert "pb analysis written" in capsys.readouterr().out


def test_doe_optimize_reports_gap_at_paper_optimum(tmp_path, capsys):
    a = tmp_path / "ccd"
    assert main(["doe", "analyze", str(PAPER / "table7_central_composite.csv"), "--coding",
                 str(PAPER / "table7_coding.csv"), "--out", str(a)]) == 0
    capsys.readouterr()
    assert main(["doe", "optimize", str(a), "--target", "62.92", "--model", "truncated",
                 "--at", "L=0.78,B=0.47,H=5.21e7,G=4.61e7", "--solutions", "3"]) == 0
    out = capsys.readouterr().out
    assert "vs target 62.92 N: gap +1.2" in out or "vs target 62.92 N: gap +1.1" in out
    assert (a / "optimize" / "report.md").exists()


def test_user_errors_are_one_line_exit_2(tmp_path, capsys):
    assert main(["doe", "analyze", str(tmp_path / "missing.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tdem: error:") and "missing.csv" in err and "\n" not in err
    bad = tmp_path / "s.toml"
    bad.write_text('[study]\nscene = "nope.toml"\n[design]\ntype = "plackett_burman"\n[[factor]]\ncode = "A"\n'
                   'key = "bond.disk_radius"\nunit = "mm"\nlow = 0.6\nhigh = 1.0\n')
    assert main(["doe", "run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nope.toml" in err and "does not exist" in err and "\n" not in err
    assert main(["doe", "analyze", str(PAPER / "table6_steepest_ascent.csv"), "--design", "path"]) == 2
    assert "--target" in capsys.readouterr().err


def test_parsers_registered():
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    with pytest.raises(SystemExit):
        main(["doe", "run", "--help"])


def test_calibrate_refuses_bad_targets_in_one_line(tmp_path, capsys):
    for argv, words in ((["--target", "rupture_force_N=abc"], "not a number"),
                        (["--target", "62.92", "--target", "peak_N=3+-1"], "name one of them"),
                        (["--target", "rupture_force_N=62.92+-0"], "sd must be > 0"),
                        (["--target", "62.92", "--validate", "1"], "at least 2 seeds")):
        assert main(["calibrate", str(ROOT / "doe" / "calibration"), "--out", str(tmp_path / "out"),
                     *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("tdem: error:") and words in err and "\n" not in err, err
    assert not (tmp_path / "out").exists()          # nothing half-written


def test_shipped_calibration_studies_compute_their_path():
    from tdem.doe.calibrate import find_studies
    st = find_studies([ROOT / "doe" / "calibration"])
    assert st["path"].design["from_screening"] is True
    codes = {f.code for f in st["screening"].varied}
    # the paper's eleven factors, the bonding range as a count, and the separation factor
    assert codes == set("ABCDEFGHJKL") | {"M", "N"}
    assert st["screening"].factor("M").key == "bond.target_bonds_per_particle"
    assert st["screening"].factor("N").key == "bond.separation_factor"
    # the paper's printed path stays as written
    assert find_studies([ROOT / "doe"])["path"].design["from_screening"] is False
