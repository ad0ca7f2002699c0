"""Backend choice and its errors: vulkan and auto, one-line messages, what summary.json names."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import floor, particle_scene
from tdem.engine.engine import compile_failure
from tdem.engine.runtime import backend_of_arch

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "scenes" / "orss_mini.toml"
# the Vulkan loader finds no driver manifest here: a machine without a Vulkan device
NO_VULKAN = dict(os.environ, VK_ICD_FILENAMES="/nonexistent/icd.json", VK_DRIVER_FILES="/nonexistent/icd.json")


def test_compile_failure_names_backend_precision_and_fix():
    err = RuntimeError("[spirv_codegen.cpp:visit@951] Instruction Cos(14) does not 64bits operation\n")
    msg = compile_failure("scene.toml", "f64", "vulkan", err)
    assert "\n" not in msg
    assert "vulkan backend" in msg and "in f64" in msg and "Cos(14)" in msg
    assert msg.endswith('use precision = "f32" or backend = "cpu"')


def test_arch_names_map_to_backends():
    assert [backend_of_arch(a) for a in ("x64", "arm64", "cuda", "vulkan")] == ["cpu", "cpu", "cuda", "vulkan"]


def test_vulkan_without_a_device_is_a_one_line_error(tmp_path):
    res = subprocess.run([sys.executable, "-m", "tdem", "run", str(MINI), "--out", str(tmp_path), "--quiet",
                          "--set", "simulation.backend=vulkan"], capture_output=True, text=True, env=NO_VULKAN,
                         cwd=ROOT, timeout=300)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("tdem: error:")]
    assert len(lines) == 1 and "no usable Vulkan device" in lines[0] and "backend = 'cpu'" in lines[0]
    assert "Traceback" not in res.stderr


def test_auto_without_gpu_runs_on_the_cpu():
    code = "from tdem.engine.runtime import ensure_runtime; print(ensure_runtime('auto', 'f64'))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=NO_VULKAN, cwd=ROOT,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] in ("x64", "arm64")


def test_summary_names_backend_and_device(taichi_cpu, tmp_path):
    from tdem.run import run_scene

    scene = particle_scene([[0.0, 0.0, 2e-3]], [1e-3], walls=[floor()], dt=1e-6, duration=1e-5)
    summary = run_scene(scene, tmp_path, progress=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["backend"] == summary["backend"] == "cpu"
    assert on_disk["arch"] in ("x64", "arm64")
    assert on_disk["device"] and "threads" in on_disk["device"]
