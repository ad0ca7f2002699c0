"""The one Taichi runtime of a process.

Taichi may be initialised only once per process (a second ``ti.init`` would
invalidate every field already allocated), so the first Simulation decides
backend and precision and later ones must agree.
"""
from __future__ import annotations

from tdem.errors import SceneError

_current: tuple | None = None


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
    if backend == "cpu":
        arch = ti.cpu
    elif backend == "cuda":
        arch = ti.cuda
    else:  # auto
        arch = ti.gpu
    ti.init(arch=arch, **kwargs)
    used = ti.lang.impl.current_cfg().arch.name
    if backend == "cuda" and used != "cuda":
        raise SceneError(
            "simulation.backend = 'cuda' but no usable CUDA device was found; "
            "use backend = 'cpu' or 'auto'"
        )
    _current = (key[:2], used)
    return used
