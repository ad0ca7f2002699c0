#!/usr/bin/env bash
# GPU check of tdem on one NVIDIA GPU: at most 5 minutes (each step has its own timeout: 50 + 80 + 100 + 100 s).
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]      (default OUT_DIR: ${OUT:-bench_gpu})
#
# 1. scenes/orss_mini.toml, 200 steps on CPU and on CUDA (both f64): the
#    summaries must agree within the tolerances below (the kernels' sums run in
#    a fixed order on both, so only the last bits of the transcendental
#    functions differ). Not more steps: the specimen amplifies round-off (one
#    sphere moved by one ulp changes the platen force by 3 % after 1600 steps,
#    docs/gpu.md), so after 2000 steps a last-bit difference in cos would fail
#    any tight bound; after 200 a one-ulp nudge on the CPU moves it by 1e-13;
# 2. throughput of the paper stalk (scenes/orss_paper.toml, ~28,000 spheres) on
#    CUDA: benchmarks/run.py --backend cuda --cases paper,coarse;
# 3. a batched ensemble of 27 replicas (seeds 1..27) of the stalk named by
#    BATCH_SCENE (default the coarse stalk; the paper stalk needs its 27
#    packings in the carried cache: python benchmarks/prepare_packings.py)
#    against the same replicas one after another: benchmarks/batch.py.
# Prints a table; every result is also written as JSON under OUT_DIR.
set -u
cd "$(dirname "$0")/.."
OUT_DIR="${1:-${OUT:-bench_gpu}}"
mkdir -p "$OUT_DIR"
PY="${PYTHON:-python}"
if [ -x /work/venv/bin/python ] && [ -z "${PYTHON:-}" ]; then PY=/work/venv/bin/python; fi
export TDEM_CACHE_DIR="${TDEM_CACHE_DIR:-$PWD/.tdem-cache}"
# relative tolerances of the CPU/CUDA comparison
FORCE_RTOL="${FORCE_RTOL:-1e-6}"
POS_ATOL_M="${POS_ATOL_M:-1e-12}"
STATUS=0
start=$(date +%s)

echo "== machine"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "nvidia-smi: not available"
grep -m1 "model name" /proc/cpuinfo
"$PY" -c "import taichi, tdem; print('taichi', taichi.__version__, 'tdem', tdem.__version__)"

echo "== 1. mini scene: CPU vs CUDA (200 steps)"
timeout 50 "$PY" benchmarks/backend_summary.py scenes/orss_mini.toml --backend cpu --steps 200 \
    --out "$OUT_DIR/mini_cpu.json" > "$OUT_DIR/mini_cpu.log" 2>&1 || { echo "CPU run failed: see $OUT_DIR/mini_cpu.log"; STATUS=1; }
timeout 80 "$PY" benchmarks/backend_summary.py scenes/orss_mini.toml --backend cuda --steps 200 \
    --out "$OUT_DIR/mini_cuda.json" > "$OUT_DIR/mini_cuda.log" 2>&1 || { echo "CUDA run failed: see $OUT_DIR/mini_cuda.log"; STATUS=1; }
"$PY" - "$OUT_DIR" "$FORCE_RTOL" "$POS_ATOL_M" <<'EOF' || STATUS=1
import json, sys
import numpy as np
out, rtol, atol = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
try:
    a = json.load(open(f"{out}/mini_cpu.json")); b = json.load(open(f"{out}/mini_cuda.json"))
except OSError as err:
    print("comparison skipped:", err); sys.exit(1)
if b["arch"] != "cuda":
    print(f"CUDA run used arch {b['arch']!r}, not cuda"); sys.exit(1)
dpos = float(np.max(np.abs(np.array(a["position"]) - np.array(b["position"]))))
fa, fb = a["loading_force_N"], b["loading_force_N"]
rel_f = abs(fb - fa) / max(abs(fa), 1e-30)
checks = [
    ("platen force (N)", fa, fb, rel_f <= rtol, f"rel diff {rel_f:.2e} <= {rtol:g}"),
    ("intact bonds", a["intact_bonds"], b["intact_bonds"], a["intact_bonds"] == b["intact_bonds"], "equal"),
    ("contacts", a["contacts"], b["contacts"], a["contacts"] == b["contacts"], "equal"),
    ("max |position diff| (m)", 0.0, dpos, dpos <= atol, f"<= {atol:g} m"),
]
ok = True
print(f"{'quantity':26} {'cpu':>14} {'cuda':>14}  check")
for name, x, y, good, rule in checks:
    ok &= bool(good)
    print(f"{name:26} {x:14.8g} {y:14.8g}  {'PASS' if good else 'FAIL'} ({rule})")
json.dump({"pass": ok, "max_position_diff_m": dpos, "force_rel_diff": rel_f}, open(f"{out}/mini_compare.json", "w"))
sys.exit(0 if ok else 1)
EOF

echo "== 2. throughput on CUDA (paper stalk, coarse stalk, packing)"
timeout 100 "$PY" benchmarks/run.py --backend cuda --cases paper,coarse,packing --reps 3 \
    --out "$OUT_DIR/run_cuda.json" 2> "$OUT_DIR/run_cuda.log" || { echo "run.py on CUDA failed: see $OUT_DIR/run_cuda.log"; STATUS=1; }

echo "== 3. batched ensemble of 27 replicas vs one after another (${BATCH_SCENE:-scenes/orss_coarse.toml})"
timeout 100 "$PY" benchmarks/batch.py --backend cuda --scene "${BATCH_SCENE:-scenes/orss_coarse.toml}" --replicas 27 \
    --steps "${BATCH_STEPS:-200}" --out "$OUT_DIR/batch_cuda.json" 2> "$OUT_DIR/batch_cuda.log" \
    || { echo "batched run failed: see $OUT_DIR/batch_cuda.log"; STATUS=1; }

echo "== done in $(( $(date +%s) - start )) s; results in $OUT_DIR (status $STATUS)"
exit $STATUS
