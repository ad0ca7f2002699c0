"""tdem.measure.measured and `tdem measured`: reading test-machine exports.

No real exports were available, so the fixtures below are written by hand
from the layouts these programs produce, filled with an analytic curve
whose rupture point and stiffness are known by construction (``truth``).
What each imitates:

* ``generic.csv``: a plain comma-separated export, one specimen per file,
  comment and key/value lines above the column names, units in the names.
* ``exponent.csv``: Stable Micro Systems Exponent "export all graphs"
  layout: a title line, a line of specimen names over column triplets
  ``Time (sec), Distance (mm), Force (g)`` per specimen, quoted cells,
  shorter specimens padded with empty cells.
* ``vectorpro_semicolon.txt`` / ``vectorpro_tab.txt``: Mecmesin VectorPro
  text export: report lines (test name, sample, speed), then
  ``Time (s); Load (gf); Displacement (mm)`` with decimal commas.
* ``units_row.tsv``: tab-separated with the units in their own row
  (``s  m  kN``), a crosshead *position* in m that falls as the platen
  descends and compression logged as negative force.

The static copies in tests/data/measured/ are the same files (checked by
``test_static_fixtures_match``) so that `tdem measured` can be tried by hand.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from tdem.cli import main
from tdem.errors import DataError
from tdem.measure import measured as m
from tdem.measure.curve import initial_stiffness

G0 = 9.80665
DATA = Path(__file__).parent / "data" / "measured"
SPEED_MM_PER_S = 10.0 / 60.0  # 10 mm/min


def truth(k, d_r, d_max=5.0, step=0.05):
    """Linear rise F = k d to the rupture at d_r, a fall to 55 % and a slow rise (mm, N)."""
    d = np.round(np.arange(0.0, d_max + step / 2, step), 6)
    f = np.where(d <= d_r + 1e-9, k * d, 0.55 * k * d_r + 1.5 * (d - d_r))
    return d, f


SPECIMENS = {  # name: (stiffness N/mm, rupture displacement mm, last displacement mm)
    "Stalk 1": (17.0, 3.60, 5.0),
    "Stalk 2": (19.5, 3.20, 4.5),
    "Stalk 3": (15.0, 4.10, 5.0),
}


def write_generic(path):
    d, f = truth(17.0, 3.60)
    lines = ["# generic comma-separated export, one specimen", "Sample,stalk-A",
             "Time (s),Distance (mm),Force (N)"]
    lines += [f"{di / SPEED_MM_PER_S:.3f},{di:.3f},{fi:.4f}" for di, fi in zip(d, f)]
    path.write_text("\n".join(lines) + "\n")


def write_exponent(path):
    curves = {n: truth(k, dr, dmax) for n, (k, dr, dmax) in SPECIMENS.items()}
    names = list(curves)
    rows = ['"Exponent export: ORSS diametral compression",' + "," * (3 * len(names) - 2),
            ",".join(f'"{n}",,' for n in names),
            ",".join('"Time (sec)","Distance (mm)","Force (g)"' for _ in names)]
    longest = max(c[0].size for c in curves.values())
    for i in range(longest):
        cells = []
        for n in names:
            d, f = curves[n]
            if i < d.size:
                cells += [f"{d[i] / SPEED_MM_PER_S:.2f}", f"{d[i]:.3f}", f"{f[i] / G0 * 1000:.1f}"]
            else:
                cells += ["", "", ""]
        rows.append(",".join(cells))
    path.write_text("\r\n".join(rows) + "\r\n")  # Windows line ends, as exported


def write_vectorpro(path, sep):
    d, f = truth(17.0, 3.60)
    head = ["Mecmesin VectorPro", f"Test name{sep}ORSS compression", f"Sample{sep}ORSS-07",
            f"Speed{sep}10,0 mm/min", f"Date{sep}12/05/2024 10:31", "",
            sep.join(["Time (s)", "Load (gf)", "Displacement (mm)"])]
    body = [sep.join([f"{di / SPEED_MM_PER_S:.2f}".replace(".", ","),
                      f"{fi / G0 * 1000:.1f}".replace(".", ","),
                      f"{di:.3f}".replace(".", ",")]) for di, fi in zip(d, f)]
    path.write_bytes(("\r\n".join(head + body) + "\r\n").encode("cp1252"))


def write_units_row(path):
    d, f = truth(19.5, 3.20, 4.5)
    start_m = 0.1000
    lines = ["Time\tPosition\tForce", "s\tm\tkN"]
    lines += [f"{di / SPEED_MM_PER_S:.3f}\t{start_m - di / 1000:.7f}\t{-fi / 1000:.7f}"
              for di, fi in zip(d, f)]
    path.write_text("\n".join(lines) + "\n")


WRITERS = {
    "generic.csv": write_generic,
    "exponent.csv": write_exponent,
    "vectorpro_semicolon.txt": lambda p: write_vectorpro(p, ";"),
    "vectorpro_tab.txt": lambda p: write_vectorpro(p, "\t"),
    "units_row.tsv": write_units_row,
}


@pytest.fixture
def files(tmp_path):
    out = {}
    for name, writer in WRITERS.items():
        writer(tmp_path / name)
        out[name] = tmp_path / name
    return out


def check_curve(spec, k, d_r, d_tol=1e-3, f_tol=2e-3):
    # first contact by the default trigger, 2 % of the peak force k d_r: on the linear start
    # F = k d the force crosses it at d_t = 0.02 d_r, the new zero; rows below it are cut
    d_t = 0.02 * d_r
    d, f = truth(k, d_r, spec.displacement_mm[-1] + d_t + 1e-6)
    keep = f >= 0.02 * k * d_r - f_tol
    np.testing.assert_allclose(spec.displacement_mm, d[keep] - d_t, atol=d_tol)
    np.testing.assert_allclose(spec.force_N, f[keep], atol=f_tol)
    assert spec.cut["pre_contact_travel_mm"] == pytest.approx(d_t, abs=d_tol)
    row = m.analyse(spec)
    assert row["rupture_force_N"] == pytest.approx(k * d_r, abs=f_tol)
    assert row["rupture_displacement_mm"] == pytest.approx(d_r - d_t, abs=d_tol)
    assert row["initial_stiffness_N_per_mm"] == pytest.approx(k, rel=1e-3)


def test_generic_csv(files):
    (s,) = m.read_measured([files["generic.csv"]])
    assert s.name == "stalk-A"
    check_curve(s, 17.0, 3.60)
    # time counts from the first row kept, as displacement does from first contact
    np.testing.assert_allclose(s.time_s, (s.displacement_mm - s.displacement_mm[0]) / SPEED_MM_PER_S,
                               atol=1e-3)


def test_exponent_side_by_side(files):
    specs = m.read_measured([files["exponent.csv"]])
    assert [s.name for s in specs] == list(SPECIMENS)
    for s in specs:
        k, dr, dmax = SPECIMENS[s.name]
        # from first contact; the 0.1 g force rounding moves the crossing by under 1 um
        assert s.displacement_mm[-1] == pytest.approx(dmax - 0.02 * dr, abs=1e-3)
        # force exported in gram-force with 0.1 g resolution (about 1e-3 N)
        check_curve(s, k, dr, f_tol=0.6e-3)


@pytest.mark.parametrize("name", ["vectorpro_semicolon.txt", "vectorpro_tab.txt"])
def test_vectorpro_decimal_commas_in_gram_force(files, name):
    (s,) = m.read_measured([files[name]])
    assert s.name == "ORSS-07"
    check_curve(s, 17.0, 3.60, f_tol=0.6e-3)


def test_units_row_position_in_metres_and_negative_force(files):
    (s,) = m.read_measured([files["units_row.tsv"]])
    check_curve(s, 19.5, 3.20, d_tol=2e-4, f_tol=1e-4)


def test_static_fixtures_match(tmp_path):
    for name, writer in WRITERS.items():
        writer(tmp_path / name)
        assert (DATA / name).read_bytes() == (tmp_path / name).read_bytes(), name


def test_frame_correction_recovers_the_specimen(tmp_path):
    # frame: 400 N/mm with a slight stiffening-free quadratic term, measured to 150 N
    frame_f = np.linspace(0, 150, 301)
    frame_d = frame_f / 400.0 + 2e-6 * frame_f ** 2
    (tmp_path / "frame.csv").write_text(
        "Deflection (mm),Force (N)\n" + "".join(f"{a:.5f},{b:.4f}\n" for a, b in zip(frame_d, frame_f)))
    d, f = truth(17.0, 3.60)
    recorded = d + np.interp(f, frame_f, frame_d)
    (tmp_path / "spec.csv").write_text(
        "Distance (mm),Force (N)\n" + "".join(f"{a:.5f},{b:.4f}\n" for a, b in zip(recorded, f)))
    (raw,) = m.read_measured([tmp_path / "spec.csv"])
    (cor,) = m.read_measured([tmp_path / "spec.csv"], frame=tmp_path / "frame.csv")
    assert cor.frame_corrected
    # the specimen's own trigger (2 % of 61.2 N) at d_t = 0.072 mm is the zero; rows below cut
    keep = f >= 0.02 * 61.2
    np.testing.assert_allclose(cor.displacement_mm, d[keep] - 0.072, atol=2e-4)
    assert initial_stiffness(cor.displacement_mm, cor.force_N) == pytest.approx(17.0, rel=2e-3)
    # uncorrected: springs in series, 1 / (1/17 + 1/400) at low force (quadratic term small)
    assert initial_stiffness(raw.displacement_mm, raw.force_N) == pytest.approx(
        1 / (1 / 17.0 + 1 / 400.0), rel=0.01)


def test_frame_extrapolates_above_its_largest_force(tmp_path):
    (tmp_path / "frame.csv").write_text("Deflection (mm),Force (N)\n0,0\n0.05,20\n0.1,40\n")
    fr = m.read_frame(tmp_path / "frame.csv", trigger_N=0.0)
    np.testing.assert_allclose(m.frame_deflection_mm(fr, [-5.0, 20.0, 80.0]), [0.0, 0.05, 0.2])


def _write(tmp_path, text, name="bad.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, pieces", [
    ("", ["empty"]),
    ("Time (s),Distance (mm),Stress (MPa)\n0,0,0\n1,0.1,2\n", ["no force column"]),
    ("Distance (mm),Force (N)\n0,0\n0.1,1\nn/a,2\n0.3,3\n", ["line 4", "non-numeric", "n/a"]),
    ("Distance (mm),Force (N)\n0,0\n1,10\n2,20\n1.5,15\n3,30\n", ["line 5", "backwards"]),
    ("Distance (mm),Force (N)\n0.5,3\n", ["1 data row"]),
    ("Distance (mm),Force (lbs)\n0,0\n1,1\n", ["unknown force unit 'lbs'", "kgf"]),
    ("Distance,Force\n0,0\n1,1\n", ["line 1", "no unit", "Distance (mm)"]),
    ("Distance (mm),Force (N),Distance (mm),Force (N)\n0,0,0,0\n1,1,,\n2,2,2,2\n",
     ["line 4", "gaps"]),
])
def test_errors_name_file_and_line(tmp_path, text, pieces):
    p = _write(tmp_path, text)
    with pytest.raises(DataError) as err:
        m.read_measured([p])
    msg = str(err.value)
    assert str(p) in msg and "\n" not in msg
    for piece in pieces:
        assert piece in msg


def test_small_backward_noise_is_accepted(tmp_path):
    p = _write(tmp_path, "Distance (mm),Force (N)\n0,0\n1,10\n2,20\n1.998,20.5\n3,30\n")
    (s,) = m.read_measured([p], trigger_N=0.0)
    assert s.force_N.size == 5


def test_summary_from_toml_json_and_options(tmp_path):
    p = _write(tmp_path, 'n = 10\nrupture_force = "62.92 +- 8.70 N"\n'
                         '[rupture_displacement]\nmean = 3.63\nsd = 0.73\nunit = "mm"\n', "s.toml")
    s = m.read_summary(p)
    assert s.n == 10
    assert s.quantities["rupture_force_N"].mean == 62.92
    assert s.quantities["rupture_force_N"].sd == 8.70
    assert s.quantities["rupture_displacement_mm"].sd == 0.73
    # the paper's physical tests as the lead stores them (section 3.1)
    paper = m.read_summary(Path(__file__).parents[1] / "doe" / "paper" / "physical_tests.json")
    assert paper.quantities["rupture_force_N"].mean == 62.92
    assert paper.quantities["rupture_force_N"].min == 45.56
    assert paper.quantities["rupture_displacement_mm"].mean == 3.63
    o = m.summary_from_options(rupture_force="6.416 ± 0.887 kgf", rupture_displacement="0.363 +- 0.073 cm", n=10)
    assert o.quantities["rupture_force_N"].mean == pytest.approx(62.92, abs=0.005)
    assert o.quantities["rupture_displacement_mm"].sd == pytest.approx(0.73)
    with pytest.raises(DataError, match="--rupture-force"):
        m.summary_from_options(rupture_force="about sixty")
    with pytest.raises(DataError, match="no unit"):
        m.summary_from_options(rupture_force="62.92 +- 8.70")


def test_cli_measured_writes_summary_and_plot(files, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["measured", str(files["exponent.csv"]), str(files["generic.csv"]), "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "measured_summary.json").read_text())
    assert [s["name"] for s in doc["specimens"]] == list(SPECIMENS) + ["stalk-A"]
    forces = np.array([17.0 * 3.6, 19.5 * 3.2, 15.0 * 4.1, 17.0 * 3.6])
    assert doc["overall"]["rupture_force_N"]["mean"] == pytest.approx(forces.mean(), abs=1e-3)
    assert doc["overall"]["rupture_force_N"]["sd"] == pytest.approx(forces.std(ddof=1), abs=1e-3)
    assert doc["overall"]["rupture_force_N"]["n"] == 4
    png = (out / "measured_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    screen = capsys.readouterr().out
    assert "Stalk 2" in screen and "rupture force" in screen and " N" in screen


def test_cli_summary_options(tmp_path, capsys):
    rc = main(["measured", "--rupture-force", "62.92 +- 8.70 N",
               "--rupture-displacement", "3.63 +- 0.73 mm", "--n", "10", "--out", str(tmp_path)])
    assert rc == 0
    doc = json.loads((tmp_path / "measured_summary.json").read_text())
    assert doc["specimens"] == []
    assert doc["overall"]["rupture_force_N"] == {"mean": 62.92, "sd": 8.70, "min": None, "max": None, "n": 10}


def test_cli_error_is_one_line_exit_2(tmp_path, capsys):
    p = _write(tmp_path, "Distance (mm),Force (N)\n0,0\n")
    assert main(["measured", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdem: error: ") and err.count("\n") == 1
    assert main(["measured", str(p), "--drop-fraction", "1.5"]) == 2


def test_cli_frame_option(tmp_path):
    frame_f = np.linspace(0, 100, 101)
    (tmp_path / "frame.csv").write_text(
        "Deflection (mm),Force (N)\n" + "".join(f"{f / 200:.5f},{f:.3f}\n" for f in frame_f))
    # a displacement-controlled crosshead u never runs backwards: the specimen (17 N/mm) and
    # a 200 N/mm frame in series load at k_eff up to the 61.2 N rupture at u_r
    k_eff = 1 / (1 / 17.0 + 1 / 200.0)
    u_r = 61.2 / k_eff
    u = np.union1d(np.arange(0, 5.0, 0.05), [u_r])
    f = np.where(u <= u_r, k_eff * u, 0.55 * 61.2 + 1.5 * (u - u_r))
    (tmp_path / "spec.csv").write_text(
        "Distance (mm),Force (N)\n" + "".join(f"{a:.5f},{b:.4f}\n" for a, b in zip(u, f)))
    out = tmp_path / "out"
    assert main(["measured", str(tmp_path / "spec.csv"), "--frame", str(tmp_path / "frame.csv"),
                 "--out", str(out)]) == 0
    (row,) = json.loads((out / "measured_summary.json").read_text())["specimens"]
    assert row["frame_corrected"]
    # from first contact: the specimen crosses its trigger (2 % of 61.2 N) at 1.224 / 17 mm
    assert row["rupture_displacement_mm"] == pytest.approx(3.60 - 1.224 / 17.0, abs=1e-4)
    assert row["initial_stiffness_N_per_mm"] == pytest.approx(17.0, rel=1e-3)


def test_unusable_extra_columns_are_skipped(tmp_path):
    # 'Deformation (%)' cannot be a displacement, but 'Distance (mm)' is there; the time
    # column has no unit and time is optional
    p = _write(tmp_path, "Sample: stalk-B\nTime,Deformation (%),Distance (mm),Force (N)\n"
                         "0,0,0,0\n1,1,0.1,1.7\n2,2,0.2,3.4\n")
    (s,) = m.read_measured([p], trigger_N=0.0)   # no trigger: every row kept
    assert s.name == "stalk-B" and s.time_s is None
    np.testing.assert_allclose(s.displacement_mm, [0, 0.1, 0.2])


def test_units_row_in_parentheses_with_decimal_commas_and_trailing_separator(tmp_path):
    # VectorPro variant: units on their own line in parentheses, rows ending in ';'
    p = _write(tmp_path, "Time;Load;Displacement;\n(s);(gf);(mm);\n0,0;0,0;0,000;\n"
                         "0,6;203,9;0,100;\n1,2;407,9;0,200;\n", "v.txt")
    (s,) = m.read_measured([p], trigger_N=0.0)
    np.testing.assert_allclose(s.force_N, np.array([0.0, 203.9, 407.9]) * G0 / 1000)
    np.testing.assert_allclose(s.displacement_mm, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(s.time_s, [0.0, 0.6, 1.2])


def test_cli_measured_takes_the_rupture_rule_from_a_scene(tmp_path):
    # issue 16: --scene gives tdem measured the scene's output.rupture_drop_fraction, so the
    # measured ruptures follow the rule of the scene's summary.json; without it, the default
    from tdem.measure.curve import RUPTURE_DROP_FRACTION, find_rupture

    # a first peak at 3.0 mm that falls by 20 %, a higher one at 4.0 mm that falls by 45 %
    d = np.round(np.arange(0.0, 5.0 + 0.025, 0.05), 6)
    f = np.select([d <= 3.0, d <= 3.1, d <= 4.0], [10.0 * d, 30.0 - 60.0 * (d - 3.0), 24.0 + 10.0 * (d - 3.1)],
                  33.0 - 148.5 * np.minimum(d - 4.0, 0.1))
    lines = ["Time (s),Distance (mm),Force (N)"] + [f"{di:.3f},{di:.3f},{fi:.4f}" for di, fi in zip(d, f)]
    curve = tmp_path / "two_peaks.csv"
    curve.write_text("\n".join(lines) + "\n")
    scene = tmp_path / "drop25.toml"
    scene.write_text(Path("scenes/orss_mini.toml").read_text().replace(
        "rupture_drop_fraction = 0.15", "rupture_drop_fraction = 0.25"))
    got = {}
    for label, extra in (("scene", ["--scene", str(scene)]), ("default", [])):
        out = tmp_path / label
        assert main(["measured", str(curve), "--out", str(out), *extra]) == 0
        doc = json.loads((out / "measured_summary.json").read_text())
        got[label] = (doc["drop_fraction"], doc["specimens"][0]["rupture_force_N"])
    assert got["scene"][0] == 0.25 and got["default"][0] == RUPTURE_DROP_FRACTION
    # independent: the rule itself on the curve, at each drop fraction
    assert got["scene"][1] == pytest.approx(find_rupture(d, f, drop_fraction=0.25).force_N, rel=1e-3)
    assert got["default"][1] == pytest.approx(find_rupture(d, f, drop_fraction=0.15).force_N, rel=1e-3)
    assert got["scene"][1] > 1.05 * got["default"][1]
    assert main(["measured", str(curve), "--scene", str(scene), "--drop-fraction", "0.2"]) == 2
