"""tdem.runs: one executor (in this process, pooled, batched), one store, the typed run summary.

The runner is an analytic stand-in (its summary is a formula of the
overrides), so every result can be checked against the formula and the
three ways of running against each other; no simulation runs here.
"""
import json
import shutil
from pathlib import Path

import pytest

from tdem import io as tio
from tdem.doe.study import DesignRun
from tdem.loop.simcache import SimCache, scene_key
from tdem.output.curve import write_curve
from tdem.runs import key as runkey
from tdem.runs.executor import Executor, RunResult
from tdem.runs.key import runner_key
from tdem.runs.spec import RunSpec
from tdem.runs.store import FolderStore
from tdem.runs.summary import RunSummary

ROOT = Path(__file__).resolve().parents[1]
SCENE = str(ROOT / "scenes" / "orss_mini.toml")
PAPER_SUMMARY = ROOT / "docs" / "orss_paper_run" / "summary.json"


def _value(spec):
    return float(dict(o.split("=", 1) for o in spec.overrides)["x"])


def analytic_runner(spec, out_dir):
    """rupture force 2 x + 1 N for override x=...; refuses x = 3; writes a curve and its summary."""
    x = _value(spec)
    if x == 3.0:
        raise ValueError("the stand-in refuses x = 3")
    write_curve(out_dir / "curve.csv", [(0.0, 0.0, 0.0, 0, 0.0), (1.0, 1.0, 2 * x + 1, 0, 0.0)])
    summary = {"complete": True, "error": None, "rupture_force_N": 2 * x + 1, "n_bonds_broken": int(x)}
    tio.write_json(out_dir / "summary.json", summary)
    return summary


def _specs(n=7):
    return [RunSpec(f"r{k}", "stand-in.toml", (f"x={k}",)) for k in range(n)]


def _outcome(results):
    return [(r.spec.run_id, r.ok, r.summary.rupture_force_N if r.summary else None, r.error) for r in results]


def test_executor_gives_the_same_results_in_process_pooled_and_batched(tmp_path):
    specs = _specs()
    runs = {}
    for name, kw in {"in_process": {}, "pool": {"workers": 2}, "batched": {"workers": 2, "batch": 3},
                     "batched_in_process": {"batch": 3}}.items():
        seen = []
        results = Executor(runner=analytic_runner, **kw).run([(s, tmp_path / name / s.run_id) for s in specs],
                                                              on_result=seen.append)
        assert sorted(r.spec.run_id for r in seen) == [s.run_id for s in specs]   # each reported once
        runs[name] = _outcome(results)
    expected = [(f"r{k}", k != 3, 2.0 * k + 1 if k != 3 else None,
                 "ValueError: the stand-in refuses x = 3" if k == 3 else None) for k in range(7)]
    for name, got in runs.items():
        assert got == expected, name
        assert (tmp_path / name / "r5" / "summary.json").exists()


def test_executor_progress_lines_name_the_run_and_its_time(tmp_path):
    lines = []
    Executor(runner=analytic_runner, log=lines.append).run([(s, tmp_path / s.run_id) for s in _specs(4)])
    assert len(lines) == 4
    assert lines[0].startswith("  run 1/4 finished in ") and lines[0].endswith(" s: x=0")
    assert "failed (ValueError: the stand-in refuses x = 3)" in lines[3]


def test_a_runner_that_returns_no_summary_is_a_failed_run(tmp_path):
    res = Executor(runner=lambda spec, out: 42).run([(RunSpec("r", "s.toml"), tmp_path / "r")])
    assert isinstance(res[0], RunResult) and not res[0].ok
    assert res[0].error == "TypeError: the runner returned int, not a RunSummary or summary dict"


def counting_runner(spec, out_dir):
    counting_runner.calls.append(spec.overrides)
    x = float(spec.overrides[-1].split("=")[1])
    return analytic_runner(RunSpec(spec.run_id, spec.scene_path, (f"x={x}",)), out_dir)


def test_store_serves_a_finished_run_without_running_it_again(tmp_path):
    counting_runner.calls = []
    sets = [["simulation.seed=1"], ["simulation.seed=2"], ["simulation.seed=1"]]
    cache = SimCache(tmp_path, runner=counting_runner)
    first = cache.simulate(SCENE, sets)
    assert len(counting_runner.calls) == 2 and cache.runs_done == 2          # the repeated set ran once
    assert [c.cached for c in first] == [False, False, False]
    assert first[1].summary.rupture_force_N == 5.0 and first[1].force_N[-1] == 5.0
    again = SimCache(tmp_path, runner=counting_runner).simulate(SCENE, sets)
    assert len(counting_runner.calls) == 2 and all(c.cached for c in again)
    assert [c.summary for c in again] == [c.summary for c in first]
    # a run killed mid-way (summary not complete) is run again
    key = again[0].scene_hash
    folder = FolderStore(tmp_path).folder(key)
    tio.write_json(folder / "summary.json", {"complete": False, "error": "interrupted (Ctrl-C or SIGTERM)"})
    assert FolderStore(tmp_path, required=("summary.json", "curve.csv")).get(key) is None
    SimCache(tmp_path, runner=counting_runner).simulate(SCENE, sets[:1])
    assert len(counting_runner.calls) == 3


def racing_runner(spec, out_dir):
    # The second of two loops sharing a cache folder: it checked the cache before the first loop
    # finished this run, and starts it only now, after the first has finished and published.
    # A run's start removes the summary in its folder (tdem run does): written in place, that
    # deleted the summary the first loop was about to read.
    if racing_runner.first_loop is not None:
        first, racing_runner.first_loop = racing_runner.first_loop, None
        racing_runner.seen_by_first = first.simulate(SCENE, [list(spec.overrides)])
    (out_dir / "summary.json").unlink(missing_ok=True)
    racing_runner.published_meanwhile = FolderStore(racing_runner.root).get(spec.run_id)
    return analytic_runner(RunSpec(spec.run_id, spec.scene_path, ("x=2",)), out_dir)


