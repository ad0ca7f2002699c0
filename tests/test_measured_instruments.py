"""Instrument records as the instruments write them: dwell, pre-travel, return stroke, noise.

The files are written here, in the layouts of the two instruments, from an
analytic specimen whose rupture point and stiffness are known by
construction:

* Stable Micro Systems Exponent ``.tab`` (TA.XTplus): tab-separated, CRLF,
  force in grams, 200 Hz, three specimens side by side under a
  ``Test ID:`` line (the label shifts each name one column to the right),
  or with the name repeated over every column of its specimen;
* Mecmesin VectorPro text: report lines, semicolons, decimal commas, force
  in gf rounded to 0.1 gf, crosshead position logged *downwards*.

Every record has what an instrument adds: a dwell at the start position,
~1.5 mm of travel before the platen touches, the loading, then the return
stroke to the start, and 1 % force noise. The expected figures come from
the analytic curve, not from the reader: the zero is where the true curve
crosses the trigger (2 % of its peak), the rupture is at d_r less that.
"""
import json

import numpy as np
import pytest

from tdem.cli import main
from tdem.loop import synthetic as syn
from tdem.measure import measured as m
from tdem.measure.curve import find_rupture

G0 = 9.80665
RATE_HZ = 200.0
SPEED = 10.0 / 60.0      # test speed, mm/s (10 mm/min)
RETURN_SPEED = 10.0      # return stroke, mm/s
PRE_TRAVEL = 1.5         # mm before the platen touches
DWELL_S = 2.0


def specimen_force(s, k, d_r):
    """Force of the analytic specimen at compression s (mm): linear to the rupture at d_r,
    a fall to 55 % over 0.05 mm, then a slow rise at 10 % of the initial slope."""
    p = k * d_r
    return np.where(s <= 0, 0.0,
                    np.where(s <= d_r, k * s,
                             np.where(s <= d_r + 0.05, p - 0.45 * p * (s - d_r) / 0.05,
                                      0.55 * p + 0.1 * k * (s - d_r - 0.05))))


def record(k, d_r, travel, rng, noise_fraction=0.01):
    """(time s, crosshead travel mm, force N, rows of the return stroke) at 200 Hz."""
    n_dwell = int(DWELL_S * RATE_HZ)
    n_down = int((PRE_TRAVEL + travel) / SPEED * RATE_HZ) + 1
    n_back = int((PRE_TRAVEL + travel) / RETURN_SPEED * RATE_HZ)
    u = np.concatenate([np.zeros(n_dwell), np.linspace(0.0, PRE_TRAVEL + travel, n_down),
                        PRE_TRAVEL + travel - RETURN_SPEED / RATE_HZ * np.arange(1, n_back + 1)])
    s = u - PRE_TRAVEL
    f = specimen_force(s, k, d_r)
    back = np.arange(u.size) >= n_dwell + n_down
    f[back] = 0.4 * k * d_r * np.clip(1 - (np.arange(u.size)[back] - n_dwell - n_down) / 10, 0, 1)
    f = f + rng.normal(0.0, noise_fraction * k * d_r, f.size)
    t = np.arange(u.size) / RATE_HZ
    return t, u, f, n_back


SPECIMENS = {"Stalk 1": (17.0, 3.6, 5.0), "Stalk 2": (19.5, 3.2, 4.5), "Stalk 3": (15.0, 4.1, 5.0)}


def write_exponent_tab(path, rng, repeated_names=False):
    recs = {n: record(k, dr, tr, rng) for n, (k, dr, tr) in SPECIMENS.items()}
    syn.write_exponent_tab(path, {n: (f, u, t) for n, (t, u, f, _) in recs.items()}, repeated_names)
    return recs


