"""The paper's test on the mini ORSS scene: compression, rupture, determinism.

The mini scene (a 3.6 mm stalk segment) is compressed past rupture. The run
must break bonds, show a first peak followed by a sharp drop, and give the
same numbers bit for bit when rerun: in-process (serial stepping), and in
fresh processes stepping in parallel on 1 and on 2 threads.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "scenes" / "orss_mini.toml"
SHORT = []   # the whole 6 mm: the mini segment's 15 % drop comes at about 5 mm
# timings vary; the scene hash covers the overrides that pick the stepping mode
VOLATILE = {"wall_time_s", "build_time_s", "particle_steps_per_s", "scene", "scene_hash"}


@pytest.fixture(scope="module")
def mini_run(tmp_path_factory):
    from tdem.run import run_scene_file

    out = tmp_path_factory.mktemp("mini")
    summary = run_scene_file(MINI, out, overrides=SHORT)
    return out, summary


def test_mini_compresses_breaks_bonds_and_ruptures(mini_run):
    out, s = mini_run
    assert s["complete"]
    assert s["n_bonds"] > 1000
    assert 0 < s["n_bonds_broken"] < s["n_bonds"]
    # with the paper's stiffness per area no bond reaches its critical stress: they part (physics.md)
    assert s["bonds_broken_by_mode"]["separation"] == s["n_bonds_broken"]
    assert s["rupture_force_N"] is not None and s["rupture_force_N"] > 0
    curve = np.genfromtxt(out / "curve.csv", delimiter=",", names=True)
    f, d = curve["force_N"], curve["displacement_mm"]
    k = int(np.argmin(np.abs(d - s["rupture_displacement_mm"])))
    # a first peak followed by a drop of at least the documented fraction
    assert f[k:].min() <= (1 - s["rupture_drop_fraction"]) * s["rupture_force_N"]
    assert f[:k + 1].max() == pytest.approx(s["rupture_force_N"], rel=1e-9)
    # bonds are lost mostly after the platen starts loading the stalk, not at formation
    intact = curve["intact_bonds"]
    assert intact[0] == s["n_bonds"]
    assert intact[d < 0.2 * s["rupture_displacement_mm"]].min() > 0.97 * s["n_bonds"]
    # the platen's reaction equals minus the wall force the run recorded
    walls = np.genfromtxt(out / "walls.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    top = walls[walls["wall"] == "top"]
    np.testing.assert_allclose(top["fz_N"], curve["force_N"], rtol=1e-12, atol=1e-12)
    assert (out / "curve.png").stat().st_size > 1000
    assert s["quasi_static_ratio"] is not None


def test_stop_after_rupture_ends_the_run_past_the_peak_with_the_whole_strokes_rupture(mini_run, tmp_path):
    from tdem.run import run_scene_file

    full_out, full = mini_run
    past_mm = 0.3
    s = run_scene_file(MINI, tmp_path, overrides=SHORT + [f"walls.1.stop_after_rupture={past_mm} mm"])
    assert s["complete"] and s["stopped_after_rupture"] and not full["stopped_after_rupture"]
    assert s["steps"] < full["steps"]
    for key in ("rupture_force_N", "rupture_displacement_mm", "initial_stiffness_N_per_mm"):
        assert s[key] == full[key], key
    short = np.genfromtxt(tmp_path / "curve.csv", delimiter=",", names=True)
    whole = np.genfromtxt(full_out / "curve.csv", delimiter=",", names=True)
    # the same run cut short: its rows are the first rows of the whole stroke, bit for bit
    assert len(short) < len(whole)
    for name in whole.dtype.names:
        np.testing.assert_array_equal(short[name], whole[name][:len(short)])
    # it stopped at the first sample at least stop_after_rupture past the rupture peak
    d = whole["displacement_mm"]
    first = int(np.flatnonzero(d >= full["rupture_displacement_mm"] + past_mm - 1e-9)[0])
    assert len(short) == first + 1
    assert s["end_displacement_mm"] == pytest.approx(d[first], abs=0)


def _stopped_where(d, f, past_mm):
    """Feed a curve to the recorder's stop rule sample by sample; the rows it keeps."""
    from types import SimpleNamespace

    from tdem.run import Recorder

    ended = []
    stub = SimpleNamespace(curve_rows=[], peak_force_N=0.0, has_fallen=False, stop_after_rupture_mm=past_mm,
                           stopped_after_rupture=False,
                           sim=SimpleNamespace(scene=SimpleNamespace(output=SimpleNamespace(rupture_drop_fraction=0.15)),
                                               end_now=lambda: ended.append(True)))
    for di, fi in zip(d, f):
        stub.curve_rows.append((0.0, di, fi, 0, 0.0))
        Recorder._stop_if_ruptured(stub)
        if ended:
            break
    return np.array([r[1] for r in stub.curve_rows]), np.array([r[2] for r in stub.curve_rows])


