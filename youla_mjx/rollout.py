"""Closed-loop rollouts: one ``lax.scan`` over control steps, differentiable end to end.

* continuous (analytic plant): the paper's neural ODE; plant state and controller ``cont`` state are
  integrated together by one RK4 step per sample, the LSTM ``disc`` state held over the step;
* sampled data (MJX plant): ``plant.step`` advances the true plant with u held, the controller advances
  over the same dt (``Policy.cont_step``).

Many policies share one loop (:func:`rollouts`): a *group* is one policy with its own batch of initial
states, and at every step -- at every RK stage on the analytic plant -- the plant runs once, vmapped over the
states of every group's rollouts (``mjx.step``, or the vector field; groups of one size stacked, rollouts
inner, so a device layout that splits each group's rollouts splits them all alike), while each group's
policy computes its controls on its own part. Every rollout's arithmetic is its own (the plant and the policies
are vmapped, so nothing mixes across rollouts), so a group computes what it would alone; on a GPU, whose
steps are bound by kernel-launch latency, one loop for all groups costs about what one group does.

The carry of a rollout is ``(x_k, cont_k, disc_{k-1})``; one step is :func:`closed_loop_step` (the one-group,
one-rollout case of the same step), which the stability certificate linearizes, so the certified map is
exactly the simulated one.

Divergence guard: a closed loop that is unstable (a true plant far from the observer's nominal model, say)
grows exponentially and overflows float32 within a few seconds; one such rollout makes the batch loss and
its gradient NaN, and training against randomized plants could then never take a step. :func:`rollouts`
therefore *freezes* a rollout at its last state inside ``bound`` (every entry of x and of the controller
state finite and ``|.| <= bound``) and flags it (``Trajectory.ok``). The frozen rollout keeps paying the
running cost of that state, so its loss is large but finite and its gradient (through the steps before the
freeze, whose sensitivities are capped by the bound) points away from divergence. Rollouts that stay inside
the bound -- every stable one -- are computed exactly as without the guard.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp

from youla_mjx.policies import Context, Policy


DIVERGENCE_BOUND = 1e3


class Trajectory(NamedTuple):
    """``x`` (..., N+1, n_x) states at t = k dt; ``u`` (..., N, n_u) controls held over [t_k, t_k+1); ``xhat``
    (..., N+1, n_x) the observer estimate (Youla classes; a copy of ``x`` otherwise); ``gate`` (..., N, 1) the
    MAD factor D; ``ok`` (..., N) False from the step at which the divergence guard froze the rollout on.
    The leading axes are the rollouts' (none for :func:`rollout`, (B,) for a group of :func:`rollouts`)."""

    x: jnp.ndarray
    u: jnp.ndarray
    xhat: jnp.ndarray
    gate: jnp.ndarray
    ok: jnp.ndarray


def _inside(tree, bound):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a) & (jnp.abs(a) <= bound)) for a in jax.tree.leaves(tree)]))


def diverged(tr: Trajectory, bound: float = DIVERGENCE_BOUND):
    """A rollout diverged: the guard froze it, or (``bound`` raised) a state is non-finite or beyond ``bound``
    (per rollout: reduces the time and state axes)."""
    return (jnp.any(~tr.ok, axis=-1) | jnp.any(~jnp.isfinite(tr.x), axis=(-2, -1))
            | jnp.any(jnp.abs(tr.x) > bound, axis=(-2, -1)))


def _plant_map(fn, params, p_axes, xs: Sequence, us: Sequence) -> list:
    """``fn(params, x, u)`` once, vmapped over the rollouts of every group; split back into the groups.

    Groups of one size are stacked on a new leading axis (vmapped twice, ``params`` shared by the groups):
    the rollout axis stays the inner one, so a layout that splits each group's rollouts over devices
    (``youla_mjx.sharding``, batch) splits the stack the same way, with no data moved between devices. Groups
    of different sizes are concatenated (only with shared ``params``: :func:`rollouts` checks)."""
    one = jax.vmap(fn, in_axes=(p_axes, 0, 0))
    sizes = [x.shape[0] for x in xs]
    if len(xs) == 1:
        return [one(params, xs[0], us[0])]
    if len(set(sizes)) == 1:
        out = jax.vmap(one, in_axes=(None, 0, 0))(params, jnp.stack(xs), jnp.stack(us))
        return [out[i] for i in range(len(xs))]
    out = one(params, jnp.concatenate(xs), jnp.concatenate(us))
    return jnp.split(out, [sum(sizes[:i + 1]) for i in range(len(sizes) - 1)])