def write_vectorpro(path, rng, k=0.0393, d_r=3.0, travel=4.0):
    t, u, f, n_back = record(k, d_r, travel, rng)
    head = ["Mecmesin VectorPro", "Test name;ORSS compression", "Sample;ORSS-12",
            "Speed;10,0 mm/min", "Date;12/05/2024 10:31", "", "Time (s);Load (gf);Displacement (mm)"]
    body = [";".join([f"{ti:.3f}".replace(".", ","), f"{fi / G0 * 1000:.1f}".replace(".", ","),
                      f"{-ui:.3f}".replace(".", ",")]) for ti, ui, fi in zip(t, u, f)]
    path.write_bytes(("\r\n".join(head + body) + "\r\n").encode("cp1252"))
    return n_back


def expected(k, d_r):
    """Zero and rupture displacement from first contact by the 2 % trigger, analytically."""
    d_t = 0.02 * d_r                 # F = k s crosses 0.02 k d_r at s = 0.02 d_r
    return d_t, d_r - d_t


@pytest.mark.parametrize("repeated", [False, True])
def test_exponent_tab_loading_branch_names_and_rupture(tmp_path, repeated):
    recs = write_exponent_tab(tmp_path / "stalks.tab", np.random.default_rng(3), repeated)
    specs = m.read_measured([tmp_path / "stalks.tab"])
    assert [s.name for s in specs] == list(SPECIMENS)
    for s in specs:
        k, d_r, travel = SPECIMENS[s.name]
        d_t, d_rup = expected(k, d_r)
        cut = s.cut
        # the dwell and the pre-contact travel are cut, the zero lies where the curve crosses
        # its trigger; 1 % noise on 40 samples per bin moves it by well under 0.02 mm
        assert cut["pre_contact_travel_mm"] == pytest.approx(PRE_TRAVEL + d_t, abs=0.02)
        assert cut["rows_before_contact"] > DWELL_S * RATE_HZ + PRE_TRAVEL / SPEED * RATE_HZ * 0.95
        # the return stroke is cut exactly: every row after the maximum travel
        assert cut["rows_after_max_travel"] == recs[s.name][3]
        assert cut["return_stroke_mm"] == pytest.approx(PRE_TRAVEL + travel, abs=1e-3)
        assert s.displacement_mm.max() == pytest.approx(travel - d_t, abs=0.02)
        row = m.analyse(s)
        # rupture on the binned curve: within a bin (travel / 200 = 0.03 mm) of the truth
        assert row["rupture_displacement_mm"] == pytest.approx(d_rup, abs=0.04)
        # the bin mean at the peak lies below the sharp peak by at most half a bin of slope
        assert row["rupture_force_N"] == pytest.approx(k * d_r, rel=0.015)
        assert row["initial_stiffness_N_per_mm"] == pytest.approx(k, rel=0.03)


def test_raw_sample_rupture_is_what_binning_fixes(tmp_path):
    # the reason for binning: on the raw 200 Hz samples the rupture peak is the largest noise
    # spike near the true peak
    write_exponent_tab(tmp_path / "stalks.tab", np.random.default_rng(3))
    for s in m.read_measured([tmp_path / "stalks.tab"]):
        k, d_r, _ = SPECIMENS[s.name]
        raw = find_rupture(s.displacement_mm, s.force_N)
        binned = m.analyse(s)
        # the raw maximum sits on a noise spike: above the true peak by more than half a noise sd
        assert raw.force_N > k * d_r * 1.005
        assert abs(binned["rupture_force_N"] - k * d_r) < abs(raw.force_N - k * d_r)


def test_vectorpro_decimal_commas_gf_downward_position(tmp_path):
    k, d_r = 0.0393, 3.0            # peak 0.118 N, as in the export
    n_back = write_vectorpro(tmp_path / "v.txt", np.random.default_rng(8), k, d_r)
    (s,) = m.read_measured([tmp_path / "v.txt"])
    assert s.name == "ORSS-12"
    assert s.cut["rows_after_max_travel"] == n_back
    d_t, d_rup = expected(k, d_r)
    assert s.cut["pre_contact_travel_mm"] == pytest.approx(PRE_TRAVEL + d_t, abs=0.02)
    row = m.analyse(s)
    assert row["rupture_force_N"] == pytest.approx(k * d_r, rel=0.02)
    assert row["rupture_displacement_mm"] == pytest.approx(d_rup, abs=0.04)
    assert row["initial_stiffness_N_per_mm"] == pytest.approx(k, rel=0.05)


