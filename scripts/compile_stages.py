"""Where an XLA:GPU compile's time went, from XLA's own timers in a log.

    TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1 youla bench ... > run.log 2>&1
    python scripts/compile_stages.py run.log [more.log ...] [--min-s 1] [--out stages.json]

XLA logs a timer line at VLOG 1 for each stage of each program it compiles: ``GpuCompiler::RunHloPasses``
(the HLO optimization passes, autotuning included: one thread), ``GpuCompiler::RunBackend`` (emitting LLVM IR
and turning it into GPU code) and, inside the backend, one ``CompileToPtx`` (LLVM to PTX) and one
``PtxToCubin`` (ptxas) line per LLVM module the backend split the program into; those run on several
threads at once, so their sums exceed the backend's wall time. ``scripts/gpu_bench.sh`` sets the two
variables for its ``compile_flags_`` parts with ``COMPILE_LOG=1``.

Prints, per log, every program whose passes and backend took at least ``--min-s`` seconds (the training
chunk, the evaluator; not the small programs of eager setup) and writes the same as JSON with ``--out`` (a new
file: an existing one is refused): ``{log: {program: {"hlo_passes_s", "backend_s", "llvm_to_ptx_s",
"ptx_to_cubin_s", "modules"}}}``.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

# "... GpuCompiler::RunHloPasses for jit_chunk time: 1.05 min (63274378 us) (cumulative: ...)"
TIMER = re.compile(r"\] (?:GpuCompiler::(RunHloPasses|RunBackend)|NVPTXCompiler::CompileTargetBinary - "
                   r"(CompileToPtx|PtxToCubin)) for (\S+) time: .*? \((\d+) us\)")
KEYS = {"RunHloPasses": "hlo_passes_s", "RunBackend": "backend_s", "CompileToPtx": "llvm_to_ptx_s",
        "PtxToCubin": "ptx_to_cubin_s"}


def stages(lines) -> dict:
    """``{program: {stage_s: seconds, "modules": n}}`` summed over the timer lines of each program name."""
    out: dict = {}
    for line in lines:
        m = TIMER.search(line)
        if not m:
            continue
        stage, name, us = m.group(1) or m.group(2), m.group(3), int(m.group(4))
        rec = out.setdefault(name, {"hlo_passes_s": 0.0, "backend_s": 0.0, "llvm_to_ptx_s": 0.0,
                                    "ptx_to_cubin_s": 0.0, "modules": 0})
        rec[KEYS[stage]] += us / 1e6
        rec["modules"] += stage == "PtxToCubin"
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--min-s", type=float, default=1.0, help="leave out programs of less (passes + backend)")
    ap.add_argument("--out", type=Path, help="JSON file for the table")
    a = ap.parse_args(argv)
    if a.out is not None and a.out.exists():
        ap.exit(2, f"compile_stages.py: {a.out} exists (nothing was overwritten)\n")
    result = {}
    for log in a.logs:
        with log.open(errors="replace") as f:
            found = stages(f)
        big = {k: {s: round(v, 3) if isinstance(v, float) else v for s, v in r.items()} for k, r in found.items()
               if r["hlo_passes_s"] + r["backend_s"] >= a.min_s}
        result[log.name] = big
        for name, r in big.items():
            print(f"{log.stem} {name}: HLO passes {r['hlo_passes_s']:.1f} s, backend {r['backend_s']:.1f} s "
                  f"({r['modules']} modules: LLVM to PTX {r['llvm_to_ptx_s']:.1f} s, ptxas "
                  f"{r['ptx_to_cubin_s']:.1f} s, summed over threads)")
    if a.out:
        a.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
