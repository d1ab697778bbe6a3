"""The `youla` command: typed subcommands (tyro) over thin applications.

    youla train    --policy NAME --plant {analytic,mjx} --preset {paper,reference} --seeds N --epochs E --out DIR
    youla compare  --plant ... --preset ... --seeds N --epochs E --out DIR [--policies a,b,c]
    youla certify  --policy NAME --random N [--scale S]
    youla mismatch --runs DIR --out DIR2 --param NAME=LO:HI:N [...]
    youla identify --out DIR [--true NAME=SCALE ...] [--model PATH] [--fix NAME=SCALE ...] [--noise STD]
    youla model    [--model PATH] [--x V,V,...] [--u V,...] [--json]
    youla bench    --plant ... --policy NAME --batch B[,B2] --seeds S --epochs E --out FILE.json

Bad input exits with code 2 and one line naming the field and the allowed values; nothing is written.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Annotated, Optional, Union

import tyro

QUICK = dict(seeds=2, epochs=30, eval_every=15, eval_batch=64)
CACHE_MAX_MB = 2048  # default size limit of the compilation cache and, separately, of its program store


def usable_cache(cache_dir: Optional[Path]) -> Optional[Path]:
    """The compilation cache folder: ``cache_dir``, else ``$YOULA_CACHE_DIR`` (set and not empty), else
    ``~/.cache/youla_mjx/jax``; created if missing. A folder that cannot be created or written (a read-only
    home, a file in the way) gives one warning naming it and ``None``: the run goes on without a cache."""
    cache = cache_dir or os.environ.get("YOULA_CACHE_DIR") or None
    try:
        cache = Path(cache) if cache else Path.home() / ".cache" / "youla_mjx" / "jax"
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=cache):
            pass
    except (OSError, RuntimeError) as err:  # RuntimeError: Path.home() without a home directory
        reason = getattr(err, "strerror", None) or err
        print(f"youla: warning: cannot use the compilation cache {cache} ({reason}); running without it "
              "(every program compiles anew; --cache-dir picks another folder, --no-cache silences this)",
              file=sys.stderr)
        return None
    return cache


def setup_jax(*, cache_dir: Optional[Path], no_cache: bool, matmul_precision: str, x64: bool = False,
              distributed: bool = False, cache_max_mb: int = CACHE_MAX_MB) -> dict:
    """Process-wide JAX settings of the CLI: persistent compilation cache, matmul precision, float64.

    ``cache_max_mb``: size limit of the compilation cache (JAX evicts the least recently used programs;
    it needs the ``filelock`` package, without which the cache is left unlimited with one warning) and,
    separately, of the traced-program store in it (``runio.program_store``); ``0``: no limit."""
    import jax

    from train import runio

    if matmul_precision not in ("highest", "high", "default"):
        raise ValueError(f"matmul_precision: unknown '{matmul_precision}' (allowed: highest, high, default)")
    if cache_max_mb < 0:
        raise ValueError(f"cache_max_mb: must be >= 0 MiB (0: no limit), got {cache_max_mb}")
    if distributed:  # before any other JAX work; the coordinator/process settings come from the environment
        from youla_mjx.sharding import initialize_distributed

        initialize_distributed()
    jax.config.update("jax_default_matmul_precision", matmul_precision)
    if x64:
        jax.config.update("jax_enable_x64", True)
    cache = None if no_cache else usable_cache(cache_dir)
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(cache))
        # every program, the small ones of eager setup included: a warm start then reads the ~185 op
        # programs that building a problem and its initial parameters compile instead of compiling them
        # again (docs/benchmarks.md, "Compile time and warm starts")
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    limited = cache is not None and cache_max_mb > 0
    xla_limited = False
    if limited:
        try:
            import filelock  # noqa: F401  (JAX's size-limited cache locks its folder with it)
        except ImportError:
            print("youla: the 'filelock' package is missing, so the compilation cache has no size limit "
                  "(pip install filelock); the traced-program store keeps its limit", file=sys.stderr)
        else:
            runio.add_cache_access_times(cache)
            jax.config.update("jax_compilation_cache_max_size", cache_max_mb * 2**20)
            xla_limited = True
    # the limit as it applies: the program store always keeps it, XLA's cache only with filelock
    return {"compilation_cache": str(cache) if cache else None, "matmul_precision": matmul_precision,
            "x64": x64, "cache_max_mb": cache_max_mb if limited else None,
            "xla_cache_limited": xla_limited}


@dataclasses.dataclass
class RunArgs:
    """Options shared by `train` and `compare`."""

    plant: str = "analytic"
    """analytic (RK4 neural ODE, the paper's setup) or mjx (MuJoCo MJX true plant, sampled data)."""
    preset: str = "paper"
    """paper (Section 4 weights, fresh initial states every epoch) or reference (the paper's public code)."""
    seeds: int = 5
    epochs: int = 300
    out: Path = Path("runs/latest")
    """Output folder; re-running with the same folder resumes the run there."""
    lr: float = 5e-3
    batch: int = 16
    eval_every: int = 50
    eval_batch: int = 256
    horizon_s: float = 5.0
    """Training horizon T [s] (the paper: 5 s = 200 samples); the goal is judged on 4 T."""
    model: Optional[Path] = None
    """Another MJCF (default models/cartpole.xml)."""
    w_state: Optional[float] = None
    """Cost weight gamma_1 (default: the preset's)."""
    w_obstacle: Optional[float] = None
    w_control: Optional[float] = None
    w_terminal: Optional[float] = None
    randomize: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Domain randomization of the MJX true plant: NAME=LO:HI scale ranges (pole_mass, pole_length, ...)."""
    seed: int = 0
    chunk: int = 10
    """Epochs per compiled call."""
    remat: bool = False
    """jax.checkpoint over rollout steps (less memory, more compute)."""
    unroll: int = 1
    """Rollout steps per compiled loop iteration (lax.scan unroll): same results, longer compile; meant for
    the GPU's per-step launch latency (slower on the CPU; docs/benchmarks.md)."""
    clip_norm: Optional[float] = None
    """Clip each seed's gradient to this global norm before Adam (off by default; helps --randomize)."""
    divergence_bound: float = 1e3
    """A rollout whose state leaves |x| <= this bound is frozen there and counted as diverged."""
    debug_nans: bool = False
    """Report the first time step and state at which a rollout or its gradient stopped being finite."""
    quick: bool = False
    """Short run: 2 seeds x 30 epochs, eval every 15 on 64 states (overrides those four flags)."""
    cache_dir: Optional[Path] = None
    no_cache: bool = False
    cache_max_mb: int = CACHE_MAX_MB
    """Size limit (MiB) of the compilation cache and, separately, of its traced programs (least recently used
    go first); 0: no limit."""
    matmul_precision: str = "highest"
    distributed: bool = False
    """Multi-host: jax.distributed.initialize() first (docs/benchmarks.md, 'Several hosts')."""
    rerun_connect: Optional[str] = None
    """Also stream the recording to a viewer at this loopback address (e.g. rerun+http://127.0.0.1:9876/proxy)."""
    rerun_spawn: bool = False
    no_recording: bool = False
    quiet: bool = False


@dataclasses.dataclass
class TrainArgs(RunArgs):
    policy: str = "youla_mad"


@dataclasses.dataclass
class CompareArgs(RunArgs):
    policies: Optional[str] = None
    """Comma-separated policy classes, trained together in one compiled program (default: every class of
    youla_mjx.policies.DEFAULT_COMPARE, i.e. each that declares in_default_compare)."""


def parse_randomize(items) -> tuple:
    out = []
    for item in items:
        name, sep, rng = item.partition("=")
        lo, sep2, hi = rng.partition(":")
        try:
            lo_f, hi_f = float(lo), float(hi)
        except ValueError:
            lo_f = hi_f = None
        if not sep or not sep2 or lo_f is None:
            raise ValueError(f"randomize: expected NAME=LO:HI, got '{item}'")
        name = name.strip()
        if name in (n for n, _, _ in out):
            raise ValueError(f"randomize: '{name}' is given twice")
        try:
            from youla_mjx.plant import check_scales

            check_scales({name: [lo_f, hi_f]})
        except ValueError as err:
            raise ValueError(f"randomize: {err}") from None
        out.append((name, lo_f, hi_f))
    return tuple(out)


def _base_config(a: RunArgs, policy: str):
    from youla_mjx.cost import PRESETS
    from youla_mjx.trainer import TrainConfig

    q = QUICK if a.quick else {}
    weights = None
    overrides = (a.w_state, a.w_obstacle, a.w_control, a.w_terminal)
    if any(w is not None for w in overrides):
        if a.preset not in PRESETS:
            raise ValueError(f"preset: unknown '{a.preset}' (allowed: {', '.join(PRESETS)})")
        weights = tuple(d if w is None else float(w) for w, d in zip(overrides, PRESETS[a.preset]))
    return TrainConfig(
        policy=policy, plant=a.plant, preset=a.preset, seeds=q.get("seeds", a.seeds), epochs=q.get("epochs", a.epochs),
        lr=a.lr, batch=a.batch, eval_every=q.get("eval_every", a.eval_every),
        eval_batch=q.get("eval_batch", a.eval_batch), horizon_s=a.horizon_s, weights=weights, seed=a.seed,
        chunk=a.chunk, remat=a.remat, unroll=a.unroll, randomize=parse_randomize(a.randomize), debug_nans=a.debug_nans,
        clip_norm=a.clip_norm, divergence_bound=a.divergence_bound).validate()


def run_training(a: RunArgs, policies: list[str], kind: str) -> None:
    from train import app

    base = _base_config(a, policies[0])
    configs = app.class_configs(base, policies)
    jax_info = setup_jax(cache_dir=a.cache_dir, no_cache=a.no_cache, cache_max_mb=a.cache_max_mb,
                         matmul_precision=a.matmul_precision,
                         distributed=a.distributed)
    cartpole = app.load_model(a.model)
    run_config = app.run_config_dict(base, policies, cartpole, {
        "matmul_precision": jax_info["matmul_precision"], "kind": kind})
    from train import runio

    summary = app.run_classes(configs, cartpole, a.out, run_config=run_config, quiet=a.quiet, recording_opts={
        "disabled": a.no_recording, "connect": a.rerun_connect, "spawn": a.rerun_spawn, "kind": kind},
        store=runio.program_store(jax_info["compilation_cache"], jax_info["cache_max_mb"]))
    print(app.table(summary))
    from youla_mjx.sharding import is_lead

    if is_lead():
        rec = "" if a.no_recording else ", recording.rrd, recording_rollouts.rrd"
        print(f"youla: results in {a.out}/ (summary.json, table.md, checkpoints/, figures/{rec})")
    else:
        print(f"youla: results written by process 0 in its {a.out}/")


def cmd_train(a: TrainArgs) -> None:
    from train import app

    policies = app.parse_policies(a.policy, field="policy")
    if len(policies) != 1:
        raise ValueError(f"policy: `youla train` trains one class, got '{a.policy}' (use `youla compare "
                         "--policies a,b` for several)")
    run_training(a, policies, "train")


def cmd_compare(a: CompareArgs) -> None:
    from train import app

    run_training(a, app.parse_policies(a.policies), "compare")


def _commands():
    from train import certify_app

    cmds = {
        "train": (TrainArgs, cmd_train),
        "compare": (CompareArgs, cmd_compare),
        "certify": (certify_app.CertifyArgs, certify_app.run),
    }
    # Subcommands of other applications register here (module, args class, run function).
    for name, module in (("mismatch", "train.mismatch_app"), ("identify", "train.identify_app"),
                         ("model", "train.model_app"), ("bench", "train.bench_app")):
        try:
            mod = __import__(module, fromlist=["Args", "run"])
        except ModuleNotFoundError as err:
            if err.name != module:
                raise
            continue
        cmds[name] = (mod.Args, mod.run)
    return cmds


def _one_line(text: str) -> str:
    """tyro's boxed parse error as one line: 'title: message (perhaps you meant --x); see youla --help'."""
    title, sections = None, [[]]
    for raw in text.splitlines():
        line = raw.strip()
        if line[:1] in ("╭", "╰"):  # rich box border; the top one carries the title
            title = title or line.strip("╭╮╰╯─ ") or None
            continue
        line = line.strip("│|").strip()
        if line and set(line) <= set("-─━═"):
            sections.append([])
        elif line:
            sections[-1].append(line)
    sections = [sec for sec in sections if sec]
    if title is None and sections and len(sections[0]) == 1:  # plain-text form: the title, then a rule
        title = sections.pop(0)[0]
    body, tail = [], ""
    for sec in sections:
        head = sec[0].lower()
        if head.startswith("perhaps you meant"):
            names = dict.fromkeys(w.split()[0] for w in sec[1:] if w.startswith("-"))
            body[-1:] = [" ".join(body[-1:] + [f"(perhaps you meant {', '.join(names)})"])]
        elif head.startswith("for full helptext"):
            tail = "; " + sec[0][0].lower() + sec[0][1:]
        elif not head.startswith("argument helptext"):
            body.append(" ".join(sec))
    msg = "; ".join(b.rstrip(".") for b in body) or "invalid arguments"
    if title and not msg.lower().startswith((title.lower(), "error parsing")):
        msg = f"{title}: {msg}"
    return " ".join((msg + tail).split())


def _parse(union, argv):
    """tyro.cli, with a parse error reported as one line on stderr; returns (args, None) or (None, code)."""
    import contextlib
    import io

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(union, args=argv, prog="youla"), None
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        if code == 0:  # --help (printed to stdout) or similar
            sys.stderr.write(err.getvalue())
        else:
            print(f"youla: error: {_one_line(err.getvalue())}", file=sys.stderr)
        return None, code


def main(argv=None) -> int:
    """The `youla` command; its exit status. Results go to stdout, diagnostics to stderr. A reader that closes
    stdout early (``youla ... | head -1``) ends the command quietly with status 141 (128 + SIGPIPE, as a
    shell reports a command killed by a closed pipe): the run's files are written before its results are
    printed, so nothing is lost."""
    try:
        code = _main(argv)
        sys.stdout.flush()  # a closed pipe shows up here when the output was buffered
        return code
    except BrokenPipeError:
        # Python flushes stdout again at exit: point it at /dev/null so that this also stays quiet
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


def _show_warning(message, category, filename, lineno, file=None, line=None, _default=warnings.showwarning):
    """The library's model warnings as one ``youla: warning:`` line on stderr; others as Python shows them."""
    from youla_mjx.model import ModelWarning

    if issubclass(category, ModelWarning):
        print(f"youla: warning: {message}", file=sys.stderr)
    else:
        _default(message, category, filename, lineno, file, line)


def _main(argv) -> int:
    with warnings.catch_warnings():  # the previous handler is back once the command returns
        warnings.showwarning = _show_warning
        return _run_command(argv)


def _run_command(argv) -> int:
    from train.runio import RunFolderError  # noqa: F401  (a ValueError)

    cmds = _commands()
    union = Union[tuple(Annotated[cls, tyro.conf.subcommand(name)] for name, (cls, _) in cmds.items())]
    args, code = _parse(union, argv)
    if args is None:
        return code
    run = next(fn for cls, fn in cmds.values() if type(args) is cls)
    try:
        run(args)
    except ValueError as err:  # bad configuration, model, folder or checkpoint: one line, exit 2
        msg = " ".join(str(err).split())
        print(f"youla: error: {msg}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise
    except OSError as err:  # unwritable output, disk full
        # a write that fails names no file (ENOSPC from write()); the writers set it, else name the output
        where = err.filename or f"writing into {getattr(args, 'out', None) or 'the output'}"
        print(f"youla: error: {err.strerror or err}: {where} (earlier checkpoints are intact)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a second Ctrl-C: no checkpoint now, but every one written so far is whole
        print("\nyoula: aborted; the checkpoints written so far are intact (files are replaced atomically). "
              "Re-run the same command (same --out) to resume from the last one.", file=sys.stderr)
        return 130
    except SystemExit as exc:  # an interrupted run (130/143) reports through its exit code
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
