"""The one Taichi runtime of a process.

Taichi may be initialised only once per process (a second ``ti.init`` would
invalidate every field already allocated), so the first Simulation decides
backend and precision and later ones must agree.

Backends: ``cpu`` (LLVM, x64/arm64), ``cuda`` and ``vulkan`` (SPIR-V; on a
machine without a GPU, Mesa's software device lavapipe runs it, which is how
the GPU code path is tested: docs/gpu.md). ``auto`` takes CUDA, else Vulkan,
else the CPU.
"""
from __future__ import annotations

import os
import sys

from tdem.errors import SceneError

_current: tuple | None = None
_device: str | None = None
_trig_free = False

# set to 1 to take the trig-free bond spin (tdem.engine.bond.cayley_cos_sin) on every backend;
# for comparing it with cos/sin on the CPU
TRIG_FREE_ENV = "TDEM_TRIG_FREE_SPIN"

ARCH_OF_BACKEND = {"cpu": "x64", "cuda": "cuda", "vulkan": "vulkan"}


def backend_of_arch(arch: str) -> str:
    """The backend name (cpu, cuda, vulkan) of a Taichi arch name (x64, arm64, cuda, vulkan)."""
    return "cpu" if arch in ("x64", "arm64") else arch


def available(backend: str) -> bool:
    """Whether Taichi finds a device for the backend (checked without ti.init)."""
    import taichi as ti
    from taichi.lang.misc import is_arch_supported

    if backend == "cpu":
        return True
    # Taichi's C++ probe prints "RHI Error: ..." to stderr when there is no device; the
    # caller says it in one line of its own, so the probe's output is dropped
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            return bool(is_arch_supported({"cuda": ti.cuda, "vulkan": ti.vulkan}[backend]))
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def ensure_runtime(backend: str = "cpu", precision: str = "f64", threads: int | None = None) -> str:
    """Initialise Taichi on first use; return the arch name actually in use."""
    global _current
    import taichi as ti

    key = (backend, precision, threads)
    if _current is not None:
        if _current[0] != key[:2]:
            raise SceneError(
                f"this process already runs Taichi with backend={_current[0][0]!r}, precision="
                f"{_current[0][1]!r}; a scene asking for backend={backend!r}, precision={precision!r} "
                "must run in its own process (use `tdem run` or a sweep worker)"
            )
        return _current[1]

    fp = ti.f64 if precision == "f64" else ti.f32
    # IEEE arithmetic everywhere: fast-math lets the compiler reorder floating
    # point differently in the serial and the parallel kernels, and results then
    # differ in the last bits (f64 on CUDA needs it too)
    kwargs = dict(default_fp=fp, default_ip=ti.i32, random_seed=0, log_level=ti.WARN, fast_math=False)
    if threads:
        kwargs["cpu_max_num_threads"] = int(threads)
    if backend == "auto":
        # Taichi's own ti.gpu order differs (it may take OpenGL or Metal first); ours is fixed
        chosen = next((b for b in ("cuda", "vulkan") if available(b)), "cpu")
    else:
        chosen = backend
        if backend != "cpu" and not available(backend):
            raise SceneError(
                f"simulation.backend = '{backend}' but no usable {backend.upper() if backend == 'cuda' else 'Vulkan'} "
                "device was found; use backend = 'cpu' or 'auto'"
                + (" (or install a Vulkan driver, e.g. apt-get install mesa-vulkan-drivers)"
                   if backend == "vulkan" else "")
            )
    ti.init(arch={"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}[chosen], **kwargs)
    used = ti.lang.impl.current_cfg().arch.name
    if chosen != "cpu" and used != ARCH_OF_BACKEND[chosen]:
        # the driver was found but the device failed to start; Taichi fell back to the CPU
        raise SceneError(
            f"simulation.backend = '{backend}': the {chosen} device did not start (Taichi fell back to {used}); "
            "use backend = 'cpu'"
        )
    global _trig_free
    # SPIR-V has no f64 sin/cos ("Instruction Cos(14) does not 64bits operation")
    _trig_free = (used == "vulkan" and precision == "f64") or os.environ.get(TRIG_FREE_ENV) == "1"
    _current = (key[:2], used)
    return used


def cpu_thread_count() -> int:
    """Threads of Taichi's CPU thread pool in this process (set by the first ti.init)."""
    import taichi as ti

    return int(ti.lang.impl.current_cfg().cpu_max_num_threads)


def trig_free_spin() -> bool:
    """Whether the kernels rotate bond state without trigonometry (read when kernels compile)."""
    return _trig_free


def device_name() -> str:
    """What runs the kernels, in words: the CPU model, the CUDA GPU or the Vulkan device."""
    global _device
    if _device is None:
        arch = _current[1] if _current else "x64"
        from tdem.engine import devices

        _device = devices.describe(backend_of_arch(arch))
    return _device


def busy_cores(interval_s: float = 0.1) -> float:
    """How many cores other work keeps busy now: the non-idle share of all CPUs over
    ``interval_s`` (this process sleeps meanwhile) times their count. psutil (a dependency of
    dask distributed) reads it on every platform. The 1-minute load average would say a core is
    busy for a minute after a benchmark's other code or the user's last run has finished."""
    import psutil

    return psutil.cpu_percent(interval=interval_s) / 100.0 * (psutil.cpu_count() or 1)
