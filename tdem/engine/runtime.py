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
    kwargs = dict(default_fp=fp, default_ip=ti.i32, random_seed=0, log_level=ti.WARN)
    if threads:
        kwargs["cpu_max_num_threads"] = int(threads)
    if backend == "cpu":
        arch = ti.cpu
    elif backend == "cuda":
        arch = ti.cuda
        # f64 atomics and transcendental functions must stay IEEE on the GPU
        kwargs["fast_math"] = False
    else:  # auto
        arch = ti.gpu
        kwargs["fast_math"] = False
    ti.init(arch=arch, **kwargs)
    used = ti.lang.impl.current_cfg().arch.name
    if backend == "cuda" and used != "cuda":
        raise SceneError(
            "simulation.backend = 'cuda' but no usable CUDA device was found; "
            "use backend = 'cpu' or 'auto'"
        )
    _current = (key[:2], used)
    return used
