"""How long ``Prepared.precompile`` and its reference losses take in the README's main job, cold: runs
``youla compare --plant mjx --quick`` with an empty compilation cache of its own, prints the two times and
all of ``trainer.prepare``'s (``prepare_s``: building, tracing and compiling), and stops before the first
epoch (docs/benchmarks.md, "One program for every class of a compare"). With ``--build-only`` it stops
where ``precompile`` would begin and prints ``build_s``, the XLA compiles so far and the process's time to
there (the start's small programs: ``docs/bench/cpu-2core-zen5/build_compiles.json``).

    python scripts/precompile_time.py [--cache-dir EMPTY_DIR] [--out RUN_DIR] [--build-only]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

T0 = time.perf_counter()  # the process's start, as near as the script sees it

from youla_mjx import trainer  # noqa: E402


class CountCompiles(logging.Handler):
    """Counts the XLA compiles that ``jax_log_compiles`` reports."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.n = 0

    def emit(self, record):
        self.n += record.getMessage().startswith("Finished XLA compilation")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache-dir", type=Path, help="an empty or new folder (default: a temporary one)")
    ap.add_argument("--out", type=Path, help="the run folder, new (default: a temporary one)")
    ap.add_argument("--build-only", action="store_true", help="stop where precompile begins: build_s, compiles")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="precompile_time_"))
    cache, out = a.cache_dir or tmp / "cache", a.out or tmp / "run"
    if cache.exists() and any(cache.iterdir()):
        ap.error(f"--cache-dir {cache}: not empty (the measurement is of a cold start)")
    if out.exists():
        ap.error(f"--out {out}: exists (nothing was overwritten)")
    compute, precompile = trainer.Prepared.compute_references, trainer.Prepared.precompile
    times = {}

    def timed_references(self, *args):
        t0 = time.perf_counter()
        refs = compute(self, *args)
        times["compute_references_s"] = time.perf_counter() - t0
        return refs

    compiles = CountCompiles()

    def timed_precompile(self):
        if a.build_only:
            times.update(build_s=self.timings["build_s"], compiles_before_precompile=compiles.n,
                         process_to_here_s=time.perf_counter() - T0)
            raise SystemExit(0)
        t0 = time.perf_counter()
        precompile(self)
        times["precompile_s"] = time.perf_counter() - t0
        times["prepare_s"] = self.prepare_s  # all of trainer.prepare's work: building, tracing, compiling
        times.update(self.timings)           # its stages (Prepared.precompile)
        raise SystemExit(0)

    trainer.Prepared.compute_references = timed_references
    trainer.Prepared.precompile = timed_precompile
    from youla_train import cli

    if a.build_only:
        import jax

        jax.config.update("jax_log_compiles", True)
        log = logging.getLogger("jax")
        log.addHandler(compiles)
        log.setLevel(logging.WARNING)
        log.propagate = False  # counted, not printed

    try:
        cli.main(["compare", "--plant", "mjx", "--quick", "--out", str(out), "--cache-dir", str(cache),
                  "--no-recording", "--quiet"])
    except SystemExit as stop:
        if stop.code not in (0, None) or not {"precompile_s", "compiles_before_precompile"} & set(times):
            raise
    print(", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in times.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
