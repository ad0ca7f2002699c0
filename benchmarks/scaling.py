"""Steps per second against sphere count, on 1 and 2 CPU threads (docs/benchmarks.md, scaling).

    python benchmarks/scaling.py [--sizes 3000,10000,34000,100000] [--threads 1,2] [--reps 3]
                                 [--out FILE.json]

Each point is the ``packing`` case of benchmarks/run.py (a pre-compressed
box of glass spheres, no bonds, top wall moving) at that size, in a fresh
process per thread count (Taichi's thread pool is fixed per process), with
the kernel tdem picks by itself (serial below 12,000 spheres on 2 threads,
parallel above, serial always on 1 thread). The thread counts of one size
run one after another, so a load change hits them alike. The steps per
repetition shrink with the size so each repetition takes a few seconds.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402


def steps_for(n: int) -> int:
    # about 3e6 particle-steps per repetition
    return max(20, int(3.0e6 / n))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="3000,10000,34000,100000")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--out", default=None, metavar="FILE.json")
    args = p.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",")]
    threads = [int(x) for x in args.threads.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for t in threads:
                out = Path(tmp) / f"{n}_{t}.json"
                cmd = [sys.executable, str(common.REPO / "benchmarks" / "run.py"), "--cases", "packing",
                       "--packing-n", str(n), "--threads", str(t), "--reps", str(args.reps),
                       "--steps", str(steps_for(n)), "--out", str(out)]
                print(f"[{n} spheres, {t} thread(s)]", file=sys.stderr, flush=True)
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                rep = json.loads(out.read_text())
                r = rep["results"][0]
                rows.append({"requested": n, "threads": t, "n_particles": r["n_particles"],
                             "kernel": "serial" if r["serial_kernel"] else "parallel",
                             "steps_per_s": r["steps_per_s"],
                             "particle_steps_per_s": r["median_particle_steps_per_s"],
                             "contacts_per_s": r["median_contacts_per_s"],
                             "build_and_compile_s": r["build_and_compile_s"],
                             "load_average": [rep["load_average_start"][0], rep["load_average_end"][0]]})
                if args.out:   # written as it goes: a long sweep keeps what it measured
                    write(args.out, rows)
    print("| spheres | threads | kernel | steps/s | particle-steps/s | 2 threads / 1 thread |")
    print("| ---: | ---: | --- | ---: | ---: | ---: |")
    for row in rows:
        one = next((x for x in rows if x["requested"] == row["requested"] and x["threads"] == 1), None)
        ratio = f"{row['steps_per_s'] / one['steps_per_s']:.2f}x" if one and row["threads"] != 1 else ""
        print(f"| {row['n_particles']:,} | {row['threads']} | {row['kernel']} | {row['steps_per_s']:.1f} | "
              f"{row['particle_steps_per_s']:.3g} | {ratio} |")
    return 0


def write(path: str, rows: list) -> None:
    common.write_json(path, {"benchmark": "steps per second against sphere count",
                             "command": common.command_line(), "when": common.now_utc(),
                             "machine": common.machine(None), "rows": rows})


if __name__ == "__main__":
    sys.exit(main())