def test_two_loops_sharing_a_cache_folder_never_remove_each_others_runs(tmp_path):
    racing_runner.root = tmp_path
    racing_runner.first_loop = SimCache(tmp_path, runner=racing_runner)
    second = SimCache(tmp_path, runner=racing_runner)
    got = second.simulate(SCENE, [["simulation.seed=1"]])
    first = racing_runner.seen_by_first
    assert first[0].summary.rupture_force_N == 5.0 and not first[0].cached
    # while the second loop ran, the first one's finished run stayed in place, complete
    assert racing_runner.published_meanwhile is not None and racing_runner.published_meanwhile.complete
    assert got[0].summary == first[0].summary and got[0].scene_hash == first[0].scene_hash
    assert sorted(p.name for p in tmp_path.iterdir()) == [".staging", got[0].scene_hash]
    assert list((tmp_path / ".staging").iterdir()) == []


def test_a_stand_in_runner_never_answers_for_the_simulation():
    key = scene_key(SCENE, ["simulation.seed=1"])
    assert SimCache("unused", runner=counting_runner).key(SCENE, ["simulation.seed=1"]) == \
        runner_key(key, counting_runner) != key
    assert SimCache("unused").key(SCENE, ["simulation.seed=1"]) == key == RunSpec("a", SCENE, ("simulation.seed=1",)).key()


# --------------------------------------------------------------------------- the run key (issue 16)

PARTICLE_SCENE = """\
[simulation]
duration = 0.01
[materials.glass]
density = 2800
poisson = 0.2
shear_modulus = 2.0e10
[[interactions]]
materials = ["glass", "glass"]
restitution = 0.5
static_friction = 0.3
[[bodies]]
kind = "particles"
material = "glass"
file = "packing.csv"
[bond]
normal_stiffness_per_area = 3.2e7
shear_stiffness_per_area = 5.21e7
critical_normal_stress = 1e6
critical_shear_stress = 1e6
disk_radius = 7.8e-4
"""


def _spec(scene, *overrides):
    return RunSpec("r-001", str(scene), tuple(overrides))


@pytest.fixture
def particle_scene(tmp_path):
    shutil.copy(Path(__file__).parent / "data" / "packing.csv", tmp_path / "packing.csv")
    path = tmp_path / "particles.toml"
    path.write_text(PARTICLE_SCENE)
    return path


def test_run_key_is_of_the_values_not_their_spelling(particle_scene, tmp_path):
    key = _spec(particle_scene).key()
    assert len(key) == 64
    # the same values spelled with units, in the scene or as overrides: one run
    spelled = tmp_path / "spelled.toml"
    spelled.write_text(PARTICLE_SCENE.replace("= 3.2e7", '= "32000000 N/m^3"').replace("= 7.8e-4", '= "0.78 mm"'))
    assert _spec(spelled).key() == key
    assert _spec(particle_scene, "bond.normal_stiffness_per_area=32000000 N/m^3",
                 "bond.disk_radius=0.78 mm").key() == key
    assert _spec(particle_scene, "bond.normal_stiffness_per_area=3.3e7").key() != key
    # one key for the DOE sweep and the loop's simulation cache
    assert scene_key(spelled, []) == key == DesignRun("r", 1, "factorial", {}, {}, 1, str(spelled), ()).spec_hash()


def test_run_key_changes_with_a_named_csv_file_and_the_code(particle_scene, monkeypatch):
    key = _spec(particle_scene).key()
    packing = particle_scene.parent / "packing.csv"
    packing.write_text(packing.read_text().replace("0.002,0.0,0.002", "0.0025,0.0,0.002", 1))
    moved = _spec(particle_scene).key()
    assert moved != key
    monkeypatch.setattr(runkey, "_CODE_HASH", "0" * 8)   # as if the engine had changed
    assert _spec(particle_scene).key() != moved


# --------------------------------------------------------------------------- the summary record

def test_run_summary_round_trips_summary_json(tmp_path):
    text = PAPER_SUMMARY.read_text()
    s = RunSummary.read(PAPER_SUMMARY.parent)
    assert s.extra == {}                      # every key tdem run writes is a field of the record
    assert s.rupture_force_N == json.loads(text)["rupture_force_N"]
    assert s.bonds_broken == json.loads(text)["n_bonds_broken"] and s.particles == 34054
    tio.write_json(tmp_path / "summary.json", s.to_dict())
    assert (tmp_path / "summary.json").read_text() == text       # same keys, order, values
    assert RunSummary.read(tmp_path) == s
    assert s.response("n_bonds_broken") == s.bonds_broken and s.response("no_such_key") is None


def test_run_summary_keeps_what_it_does_not_know():
    d = {"complete": False, "error": "blow-up", "my_metric_N": 3.5, "batch": {"size": 4, "index": 1}}
    s = RunSummary.from_dict(d)
    assert not s.complete and s.extra == {"my_metric_N": 3.5} and s.batch["index"] == 1
    assert s.to_dict() == d and list(s.to_dict()) == list(d)
    assert s.response("my_metric_N") == 3.5
    assert RunSummary(rupture_force_N=1.0).to_dict() == {"complete": True, "rupture_force_N": 1.0}


def test_workers_below_one_is_a_one_line_error():
    from tdem.errors import DataError

    with pytest.raises(DataError, match=r"^--workers must be >= 1, got 0$"):
        Executor(workers=0)
