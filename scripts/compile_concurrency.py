"""Whether two XLA compiles at once beat one after the other: lowers the README's main job's three programs
(``youla compare --plant mjx --quick``: the training chunk, the evaluator, the reference losses) and
compiles them either one after the other (``seq``) or as ``Prepared.precompile`` does, the chunk and then
the references in a worker thread while this one compiles the evaluator (``overlap``); ``trace`` only
lowers them (their tracing times). Each mode runs in a fresh process (JAX keeps what a process compiled),
without the persistent cache or a program store; prints and writes JSON (docs/benchmarks.md, "One program
for every class of a compare").

    python scripts/compile_concurrency.py --mode seq|overlap|trace [--out FILE.json]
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
    ap.add_argument("--mode", choices=("seq", "overlap", "trace"), required=True)
    ap.add_argument("--out", type=Path, help="JSON file for the times (new)")
    a = ap.parse_args(argv)
    if a.out is not None and a.out.exists():
        ap.error(f"--out {a.out}: exists (nothing was overwritten)")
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
    print(", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in times.items()))
    if a.out is not None:
        a.out.write_text(json.dumps({"command": "python scripts/compile_concurrency.py " + " ".join(argv or sys.argv[1:]),
                                     **times}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
