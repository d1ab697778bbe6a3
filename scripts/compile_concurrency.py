"""Whether two XLA compiles at once beat one after the other: lowers the README's main job's three programs
(``youla compare --plant mjx --quick``: the training chunk, the evaluator, the reference losses) and
compiles them either one after the other (``seq``) or as ``Prepared.precompile`` does, the chunk and then
the references in a worker thread while this one compiles the evaluator (``overlap``); ``trace`` only
lowers them (their tracing times); ``part`` lowers, compiles and runs one program alone (``--part``): the
evaluator, its held-out rollouts alone, its certificate alone (``certificate.jacobians_stacked``) or, of that,
the MJX plant's linearization alone (one per class and seed, at u = 0). Each mode runs in a fresh process
(JAX keeps what a process compiled), without the persistent cache or a program store; prints and writes
JSON (docs/benchmarks.md, "One program for every class of a compare").

    python scripts/compile_concurrency.py --mode seq|overlap|trace [--out FILE.json]
    python scripts/compile_concurrency.py --mode part --part evaluate|rollouts|certificate|plant [--out FILE.json]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=("seq", "overlap", "trace", "part"), required=True)
    ap.add_argument("--part", choices=PARTS, help="the program of --mode part")
    ap.add_argument("--out", type=Path, help="JSON file for the times (new)")
    a = ap.parse_args(argv)
    if a.out is not None and a.out.exists():
        ap.error(f"--out {a.out}: exists (nothing was overwritten)")
    if (a.mode == "part") != (a.part is not None):
        ap.error("--part goes with --mode part, and --mode part needs it")
    from youla_train import app, cli

    cli.setup_jax(cache=cli.Cache(cache=False), matmul_precision=cli.MATMUL_PRECISION)
    import jax
    import jax.numpy as jnp

    from youla_mjx import policies, trainer

    names = list(policies.DEFAULT_COMPARE)
    base = dataclasses.replace(cli.train_config(cli.CompareArgs(quick=True), names[0]), plant="mjx")
    model = app.load_model(None, base.analytic_model)
    prep = trainer.prepare(app.class_configs(app.resolved_config(base, model), names), model, precompile=False)
    from youla_train import bench_app

    times = {"mode": a.mode, "device": bench_app.device_info()["device"], "jax": jax.__version__}
    if a.mode == "part":
        times.update(part=a.part, **_one_part(prep, a.part))
        return _report(times, a.out, argv)
    t = time.perf_counter()
    lowered = {"chunk": prep.chunk_for(prep.states).lower(prep.states, jnp.int32(1))}
    times["chunk_trace_lower_s"] = time.perf_counter() - t
    t = time.perf_counter()
    lowered["evaluate"] = prep.evaluate.lower(prep.params(prep.states))
    times["evaluate_trace_lower_s"] = time.perf_counter() - t
    t = time.perf_counter()
    lowered["references"] = prep._reference_program().lower()
    times["references_trace_lower_s"] = time.perf_counter() - t

    def timed(name):
        t0 = time.perf_counter()
        lowered[name].compile()
        times[f"{name}_compile_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    if a.mode == "seq":
        for name in ("evaluate", "chunk", "references"):
            timed(name)
    elif a.mode == "overlap":
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            later = [pool.submit(timed, "chunk"), pool.submit(timed, "references")]
            timed("evaluate")
            for f in later:
                f.result()
    if a.mode != "trace":
        times["compiles_wall_s"] = time.perf_counter() - t
    return _report(times, a.out, argv)


def _report(times, out, argv):
    print(", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in times.items()))
    if out is not None:
        out.write_text(json.dumps({"command": "python scripts/compile_concurrency.py " + " ".join(argv or sys.argv[1:]),
                                   **times}, indent=1) + "\n")
    return 0


def _evaluator_parts(prep):
    """The evaluator of ``prep`` and its pieces as jitted functions of its parameters (``trainer.make_evaluator``
    is the first; the others take its two halves apart, with the same arguments)."""
    import jax
    import jax.numpy as jnp

    from youla_mjx import certificate

    problem, names = prep.problem, tuple(prep.statics)
    arrays = lambda params: [params[n] for n in names]  # noqa: E731
    statics = [prep.statics[n] for n in names]
    forms = [prep.forms[n] for n in names]
    S = problem.config.seeds
    dtype = problem.ctx.K.dtype

    def rollouts(params):
        return problem.evaluate_stacked(prep.statics, params, S)

    def certificate_(params):
        return certificate.jacobians_stacked(arrays(params), statics, problem.ctx, problem.plant,
                                             problem.nominal_params, forms, S)

    def plant(params):
        us = jnp.zeros((len(names) * S, problem.ctx.K.shape[0]), dtype)
        x0 = jnp.zeros((problem.ctx.K.shape[-1],), dtype)
        return jax.vmap(lambda u: certificate._linearize_plant(problem.plant, problem.nominal_params, x0, u,
                                                               "sampled"))(us)

    return {"evaluate": prep.evaluate, "rollouts": jax.jit(rollouts), "certificate": jax.jit(certificate_),
            "plant": jax.jit(plant)}


PARTS = ("evaluate", "rollouts", "certificate", "plant")


def _one_part(prep, name):
    import jax

    fn = _evaluator_parts(prep)[name]
    params = prep.params(prep.states)
    t = time.perf_counter()
    lowered = fn.lower(params)
    out = {"trace_lower_s": time.perf_counter() - t}
    t = time.perf_counter()
    compiled = lowered.compile()
    out["compile_s"] = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(compiled(params))
    out["run_s"] = time.perf_counter() - t
    out["stablehlo_chars"] = len(lowered.as_text())
    return out


if __name__ == "__main__":
    sys.exit(main())
