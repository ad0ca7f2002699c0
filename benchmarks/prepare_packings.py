"""Build (and cache) the packings of a scene for seeds 1..N, so a GPU check only loads them.

    python benchmarks/prepare_packings.py [--scene scenes/orss_paper.toml] [--seeds 27] [--ship]

--ship copies each packing into scenes/packings/, where every checkout finds it
(tdem.specimen.cache): for packings too slow to build on a user's first run.

The cache is TDEM_CACHE_DIR (default .tdem-cache beside the repository, as for
the tests and benchmarks); carry that folder to the GPU machine.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import os  # noqa: E402

from common import REPO  # noqa: E402  (importing common sets TDEM_CACHE_DIR)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="scenes/orss_paper.toml")
    p.add_argument("--seeds", type=int, default=27)
    p.add_argument("--ship", action="store_true", help="copy the packings into scenes/packings/")
    args = p.parse_args(argv)

    from tdem.specimen import assemble
    from tdem.scene import load_scene

    for seed in range(1, args.seeds + 1):
        t0 = time.perf_counter()
        a = assemble(load_scene(args.scene, [f"simulation.seed={seed}"]))
        print(f"seed {seed:3d}: {a.n_particles} spheres in {time.perf_counter() - t0:.1f} s", flush=True)
        if args.ship:
            import shutil

            from tdem.specimen.cache import SHIPPED_DIR, default_cache_dir

            key = a.info["stalk"]["cache_key"]
            SHIPPED_DIR.mkdir(parents=True, exist_ok=True)
            for ext in ("npz", "json"):
                src = default_cache_dir() / f"{key}.{ext}"
                if src.is_file():
                    shutil.copyfile(src, SHIPPED_DIR / f"{key}.{ext}")
            print(f"  shipped as scenes/packings/{key}.npz", flush=True)
    cache = Path(os.environ["TDEM_CACHE_DIR"])
    print(f"packings cached in {cache} ({'inside' if REPO in cache.resolve().parents else 'outside'} the repository)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
