#!/usr/bin/env bash
# The runs behind this folder's JSON (docs/benchmarks.md, "Training epoch on the CPU"): six classes in one
# program at a compare's size, as is (b*), without XLA:CPU's concurrency-optimized scheduler (f*) and with
# 512-bit vectors preferred (w*), two runs of each in turn. From the repository root, after ./setup.sh:
#   bash docs/bench/cpu-2core-zen5/xla_cpu_flags/run.sh      # JSON and /usr/bin/time logs into $OUT
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../../../.."
OUT=${OUT:-runs/xla_cpu_flags}
mkdir -p "$OUT"
P=youla_mad,youla,residual_mlp,residual_lstm,mlp,lstm
for v in b1 f1 w1 b2 f2 w2; do
  case $v in b*) F="";; f*) F="--xla_cpu_enable_concurrency_optimized_scheduler=false";; w*) F="--xla_cpu_prefer_vector_width=512";; esac
  XLA_FLAGS="$F" /usr/bin/time -v .venv/bin/youla bench --plant analytic --policy $P --seeds 5 --batch 16 --epochs 15 \
    --no-cache --out "$OUT/$v.json" > "$OUT/$v.log" 2>&1
done
