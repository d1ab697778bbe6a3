"""What a run's sizes imply, checked before anything is allocated or written: step counts and memory.

Every command that builds rollouts goes through these checks (``trainer.Problem`` for the step counts,
:func:`check_training`, :func:`check_draws` and :func:`check_sweep` before a run starts), so an overflowing
horizon, a run that cannot fit the device or an epoch count beyond the int32 counter are refused with one
line naming the field (``ValueError``, "memory: ..." for the estimate), never met as an allocation failure
half-way through.

The memory estimate is a stated figure per rollout-step, not a compile: the bytes XLA's memory analysis
reports for the training program, per closed-loop step of one rollout (forward values kept for the
backward pass, every class at its default size, float32; float64 doubles it), measured by
``scripts/memory_figures.py`` and written in ``docs/benchmarks.md``. ``--remat`` keeps only each step's
carry. The estimate is meant to catch runs that cannot fit at all, not to budget the last gigabyte: XLA's
own buffers and the runtime come on top.
"""

from __future__ import annotations

import math
import os
from typing import Iterable, NamedTuple

MAX_STEPS = 1_000_000  # closed-loop steps of one rollout (training or evaluation horizon / dt)
MAX_EPOCHS = 2**31 - 1  # the checkpoint's epoch counter is int32

# Bytes per rollout-step of the training program (forward + backward), float32: the largest over the classes
# (youla_mad on both plants; scripts/memory_figures.py, docs/benchmarks.md), rounded up.
TRAIN_BYTES_PER_ROLLOUT_STEP = {"analytic": 9_000, "mjx": 17_000}
REMAT_BYTES_PER_ROLLOUT_STEP = {"analytic": 700, "mjx": 1_000}
# The held-out evaluation is forward only: each step's carry and cost terms (about 60 B measured).
EVAL_BYTES_PER_ROLLOUT_STEP = 100
# Per parameter of one seed: the parameters, their gradient and Adam's two moments.
BYTES_PER_PARAM = 4 * 4
# Per epoch of one seed: the loss, gradient-norm and skipped histories of the checkpoint.
BYTES_PER_EPOCH = 4 + 4 + 1
# Bytes per rollout-step of the `youla mismatch` program (held-out rollouts and the certificate's Jacobians
# under the vmaps over grid points and seeds), float32: XLA's memory analysis of ``mismatch.Sweep``'s program
# on the CPU at two held-out batch sizes (``scripts/memory_figures.py --mismatch``, docs/benchmarks.md),
# rounded up.
SWEEP_BYTES_PER_ROLLOUT_STEP = 100
# Per row of a sweep's results (grid point x class x seed) on the host: the row (0.8 kB) and the peak of
# writing it into mismatch.json (3.0 kB), tracemalloc of ``mismatch.to_rows`` and ``json.dumps`` of 4,000
# rows, rounded up.
SWEEP_BYTES_PER_ROW = 4_000
# Per certified draw and parameter: the draw, its Jacobian's forward pass and the host copies (float64):
# 39-55 B measured from the peak memory of `youla certify` at 300 and 1,200 draws (youla_mad, lstm,
# residual_lstm), rounded up.
CERTIFY_BYTES_PER_PARAM = 64


class Part(NamedTuple):
    """One term of an estimate: what it is, its bytes, and the fields that scale it."""

    what: str
    bytes: float
    fields: tuple[str, ...]


def n_steps(horizon_s: float, dt: float, field: str = "horizon_s", factor: int = 1) -> int:
    """``round(horizon_s / dt)``, the closed-loop steps of one rollout, checked: at least 1, and
    ``factor`` times it (the evaluation horizon) at most :data:`MAX_STEPS`; never an overflow."""
    steps = horizon_s / dt if dt > 0 else math.inf
    if not math.isfinite(steps) or steps * factor > MAX_STEPS:
        span = f"{factor} x {horizon_s:g} s" if factor > 1 else f"{horizon_s:g} s"
        raise ValueError(f"{field}: {span} is more than {MAX_STEPS:,} steps of dt = {dt:g} s; give a shorter "
                         "horizon")
    out = int(round(steps))
    if out < 1:
        raise ValueError(f"{field}: {horizon_s:g} s is shorter than one step dt = {dt:g} s")
    return out


def memory_limit() -> tuple[int | None, str]:
    """``(bytes, what)``: the memory the run's device offers. An accelerator's own limit (``bytes_limit`` of
    its memory stats); on the CPU the smaller of the physical memory and a cgroup limit. ``None`` when
    unknown."""
    import jax

    dev = jax.local_devices()[0]
    if dev.platform != "cpu":
        try:
            stats = dev.memory_stats() or {}
        except Exception:  # a backend without memory stats
            stats = {}
        if stats.get("bytes_limit"):
            return int(stats["bytes_limit"]), f"{dev.device_kind} memory"
        return None, f"{dev.device_kind} memory"
    limits = []
    try:
        limits.append(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError):
        pass
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = open(path).read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 2**60:
            limits.append(int(text))
    return (min(limits), "host memory") if limits else (None, "host memory")


