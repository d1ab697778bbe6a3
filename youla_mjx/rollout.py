"""Closed-loop rollouts: one ``lax.scan`` over control steps, differentiable end to end.

* continuous (analytic plant): the paper's neural ODE; plant state and controller ``cont`` state are
  integrated together by one RK4 step per sample, the LSTM ``disc`` state held over the step;
* sampled data (MJX plant): ``plant.step`` advances the true plant with u held, the controller advances
  over the same dt (``Policy.cont_step``).

The carry is ``(x_k, cont_k, disc_{k-1})``; one step is :func:`closed_loop_step`, which the stability
certificate linearizes too, so the certified map is exactly the simulated one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from youla_mjx.policies import Context, Policy


class Trajectory(NamedTuple):
    """``x`` (N+1, 4) states at t = k dt; ``u`` (N, 1) controls held over [t_k, t_k+1); ``xhat`` (N+1, 4)
    the observer estimate (Youla classes; a copy of ``x`` otherwise); ``gate`` (N, 1) the MAD factor D."""

    x: jnp.ndarray
    u: jnp.ndarray
    xhat: jnp.ndarray
    gate: jnp.ndarray


def closed_loop_step(policy: Policy, ctx: Context, plant, params, carry):
    """One control step of the closed loop. ``carry = (x, cont, disc_prev)``; returns ``(carry', (u, D))``."""
    x, cont, disc_prev = carry
    disc = policy.update_disc(disc_prev, x)
    dt = plant.dt
    if plant.continuous:
        def field(z):
            xs, cs = z
            u = policy.action(cs, disc, xs, ctx)
            return plant.vector_field(params, xs, u), policy.cont_field(cs, disc, xs, u, ctx)

        def axpy(a, k, z):
            return jax.tree.map(lambda zi, ki: zi + a * ki, z, k)

        z = (x, cont)
        k1 = field(z)
        k2 = field(axpy(0.5 * dt, k1, z))
        k3 = field(axpy(0.5 * dt, k2, z))
        k4 = field(axpy(dt, k3, z))
        x1, c1 = jax.tree.map(lambda zi, a, b, c, d: zi + dt / 6.0 * (a + 2 * b + 2 * c + d), z, k1, k2, k3, k4)
        u = policy.action(cont, disc, x, ctx)
    else:
        u = policy.action(cont, disc, x, ctx)
        x1 = plant.step(params, x, u)
        c1 = policy.cont_step(cont, disc, x, u, dt, ctx)
    return (x1, c1, disc), (u, policy.gate(disc))


def rollout(policy: Policy, ctx: Context, plant, params, x0, n_steps: int, *, remat: bool = False) -> Trajectory:
    """Simulate ``n_steps`` control steps from ``x0`` (shape (4,)). ``remat`` wraps the step in
    ``jax.checkpoint`` (recompute in the backward pass: memory O(1) in the RK stages per step)."""
    state = policy.init_state(x0, ctx)

    def body(carry, _):
        x, cont, _ = carry
        new, (u, gate) = closed_loop_step(policy, ctx, plant, params, carry)
        xhat = cont[:4] if policy.has_observer else x
        return new, (x, u, xhat, gate)

    if remat:
        body = jax.checkpoint(body)
    (xN, cN, _), (xs, us, xh, gs) = jax.lax.scan(body, (x0, state.cont, state.disc), None, length=n_steps)
    xhN = cN[:4] if policy.has_observer else xN
    return Trajectory(x=jnp.concatenate([xs, xN[None]]), u=us, xhat=jnp.concatenate([xh, xhN[None]]), gate=gs)
