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
