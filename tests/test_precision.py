"""f32: the drift of particles and walls is compensated, so sub-ulp steps still add up.

A quasi-static step moves a sphere by far less than one f32 ulp of its
absolute position (docs/benchmarks.md, section 7). Here a free sphere and a
wall move at 1e-4 m/s with dt = 1e-7 s: 1e-11 m per step, about 0.01 ulp at
10 mm. With the plain update the sphere ends 2.0e-6 m short of its 2e-5 m
travel (measured with the compensation switched off); compensated, after
200,000 steps both must sit at x0 + v t to within one ulp of the final
position. f32 needs its own process (one ti.init per process).
"""
import json
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    sys.path.insert(0, {tests!r})
    from conftest import floor, particle_scene
    from tdem.engine.simulation import Simulation

    wall = floor(point=(0.0, 0.0, -0.01), velocity=(0.0, 0.0, 1e-4), name="moving")
    scene = particle_scene([[0.0, 0.0, 0.01]], [1e-3], [[0.0, 0.0, 1e-4]], walls=(wall,), dt=1e-7,
                           duration=0.02)
    scene = dataclasses.replace(scene, simulation=dataclasses.replace(scene.simulation, precision="f32"))
    sim = Simulation(scene)
    sim.step(200000)
    print(json.dumps({{"steps": sim.steps, "z": float(sim.positions_m()[0, 2]),
                       "wall_z": float(sim.wall_points_m()[0, 2])}}))
""")


def test_f32_drift_adds_up_sub_ulp_steps(tmp_path):
    import os

    tests = os.path.dirname(__file__)
    proc = subprocess.run([sys.executable, "-c", SCRIPT.format(tests=tests)], capture_output=True, text=True,
                          timeout=300, cwd=os.path.dirname(tests))
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    t = out["steps"] * 1e-7
    assert out["steps"] == 200000
    ulp = float(np.spacing(np.float32(0.01)))
    assert abs(out["z"] - (0.01 + 1e-4 * t)) <= ulp            # 2e-5 m of travel, kept to 1 ulp (9e-10 m)
    assert abs(out["wall_z"] - (-0.01 + 1e-4 * t)) <= ulp
