#!/usr/bin/env bash
# The README's main job (`youla compare --plant mjx --quick`) on this machine, cold (an empty compilation
# cache) and warm (the cache the cold run filled), for two copies of models/cartpole.xml: with
# jacobian="dense" (what MJX's default, "auto", resolves to for fewer than 60 dofs on a CPU or GPU: the mass
# matrix factored and solved through LAPACK custom calls) and with jacobian="sparse" (the same arithmetic as
# gathers and scatters that XLA fuses). ROUNDS rounds (default 2), the two models' order alternating between
# rounds, one run at a time: run it on an idle machine. Every run is the whole process under /usr/bin/time.
#
#   ROUNDS=2 OUT=runs/cpu_compare_bench bash scripts/cpu_compare_bench.sh   # -> $OUT/compare_mjx_quick.json
#
# Extra flags for every compare: EXTRA="--epochs 10" (default none: the main job as the README runs it).
# Then, in as many rounds, the training epoch alone: `youla bench` of the compare's six trained classes in one
# program (2 seeds x batch 16, 10 timed epochs, no cache) for each model -> $OUT/bench_MODEL_ROUND.json.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
OUT=${OUT:-runs/cpu_compare_bench}
ROUNDS=${ROUNDS:-2}
PY=${PYTHON:-.venv/bin/python}
read -ra EXTRA <<< "${EXTRA:-}"
if [[ -e $OUT ]]; then echo "cpu_compare_bench: $OUT exists; choose another OUT (nothing was overwritten)" >&2; exit 2; fi
if grep -q 'jacobian=' models/cartpole.xml; then echo "models/cartpole.xml sets a jacobian already" >&2; exit 2; fi
mkdir -p "$OUT"
declare -A MODEL
for v in dense sparse; do
  MODEL[$v]=$OUT/cartpole_$v.xml
  sed "s/<option /<option jacobian=\"$v\" /" models/cartpole.xml > "${MODEL[$v]}"
done

# the models in round $1's order: dense first in odd rounds, sparse first in even ones
in_order() { if (( $1 % 2 )); then echo dense sparse; else echo sparse dense; fi; }

order=1
for ((r = 1; r <= ROUNDS; r++)); do
  for v in $(in_order "$r"); do
    cache=$OUT/cache_${v}_$r
    for c in cold warm; do
      run=$OUT/${v}_${c}_$r
      echo "cpu_compare_bench: $v $c (round $r)" >&2
      /usr/bin/time -f '{"process_wall_s": %e, "user_s": %U, "sys_s": %S, "max_rss_kb": %M}' -o "$run.time" \
        "$PY" -m youla_train.cli compare --plant mjx --quick --model "${MODEL[$v]}" --cache-dir "$cache" \
        "${EXTRA[@]}" --out "$run" > "$run.log" 2>&1
      echo "{\"jacobian\": \"$v\", \"caches\": \"$c\", \"round\": $r, \"order\": $order, \"run\": \"$run\"}" > "$run.meta"
      order=$((order + 1))
    done
    rm -rf "$cache"
  done
done

for ((r = 1; r <= ROUNDS; r++)); do
  for v in $(in_order "$r"); do
    echo "cpu_compare_bench: youla bench, $v (round $r)" >&2
    "$PY" -m youla_train.cli bench --plant mjx --policy youla_mad,youla,residual_mlp,residual_lstm,mlp,lstm \
      --seeds 2 --batch 16 --epochs 10 --no-cache --model "${MODEL[$v]}" --out "$OUT/bench_${v}_$r.json" \
      > "$OUT/bench_${v}_$r.log" 2>&1
  done
done

"$PY" - "$OUT" "${EXTRA[*]}" <<'PY'
import json, os, pathlib, platform, sys
import importlib.metadata as md
import jax
out, extra = pathlib.Path(sys.argv[1]), sys.argv[2]
runs = []
for meta in sorted(out.glob("*.meta"), key=lambda p: json.loads(p.read_text())["order"]):
    row = json.loads(meta.read_text())
    t = json.loads(pathlib.Path(row["run"] + ".time").read_text().strip().splitlines()[-1])
    s = json.loads((pathlib.Path(row["run"]) / "summary.json").read_text())
    pol = s["policies"]
    one = next(iter(pol.values()))
    t["max_rss_mb"] = round(t.pop("max_rss_kb") / 1024)
    row.update(t, wall_s=s["wall_s"], prepare_s=one["prepare_s"], training_s=one["wall_s"],
               final_loss_mean={k: round(v["final_loss"]["mean"], 6) for k, v in pol.items() if v.get("final_loss")})
    del row["run"]
    runs.append(row)
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
result = {"command": f"youla compare --plant mjx --quick --model MODEL --cache-dir CACHE {extra}".strip()
          + " (scripts/cpu_compare_bench.sh)",
          "machine": f"{len(jax.devices())} device(s) {jax.devices()[0]}, {cpu}, {os.cpu_count()} cores",
          "versions": {p: md.version(p) for p in ("jax", "jaxlib", "mujoco-core", "mujoco-mjx", "optax", "equinox")}
          | {"python": platform.python_version()},
          "runs": runs}
(out / "compare_mjx_quick.json").write_text(json.dumps(result, indent=1))
for r in runs:
    print(f"{r['jacobian']:6s} {r['caches']} round {r['round']}: process {r['process_wall_s']:.1f} s, prepare "
          f"{r['prepare_s']:.1f} s, training {r['training_s']:.1f} s, max RSS {r['max_rss_mb'] / 1024:.1f} GiB")
PY
