"""The planted cases of tests/test_loop.py on the mini scene, as a table for docs/loop.md.

Usage (from the repository root; the 36 mini-scene simulations are cached in DIR):

    TDEM_LOOP_TEST_CACHE=DIR python -m pytest tests/test_loop.py     # simulate once
    python docs/loop_cases/mini_cases.py DIR [--replicates B] [--rng 5,6,7] [--only TEXT] [--sizes]

For each planted case and each rng draw of the diameters and noise: the effect the
loop names, the fitted size with its 95 % bootstrap interval, and the residual verdict;
with ``--sizes`` also the sizes the data allow of each planted effect (``size_range``:
alone, and beside the effect the loop added).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import test_loop as t  # noqa: E402
from tdem.loop import loop as lp  # noqa: E402
from tdem.loop import report as rp  # noqa: E402

CASES = [
    ("nothing", "none", {}, None, {}),
    (f"seating toe {t.PLANTED_TOE_MM:g} mm", "none", {"toe_mm": t.PLANTED_TOE_MM},
     ("seating_toe", "d_toe_mm", t.PLANTED_TOE_MM), {}),
    ("frame compliance 0.5 mm/N", "none", {"frame_mm_per_N": 0.5},
     ("frame_compliance", "compliance_mm_per_N", 0.5), {}),
    ("cortex stiffness x 3, measured diameters given", "cortex_stiffness", {},
     ("cortex_stiffness", "bond.cortex_stiffness_factor", 3.0), {"give_diameter": True}),
    ("strength scatter 0.45", "strength_scatter", {}, ("strength_scatter", "bond.strength_scatter", 0.45), {}),
    ("frame 0.3 mm/N + toe 0.3 mm", "none", {"frame_mm_per_N": 0.3, "toe_mm": 0.3}, None, {}),
    (f"frame 0.3 mm/N + toe {t.PLANTED_TOE_MM:g} mm", "none",
     {"toe_mm": t.PLANTED_TOE_MM, "frame_mm_per_N": 0.3},
     None, {}),
    ("load-cell gain F (1 + 0.15 F / 1 N), not in the catalogue", "none", {}, None, {"gain": 0.15}),
    ("cortex stiffness x 3, measured diameters given, base range 4.0e7-6.4e7 N/m^3", "cortex_stiffness", {},
     ("cortex_stiffness", "bond.cortex_stiffness_factor", 3.0),
     {"give_diameter": True, "free": "bond.normal_stiffness_per_area=4.0e7:6.4e7"}),
]
# the planted sizes whose allowed sizes --sizes prints (the candidate's name, the true size)
PLANTED_SIZES = {
    "seating toe": [("seating_toe", t.PLANTED_TOE_MM)], "frame compliance 0.5": [("frame_compliance", 0.5)],
    "cortex stiffness": [("cortex_stiffness", 3.0)], "strength scatter": [("strength_scatter", 0.45)],
    "frame 0.3 mm/N + toe 0.3": [("frame_compliance", 0.3), ("seating_toe", 0.3)],
    f"frame 0.3 mm/N + toe {t.PLANTED_TOE_MM:g}": [("seating_toe", t.PLANTED_TOE_MM), ("frame_compliance", 0.3)],
    "nothing": [("frame_compliance", None), ("seating_toe", None), ("cortex_stiffness", None)],
}


def _allowed(rep, name, truth) -> str:
    """The sizes of ``name`` the data allow alone and, when another effect was added, beside it."""
    def one(sr):
        lo, hi = sr["range"]
        txt = f"{lo:.3g} - {hi:.3g}{'+' if sr['open_above'] else ''}"
        if truth is not None:
            txt += " (covers)" if lo <= truth <= hi else " (misses)"
        moved = [f"{k} {a:.3g} to {b:.3g}" for k, (a, b) in sr["others_at_ends"].items() if k in sr["trades_with"]]
        return txt + (f", {'; '.join(moved)} along it" if moved else "")
    row = next(c for c in rep["candidates"] if c["name"] == name)
    out = f"{name} {one(row['size_range'])}"
    beside = (rep.get("leftover") or {}).get("second_size_ranges") or {}
    if name in beside:
        out += f"; beside {rep['effect']}: {one(beside[name])}"
    return out


def _specimens(cache, planted, rig, rng, give_diameter=False, gain=None):
    # the tests' rig (tests/planted.py); gain: a load cell that reads F (1 + gain F / 1 N)
    return t._specimens(t.Draw(cache), planted=planted, rig=dict(rig), rng_seed=rng, give_diameter=give_diameter,
                        gain=gain or 0.0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--replicates", type=int, default=100)
    ap.add_argument("--rng", default="5")
    ap.add_argument("--only", default="", help="run only the cases whose label contains this text")
    ap.add_argument("--sizes", action="store_true",
                    help="a column of the sizes the data allow of each planted effect (alone, and beside the effect added)")
    a = ap.parse_args()
    print("| planted | rng | named | size, 95 % interval | covers | residual after |" + (" allowed sizes |" if a.sizes else ""))
    print("| --- | --- | --- | --- | --- | --- |" + (" --- |" if a.sizes else ""))
    t0 = time.perf_counter()
    for label, planted, rig, truth, extra in CASES:
        if a.only not in label:
            continue
        for r in [int(x) for x in a.rng.split(",")]:
            spec_kw = {k: v for k, v in extra.items() if k != "free"}
            cfg_kw = {"free": extra["free"]} if "free" in extra else {}
            specs = _specimens(a.cache, planted, rig, r, **spec_kw)
            cfg = t._config(t.Draw(a.cache), null_replicates=a.replicates, verify_runs=0, **cfg_kw)
            rep = lp.run_loop(cfg, specs, log=lambda *x: None).report
            size, cov = "-", "-"
            if rep["effect"]:
                # the interval the report states (its source: the bootstrap, or for a measuring-chain
                # effect the allowed sizes), and the bootstrap's beside a stated allowed range
                size = "; ".join(f"{k} = {p['value']:.3g} ({rp.interval_text(p['interval']['range'])}, "
                                 f"{p['interval']['source']}"
                                 + (f"; bootstrap {rp.interval_text(p['bootstrap']['interval'])}"
                                    if p['interval']['source'] != "bootstrap" else "")
                                 + f") {p['unit']}" for k, p in rep["parameters"].items())
                if truth and rep["effect"] == truth[0]:
                    q = rep["parameters"][truth[1]]
                    cov = ("yes" if rp.covers(q["interval"]["range"], truth[2]) else "no") + (
                        "" if q["interval"]["source"] == "bootstrap"
                        else f" (bootstrap {'yes' if rp.covers(q['bootstrap']['interval'], truth[2]) else 'no'})")
            named = rep["effect"] or ("nothing (" + rep["withheld"] + ")" if rep.get("withheld") else "nothing")
            if rep.get("second_effect"):
                named += f" + {rep['second_effect']['name']}"
            sizes = ""
            if a.sizes:
                which = next((v for k, v in PLANTED_SIZES.items() if label.startswith(k)), [])
                sizes = " " + "; ".join(_allowed(rep, n, v) for n, v in which) + " |"
            print(f"| {label} | {r} | {named} | {size} | {cov} | {rep['leftover']['verdict']} "
                  f"(p = {rep['leftover']['null_p_value']:.2g}) |{sizes}", flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
