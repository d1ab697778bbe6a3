#!/usr/bin/env bash
# The runs behind this folder's JSON (docs/benchmarks.md, "Where the preparation goes"): each class's training
# step alone, then all six in one program, each compiled anew. From the repository root, after ./setup.sh:
#   bash docs/bench/cpu-2core-zen5/compile_by_class/run.sh    # JSON and logs into $OUT
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../../../.."
OUT=${OUT:-runs/compile_by_class}
mkdir -p "$OUT"
ALL=youla_mad,youla,residual_mlp,residual_lstm,mlp,lstm
for p in ${ALL//,/ } all; do
  [[ $p == all ]] && pol=$ALL || pol=$p
  .venv/bin/youla bench --plant analytic --policy "$pol" --seeds 5 --batch 16 --epochs 2 --no-cache \
    --out "$OUT/$p.json" > "$OUT/$p.log" 2>&1
done