def write_frame(path, rng, compliance_mm_per_N=0.01, f_max=80.0):
    """A frame run: 1.5 mm to touch the anvil, then deflection c F, then the return stroke."""
    n_down = int((PRE_TRAVEL + c_f(compliance_mm_per_N, f_max)) / SPEED * RATE_HZ) + 1
    u = np.linspace(0.0, PRE_TRAVEL + c_f(compliance_mm_per_N, f_max), n_down)
    f = np.clip(u - PRE_TRAVEL, 0, None) / compliance_mm_per_N
    u = np.concatenate([u, u[::-1][1:200]])
    f = np.concatenate([f, f[::-1][1:200]]) + rng.normal(0.0, 0.02, u.size)
    path.write_text("Time (s)\tDistance (mm)\tForce (N)\n"
                    + "".join(f"{i / RATE_HZ:.3f}\t{a:.5f}\t{b:.4f}\n" for i, (a, b) in enumerate(zip(u, f))))


def c_f(c, f):
    return c * f


def test_frame_run_pre_travel_is_not_subtracted(tmp_path):
    # specimen 17 N/mm, rupture at 3.6 mm, behind a 0.01 mm/N frame: the crosshead records
    # s + 0.01 F. The frame run has its own 1.5 mm of pre-travel; subtracting it would move
    # the rupture to about 2.1 mm.
    rng = np.random.default_rng(4)
    write_frame(tmp_path / "frame.txt", rng)
    k, d_r = 17.0, 3.6
    s = np.linspace(0.0, 5.0, 2001)
    f = specimen_force(s, k, d_r)
    u = PRE_TRAVEL + s + 0.01 * f
    keep = u >= np.maximum.accumulate(u)     # the crosshead does not move back at the snap
    u, f = np.concatenate([[0.0], u[keep]]), np.concatenate([[0.0], f[keep]])
    (tmp_path / "spec.txt").write_text("Distance (mm)\tForce (N)\n"
                                       + "".join(f"{a:.5f}\t{b:.4f}\n" for a, b in zip(u, f)))
    out = tmp_path / "out"
    assert main(["measured", str(tmp_path / "spec.txt"), "--frame", str(tmp_path / "frame.txt"),
                 "--out", str(out)]) == 0
    (row,) = json.loads((out / "measured_summary.json").read_text())["specimens"]
    d_t, d_rup = expected(k, d_r)
    assert row["rupture_displacement_mm"] == pytest.approx(d_rup, abs=0.01)
    assert row["initial_stiffness_N_per_mm"] == pytest.approx(k, rel=0.02)


def test_cli_reports_what_was_cut(tmp_path, capsys):
    write_exponent_tab(tmp_path / "stalks.tab", np.random.default_rng(3))
    out = tmp_path / "out"
    assert main(["measured", str(tmp_path / "stalks.tab"), "--out", str(out)]) == 0
    screen = capsys.readouterr().out
    assert screen.count("before it cut") == 3 and "return stroke" in screen
    doc = json.loads((out / "measured_summary.json").read_text())
    assert all(r["cut"]["rows_after_max_travel"] > 0 for r in doc["specimens"])
    # an absolute trigger in grams: 500 g = 4.9 N; the Stalk 1 zero moves to 4.9 / 17 mm
    assert main(["measured", str(tmp_path / "stalks.tab"), "--trigger", "500 g", "--out", str(out)]) == 0
    doc = json.loads((out / "measured_summary.json").read_text())
    s1 = doc["specimens"][0]
    assert s1["cut"]["trigger_force_N"] == pytest.approx(0.5 * G0)
    assert s1["cut"]["pre_contact_travel_mm"] == pytest.approx(PRE_TRAVEL + 0.5 * G0 / 17.0, abs=0.02)
    assert main(["measured", str(tmp_path / "stalks.tab"), "--trigger", "lots"]) == 2
