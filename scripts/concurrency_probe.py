"""Probe for the GPU compare's latency bound: do policy classes train faster side by side (one host thread
each, one device) than one after the other, as `youla compare` runs them?

At the compare's size (5 seeds x batch 16) an epoch is a chain of small kernels (docs/benchmarks.md, GPU
sections), so one class leaves most of the device idle. This trains the same prepared classes twice --
sequentially, then all at once in threads -- and reports the wall times and whether every final loss is
identical (it must be: the classes share nothing). Used by scripts/gpu_bench.sh (part `concurrency`).

    python scripts/concurrency_probe.py --policies youla,residual_mlp,residual_lstm --epochs 100 \
        --unroll 4 --out probe.json [--seeds 5 --batch 16 --horizon-s 5]
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", default="youla,residual_mlp,residual_lstm")
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--horizon-s", type=float, default=5.0)
    ap.add_argument("--unroll", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)

    from train.cli import setup_jax

    jax_info = setup_jax(cache_dir=None, no_cache=False, matmul_precision="highest")
    import jax
    import numpy as np

    from train import app
    from youla_mjx import model, trainer
    from youla_mjx.trainer import TrainConfig

    cartpole = model.load()
    policies = app.parse_policies(a.policies)
    base = TrainConfig(policy=policies[0], plant="analytic", seeds=a.seeds, epochs=a.epochs, batch=a.batch,
                       eval_every=a.epochs, chunk=a.epochs, horizon_s=a.horizon_s, unroll=a.unroll)
    configs = app.class_configs(base, policies)
    t0 = time.perf_counter()
    prepared = [trainer.prepare(c, cartpole) for c in configs]
    prepare_s = time.perf_counter() - t0
    # trainer.train evaluates under trainer.EVALUATION_LOCK, as in `youla compare --parallel`

    def run(i, out):
        t = time.perf_counter()
        res = trainer.train(configs[i], cartpole, prepared=prepared[i])
        jax.block_until_ready(res.state)
        out[i] = (res, time.perf_counter() - t)

    for i in range(len(configs)):  # warm-up: first calls (and the evaluation's) outside the timings
        run(i, {})
    seq = {}
    t0 = time.perf_counter()
    for i in range(len(configs)):
        run(i, seq)
    seq_s = time.perf_counter() - t0
    conc = {}
    threads = [threading.Thread(target=run, args=(i, conc)) for i in range(len(configs))]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    conc_s = time.perf_counter() - t0
    same = all(np.array_equal(np.asarray(seq[i][0].state.loss), np.asarray(conc[i][0].state.loss))
               for i in range(len(configs)))
    doc = {"device": str(jax.devices()[0].device_kind), "policies": policies, "epochs": a.epochs, "seeds": a.seeds,
           "batch": a.batch, "unroll": a.unroll, "prepare_s": prepare_s, "sequential_s": seq_s,
           "concurrent_s": conc_s, "speedup": seq_s / conc_s, "identical_losses": same,
           "per_class_sequential_s": {p: seq[i][1] for i, p in enumerate(policies)},
           "per_class_concurrent_s": {p: conc[i][1] for i, p in enumerate(policies)}, "jax": jax_info}
    a.out.write_text(json.dumps(doc, indent=1))
    print(f"concurrency: {len(policies)} classes x {a.epochs} epochs: sequential {seq_s:.2f} s, concurrent "
          f"{conc_s:.2f} s ({seq_s / conc_s:.2f}x), identical losses {same}, {doc['device']}")
    return doc


if __name__ == "__main__":
    main()
