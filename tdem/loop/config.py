"""The loop's settings and their defaults, declared once (``tdem loop``, its ``[loop]`` file
and the Python API all fall back to :class:`LoopConfig`'s defaults).

Plain data, no numerics: the command line reads the defaults for its help text
without importing the loop.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Dict, List, Optional, Tuple

if TYPE_CHECKING:
    from tdem.loop import catalogue as cat

CACHE_FOLDER = "sim_cache"   # the simulation cache's folder name (see default_cache_dir)


def default_cache_dir(out_dir=None) -> Path:
    """Where the simulations are cached when no cache folder is given: ``sim_cache`` in the
    output folder (``tdem loop --out DIR``: ``DIR/sim_cache``), or in the working folder for
    the Python API, which has no output folder until :func:`tdem.loop.report.write_outputs`."""
    return Path(out_dir if out_dir is not None else ".") / CACHE_FOLDER


# The keys of a [loop] file, each with its one-line doc (docs/scene-keys.md lists them, generated);
# a key that sets a LoopConfig field takes that field's default when absent
LOOP_FILE_KEYS = {
    "free": "base parameters: a list of scene keys (bounds from the scene), or a table {key = [lo, hi]}",
    "effects": "catalogue effects to try, a list of names (default: every fitted one; tdem loop --list-effects)",
    "levels": "surrogate design levels per in-specimen scene key, {key = [v1, v2]}",
    "seeds": "packing seeds of the model's centre runs (default 1..N, N twice the fit specimens, at least 3)",
    "level_seeds": "how many of the seeds run at each design level",
    "cross_validate": "leave-one-out gate on the fitting specimens (needs 3 or more)",
    "holdout": "the last N specimens are held out of the fit",
    "set": "--set overrides for every simulation, a list of 'KEY=VALUE'",
    "workers": "parallel simulations (spawn processes)",
    "verify_runs": "simulations of the fitted models (the first N seeds) to check the surrogate",
    "alpha": "significance level before Bonferroni",
    "n_bins": "displacement bins of the residual statistic",
    "n_grid": "points of the surrogate's displacement grid",
    "null_replicates": "bootstrap replicates of the null gate and the intervals",
    "trigger": "first-contact force for data and model, e.g. '0.05 N' (default: 2 % of the mean peak)",
    "geometry": "CSV/TSV of measured specimen geometry (columns specimen, diameter in mm), used, not fitted",
}


@dataclass
class LoopConfig:
    """The loop's settings. These defaults are the only ones: ``tdem loop`` and its
    ``[loop]`` file fall back to them too (tdem.loop.cli), so the Python API and the
    command line run the same loop."""

    scene_path: str
    free: List[cat.FreeParam]                       # base parameters (scene keys)
    candidates: Optional[List[str]] = None          # None: every fitted candidate
    levels: Dict[str, Tuple[float, ...]] = field(default_factory=dict)   # design levels per scene key
    # None: 1..max(MIN_CENTRE_SEEDS, CENTRE_SEEDS_PER_FIT_SPECIMEN x fit specimens), chosen once
    # the specimens are read (centre_seeds)
    seeds: Optional[Tuple[int, ...]] = None
    level_seeds: int = 2                            # seeds (the first N) run at each design level
    holdout: int = 1                                # last N specimens are held out
    n_grid: int = 60
    n_bins: int = 12
    alpha: float = 0.05
    workers: int = 2                                # parallel simulations (spawn processes)
    cache_dir: Optional[str] = None                 # None: default_cache_dir()
    base_overrides: Tuple[str, ...] = ()
    # simulations of the fitted models (seeds[:N]); with one, that packing's own rupture decided
    # the check and withdrew a correct cortex factor (analytic stand-in: 2.99 against 3)
    verify_runs: int = 2
    cross_validate: bool = True                     # leave-one-out gate (needs >= 3 specimens)
    trigger_N: Optional[float] = None               # first-contact force for data and model (None: 2 % of the mean peak)
    null_replicates: int = 200                      # bootstrap replicates of the null gate
    null_seed: int = 0                              # their random numbers (the loop is reproducible)
    verify_gate: bool = True                        # the simulated check must confirm the effect
    # what turns a run spec into a run (tdem.runs.executor.Runner); None: real simulations.
    # The loop's statistics are tested on analytic runners through it (tests/test_loop_analytic.py)
    runner: Optional[Callable] = None


# One model mean serves every comparison, so its error is shared by all of them and no gate
# sees it: on the analytic stand-in's 20 null datasets with one model, 6 centre seeds against
# 5 fit specimens added an effect to 3 of 20, 12 seeds to 1 (docs/loop.md, "The null over 20
# datasets"). With twice as many seeds as fit specimens the model mean's error is 0.71 x the
# data mean's.
CENTRE_SEEDS_PER_FIT_SPECIMEN = 2
MIN_CENTRE_SEEDS = 3


def centre_seeds(n_fit_specimens: int) -> Tuple[int, ...]:
    """The default packing seeds at the surrogate centre for ``n_fit_specimens`` fit specimens."""
    return tuple(range(1, max(MIN_CENTRE_SEEDS, CENTRE_SEEDS_PER_FIT_SPECIMEN * n_fit_specimens) + 1))
