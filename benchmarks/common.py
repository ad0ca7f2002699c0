"""Shared pieces of the benchmark scripts: machine description, timing, JSON.

Benchmarks are measurements, not tests: nothing here asserts a speed. Every
result file records what was measured, on which machine and how, so a figure
in docs/benchmarks.md can always be traced to the command that produced it.
"""
from __future__ import annotations

import datetime as _dt
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# Same packing cache as the test suite, so a stalk built once is reused.
os.environ.setdefault("TDEM_CACHE_DIR", str(REPO / ".tdem-cache"))


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        if out.returncode == 0:
            dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10).stdout.strip()
            return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return None


def gpu_name() -> str | None:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip().splitlines()[0]
    except (OSError, subprocess.SubprocessError):
        pass
    return None


def taichi_threads() -> int | None:
    """CPU threads Taichi runs its parallel loops on (None before ti.init or on a GPU)."""
    try:
        import taichi as ti

        cfg = ti.lang.impl.current_cfg()
        if cfg.arch.name in ("x64", "arm64"):
            return int(cfg.cpu_max_num_threads)
    except Exception:  # noqa: BLE001 - information only
        pass
    return None


def source_digest(paths=None) -> str:
    """Short sha256 of the engine sources (and any extra files), to tell tree states apart."""
    import hashlib

    files = sorted((REPO / "tdem" / "engine").glob("*.py")) + [Path(p) for p in (paths or [])]
    h = hashlib.sha256()
    for f in files:
        try:
            h.update(f.read_bytes())
        except OSError:
            h.update(b"missing:" + str(f).encode())
    return h.hexdigest()[:12]


def machine(threads_used=None) -> dict:
    import tdem

    return {
        "cpu_model": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "threads_used": threads_used,
        "gpu": gpu_name(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "tdem_version": tdem.__version__,
        "git_commit": git_commit(),
        "engine_sources_sha256": source_digest(),
    }


def provenance(threads_used=None) -> dict:
    """When, how and where a result was measured: the fields every result JSON carries."""
    return {"date_utc": now_utc(), "command": command_line(), "machine": machine(threads_used),
            "load_average": [round(v, 2) for v in os.getloadavg()]}


def command_line() -> str:
    return " ".join(shlex.quote(a) for a in [Path(sys.executable).name] + sys.argv)


def now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def median(values):
    return float(statistics.median(values)) if values else float("nan")


class Stopwatch:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        return False


def write_json(path, obj) -> None:
    from tdem.io import write_json as _write

    _write(path, obj)
