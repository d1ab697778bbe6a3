"""One generic trainer for every policy class and both plants (Sections 3-4 of the paper).

``train(config, cartpole, ...)`` trains all seeds of one policy class in one compiled program (vmap over
seeds): gradients of the rollout cost come from differentiating through the closed-loop rollout (analytic
RK4 neural ODE or MJX sampled data), Adam updates come from optax, and non-finite updates are skipped by
``optax.apply_if_finite`` (and counted). Compiled work -- several epochs scanned inside one jitted call --
is kept apart from the Python work of the thin outer loop (evaluation, checkpoints, progress), which reaches
loggers through ``progress_fn``, as in Brax.

Nothing here touches files, the CLI or Rerun: checkpoints go through the ``checkpoint_fn`` callback, and
resuming takes the state it wrote back (``resume``).

Randomness: seed s of a run draws its initialization from ``fold_in(PRNGKey(config.seed), s)`` and epoch e's
initial states from ``fold_in(fold_in(that, 1), e)``, so a run resumed from any checkpoint replays exactly
the epochs an uninterrupted run would (bit-identical on CPU). Held-out evaluation uses one fixed set of
``eval_batch`` initial states from a separate key, the same for every class and seed.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Callable, NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from youla_mjx import aot, certificate, cost, plant as plant_lib, sharding
from youla_mjx.cost import CostWeights
from youla_mjx.model import CartPole
from youla_mjx.policies import LEARNABLE, POLICIES, Context, make_context, make_policy, count_params
from youla_mjx.rollout import DIVERGENCE_BOUND, diverged, rollout

EVAL_KEY_OFFSET = 1_000_003
LOSS_THRESHOLD = 3.0  # the paper's sample-efficiency measure: first epoch with loss below 3.0


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (the resolved config is written beside checkpoints)."""

    policy: str = "youla_mad"
    plant: str = "analytic"           # analytic | mjx
    preset: str = "paper"             # paper | reference
    seeds: int = 5
    epochs: int = 300
    lr: float = 5e-3
    batch: int = 16
    eval_every: int = 50
    eval_batch: int = 256
    horizon_s: float = 5.0
    goal_factor: int = 4              # goal judged on a rollout goal_factor x the training horizon
    x0_mean: tuple[float, ...] = (-2.0, 0.0, 0.0, 0.0)
    x0_std: float = 0.05
    weights: tuple[float, float, float, float] | None = None  # (state, obstacle, control, terminal) override
    seed: int = 0
    chunk: int = 10                   # epochs per compiled call (progress/checkpoint granularity)
    remat: bool = False
    randomize: tuple[tuple[str, float, float], ...] = ()  # domain randomization: (name, lo, hi) scale ranges
    randomize_pool: int = 256
    policy_kwargs: tuple[tuple[str, int | float], ...] = ()
    debug_nans: bool = False
    clip_norm: float | None = None    # clip each seed's gradient to this global norm before Adam (None: off)
    divergence_bound: float = DIVERGENCE_BOUND  # rollouts freeze once |x| leaves this bound (rollout.rollout)
    unroll: int = 1                   # rollout steps per compiled loop iteration (lax.scan unroll; same results)

    def cost_weights(self) -> CostWeights:
        return CostWeights(*self.weights) if self.weights is not None else cost.PRESETS[self.preset]

    def validate(self) -> "TrainConfig":
        """Raise ``ValueError`` naming the field and the allowed values for bad input."""
        if self.policy not in POLICIES:
            raise ValueError(f"policy: unknown '{self.policy}' (allowed: {', '.join(POLICIES)})")
        if self.plant not in ("analytic", "mjx"):
            raise ValueError(f"plant: unknown '{self.plant}' (allowed: analytic, mjx)")
        if self.preset not in cost.PRESETS:
            raise ValueError(f"preset: unknown '{self.preset}' (allowed: {', '.join(cost.PRESETS)})")
        for name in ("seeds", "epochs", "batch", "eval_every", "eval_batch", "goal_factor", "chunk",
                     "randomize_pool", "unroll"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        for name in ("lr", "horizon_s", "x0_std", "divergence_bound"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        if len(self.x0_mean) != 4 or not all(math.isfinite(v) for v in self.x0_mean):
            raise ValueError(f"x0_mean: must be 4 finite numbers, got {self.x0_mean!r}")
        if self.weights is not None and (len(self.weights) != 4 or not all(
                math.isfinite(v) and v >= 0 for v in self.weights)):
            raise ValueError(f"weights: must be 4 finite numbers >= 0, got {self.weights!r}")
        for item in self.randomize:
            if len(item) != 3:
                raise ValueError(f"randomize: entries are (name, lo, hi), got {item!r}")
            name, lo, hi = item
            plant_lib.check_scales({name: [lo, hi]})
            if lo > hi:
                raise ValueError(f"randomize: {name}={lo}:{hi} has lo > hi")
        if self.clip_norm is not None and not (isinstance(self.clip_norm, (int, float))
                                                and math.isfinite(self.clip_norm) and self.clip_norm > 0):
            raise ValueError(f"clip_norm: must be a finite number > 0 or None, got {self.clip_norm!r}")
        if self.randomize and self.plant != "mjx":
            raise ValueError("randomize: domain randomization trains against MJX true plants (use --plant mjx)")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}")
        return self

    def to_dict(self) -> dict:
        """The config as written beside checkpoints. Fields added after the first runs (``LATE_FIELDS``)
        appear only when they differ from their default, so the runs made before them still resume and load."""
        d = dataclasses.asdict(self)
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for k in LATE_FIELDS:
            if d[k] == defaults[k]:
                del d[k]
        d["cost_weights"] = self.cost_weights()._asdict()
        return d


LATE_FIELDS = ("clip_norm", "divergence_bound", "unroll")


class TrainState(NamedTuple):
    """All that a checkpoint holds; leaves have a leading seed axis S where it applies."""

    params: object          # policy arrays, stacked over seeds
    opt_state: object
    epoch: jnp.ndarray      # scalar int32: epochs completed
    loss: jnp.ndarray       # (E, S) training loss per epoch (NaN where not yet run)
    grad_norm: jnp.ndarray  # (E, S)
    skipped: jnp.ndarray    # (E, S) bool: update skipped (non-finite)


@dataclasses.dataclass
class SeedResult:
    seed: int
    final_loss: float
    loss_curve: list
    grad_norm_curve: list
    eval_cost: float
    collision_rate: float
    goal_rate: float
    failed: bool
    failure: str | None
    certified: bool
    stability_margin: float
    equilibrium_residual: float
    skipped_updates: int
    epochs_to_3: int | None
    lqr_loss: float


@dataclasses.dataclass
class TrainResult:
    policy: str
    n_params: int
    seeds: list[SeedResult]
    eval_history: dict           # {"epochs": [...], metric: [[per seed] per eval]}
    rollouts: dict               # held-out rollouts for viz: t, x, u, xhat (S, n_show, ...)
    wall_s: float
    state: TrainState | None
    diagnostics: list            # non-finite diagnostics (debug_nans)
    prepare_s: float = 0.0       # wall time of trainer.prepare (ahead of train when passed in, else in wall_s)
    programs: dict = dataclasses.field(default_factory=dict)  # how each program was made (Prepared.programs)

    def summary(self) -> dict:
        finals = np.array([s.final_loss for s in self.seeds], dtype=float)
        fin = finals[np.isfinite(finals)]
        stat = {"mean": float(fin.mean()) if fin.size else float("nan"),
                "min": float(fin.min()) if fin.size else float("nan"),
                "max": float(fin.max()) if fin.size else float("nan")}
        return {"n_params": self.n_params, "final_loss": stat, "wall_s": self.wall_s, "prepare_s": self.prepare_s,
                "programs": self.programs,
                "seeds": [dataclasses.asdict(s) for s in self.seeds], "eval_history": self.eval_history,
                "diagnostics": self.diagnostics}


# --------------------------------------------------------------------------------------------- the problem


class Problem:
    """Everything a run compiles against: plant, context, task, initial-state sampler, loss and evaluation.

    Built once per (config, cartpole); :func:`train` and the evaluation/benchmark code share it.
    """

    def __init__(self, config: TrainConfig, cartpole: CartPole, *, dtype=None):
        self.config = config.validate()
        self.cartpole = cartpole
        self.dtype = dtype or jnp.zeros(()).dtype
        self.plant, nominal = plant_lib.make_plant(config.plant, cartpole)
        if config.plant == "analytic":
            nominal = plant_lib.PhysParams(*(jnp.asarray(v, self.dtype) for v in nominal))
        self.nominal_params = nominal
        self.ctx: Context = make_context(cartpole, self.dtype)
        self.task = cartpole.task
        self.weights = config.cost_weights()
        self.n_steps = int(round(config.horizon_s / cartpole.dt))
        if self.n_steps < 1:
            raise ValueError(f"horizon_s: {config.horizon_s} s is shorter than one step dt = {cartpole.dt} s")
        self.n_eval_steps = self.n_steps * config.goal_factor
        self.x0_mean = jnp.asarray(config.x0_mean, self.dtype)
        # Domain randomization: a pool of true-plant variants drawn once, sampled per rollout every epoch.
        self.pool, self.pool_axes = None, None
        if config.randomize:
            rng = np.random.default_rng(config.seed + 7)
            scales = {n: rng.uniform(lo, hi, config.randomize_pool) for n, lo, hi in config.randomize}
            self.pool, self.pool_axes = plant_lib.mjx_variants(cartpole, scales)
        eval_key = jax.random.PRNGKey(config.seed + EVAL_KEY_OFFSET)
        self.eval_x0 = self.sample_x0(eval_key, config.eval_batch)

    # initial states ---------------------------------------------------------------------------------
    def sample_x0(self, key, n):
        """x0 ~ N(x0_mean, x0_std^2 I), shape (n, 4)."""
        return self.x0_mean + self.config.x0_std * jax.random.normal(key, (n, 4), self.dtype)

    def seed_key(self, seed):
        return jax.random.fold_in(jax.random.PRNGKey(self.config.seed), seed)

    def epoch_x0(self, seed_key, epoch):
        """The training batch of one seed at one epoch (``reference``: the same fixed batch every epoch)."""
        data_key = jax.random.fold_in(seed_key, 1)
        if self.config.preset == "reference":
            return self.sample_x0(data_key, self.config.batch)
        return self.sample_x0(jax.random.fold_in(data_key, epoch), self.config.batch)

    def epoch_plant_params(self, seed_key, epoch):
        """(params, in_axes) of the true plant for each rollout of the batch."""
        if self.pool is None:
            return self.nominal_params, None
        k = jax.random.fold_in(jax.random.fold_in(seed_key, 2), epoch)
        idx = jax.random.randint(k, (self.config.batch,), 0, self.config.randomize_pool)
        return plant_lib.index_variants(self.pool, self.pool_axes, idx), self.pool_axes

    # cost --------------------------------------------------------------------------------------------
    def rollout_cost(self, policy, x0, pparams, n_steps=None):
        tr = rollout(policy, self.ctx, self.plant, pparams, x0, n_steps or self.n_steps, remat=self.config.remat,
                     bound=self.config.divergence_bound, unroll=self.config.unroll)
        return cost.trajectory_cost(tr.x, tr.u, self.plant.dt, self.task, self.plant.tip_length(pparams),
                                    self.weights)

    def batch_loss(self, policy, x0s, pparams, p_axes=None):
        """Mean over the batch of sum_k l(x_k, u_k) dt + gamma_T ||x_N||^2 (``reference``: gamma_T = 0)."""
        costs = jax.vmap(self.rollout_cost, in_axes=(None, 0, p_axes))(policy, x0s, pparams)
        return jnp.mean(costs)

    def evaluate(self, policy, x0s=None, pparams=None, p_axes=None, n_show=4):
        """Held-out metrics on ``x0s`` (default: the fixed eval set) over goal_factor x the horizon.

        Returns ``(metrics, show)``: metrics ``cost`` (mean training-horizon cost), ``collision_rate``,
        ``goal_rate``, ``diverged_rate``; ``show``: the first ``n_show`` trajectories (x, u, xhat).
        """
        x0s = self.eval_x0 if x0s is None else x0s
        pparams = self.nominal_params if pparams is None else pparams
        N = self.n_steps

        def one(x0, pp):
            tr = rollout(policy, self.ctx, self.plant, pp, x0, self.n_eval_steps, bound=self.config.divergence_bound,
                         unroll=self.config.unroll)
            L = self.plant.tip_length(pp)
            c = cost.trajectory_cost(tr.x[:N + 1], tr.u[:N], self.plant.dt, self.task, L, self.weights)
            return (c, cost.collided(tr.x, self.task, L), cost.reached_goal(tr.x, self.plant.dt),
                    diverged(tr, self.config.divergence_bound), tr)

        c, col, goal, div, tr = jax.vmap(one, in_axes=(0, p_axes))(x0s, pparams)
        metrics = {"cost": jnp.mean(c), "collision_rate": jnp.mean(col), "goal_rate": jnp.mean(goal),
                   "diverged_rate": jnp.mean(div)}
        show = {"x": tr.x[:n_show], "u": tr.u[:n_show], "xhat": tr.xhat[:n_show]}
        return metrics, show


# optax >= 0.2.5 names it optax.tree.norm (optax.global_norm warns there); older releases only have the latter
_tree_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm


def make_optimizer(lr: float, clip_norm: float | None = None):
    """Adam with non-finite updates skipped (and counted) by ``optax.apply_if_finite``; with ``clip_norm``,
    the gradient is first clipped to that global norm (``optax.clip_by_global_norm``), which keeps the
    exploding gradients of nearly diverged rollouts (randomized plants) from throwing the parameters off."""
    inner = optax.adam(lr) if clip_norm is None else optax.chain(optax.clip_by_global_norm(clip_norm),
                                                                 optax.adam(lr))
    return optax.apply_if_finite(inner, max_consecutive_errors=2 ** 30)


def init_policies(problem: Problem, n_seeds: int | None = None):
    """Per-seed policies stacked along a leading axis: ``(params, static)`` from ``eqx.partition``."""
    cfg = problem.config
    S = n_seeds or cfg.seeds
    kwargs = dict(cfg.policy_kwargs)

    def make(s):
        return make_policy(cfg.policy, key=jax.random.fold_in(problem.seed_key(s), 0), **kwargs)

    stacked = eqx.filter_vmap(make)(jnp.arange(S))
    params, static = eqx.partition(stacked, eqx.is_inexact_array)
    params = jax.tree.map(lambda a: a.astype(problem.dtype), params)
    return params, static


def init_state(problem: Problem, params) -> TrainState:
    cfg = problem.config
    opt = make_optimizer(cfg.lr, cfg.clip_norm)
    opt_state = jax.vmap(opt.init)(params)
    E, S = cfg.epochs, cfg.seeds
    nan = jnp.full((E, S), jnp.nan, problem.dtype)
    return TrainState(params, opt_state, jnp.zeros((), jnp.int32), nan, nan, jnp.zeros((E, S), bool))


def make_train_chunk(problem: Problem, static, plan: "sharding.Plan | None" = None):
    """A jitted ``(state, n) -> state`` that runs ``n <= config.chunk`` epochs for all seeds.

    ``n`` is a traced argument, so every chunk -- a short last one, or one after a resume -- reuses one
    compiled program (no recompiles), and each epoch computes exactly what it would in any other chunking.
    ``plan`` (``youla_mjx.sharding``) spreads seeds or the batch over devices; pass a state placed by
    ``plan.place``.
    """
    cfg = problem.config
    opt = make_optimizer(cfg.lr, cfg.clip_norm)

    def seed_epoch(params, opt_state, s, epoch):
        key = problem.seed_key(s)
        x0s = problem.epoch_x0(key, epoch)
        if plan is not None:
            x0s = plan.constrain_batch(x0s)
        pp, axes = problem.epoch_plant_params(key, epoch)

        def loss_fn(p):
            return problem.batch_loss(eqx.combine(p, static), x0s, pp, axes)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, new_opt = opt.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        gnorm = _tree_norm(grads)
        skipped = ~(jnp.isfinite(gnorm) & jnp.isfinite(loss))
        return new_params, new_opt, loss, gnorm, skipped

    seeds = jnp.arange(cfg.seeds)

    @jax.jit
    def chunk(state: TrainState, n):
        def body(i, st: TrainState):
            e = st.epoch
            p, o, loss, g, sk = jax.vmap(seed_epoch, in_axes=(0, 0, 0, None))(st.params, st.opt_state, seeds, e)
            return TrainState(p, o, e + 1, st.loss.at[e].set(loss), st.grad_norm.at[e].set(g),
                              st.skipped.at[e].set(sk))

        if plan is None:
            return jax.lax.fori_loop(0, n, body, state)
        out = jax.lax.fori_loop(0, n, lambda i, st: plan.constrain_state(body(i, st)), plan.constrain_state(state))
        return plan.output_state(out)

    return chunk


def make_evaluator(problem: Problem, static, n_show=4):
    """A jitted ``params (stacked) -> (metrics per seed, show per seed, margin, residual)``."""
    cfg = problem.config
    probe = make_policy(cfg.policy, key=jax.random.PRNGKey(0), **dict(cfg.policy_kwargs))
    form = certificate.resolve_form(probe, problem.plant)
    margin = certificate.margin_fn(static, problem.ctx, problem.plant, form=form)

    @jax.jit
    def evaluate(params):
        def one(p):
            m, show = problem.evaluate(eqx.combine(p, static), n_show=n_show)
            mg, res = margin(p, problem.nominal_params)
            return m, show, mg, res

        return jax.vmap(one)(params)

    return evaluate, form


def lqr_losses(problem: Problem, epoch: int):
    """Loss of u = K x on each seed's training batch of ``epoch`` (the bar a trained seed must beat)."""
    lqr = make_policy("lqr", key=None)

    @jax.jit
    def f():
        def one(s):
            key = problem.seed_key(s)
            pp, axes = problem.epoch_plant_params(key, epoch)
            return problem.batch_loss(lqr, problem.epoch_x0(key, epoch), pp, axes)

        return jax.vmap(one)(jnp.arange(problem.config.seeds))

    return np.asarray(f(), np.float64)


def nonfinite_diagnostics(problem: Problem, static, params_seed, seed: int, epoch: int) -> dict:
    """Where the rollout or its sensitivity first stops being finite, for one seed at one epoch.

    Re-runs the epoch's batch forward without the divergence guard (the raw dynamics); the forward-mode
    tangent of every state along a random parameter direction (``jax.jvp``) finds the first step at which
    the gradient information goes non-finite. ``first_guard_freeze``: the first step at which the guarded
    training rollout would have frozen (a state beyond ``divergence_bound``).
    """
    policy = eqx.combine(params_seed, static)
    key = problem.seed_key(seed)
    x0s = problem.epoch_x0(key, epoch)
    pp, axes = problem.epoch_plant_params(key, epoch)
    tangent = jax.tree.map(lambda a: jax.random.normal(jax.random.PRNGKey(0), a.shape, a.dtype), params_seed)

    def traj(p, x0, ppi):
        return rollout(eqx.combine(p, static), problem.ctx, problem.plant, ppi, x0, problem.n_steps, bound=None).x

    @jax.jit
    def run():
        f = lambda x0, ppi: jax.jvp(lambda p: traj(p, x0, ppi), (params_seed,), (tangent,))
        return jax.vmap(f, in_axes=(0, axes))(x0s, pp)

    xs, dxs = (np.asarray(a) for a in run())
    out = {"seed": seed, "epoch": epoch}
    bad_x = ~np.isfinite(xs).all(-1)    # (B, N+1)
    bad_t = ~np.isfinite(dxs).all(-1)
    bad_g = bad_x | (np.abs(np.nan_to_num(xs, nan=np.inf)) > problem.config.divergence_bound).any(-1)
    for name, bad in (("nonfinite_state", bad_x), ("nonfinite_gradient", bad_t), ("guard_freeze", bad_g)):
        if bad.any():
            b, k = np.argwhere(bad)[np.argmin(np.argwhere(bad)[:, 1])]
            out[f"first_{name}"] = {"step": int(k), "t": float(k * problem.plant.dt),
                                              "rollout": int(b), "x0": xs[b, 0].tolist(),
                                              "state_before": xs[b, max(k - 1, 0)].tolist()}
    if not (bad_x.any() or bad_t.any()):
        out["note"] = "rollout and its tangent are finite: the non-finite value arises in the cost or update"
    return out


# ------------------------------------------------------------------------------------------------ train


def _first_below(curve, thr):
    idx = np.flatnonzero(np.asarray(curve) < thr)
    return int(idx[0]) + 1 if idx.size else None


@dataclasses.dataclass
class Prepared:
    """What :func:`train` compiles and computes before its first epoch, built by :func:`prepare`.

    ``prepare`` can run in another thread while an earlier class trains (``youla compare`` does this): XLA
    compiles outside the GIL, so the next class's programs are ready when it starts. ``prepare_s``: the wall
    time ``prepare`` took (tracing, compiling, the LQR reference losses).
    """

    config: TrainConfig
    problem: Problem
    n_show: int
    static: object = None
    state: TrainState | None = None        # the initial state, placed (:func:`place`)
    plan: "sharding.Plan | None" = None
    chunk_fn: Callable | None = None
    evaluate: Callable | None = None
    lqr: np.ndarray | None = None          # LQR's loss on each seed's last training batch
    prepare_s: float = 0.0
    programs: dict = dataclasses.field(default_factory=dict)  # {program: how aot.load_or_export made it}


EVALUATION_LOCK = threading.Lock()
"""Held by :func:`train` around every evaluation (held-out rollouts and the stability certificate, and the
``lqr`` row) until its outputs are ready, so that runs in several threads of one process evaluate one at a
time. Several such evaluations executing at once hang jaxlib 0.10.2's CPU client: every thread waits for its
result and no XLA thread has work (``scripts/hang_probe.py`` reproduces it with two threads evaluating the
same youla evaluator; the rollout alone or the certificate alone does not hang; docs/benchmarks.md).
Training chunks, which never hung side by side, are not serialized. Code that calls a :class:`Prepared`'s
``evaluate`` itself, beside runs in other threads, should go through :func:`evaluate_alone`."""


def evaluate_alone(evaluate: Callable, *args):
    """``evaluate(*args)`` holding :data:`EVALUATION_LOCK` until its outputs are ready."""
    with EVALUATION_LOCK:
        return jax.block_until_ready(evaluate(*args))


def mjb_sha256(mj) -> str:
    """sha256 of a compiled MuJoCo model's MJB bytes (every constant a program may bake in)."""
    import hashlib

    import mujoco

    mjb = np.zeros(mujoco.mj_sizeModel(mj), np.uint8)
    mujoco.mj_saveModel(mj, None, mjb)
    return hashlib.sha256(mjb.tobytes()).hexdigest()


def describe(problem: Problem) -> dict:
    """What a run's programs are a function of, besides the code (``aot.fingerprint``): the whole config, the
    compiled model (its MJB bytes), the task and the dtype."""
    return {"config": dataclasses.asdict(problem.config), "model_mjb_sha256": mjb_sha256(problem.cartpole.mj),
            "phys": repr(problem.cartpole.phys), "task": repr(problem.task), "dtype": str(problem.dtype)}


def place(state: TrainState, plan: "sharding.Plan | None") -> TrainState:
    """The state on the device mesh of ``plan``, or committed to the one device: the chunk's outputs are
    committed arrays, so its first call (and the evaluator's) then sees the same argument kind as later ones
    and no program is compiled twice (an exported program would be: ``youla_mjx.aot``)."""
    return plan.place(state) if plan is not None else jax.device_put(state, jax.devices()[0])


def stored_chunk(problem: Problem, chunk_fn, state: TrainState, store: "aot.ProgramStore", description=None):
    """``(chunk, how)``: the training chunk through ``aot.load_or_export`` (traced once per config and code).
    ``description``: ``describe(problem)`` when the caller has it already."""
    return aot.load_or_export(chunk_fn, (state, jnp.int32(1)), store=store, name="train_chunk",
                              description=description or describe(problem), out_tree=jax.tree.structure(state))


def prepare(config: TrainConfig, cartpole: CartPole, *, n_show: int = 4, precompile: bool = True,
            store: "aot.ProgramStore | None" = None) -> Prepared:
    """Build the problem, the initial state and the compiled programs of a run (see :class:`Prepared`).

    With ``precompile`` the training chunk and the evaluator are lowered and compiled now, ahead of time, for
    the initial state's types (JAX keeps the executables, so :func:`train`'s first calls only look them up),
    and the LQR reference losses are computed; otherwise they compile at their first call, inside ``train``.
    ``store`` (``youla_mjx.aot``): keep the traced programs between processes, so that a later run of the
    same config, code and device layout skips tracing them (with several processes too: each reads its own
    store, and one that traces again builds the same program).
    """
    t0 = time.perf_counter()
    cfg = config.validate()
    problem = Problem(cfg, cartpole)
    if cfg.policy == "lqr":
        return Prepared(cfg, problem, n_show, prepare_s=time.perf_counter() - t0)
    params, static = init_policies(problem)
    plan = sharding.plan(cfg.seeds, cfg.batch)  # None on one device
    state = place(init_state(problem, params), plan)
    chunk_fn = make_train_chunk(problem, static, plan)
    evaluate, _ = make_evaluator(problem, static, n_show)
    programs = {}
    if store is not None:
        desc = describe(problem) if plan is None else {**describe(problem), "plan": plan.describe()}
        chunk_fn, programs["train_chunk"] = stored_chunk(problem, chunk_fn, state, store, desc)
        evaluate, programs["evaluate"] = aot.load_or_export(evaluate, (state.params,), store=store, name="evaluate",
                                                            description={**desc, "n_show": n_show})
    lqr = None
    if precompile:
        chunk_fn.lower(state, jnp.int32(1)).compile()
        evaluate.lower(state.params).compile()
        lqr = lqr_losses(problem, cfg.epochs - 1)
    return Prepared(cfg, problem, n_show, static, state, plan, chunk_fn, evaluate, lqr, time.perf_counter() - t0,
                    programs)


def train(config: TrainConfig, cartpole: CartPole, *, progress_fn: Callable | None = None,
          checkpoint_fn: Callable | None = None, restore_fn: Callable | None = None,
          should_stop: Callable[[], bool] | None = None, n_show: int = 4,
          prepared: Prepared | None = None) -> TrainResult:
    """Train ``config.seeds`` seeds of ``config.policy`` (see module docstring).

    ``progress_fn(event: dict)`` receives ``{"kind": "train", "policy", "epochs": (n,), "loss": (n, S),
    "grad_norm": (n, S)}`` after every chunk and ``{"kind": "eval", "policy", "epoch", metric: (S,)}`` after
    every evaluation (``"diagnostic"`` events with ``debug_nans``). ``checkpoint_fn(state, eval_history)``
    is called at every evaluation and at the end; ``restore_fn(template_state)`` may return a saved
    ``(state, eval_history)`` (same structure as the template) to continue from; ``should_stop()`` is polled between chunks (e.g. SIGINT):
    the run then checkpoints and returns early with ``state`` set (``result.seeds`` empty). ``prepared``: the
    output of :func:`prepare` for the same config (made ahead, e.g. in another thread); by default it is
    made here, compiling at first use. ``TrainResult.wall_s`` counts from here, so work done in ``prepare``
    ahead of the call is not in it (``TrainResult.prepare_s`` says how long that took).
    """
    t_start = time.perf_counter()
    cfg = config.validate()
    if prepared is None:
        prepared = prepare(cfg, cartpole, n_show=n_show, precompile=False)
    elif prepared.config != cfg or prepared.n_show != n_show:
        raise ValueError("prepared: made for another config or n_show (trainer.prepare(config, ...) of this run)")
    problem = prepared.problem
    emit = progress_fn or (lambda event: None)
    if cfg.policy == "lqr":
        return dataclasses.replace(_evaluate_lqr(problem, emit, t_start, n_show), prepare_s=prepared.prepare_s)

    static, plan, chunk_fn, evaluate = prepared.static, prepared.plan, prepared.chunk_fn, prepared.evaluate
    state, history = prepared.state, None
    if restore_fn is not None:
        restored = restore_fn(state)
        if restored is not None:
            state, history = restored
            state = place(state, plan)
    history = history or {"epochs": [], "cost": [], "collision_rate": [], "goal_rate": [], "certified": [],
                          "stability_margin": []}
    diagnostics = []
    chunk_len = 1 if cfg.debug_nans else cfg.chunk

    def run_eval(st):
        m, show, mg, res = evaluate_alone(evaluate, st.params)
        e = int(st.epoch)
        certified = (np.asarray(mg) < 0) & (np.asarray(res) <= certificate.EQUILIBRIUM_TOL)
        rec = {"cost": np.asarray(m["cost"]), "collision_rate": np.asarray(m["collision_rate"]),
               "goal_rate": np.asarray(m["goal_rate"]), "certified": certified,
               "stability_margin": np.asarray(mg), "equilibrium_residual": np.asarray(res)}
        if not history["epochs"] or history["epochs"][-1] != e:
            history["epochs"].append(e)
            for k in ("cost", "collision_rate", "goal_rate", "certified", "stability_margin"):
                history[k].append(np.asarray(rec[k]).tolist())
        emit({"kind": "eval", "policy": cfg.policy, "epoch": e, **{k: v for k, v in rec.items()}})
        return rec, show

    epoch = int(state.epoch)
    stopped = False
    while epoch < cfg.epochs:
        n = min(chunk_len, cfg.epochs - epoch, cfg.eval_every - epoch % cfg.eval_every)
        prev = state
        state = chunk_fn(state, jnp.int32(n))
        new_epoch = int(state.epoch)
        loss = np.asarray(state.loss[epoch:new_epoch])
        gn = np.asarray(state.grad_norm[epoch:new_epoch])
        emit({"kind": "train", "policy": cfg.policy, "epochs": np.arange(epoch + 1, new_epoch + 1),
              "loss": loss, "grad_norm": gn, "skipped": np.asarray(state.skipped[epoch:new_epoch])})
        if cfg.debug_nans:
            sk = np.asarray(state.skipped[epoch:new_epoch])
            for s in np.flatnonzero(sk.any(0)):
                d = nonfinite_diagnostics(problem, static, jax.tree.map(lambda a: a[s], prev.params), int(s), epoch)
                diagnostics.append(d)
                emit({"kind": "diagnostic", "policy": cfg.policy, **d})
        epoch = new_epoch
        if epoch % cfg.eval_every == 0 and epoch < cfg.epochs:
            run_eval(state)
            if checkpoint_fn:
                checkpoint_fn(state, history)
        if should_stop is not None and should_stop() and epoch < cfg.epochs:
            stopped = True
            break
    if stopped:
        if checkpoint_fn:
            checkpoint_fn(state, history)
        return TrainResult(cfg.policy, count_params(eqx.combine(jax.tree.map(lambda a: a[0], state.params), static)),
                           [], history, {}, time.perf_counter() - t_start, state, diagnostics, prepared.prepare_s,
                           prepared.programs)

    rec, show = run_eval(state)
    if checkpoint_fn:
        checkpoint_fn(state, history)
    lqr = prepared.lqr if prepared.lqr is not None else lqr_losses(problem, cfg.epochs - 1)
    loss = np.asarray(state.loss, np.float64)
    gnorm = np.asarray(state.grad_norm, np.float64)
    skipped = np.asarray(state.skipped)
    seeds = []
    for s in range(cfg.seeds):
        final = float(loss[-1, s])
        failure = None
        if not np.isfinite(final):
            failure = "final loss is not finite"
        elif final > lqr[s]:
            failure = f"final loss {final:.4g} above the LQR-only loss {lqr[s]:.4g}"
        seeds.append(SeedResult(
            seed=s, final_loss=final, loss_curve=loss[:, s].tolist(), grad_norm_curve=gnorm[:, s].tolist(),
            eval_cost=float(rec["cost"][s]), collision_rate=float(rec["collision_rate"][s]),
            goal_rate=float(rec["goal_rate"][s]), failed=failure is not None, failure=failure,
            certified=bool(rec["certified"][s]), stability_margin=float(rec["stability_margin"][s]),
            equilibrium_residual=float(rec["equilibrium_residual"][s]), skipped_updates=int(skipped[:, s].sum()),
            epochs_to_3=_first_below(loss[:, s], LOSS_THRESHOLD), lqr_loss=float(lqr[s])))
    policy0 = eqx.combine(jax.tree.map(lambda a: a[0], state.params), static)
    t = np.arange(problem.n_eval_steps + 1) * problem.plant.dt
    rollouts = {"t": t, **{k: np.asarray(v) for k, v in show.items()}}
    return TrainResult(cfg.policy, count_params(policy0), seeds, history, rollouts,
                       time.perf_counter() - t_start, state, diagnostics, prepared.prepare_s, prepared.programs)


def _evaluate_lqr(problem: Problem, emit, t_start, n_show) -> TrainResult:
    """The ``lqr`` row: nothing to train; its loss on every seed's batches, held-out metrics, certificate."""
    cfg = problem.config
    lqr = make_policy("lqr", key=None)
    with EVALUATION_LOCK:  # an evaluation only
        m, show = jax.block_until_ready(jax.jit(lambda: problem.evaluate(lqr, n_show=n_show))())
        cert = certificate.certify(lqr, problem.ctx, problem.plant, problem.nominal_params)
        losses = lqr_losses(problem, cfg.epochs - 1)
    seeds = [SeedResult(seed=s, final_loss=float(losses[s]), loss_curve=[], grad_norm_curve=[],
                        eval_cost=float(m["cost"]), collision_rate=float(m["collision_rate"]),
                        goal_rate=float(m["goal_rate"]), failed=False, failure=None, certified=cert.certified,
                        stability_margin=cert.margin, equilibrium_residual=cert.equilibrium_residual,
                        skipped_updates=0, epochs_to_3=None, lqr_loss=float(losses[s])) for s in range(cfg.seeds)]
    emit({"kind": "eval", "policy": "lqr", "epoch": 0, "cost": np.full(cfg.seeds, float(m["cost"]))})
    t = np.arange(problem.n_eval_steps + 1) * problem.plant.dt
    rollouts = {"t": t, **{k: np.repeat(np.asarray(v)[None], cfg.seeds, 0) for k, v in show.items()}}
    return TrainResult("lqr", 0, seeds, {"epochs": [0]}, rollouts, time.perf_counter() - t_start, None, [])
