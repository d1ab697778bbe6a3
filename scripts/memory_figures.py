#!/usr/bin/env python3
"""The per-rollout-step memory figures of ``youla_mjx.sizes``, measured: XLA's memory analysis of the
training chunk and of the evaluator at two batch sizes, per class and plant, with and without remat.

    python scripts/memory_figures.py [--plants analytic,mjx] [--policies youla,...] [--horizon-s 1] --out FILE.json

Bytes per rollout-step = the difference of the programs' memory (arguments + outputs + temporaries)
between batch B2 and B1, divided by (B2 - B1) x steps x seeds. The largest figure over the classes is what
``sizes`` states (a run's estimate must not fall short for any class).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from youla_mjx import model as model_lib, trainer
from youla_mjx.policies import DEFAULT_COMPARE, LEARNABLE


def program_bytes(compiled) -> int:
    m = compiled.memory_analysis()
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - getattr(m, "alias_size_in_bytes", 0))


def measure(policy: str, plant: str, remat: bool, batch: int, eval_batch: int, horizon_s: float, cp) -> dict:
    cfg = trainer.TrainConfig(policy=policy, plant=plant, seeds=1, epochs=2, batch=batch, eval_batch=eval_batch,
                              horizon_s=horizon_s, chunk=1, remat=remat).validate()
    problem = trainer.Problem(cfg, cp)
    params, static = trainer.init_policies(problem)
    state = {policy: trainer.init_state(problem, params)}
    chunk = trainer.make_train_chunk(problem, {policy: static})
    train = program_bytes(chunk.lower(state, jnp.int32(1)).compile())
    evaluate, _ = trainer.make_evaluator(problem, {policy: static})
    ev = program_bytes(evaluate.lower({policy: params}).compile())
    return {"train_bytes": train, "eval_bytes": ev, "n_steps": problem.n_steps, "n_eval_steps": problem.n_eval_steps}


def measure_sweep(policy: str, chunk: int, eval_batch: int, horizon_s: float, cp, seeds: int = 2) -> dict:
    """XLA's memory analysis of the ``youla mismatch`` program (``mismatch.Sweep``, one class, ``seeds``
    seeds) for one call of ``chunk`` grid points (pole_mass scaled) from ``eval_batch`` held-out states."""
    from youla_mjx import mismatch

    cfg = trainer.TrainConfig(policy=policy, plant="mjx", seeds=seeds, epochs=2, eval_batch=eval_batch,
                              horizon_s=horizon_s).validate()
    problem = mismatch.mjx_problem(cfg, cp)
    params, static = trainer.init_policies(problem)
    runner = mismatch.Sweep(problem, {policy: static})
    models, axes, _ = mismatch.stack_models(cp, {"pole_mass": jnp.linspace(0.5, 2.0, chunk)})
    args = ({policy: params}, models)
    compiled = runner._fn(axes, seeds, args).lower(*args).compile()
    return {"sweep_bytes": program_bytes(compiled), "rollouts": chunk * seeds * eval_batch,
            "n_eval_steps": problem.n_eval_steps}


def sweep_main(a) -> int:
    """``--mismatch``: bytes per rollout-step of the sweep program, from two held-out batch sizes."""
    b1, b2 = (int(b) for b in a.batches.split(","))
    cp = model_lib.load()
    rows = []
    for policy in a.policies.split(","):
        lo = measure_sweep(policy, 2, b1, a.horizon_s, cp)
        hi = measure_sweep(policy, 2, b2, a.horizon_s, cp)
        per = (hi["sweep_bytes"] - lo["sweep_bytes"]) / ((hi["rollouts"] - lo["rollouts"]) * lo["n_eval_steps"])
        rows.append({"policy": policy, "sweep_bytes_per_rollout_step": per, "low": lo, "high": hi})
        print(f"mismatch {policy}: {per:.0f} B per rollout-step ({lo}, {hi})", file=sys.stderr, flush=True)
    doc = {"command": " ".join(sys.argv), "device": str(jax.devices()[0]), "jax": jax.__version__,
           "python": platform.python_version(), "x64": bool(jax.config.jax_enable_x64), "rows": rows}
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plants", default="analytic,mjx")
    ap.add_argument("--policies", default=",".join(n for n in DEFAULT_COMPARE if n in LEARNABLE))
    ap.add_argument("--horizon-s", type=float, default=1.0)
    ap.add_argument("--batches", default="8,32")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--mismatch", action="store_true", help="the `youla mismatch` sweep program instead")
    a = ap.parse_args(argv)
    if a.mismatch:
        jax.config.update("jax_default_matmul_precision", "highest")
        return sweep_main(a)
    b1, b2 = (int(b) for b in a.batches.split(","))
    jax.config.update("jax_default_matmul_precision", "highest")
    cp = model_lib.load()
    rows = []
    for plant in a.plants.split(","):
        for policy in a.policies.split(","):
            for remat in (False, True):
                lo = measure(policy, plant, remat, b1, b1, a.horizon_s, cp)
                hi = measure(policy, plant, remat, b2, b2, a.horizon_s, cp)
                row = {"plant": plant, "policy": policy, "remat": remat,
                       "train_bytes_per_rollout_step": (hi["train_bytes"] - lo["train_bytes"]) / ((b2 - b1) * lo["n_steps"]),
                       "eval_bytes_per_rollout_step": (hi["eval_bytes"] - lo["eval_bytes"]) / ((b2 - b1) * lo["n_eval_steps"]),
                       "batch": [b1, b2], "low": lo, "high": hi}
                rows.append(row)
                print(f"{plant} {policy} remat={remat}: train {row['train_bytes_per_rollout_step']:.0f} B, "
                      f"eval {row['eval_bytes_per_rollout_step']:.0f} B per rollout-step", file=sys.stderr, flush=True)
    doc = {"command": " ".join(sys.argv), "device": str(jax.devices()[0]), "jax": jax.__version__,
           "python": platform.python_version(), "x64": bool(jax.config.jax_enable_x64), "rows": rows}
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