def test_stop_after_rupture_ignores_a_first_touch_chatter_peak():
    from tdem.measure.curve import find_rupture

    # the coarse path run that stopped at 0.63 mm: at first touch the force fell 15 % (0.42 ->
    # 0.35 N), then rose to the real peak at 3 mm (30 N) and fell by half
    d = np.arange(0.0, 6.0, 0.05)
    f = np.where(d <= 3.0, 10.0 * d, 30.0 - 40.0 * (d - 3.0).clip(0, 0.4))
    f[2:4] = [0.42, 0.35]
    whole = find_rupture(d[d > 0], f[d > 0])
    assert whole.displacement_mm == pytest.approx(3.0)
    kept_d, kept_f = _stopped_where(d, f, past_mm=0.5)
    assert kept_d[-1] == pytest.approx(3.5)          # the first sample 0.5 mm past the real peak
    cut = find_rupture(kept_d[kept_d > 0], kept_f[kept_d > 0])
    assert (cut.force_N, cut.displacement_mm) == (whole.force_N, whole.displacement_mm)
    # a fall the force climbs back over is not the end: no stop before the stroke ends
    rising = np.where(d <= 3.0, 10.0 * d, 30.0 - 40.0 * (d - 3.0).clip(0, 0.2) + 100.0 * (d - 3.25).clip(0))
    kept_d, _ = _stopped_where(d, rising, past_mm=0.5)
    assert kept_d[-1] == d[-1]


def test_mini_specimen_is_at_rest_when_the_platen_arrives(mini_run):
    out, s = mini_run
    curve = np.genfromtxt(out / "curve.csv", delimiter=",", names=True)
    # no bond breaks while the specimen settles, before the platen first touches it
    assert s["bonds_broken_before_contact"] == 0
    before = curve["displacement_mm"] <= 0.0
    assert np.all(curve["intact_bonds"][before] == s["n_bonds"])
    # the kinetic energy left at first contact is negligible next to the work done to rupture
    work_to_rupture = np.trapezoid(curve["force_N"][curve["displacement_mm"] <= s["rupture_displacement_mm"]],
                                   curve["displacement_mm"][curve["displacement_mm"] <= s["rupture_displacement_mm"]]
                                   * 1e-3)
    assert s["kinetic_energy_at_contact_J"] < 1e-3 * work_to_rupture


def test_mini_segment_stays_put_along_its_axis(mini_run):
    from tdem.specimen import assemble
    from tdem.scene import load_scene

    out, s = mini_run
    start = assemble(load_scene(MINI)).position
    end = np.load(out / "final_state.npz")["position"]
    # the stalk axis is x; the end planes hold the segment, so its centroid keeps its place
    assert abs(end[:, 0].mean() - start[:, 0].mean()) < 0.2e-3


def _run_subprocess(out, extra):
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "tdem", "run", str(MINI), "--out", str(out), "--quiet"]
    for o in SHORT + extra:
        cmd += ["--set", o]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("threads", [1, 2])
def test_mini_is_bitwise_reproducible_serial_and_parallel(mini_run, tmp_path, threads):
    out, ref = mini_run
    got = _run_subprocess(tmp_path, ["simulation.serial_below_particles=0", f"simulation.threads={threads}"])
    _assert_same_run(out, ref, tmp_path, got)


def _assert_same_run(dir_a, summary_a, dir_b, summary_b):
    """Two runs wrote the same summary numbers and, bit for bit, the same final state."""
    for key in set(summary_a) - VOLATILE:
        if key == "stalk":
            continue
        assert summary_b[key] == summary_a[key], key
    a = np.load(dir_a / "final_state.npz")
    b = np.load(dir_b / "final_state.npz")
    for name in a.files:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_split_run_on_two_cpu_workers_computes_the_serial_bits(tmp_path):
    """One run split between two CPU workers that meet at barriers (simulation.cpu_workers)
    against the same run on the serial kernel, spatially ordered: same summary, same final state."""
    ref_dir, got_dir = tmp_path / "serial", tmp_path / "workers"
    ref_dir.mkdir()
    got_dir.mkdir()
    ordered = ["simulation.particle_order=spatial", "simulation.threads=2"]
    ref = _run_subprocess(ref_dir, ordered)
    got = _run_subprocess(got_dir, ordered + ["simulation.cpu_workers=2"])
    assert ref["n_bonds_broken"] > 0 and ref["neighbour_rebuilds"] > 3
    _assert_same_run(ref_dir, ref, got_dir, got)
