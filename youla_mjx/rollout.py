"""Closed-loop rollouts: one ``lax.scan`` over control steps, differentiable end to end.

* continuous (analytic plant): the paper's neural ODE; plant state and controller ``cont`` state are
  integrated together by one RK4 step per sample, the LSTM ``disc`` state held over the step;
* sampled data (MJX plant): ``plant.step`` advances the true plant with u held, the controller advances
  over the same dt (``Policy.cont_step``).

The carry is ``(x_k, cont_k, disc_{k-1})``; one step is :func:`closed_loop_step`, which the stability
certificate linearizes too, so the certified map is exactly the simulated one.

Divergence guard: a closed loop that is unstable (a true plant far from the observer's nominal model, say)
grows exponentially and overflows float32 within a few seconds; one such rollout makes the batch loss and
its gradient NaN, and training against randomized plants could then never take a step. :func:`rollout`
therefore *freezes* a rollout at its last state inside ``bound`` (every entry of x and of the controller
state finite and ``|.| <= bound``) and flags it (``Trajectory.ok``). The frozen rollout keeps paying the
running cost of that state, so its loss is large but finite and its gradient (through the steps before the
freeze, whose sensitivities are capped by the bound) points away from divergence. Rollouts that stay inside
the bound -- every stable one -- are computed exactly as without the guard.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from youla_mjx.policies import Context, Policy


DIVERGENCE_BOUND = 1e3


class Trajectory(NamedTuple):
    """``x`` (N+1, 4) states at t = k dt; ``u`` (N, 1) controls held over [t_k, t_k+1); ``xhat`` (N+1, 4)
    the observer estimate (Youla classes; a copy of ``x`` otherwise); ``gate`` (N, 1) the MAD factor D;
    ``ok`` (N,) False from the step at which the divergence guard froze the rollout on."""

    x: jnp.ndarray
    u: jnp.ndarray
    xhat: jnp.ndarray
    gate: jnp.ndarray
    ok: jnp.ndarray


def _inside(tree, bound):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a) & (jnp.abs(a) <= bound)) for a in jax.tree.leaves(tree)]))


def diverged(tr: Trajectory, bound: float = DIVERGENCE_BOUND):
    """A rollout diverged: the guard froze it, or (``bound`` raised) a state is non-finite or beyond ``bound``."""
    return jnp.any(~tr.ok) | jnp.any(~jnp.isfinite(tr.x)) | jnp.any(jnp.abs(tr.x) > bound)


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


def rollout(policy: Policy, ctx: Context, plant, params, x0, n_steps: int, *, remat: bool = False,
            bound: float | None = DIVERGENCE_BOUND, unroll: int = 1) -> Trajectory:
    """Simulate ``n_steps`` control steps from ``x0`` (shape (4,)). ``remat`` wraps the step in
    ``jax.checkpoint`` (recompute in the backward pass: memory O(1) in the RK stages per step). ``unroll``:
    steps per iteration of the compiled loop (``lax.scan(unroll=...)``; same results, fewer loop iterations --
    on a GPU each iteration launches the body's kernels anew -- and a longer compile). ``bound``:
    the divergence guard (module docstring); ``float('inf')`` still freezes at the first non-finite state,
    ``None`` turns the guard off (the raw dynamics, for diagnostics)."""
    state = policy.init_state(x0, ctx)

    def body(carry, _):
        x, cont, _ = carry
        new, (u, gate) = closed_loop_step(policy, ctx, plant, params, carry)
        if bound is None:
            ok = jnp.ones((), bool)
        else:
            ok = _inside(new[:2], bound)
            new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, carry)
        xhat = cont[:4] if policy.has_observer else x
        return new, (x, u, xhat, gate, ok)

    if remat:
        body = jax.checkpoint(body)
    (xN, cN, _), (xs, us, xh, gs, ok) = jax.lax.scan(body, (x0, state.cont, state.disc), None, length=n_steps,
                                                   unroll=unroll)
    xhN = cN[:4] if policy.has_observer else xN
    return Trajectory(x=jnp.concatenate([xs, xN[None]]), u=us, xhat=jnp.concatenate([xh, xhN[None]]), gate=gs,
                      ok=ok)