def joint_step(policies: Sequence[Policy], ctx: Context, plant, params, carries, *, p_axes=None):
    """One control step of several closed loops at once.

    ``carries``: one ``(x (B, n_x), cont (B, n_cont), disc_prev (B, n_disc))`` per policy (its B rollouts);
    ``params``: the true plant's parameters, shared (``p_axes=None``) or batched over the B rollouts of a
    policy, the same B plants for every policy (``p_axes``: their ``in_axes`` tree; rollout b of every
    policy runs on plant b). Returns ``(carries', [(u, D)])``.
    """
    xs = [c[0] for c in carries]
    conts = [c[1] for c in carries]
    discs = [jax.vmap(pol.update_disc)(c[2], c[0]) for pol, c in zip(policies, carries)]
    dt = plant.dt

    def actions(cs, xs_):
        return [jax.vmap(lambda c, d, x, p=pol: p.action(c, d, x, ctx))(c, d, x)
                for pol, c, d, x in zip(policies, cs, discs, xs_)]

    us = actions(conts, xs)
    if plant.continuous:
        def field(z):
            zx, zc = z
            u_stage = actions(zc, zx)
            fx = _plant_map(plant.vector_field, params, p_axes, zx, u_stage)
            fc = [jax.vmap(lambda c, d, x, u, p=pol: p.cont_field(c, d, x, u, ctx))(c, d, x, u)
                  for pol, c, d, x, u in zip(policies, zc, discs, zx, u_stage)]
            return fx, fc

        def axpy(a, k, z):
            return jax.tree.map(lambda zi, ki: zi + a * ki, z, k)

        z = (xs, conts)
        k1 = field(z)
        k2 = field(axpy(0.5 * dt, k1, z))
        k3 = field(axpy(0.5 * dt, k2, z))
        k4 = field(axpy(dt, k3, z))
        x1, c1 = jax.tree.map(lambda zi, a, b, c, d: zi + dt / 6.0 * (a + 2 * b + 2 * c + d), z, k1, k2, k3, k4)
    else:
        x1 = _plant_map(plant.step, params, p_axes, xs, us)
        c1 = [jax.vmap(lambda c, d, x, u, p=pol: p.cont_step(c, d, x, u, dt, ctx))(c, d, x, u)
              for pol, c, d, x, u in zip(policies, conts, discs, xs, us)]
    gates = [jax.vmap(pol.gate)(d) for pol, d in zip(policies, discs)]
    return list(zip(x1, c1, discs)), list(zip(us, gates))


def closed_loop_step(policy: Policy, ctx: Context, plant, params, carry):
    """One control step of one closed loop (:func:`joint_step` with one rollout). ``carry = (x, cont,
    disc_prev)``; returns ``(carry', (u, D))``."""
    (new,), ((u, gate),) = joint_step([policy], ctx, plant, params, [jax.tree.map(lambda a: a[None], carry)])
    return jax.tree.map(lambda a: a[0], tuple(new)), (u[0], gate[0])


@jax.custom_jvp
def _depends_on(x, p):
    """``x`` (a pytree); differentiated, its tangent is ``x``'s plus ``0 * sum(p's tangent)`` (``p``: one array):
    a genuine tangent even where ``x``'s is a symbolic zero. (A tangent made of constants alone JAX treats as
    zero again.)"""
    return x


@_depends_on.defjvp
def _depends_on_jvp(primals, tangents):
    x, _ = primals
    t_x, t_p = tangents
    zero = 0.0 * jnp.sum(t_p)
    return x, jax.tree.map(lambda t: t + zero.astype(t.dtype), t_x)


