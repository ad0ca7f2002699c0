"""Planted cases for tdem loop on the analytic stand-in simulator of tests/test_loop_analytic.py.

Usage (from the repository root):

    python docs/loop_cases/analytic_cases.py [--null N] [--coverage N] [--replicates B] [--only LABEL]
        [--model-seeds N] [--vary-model-seeds] [--test-levels]

For each case: what was planted, what the loop named, the fitted size with its 95 %
interval as the report states it (the bootstrap's for an effect inside the specimen, the
allowed sizes for a measuring-chain effect), and (``--coverage N``) over N datasets (new packings, diameters
and noise each time) how often the named effect was the planted one and how often its
interval covered the planted size, and how often the sizes the data allow (the candidate's
profile at the null gate's threshold, named or not) held it. ``--null N`` runs N datasets with nothing planted and
counts false discoveries. Prints a markdown table (docs/loop.md, "Planted cases").
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import test_loop_analytic as t  # noqa: E402
from tdem.loop import loop as lp  # noqa: E402
from tdem.loop import report as rp  # noqa: E402


CASES = [
    ("nothing", dict(), None, None),
    ("frame compliance 0.3 mm/N", dict(rig={"frame_mm_per_N": 0.3}),
     "frame_compliance", ("compliance_mm_per_N", 0.3)),
    ("frame compliance 0.15 mm/N", dict(rig={"frame_mm_per_N": 0.15}),
     "frame_compliance", ("compliance_mm_per_N", 0.15)),
    ("seating toe 0.4 mm", dict(rig={"toe_mm": 0.4}), "seating_toe", ("d_toe_mm", 0.4)),
    ("cortex stiffness x 3", dict(planted=["bond.cortex_stiffness_factor=3"]), "cortex_stiffness",
     ("bond.cortex_stiffness_factor", 3.0)),
    ("strength scatter 0.3", dict(planted=["bond.strength_scatter=0.3"]), "strength_scatter",
     ("bond.strength_scatter", 0.3)),
    ("frame 0.3 mm/N + toe 0.3 mm", dict(rig={"frame_mm_per_N": 0.3, "toe_mm": 0.3}), None, None),
    ("load-cell gain F (1 + 0.15 F / 1 N) (not in the catalogue)", dict(gain=0.15), None, None),
]


def dataset(k, kw):
    seeds = range(11 + 6 * k, 17 + 6 * k)
    return t.specimens(seeds=seeds, rng_seed=100 + k, **kw)


OPTIONS = {"levels": {}, "seeds": (1, 2, 3, 4, 5, 6), "vary_model_seeds": False, "alpha": 0.05, "level_seeds": 2,
           "n_bins": None, "verify_runs": 1}


def run(specs, B, k=0):
    # the catalogue's own design levels unless --test-levels (the tests use fewer, for speed: a
    # single level makes the surrogate linear in the strength scatter, and what it cannot bend
    # into a second effect). --vary-model-seeds: dataset k's model has centre seeds of its own,
    # so the datasets are independent repeats of the whole experiment, model included
    seeds = OPTIONS["seeds"]
    if OPTIONS["vary_model_seeds"]:
        seeds = tuple(s + 1000 + 20 * k for s in seeds)
    more = {"n_bins": OPTIONS["n_bins"]} if OPTIONS["n_bins"] else {}
    more["verify_runs"] = OPTIONS["verify_runs"]
    cfg = t.config(null_replicates=B, levels=OPTIONS["levels"], seeds=seeds, alpha=OPTIONS["alpha"],
                   level_seeds=OPTIONS["level_seeds"], **more)
    return lp.run_loop(cfg, specs, log=lambda *a: None).report


def clopper_pearson(k, n, level=0.95):
    """Exact binomial interval of a rate k / n (Clopper-Pearson)."""
    from scipy.stats import beta

    a = 1 - level
    lo = beta.ppf(a / 2, k, n - k + 1) if k > 0 else 0.0
    hi = beta.ppf(1 - a / 2, k + 1, n - k) if k < n else 1.0
    return float(lo), float(hi)


def describe(rep):
    if not rep["effect"]:
        why = rep.get("withheld") or rep["leftover"]["verdict"]
        return "nothing", why
    out = []
    for k, p in rep["parameters"].items():
        out.append(f"{k} = {p['value']:.3g} ({rp.interval_text(p['interval']['range'])}, "
                   f"{p['interval']['source']}) {p['unit']}")
    extra = f"; second: {rep['second_effect']['name']}" if rep.get("second_effect") else ""
    return rep["effect"], "; ".join(out) + extra + f"; residual: {rep['leftover']['verdict']}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--null", type=int, default=20)
    ap.add_argument("--coverage", type=int, default=10)
    ap.add_argument("--first-dataset", type=int, default=0,
                    help="number of the first dataset (datasets k, k+1, ...: new packings and draws)")
    ap.add_argument("--replicates", type=int, default=100)
    ap.add_argument("--only", help="run only the case whose label starts with this (e.g. nothing)")
    ap.add_argument("--model-seeds", type=int, default=6, help="centre packing seeds of the model (default 6)")
    ap.add_argument("--vary-model-seeds", action="store_true",
                    help="give each dataset's model its own centre seeds (independent repeats)")
    ap.add_argument("--test-levels", action="store_true",
                    help="the tests' fewer design levels instead of the catalogue's")
    ap.add_argument("--alpha", type=float, default=0.05, help="significance level of the null gate")
    ap.add_argument("--level-seeds", type=int, default=2, help="seeds run at each design level (default 2)")
    ap.add_argument("--bins", type=int, default=None, help="displacement bins compared (default: the loop's)")
    ap.add_argument("--repeat-all", action="store_true",
                    help="run the cases without a single true size (two effects, the gain) over --coverage datasets too")
    ap.add_argument("--verify-runs", type=int, default=1,
                    help="seeds of the simulated check (default 1, the tests' config; tdem loop's default is 2)")
    a = ap.parse_args()
    OPTIONS.update(levels=t.LEVELS if a.test_levels else {}, seeds=tuple(range(1, a.model_seeds + 1)),
                   vary_model_seeds=a.vary_model_seeds, alpha=a.alpha, level_seeds=a.level_seeds,
                   n_bins=a.bins, verify_runs=a.verify_runs)
    t0 = time.perf_counter()
    print("| planted | named (dataset 0) | size, 95 % interval (dataset 0) | named right / covered over datasets |")
    print("| --- | --- | --- | --- |")
    for label, kw, truth_name, truth in CASES:
        if a.only and not label.startswith(a.only):
            continue
        n = a.null if truth_name is None and label == "nothing" else (a.coverage if truth or a.repeat_all else 1)
        named, covered, stated, ranged, first, false, best_p, verdicts = 0, 0, 0, 0, None, [], [], {}
        for k in range(a.first_dataset, a.first_dataset + n):
            rep = run(dataset(k, kw), a.replicates, k)
            top = max(rep["candidates"], key=lambda c: c["delta_chi2"])
            size = ""
            if truth and rep["effect"] == truth_name:
                q = rep["parameters"][truth[0]]
                size = f" {q['value']:.3g} ({rp.interval_text(q['bootstrap']['interval'])})"
            best_p.append(f"{k}: {rep['effect'] or '-'}{size} (best {top['name']} p {top['null_p_value']:.2g})")
            if first is None:
                first = describe(rep)
            if truth_name is None and label == "nothing":
                named += rep["effect"] is None
                if rep["effect"] is not None:
                    false.append(f"{rep['effect']} (dataset {k})")
            elif not truth:
                verdicts[rep["effect"] or "nothing"] = verdicts.get(rep["effect"] or "nothing", 0) + 1
            elif truth:
                # the sizes the data allow (a profile at the gate's threshold), named or not
                sr = next(c for c in rep["candidates"] if c["name"] == truth_name)["size_range"]
                ranged += sr["range"][0] <= truth[1] <= sr["range"][1]
                if rep["effect"] == truth_name:
                    named += 1
                    covered += rp.covers(rep["parameters"][truth[0]]["bootstrap"]["interval"], truth[1])
                    stated += rp.covers(rep["parameters"][truth[0]]["interval"]["range"], truth[1])
        if label == "nothing":
            tally = f"nothing added in {named} of {n}" + (f"; added: {', '.join(false)}" if false else "")
        elif truth:
            lo, hi = clopper_pearson(stated, n)
            tally = (f"{named} of {n} named, {stated} of {named} stated intervals cover {truth[1]:g} "
                     f"({covered} of {named} bootstrap intervals); the allowed sizes cover it in {ranged} of {n}; "
                     f"named and covered in {stated} of {n} ({100 * stated / n:.0f} %, 95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)")
        elif n > 1:
            tally = "; ".join(f"{v} of {n}: {k}" for k, v in sorted(verdicts.items(), key=lambda kv: -kv[1]))
        else:
            tally = "-"
        if first is None:
            continue   # --null 0: the null case skipped
        print(f"| {label} | {first[0]} | {first[1]} | {tally} |", flush=True)
        print("    per dataset, effect added and the largest gain's null p: " + "; ".join(best_p), file=sys.stderr,
              flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
