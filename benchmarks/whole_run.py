"""Whole `tdem run`s of this tree against another checkout, interleaved, on the same scene.

    python benchmarks/whole_run.py --other /path/to/old/checkout [--scene S] [--pairs N]
        [--set KEY=VALUE ...] [--out FILE.json]

Each pair runs ``python -m tdem run SCENE --quiet`` once with the other checkout
first on ``PYTHONPATH`` and once with this one (A B A B ...), so a drift of the
machine's speed hits both alike. Per run: the wall time of the whole process,
the stepping time, steps, neighbour rebuilds and the rupture from summary.json;
per pair the ratio this / other, and whether the two curves are the same bytes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402


def one_run(tree: Path, scene: str, sets, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, "-m", "tdem", "run", scene, "--out", str(out), "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    # run outside both trees: `python -m` puts the working folder first on sys.path
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=out.parent)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: tdem run failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {"process_wall_s": wall, "stepping_s": summary["wall_time_s"], "steps": summary["steps"],
            "neighbour_rebuilds": summary["neighbour_rebuilds"],
            "largest_neighbour_skin_m": summary.get("largest_neighbour_skin_m"),
            "rupture_force_N": summary.get("rupture_force_N"),
            "rupture_displacement_mm": summary.get("rupture_displacement_mm"),
            "curve": (out / "curve.csv").read_bytes()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--other", required=True, help="the checkout to compare against (its root folder)")
    p.add_argument("--scene", default=str(common.REPO / "scenes" / "orss_coarse.toml"))
    p.add_argument("--pairs", type=int, default=2)
    p.add_argument("--set", action="append", default=[], help="scene override for both trees")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    other = Path(args.other).resolve()
    if not (other / "tdem" / "__init__.py").is_file():
        raise SystemExit(f"--other {other}: no tdem/ package there; give the root of a tdem checkout")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.pairs):
            b = one_run(other, args.scene, args.set, Path(tmp) / f"other{k}")
            a = one_run(common.REPO, args.scene, args.set, Path(tmp) / f"this{k}")
            row = {"this": {key: v for key, v in a.items() if key != "curve"},
                   "other": {key: v for key, v in b.items() if key != "curve"},
                   "ratio_process_wall": a["process_wall_s"] / b["process_wall_s"],
                   "ratio_stepping": a["stepping_s"] / b["stepping_s"],
                   "same_curve": a["curve"] == b["curve"]}
            rows.append(row)
            print(f"pair {k + 1}: this {a['process_wall_s']:.1f} s ({a['neighbour_rebuilds']} rebuilds), other "
                  f"{b['process_wall_s']:.1f} s ({b['neighbour_rebuilds']} rebuilds); this/other "
                  f"{row['ratio_process_wall']:.3f} whole process, {row['ratio_stepping']:.3f} stepping; "
                  f"same curve: {row['same_curve']}; rupture {a['rupture_force_N']} N at "
                  f"{a['rupture_displacement_mm']} mm against {b['rupture_force_N']} N at "
                  f"{b['rupture_displacement_mm']} mm", flush=True)
    result = {"scene": args.scene, "sets": args.set, "other": str(other), "pairs": rows,
              "median_ratio_process_wall": common.median([r["ratio_process_wall"] for r in rows]),
              "median_ratio_stepping": common.median([r["ratio_stepping"] for r in rows]),
              "commit": common.git_commit(), **common.provenance()}
    print(f"median this/other: {result['median_ratio_process_wall']:.3f} whole process, "
          f"{result['median_ratio_stepping']:.3f} stepping")
    if args.out:
        common.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