def _size(b: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if b >= scale:
            return f"{b / scale:.1f} {unit}"
    return f"{b / 1e3:.1f} kB"


def check_fits(parts: Iterable[Part], limit: int | None = None, what: str | None = None,
               remat_helps: bool = False) -> float:
    """The estimate's total bytes; ``ValueError`` when it exceeds ``limit`` (default :func:`memory_limit`),
    saying the estimate, the limit and the fields of its largest part to lower (and ``--remat`` where it
    applies)."""
    parts = list(parts)
    total = float(sum(p.bytes for p in parts))
    if limit is None:
        limit, what = memory_limit()
    if limit is None or total <= limit:
        return total
    big = max(parts, key=lambda p: p.bytes)
    lower = " or ".join(f"--{f.replace('_', '-')}" for f in big.fields)
    remat = " (or train with --remat)" if remat_helps and big.what.startswith("training rollouts") else ""
    raise ValueError(f"memory: the run needs about {_size(total)}, more than the {_size(limit)} of "
                     f"{what or 'the device'}; most of it is {big.what} ({_size(big.bytes)}): lower {lower}{remat}")


def training_parts(configs, dt: float, n_params: dict[str, int], x64: bool = False) -> list[Part]:
    """The estimate of a training run of ``configs`` (``trainer.TrainConfig``, one per class, sharing their
    sizes) on a model of timestep ``dt``; ``n_params``: parameters of one seed of each class."""
    cfg = configs[0]
    k = len(configs)
    width = 2 if x64 else 1
    steps = n_steps(cfg.horizon_s, dt, factor=cfg.goal_factor)
    eval_steps = steps * cfg.goal_factor
    per_step = (REMAT_BYTES_PER_ROLLOUT_STEP if cfg.remat else TRAIN_BYTES_PER_ROLLOUT_STEP)[cfg.plant]
    params = sum(n_params.get(c.policy, 0) for c in configs)
    return [
        Part(f"training rollouts ({k} class(es) x seeds x batch x {steps} steps)",
             width * per_step * k * cfg.seeds * cfg.batch * steps, ("batch", "seeds", "horizon_s")),
        Part(f"held-out rollouts ({k} class(es) x seeds x eval batch x {eval_steps} steps)",
             width * EVAL_BYTES_PER_ROLLOUT_STEP * k * cfg.seeds * cfg.eval_batch * eval_steps,
             ("eval_batch", "seeds", "horizon_s")),
        Part("parameters and optimizer state", width * BYTES_PER_PARAM * params * cfg.seeds, ("seeds",)),
        Part("loss histories (classes x seeds x epochs)", BYTES_PER_EPOCH * k * cfg.seeds * cfg.epochs,
             ("epochs", "seeds")),
    ]


def check_training(configs, dt: float, n_params: dict[str, int], x64: bool = False,
                   limit: int | None = None, what: str | None = None) -> float:
    """:func:`training_parts` against the device (:func:`check_fits`). Returns the estimate in bytes."""
    cfg = configs[0]
    return check_fits(training_parts(configs, dt, n_params, x64), limit, what, remat_helps=not cfg.remat)


def check_draws(n: int, n_params: int, limit: int | None = None, what: str | None = None) -> float:
    """The certificate of ``n`` random draws of a class of ``n_params`` parameters (``youla certify``)."""
    return check_fits([Part(f"{n:,} draws x {n_params:,} parameters (the Jacobians' forward pass)",
                            float(CERTIFY_BYTES_PER_PARAM) * n * max(n_params, 1), ("random",))], limit, what)


def sweep_parts(n_points: int, n_classes: int, seeds: int, eval_batch: int, eval_steps: int,
                points_per_call: int) -> list[Part]:
    """The estimate of a model-mismatch sweep (``youla_mjx.mismatch``) of ``n_points`` true plants, of which
    the compiled program takes ``points_per_call`` at a time."""
    rollouts = points_per_call * n_classes * seeds * eval_batch
    return [
        Part(f"one call of the sweep program ({points_per_call:,} grid point(s) x {n_classes} class(es) x "
             f"{seeds} seed(s) x {eval_batch:,} held-out states x {eval_steps:,} steps)",
             float(SWEEP_BYTES_PER_ROLLOUT_STEP) * rollouts * eval_steps,
             ("chunk", "eval_batch") if points_per_call > 1 else ("eval_batch",)),
        Part(f"the results ({n_points:,} grid points x {n_classes} class(es) x {seeds} seed(s))",
             float(SWEEP_BYTES_PER_ROW) * n_points * n_classes * seeds, ("param",)),
    ]


def check_sweep(n_points: int, n_classes: int, seeds: int, eval_batch: int, eval_steps: int,
                points_per_call: int, limit: int | None = None, what: str | None = None) -> float:
    """:func:`sweep_parts` against the device (:func:`check_fits`). Returns the estimate in bytes."""
    return check_fits(sweep_parts(n_points, n_classes, seeds, eval_batch, eval_steps, points_per_call), limit, what)