def _tangent_seeded(carry, policy: Policy):
    """The rollout loop's initial ``carry``, its floating leaves marked as depending on one of ``policy``'s
    floating arrays (its parameters when it is differentiated; the values are unchanged).

    Differentiating ``lax.scan`` linearizes its body for the carries whose tangents are nonzero, and again
    as long as a carry's tangent turns nonzero in the body: the initial state, the policy's and the
    observer's states start with zero tangents (nothing in them depends on the parameters) and have nonzero
    ones after one step, so without the mark JAX linearizes the whole closed-loop step twice. With it, once:
    tracing the main job's training chunk takes 23 % less time (docs/benchmarks.md, "Where the preparation
    goes"). The gradient is the same function; the extra term is ``0 *`` the initial carry's cotangent, and
    float32 results differ from the unmarked program's in the last bits only, as between any two programs
    of other shapes."""
    like = jax.tree.leaves(eqx.filter(policy, eqx.is_inexact_array))  # what the trainer differentiates
    if not like:
        return carry
    floating, rest = eqx.partition(carry, eqx.is_inexact_array)
    return eqx.combine(_depends_on(floating, like[0]), rest)


def rollouts(groups: Sequence[tuple[Policy, jnp.ndarray]], ctx: Context, plant, params, n_steps: int, *,
             p_axes=None, remat: bool = False, bound: float | None = DIVERGENCE_BOUND,
             unroll: int = 1) -> list[Trajectory]:
    """Simulate ``n_steps`` control steps of every group ``(policy, x0 of shape (B, n_x))`` in one loop.

    ``params``/``p_axes`` as :func:`joint_step`. Returns one :class:`Trajectory` per group, leading axis B.
    ``remat`` wraps the step in ``jax.checkpoint`` (recompute in the backward pass: memory O(1) in the RK
    stages per step). ``unroll``: steps per iteration of the compiled loop (``lax.scan(unroll=...)``; same
    results, fewer loop iterations -- on a GPU each iteration launches the body's kernels anew -- and a longer
    compile). ``bound``: the divergence guard (module docstring); ``float('inf')`` still freezes at the first
    non-finite state, ``None`` turns the guard off (the raw dynamics, for diagnostics)."""
    policies = [pol for pol, _ in groups]
    if p_axes is not None and len({x0.shape[0] for _, x0 in groups}) > 1:
        raise ValueError("rollouts: batched plant parameters (p_axes) need groups of one size, got "
                         f"{[x0.shape[0] for _, x0 in groups]} rollouts")
    init = []
    for pol, x0 in groups:
        st = jax.vmap(lambda x, p=pol: p.init_state(x, ctx))(x0)
        init.append(_tangent_seeded((x0, st.cont, st.disc), pol))

    def body(carries, _):
        new, outs = joint_step(policies, ctx, plant, params, carries, p_axes=p_axes)
        ys, kept = [], []
        for pol, old, nw, (u, gate) in zip(policies, carries, new, outs):
            if bound is None:
                ok = jnp.ones(old[0].shape[:1], bool)
            else:
                ok = jax.vmap(lambda a, b: _inside((a, b), bound))(nw[0], nw[1])
                nw = jax.tree.map(lambda a, b: jnp.where(ok.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), nw, old)
            kept.append(nw)
            xhat = old[1][:, :old[0].shape[-1]] if pol.has_observer else old[0]
            ys.append((old[0], u, xhat, gate, ok))
        return kept, ys

    if remat:
        body = jax.checkpoint(body)
    final, ys = jax.lax.scan(body, init, None, length=n_steps, unroll=unroll)
    out = []
    for pol, (xN, cN, _), (xs, us, xh, gs, ok) in zip(policies, final, ys):
        xhN = cN[:, :xN.shape[-1]] if pol.has_observer else xN
        t_last = lambda a: jnp.moveaxis(a, 0, 1)  # (N, B, ...) -> (B, N, ...)
        out.append(Trajectory(x=t_last(jnp.concatenate([xs, xN[None]])), u=t_last(us),
                              xhat=t_last(jnp.concatenate([xh, xhN[None]])), gate=t_last(gs), ok=t_last(ok)))
    return out


def rollout(policy: Policy, ctx: Context, plant, params, x0, n_steps: int, *, remat: bool = False,
            bound: float | None = DIVERGENCE_BOUND, unroll: int = 1) -> Trajectory:
    """One rollout from ``x0`` (shape (n_x,)): :func:`rollouts` with one group of one rollout; fields without a
    leading rollout axis."""
    (tr,) = rollouts([(policy, x0[None])], ctx, plant, params, n_steps, remat=remat, bound=bound, unroll=unroll)
    return jax.tree.map(lambda a: a[0], tr)
