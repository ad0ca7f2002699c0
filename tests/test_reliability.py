"""Reliability: bad input never gives a traceback, interruptions and blow-ups
leave outputs marked incomplete, random documents either load or fail cleanly.
"""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tdem.errors import DataError, SceneError, SimulationAborted

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "scenes" / "orss_mini.toml"
BOX = ROOT / "scenes" / "box_settle.toml"


def tdem(*args, timeout=300, **kw):
    return subprocess.run([sys.executable, "-m", "tdem", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kw)


@pytest.mark.parametrize("text, needle", [
    ("[simulation\nbackend = 'cpu'\n", "line"),                       # malformed TOML
    ("[simulaton]\nbackend = 'cpu'\n", "simulation"),                 # misspelt table: suggestion
    ("[simulation]\ndt = '2 mm'\n", "time"),                           # wrong units
    ("[simulation]\nduration = 'x s'\n", "duration"),
])
def test_bad_scene_exits_2_with_one_line(tmp_path, text, needle):
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    res = tdem("run", scene, "--out", tmp_path / "out")
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("tdem: error:")]
    assert len(lines) == 1 and needle in lines[0]
    assert not (tmp_path / "out" / "summary.json").exists()


def test_missing_scene_file_is_a_clean_error(tmp_path):
    res = tdem("run", tmp_path / "nope.toml", "--out", tmp_path / "out")
    assert res.returncode == 2 and "Traceback" not in res.stderr and "nope.toml" in res.stderr


def test_time_step_above_stability_limit_is_refused(tmp_path):
    res = tdem("run", BOX, "--out", tmp_path / "out", "--set", 'simulation.dt="1 ms"')
    assert res.returncode == 2
    assert "stability limit" in res.stderr and "simulation.dt" in res.stderr


def test_sigterm_flushes_partial_outputs_marked_incomplete(tmp_path):
    import threading

    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "tdem", "run", str(MINI), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_chunks = []

    def read_stderr():
        for chunk in iter(lambda: proc.stderr.read(64), ""):
            err_chunks.append(chunk)

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    # the progress bar shows a throughput once steps are done: then stop the run
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None and "particle-steps/s" not in "".join(err_chunks):
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=120)
    reader.join(timeout=10)
    err = "".join(err_chunks)
    assert proc.returncode != 0
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and "interrupted" in summary["error"]
    assert summary["steps"] > 0
    assert (out / "curve.csv").exists() and (out / "final_state.npz").exists()
    # nothing half-written: no temporary files left behind
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_blow_up_is_detected_and_named(tmp_path):
    from tdem.engine.simulation import Simulation
    from tdem.run import run_scene
    from tdem.scene import load_scene

    scene = load_scene(MINI, ['walls.1.stop_displacement="1 mm"'])
    sim = Simulation(scene)
    v = np.zeros((sim.n_particles, 3))
    v[7] = [2.0e3, 0.0, 0.0]                        # a runaway particle
    sim.set_state(velocity=v)
    with pytest.raises(SimulationAborted) as err:
        run_scene(scene, tmp_path, progress=False, simulation=sim)
    msg = str(err.value)
    assert "blow-up at step" in msg and "time step" in msg
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] is False


VALID = MINI.read_text()
KEYS = ["simulation.dt", "simulation.duration", "simulation.seed", "simulation.gravity", "simulation.backend",
        "materials.orss.poisson", "materials.orss.density", "interactions.0.restitution",
        "interactions.1.static_friction", "bodies.0.diameter", "bodies.0.length", "bodies.0.cortex_thickness",
        "bodies.0.pith.small.mean_radius", "bodies.0.pith.target_solid_fraction", "bond.disk_radius",
        "bond.contact_radius_factor", "walls.0.normal", "walls.1.velocity", "walls.1.stop_displacement",
        "output.rupture_drop_fraction", "simulaton.dt", "bond.disk_radiuss", "walls.7.point", "bodies.0.axes"]
VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(['"0.5 mm"', '"2 s"', '"-1 m/s"', '"abc"', "true", "[]", "[0, 0]", "[1, 2, 3]",
                     '"0.4 kg"', '["1 mm", "2 mm"]', '{a = 1}', '"1e9 Pa"', "0", "-0.0", '""']),
    st.text(max_size=12),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(KEYS), VALUES), min_size=1, max_size=3))
def test_random_overrides_load_or_fail_cleanly(tmp_path_factory, overrides):
    from tdem.scene import load_scene

    sets = [f"{k}={v}" for k, v in overrides]
    try:
        load_scene(MINI, sets)
    except SceneError as err:
        assert "\n" not in str(err).strip()


@settings(max_examples=150, deadline=None)
@given(st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=400))
def test_random_scene_documents_load_or_fail_cleanly(text):
    import tempfile

    from tdem.scene import load_scene

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scene.toml"
        # half the examples start from the valid scene and append garbage
        p.write_text(VALID + "\n" + text if len(text) % 2 else text, encoding="utf-8")
        try:
            load_scene(p)
        except SceneError as err:
            assert "\n" not in str(err).strip()


@settings(max_examples=150, deadline=None)
@given(st.lists(st.lists(st.one_of(st.floats(-1e3, 1e3).map(lambda x: f"{x:.4g}"), st.text(max_size=6)),
                         min_size=1, max_size=4), min_size=0, max_size=12),
       st.sampled_from(["Time (s),Distance (mm),Force (N)", "Distance (mm);Force (gf)", "x,y", ""]))
def test_random_measured_files_read_or_fail_cleanly(rows, header):
    import tempfile

    from tdem.measure.measured import read_measured

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "curve.csv"
        sep = ";" if ";" in header else ","
        p.write_text("\n".join([header] + [sep.join(r) for r in rows]) + "\n", encoding="utf-8")
        try:
            specimens = read_measured([p])
        except DataError as err:
            assert "\n" not in str(err).strip() and "curve.csv" in str(err)
        else:
            for s in specimens:
                assert len(s.force_N) == len(s.displacement_mm) >= 2
