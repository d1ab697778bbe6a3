"""Reproducer for the hang behind `trainer.EVALUATION_LOCK`: several evaluations executing at once in threads.

On jaxlib 0.10.2's CPU client, prepared evaluators (held-out rollouts + the stability certificate) called
from several threads at once can stop forever: every thread waits for its result and no XLA thread has
work (docs/benchmarks.md, "Classes side by side"). This prepares the named classes, then runs their
evaluations at once, ``--trials`` times, and reports for every trial whether all of them returned within
``--timeout-s``. A hung trial cannot be cancelled (its threads are inside XLA): the JSON is written and the
process exits with status 3. ``--lock`` makes each call go through `trainer.evaluate_alone`
(`trainer.EVALUATION_LOCK`), as `trainer.train` does (the control: must never hang). ``--lqr N`` adds N
threads computing the LQR reference losses beside them, as the compare's background preparation does.

    python scripts/hang_probe.py --plant analytic --policies youla,youla_mad,residual_mlp,mlp,lstm --lqr 2 \
        --trials 3 --out hang.json                    # JAX_PLATFORMS=cpu to probe the CPU client elsewhere
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", choices=("analytic", "mjx"), default="analytic")
    ap.add_argument("--policies", default="youla,youla_mad,residual_mlp,mlp,lstm",
                    help="comma-separated; a name may repeat (one evaluation thread each)")
    ap.add_argument("--lqr", type=int, default=2, help="threads computing LQR reference losses beside them")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--timeout-s", type=float, default=120.0, help="a trial not done by then counts as hung")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--eval-batch", type=int, default=64)
    ap.add_argument("--horizon-s", type=float, default=5.0)
    ap.add_argument("--lock", action="store_true", help="evaluations one at a time (trainer.EVALUATION_LOCK)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    for name in ("trials", "seeds", "batch", "eval_batch"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    if a.lqr < 0 or a.timeout_s <= 0:
        ap.error("--lqr must be >= 0 and --timeout-s > 0")

    from train.cli import setup_jax

    jax_info = setup_jax(cache_dir=None, no_cache=False, matmul_precision="highest")
    import jax

    from train import app
    from youla_mjx import model, trainer
    from youla_mjx.trainer import TrainConfig

    names = [p.strip() for p in a.policies.split(",") if p.strip()]
    app.parse_policies(",".join(dict.fromkeys(names)))  # unknown names: the CLI's own message
    if "lqr" in names:
        ap.error("--policies: lqr has no prepared evaluator; use --lqr N for LQR programs")
    cartpole = model.load()
    t0 = time.perf_counter()
    prepared = [trainer.prepare(TrainConfig(policy=p, plant=a.plant, seeds=a.seeds, epochs=2, batch=a.batch,
                                            eval_batch=a.eval_batch, horizon_s=a.horizon_s), cartpole)
                for p in names]
    prepare_s = time.perf_counter() - t0
    evaluate = trainer.evaluate_alone if a.lock else (lambda fn, *args: fn(*args))
    calls = [(lambda p=p: evaluate(p.evaluate, p.state.params)) for p in prepared]
    calls += [lambda p=prepared[0]: trainer.lqr_losses(p.problem, 1) for _ in range(a.lqr)]
    doc = {"device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
           "plant": a.plant, "policies": names, "lqr_threads": a.lqr, "lock": a.lock, "seeds": a.seeds,
           "batch": a.batch, "eval_batch": a.eval_batch, "prepare_s": prepare_s, "timeout_s": a.timeout_s,
           "trials": [], "jax": jax_info, "jax_version": jax.__version__}

    def finish(status: int):
        doc["hung"] = any(t["hung"] for t in doc["trials"])
        a.out.write_text(json.dumps(doc, indent=1))
        print(f"hang probe ({doc['platform']}, jax {jax.__version__}, {a.plant}, {len(names)} evaluations + "
              f"{a.lqr} lqr at once{', locked' if a.lock else ''}): "
              + ", ".join("HUNG" if t["hung"] else f"{t['wall_s']:.2f} s" for t in doc["trials"]), flush=True)
        if status:
            os._exit(status)  # hung threads are inside XLA: no clean shutdown
        return doc

    for i in range(a.trials):
        done = [False] * len(calls)

        def run(k):
            jax.block_until_ready(calls[k]())
            done[k] = True

        threads = [threading.Thread(target=run, args=(k,), daemon=True) for k in range(len(calls))]
        t = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join(max(0.0, a.timeout_s - (time.perf_counter() - t)))
        hung = not all(done)
        doc["trials"].append({"trial": i, "hung": hung, "wall_s": time.perf_counter() - t,
                              "finished": sum(done), "of": len(calls)})
        if hung:
            return finish(3)
    return finish(0)


if __name__ == "__main__":
    main()
