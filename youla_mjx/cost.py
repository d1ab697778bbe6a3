"""Task cost of Section 4: obstacle penalty phi(d), stage cost (eq. (stage_experiment)), terminal cost,
and the held-out metrics (collision figures, goal). Geometry comes from the MJCF (``youla_mjx.model.Task``).

The obstacle terms score the tip's position, which a ``tip`` callable gives: ``tip(x)`` for states ``x``
(..., n_x) is the (x, z) position [m], shape (..., 2) -- the ``tip`` site's by MJX kinematics in a run
(``youla_mjx.kinematics.Tip``), the cart-pole's closed form ``dynamics.tip_position`` in some tests."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from youla_mjx.model import Task


class CostWeights(NamedTuple):
    """gamma_1 ||x||^2 + gamma_2 sum_i phi_i + gamma_3 u^2 per unit time; terminal gamma_T ||x(T)||^2."""

    state: float = 0.1
    obstacle: float = 50.0
    control: float = 0.01
    terminal: float = 10.0


PRESETS = {
    # Section 4 of the paper, fresh initial states every epoch.
    "paper": CostWeights(0.1, 50.0, 0.01, 10.0),
    # The paper's public code: no control or terminal cost, one fixed batch of initial states.
    "reference": CostWeights(0.1, 50.0, 0.0, 0.0),
}

# Goal ball (held-out metric): ||x||_2 <= GOAL_RADIUS over the whole last GOAL_WINDOW_S seconds of a rollout
# four times longer than the training horizon, so that a policy that settles away from the equilibrium fails.
GOAL_RADIUS = 0.05
GOAL_WINDOW_S = 1.0


def safe_norm(v, axis=-1):
    """Euclidean norm with a finite (zero) gradient at v = 0 (plain sqrt gives NaN there)."""
    sq = jnp.sum(v * v, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def obstacle_penalty(d, task: Task):
    """phi(d) of Section 4, piecewise: 0 outside R + eps_safe, quadratic in the safety ring, exponential inside."""
    R, eps, kappa, beta = task.radius, task.eps_safe, task.kappa, task.beta
    ring = (R + eps - d) ** 2
    inside = eps ** 2 + beta * (jnp.exp(kappa * (R - jnp.minimum(d, R))) - 1.0)
    return jnp.where(d >= R + eps, 0.0, jnp.where(d >= R, ring, inside))


def obstacle_distances(x, task: Task, tip):
    """d_i = ||p_tip(x) - c_i||, shape ``x.shape[:-1] + (n_obs,)``; ``tip``: x -> tip position (module
    docstring)."""
    tip = tip(x)
    obstacles = jnp.asarray(task.obstacles)
    return safe_norm(tip[..., None, :] - obstacles.reshape((1,) * (tip.ndim - 1) + obstacles.shape), axis=-1)


def stage_cost(x, u, task: Task, tip, w: CostWeights):
    """l(x, u), eq. (stage_experiment); ``x`` (..., n_x), ``u`` (..., n_u) -> (...)."""
    phi = obstacle_penalty(obstacle_distances(x, task, tip), task).sum(-1)
    return w.state * jnp.sum(x * x, -1) + w.obstacle * phi + w.control * jnp.sum(u * u, -1)


def trajectory_cost(xs, us, dt, task: Task, tip, w: CostWeights):
    """sum_{k<N} l(x_k, u_k) dt + gamma_T ||x_N||^2 for ``xs`` (N+1, n_x), ``us`` (N, n_u) (one rollout)."""
    return jnp.sum(stage_cost(xs[:-1], us, task, tip, w)) * dt + w.terminal * jnp.sum(xs[-1] ** 2)


def collision_metrics(xs, task: Task, tip, dt):
    """Collision figures of one rollout ``xs`` (N+1, n_x), with d the tip's distance to the nearest obstacle
    centre and R its radius: ``collided`` (d < R at some sample after t = 0: the initial state is the task's,
    not the policy's), ``started_inside`` (d < R at t = 0), ``time_inside`` [s] (the samples after t = 0
    with d < R, times ``dt``) and ``max_penetration`` [m] (the largest R - d after t = 0; 0 when never
    inside)."""
    depth = jnp.max(task.radius - obstacle_distances(xs, task, tip), axis=-1)  # (N+1,)
    inside = depth[1:] > 0
    return {"collided": jnp.any(inside), "started_inside": depth[0] > 0,
            "time_inside": jnp.sum(inside) * dt, "max_penetration": jnp.maximum(jnp.max(depth[1:]), 0.0)}


def reached_goal(xs, dt):
    """Whether ||x|| <= GOAL_RADIUS at every sample of the last GOAL_WINDOW_S seconds of ``xs``."""
    n = max(1, int(round(GOAL_WINDOW_S / dt)))
    return jnp.all(jnp.linalg.norm(xs[-n:], axis=-1) <= GOAL_RADIUS) & jnp.all(jnp.isfinite(xs))
