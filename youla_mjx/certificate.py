"""Stability certificate: linearize the whole closed loop at the origin with ``jax.jacfwd``.

The loop is the one the rollout simulates (:func:`youla_mjx.rollout.closed_loop_step`): plant state x, the
controller's continuous state ``cont`` and its LSTM state ``disc``; the plant is the *true* plant (analytic
with any parameters, or MJX with any ``mjx.Model``) and the controller's observer keeps the nominal model.

* continuous time (analytic plant, no LSTM in the loop): Jacobian of the vector field of (x, cont);
  verdict max Re(lambda) < 0;
* sampled data / hybrid (MJX plant, or an LSTM state in the loop): Jacobian of the one-step map;
  verdict spectral radius < 1.

``margin`` is a continuous-time rate in both cases (max Re(lambda), or log(rho)/dt), negative when stable,
and ``decay_rate = -margin`` is the implied exponential decay rate [1/s].

Which state enters the verdict: for the Youla classes (x, x_hat, q). The MAD gate's LSTM is exogenous
(Theorem 1: D may depend on external signals with ||D|| <= 1); because h_q(0) = 0 its state does not move
(x, x_hat, q) at the origin, so the Jacobian is block triangular and the LSTM block's spectrum is reported
apart (``exo_margin``), not in the verdict. For ``residual_lstm`` and ``lstm`` the LSTM state drives u and is
part of the verdict, linearized at the cell's fixed point for x = 0.

The origin must also be an *equilibrium* of the loop: a residual that is not zero there (a biased MLP)
pushes the plant off the target whatever the Jacobian says, so ``certified`` requires
``equilibrium_residual <= EQUILIBRIUM_TOL`` too.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from youla_mjx.policies import Context, Policy
from youla_mjx.rollout import closed_loop_step

EQUILIBRIUM_TOL = 1e-6
_FIXED_POINT_ITERS = 500


class Certificate(NamedTuple):
    certified: bool
    margin: float            # max Re(lambda) [1/s] (continuous) or log(rho)/dt (discrete); < 0 is stable
    decay_rate: float        # -margin
    equilibrium_residual: float
    form: str                # "continuous" or "sampled"
    eigenvalues: np.ndarray  # spectrum of the verdict block (continuous or one-step map)
    exo_margin: float        # margin of the exogenous (MAD LSTM) block, nan if none


def _fixed_point_disc(policy: Policy, x, n_disc, dtype):
    disc = jnp.zeros((n_disc,), dtype)
    if n_disc == 0:
        return disc
    return jax.lax.fori_loop(0, _FIXED_POINT_ITERS, lambda _, d: policy.update_disc(d, x), disc)


def resolve_form(policy: Policy, plant, form: str | None = None) -> str:
    """``continuous`` for the analytic plant without an LSTM in the loop, else ``sampled``."""
    if form is None:
        return "continuous" if (plant.continuous and not (policy.disc_in_loop and policy.n_disc)) else "sampled"
    if form not in ("continuous", "sampled"):
        raise ValueError(f"unknown certificate form '{form}' (allowed: continuous, sampled)")
    if form == "continuous" and policy.disc_in_loop and policy.n_disc:
        raise ValueError(f"policy '{policy.name}' has a discrete LSTM state in the loop: use form='sampled'")
    if form == "continuous" and not plant.continuous:
        raise ValueError(f"the {plant.name} plant is sampled-data (no vector field): use form='sampled'")
    return form


@dataclasses.dataclass(frozen=True)
class _Linearized:
    """A plant replaced by its first-order expansion at (x*, u*) (``params``: ``(f0, Px, Pu, x*, u*)``, from
    :func:`_linearize_plant`): its value and derivatives there are the true plant's, so by the chain rule the
    closed loop's Jacobian at the equilibrium, and its residual, are exactly those of the simulated loop."""

    dt: float
    continuous: bool
    name: str

    def step(self, lin, x, u):
        f0, px, pu, xs, us = lin
        return f0 + px @ (x - xs) + pu @ (u - us)

    vector_field = step


def _linearize_plant(plant, params, x_star, u_star, form: str):
    """``(f0, Px, Pu, x*, u*)``: the plant's step (sampled) or vector field (continuous) and its Jacobians in x
    and u at (x*, u*); forward mode, 4 + 1 tangents."""
    fn = plant.vector_field if form == "continuous" else plant.step
    px, pu = jax.jacfwd(fn, argnums=(1, 2))(params, x_star, u_star)
    return fn(params, x_star, u_star), px, pu, x_star, u_star


def _equilibrium(policy: Policy, ctx: Context):
    """``(x*, disc*, u*)``: the origin, the LSTM state there (its fixed point for x = 0 when it drives u, else
    zero) and the control the policy applies there."""
    dtype = ctx.K.dtype
    x0 = jnp.zeros((4,), dtype)
    nd = policy.n_disc
    disc_star = _fixed_point_disc(policy, x0, nd, dtype) if policy.disc_in_loop else jnp.zeros((nd,), dtype)
    disc = policy.update_disc(disc_star, x0) if nd else disc_star
    return x0, disc_star, policy.action(jnp.zeros((policy.n_cont,), dtype), disc, x0, ctx)


def _jacobians_at(policy: Policy, ctx: Context, plant, params, form: str, disc_star):
    dtype = ctx.K.dtype
    x0 = jnp.zeros((4,), dtype)
    nc, nd = policy.n_cont, policy.n_disc
    in_loop = policy.disc_in_loop and nd > 0
    no_exo = jnp.zeros((0, 0), dtype)
    if form == "continuous":
        disc = policy.update_disc(disc_star, x0) if nd else disc_star

        def F(z):
            x, c = z[:4], z[4:]
            u = policy.action(c, disc, x, ctx)
            return jnp.concatenate([plant.vector_field(params, x, u), policy.cont_field(c, disc, x, u, ctx)])

        z_star = jnp.zeros((4 + nc,), dtype)
        exo = jax.jacfwd(lambda d: policy.update_disc(d, x0))(disc_star) if nd else no_exo
        return jax.jacfwd(F)(z_star), F(z_star), exo

    def step(z, d_exo):
        x, c = z[:4], z[4:4 + nc]
        d = z[4 + nc:] if in_loop else d_exo
        (x1, c1, d1), _ = closed_loop_step(policy, ctx, plant, params, (x, c, d))
        return jnp.concatenate([x1, c1] + ([d1] if in_loop else [])), d1

    z_star = jnp.concatenate([x0, jnp.zeros((nc,), dtype)] + ([disc_star] if in_loop else []))
    J = jax.jacfwd(lambda z: step(z, disc_star)[0])(z_star)
    exo = jax.jacfwd(lambda d: step(z_star, d)[1])(disc_star) if (nd and not in_loop) else no_exo
    return J, step(z_star, disc_star)[0] - z_star, exo


def jacobians_many(policies: Sequence[Policy], ctx: Context, plant, params, forms: Sequence[str]) -> list:
    """:func:`jacobians` of several policies on one true plant. A plant other than the analytic model (MJX)
    meets the loop once per step (its sampled-data step at (x*, u*)), so it is linearized once for all of them (one batched forward-mode pass at every policy's (x*, u*)) and each closed loop's Jacobian is
    taken through that linearization (:class:`_Linearized`): on the MJX plant, one small Jacobian of
    ``mjx.step`` (4 + 1 tangents per policy) instead of one per policy with as many tangents as the loop has
    states."""
    eqs = [_equilibrium(p, ctx) for p in policies]
    out = [None] * len(policies)
    linear = _Linearized(plant.dt, plant.continuous, plant.name)
    for form in dict.fromkeys(forms):
        idx = [i for i, f in enumerate(forms) if f == form]
        if plant.runs_model_code or (form == "sampled" and plant.continuous):
            # The analytic plant runs the observer model's own code: differentiated as it is, its rows and the
            # observer's agree to the last bit, so x - x_hat cancels exactly (_error_coordinates); and the
            # one-step map of the RK4 neural ODE meets the plant at four stages, off (x*, u*) when the origin
            # is no equilibrium.
            for i in idx:
                out[i] = _jacobians_at(policies[i], ctx, plant, params, form, eqs[i][1])
            continue
        u_stars = jnp.stack([eqs[i][2] for i in idx])
        batch = jax.vmap(lambda u: _linearize_plant(plant, params, eqs[idx[0]][0], u, form))(u_stars)
        for k, i in enumerate(idx):
            out[i] = _jacobians_at(policies[i], ctx, linear, jax.tree.map(lambda a: a[k], batch), form, eqs[i][1])
    return out


def jacobians(policy: Policy, ctx: Context, plant, params, form: str):
    """Pure-JAX (jit/vmap-able) Jacobian pieces at the origin for a resolved ``form``.

    Returns ``(J, residual, exo_J)``: ``J`` the verdict block (n_z, n_z); ``residual`` F(z*) (continuous) or
    z+ - z* (sampled) on the verdict block; ``exo_J`` the exogenous LSTM block's Jacobian ((0, 0) if none).
    The true plant enters through its linearization at the equilibrium (:func:`jacobians_many`).
    """
    return jacobians_many([policy], ctx, plant, params, [form])[0]


_jacobians_jit = eqx.filter_jit(jacobians)


def linearize(policy: Policy, ctx: Context, plant, params, *, form: str | None = None):
    """:func:`jacobians` as float64 numpy arrays, plus the resolved form: ``(J, residual, exo_J, form)``."""
    form = resolve_form(policy, plant, form)
    J, res, exo = _jacobians_jit(policy, ctx, plant, params, form)
    return np.asarray(J, np.float64), np.asarray(res, np.float64), np.asarray(exo, np.float64), form


def _error_coordinates(policy: Policy, J, xp=np):
    """``J`` in the coordinates (x, x - x_hat, q, ...) for classes with an observer (``T J T``, T = T^-1).

    A similarity: the spectrum is the same. It is there for accuracy: in (x, x_hat, q) the residual's gains
    g(0) D dh_q appear in both the x and the x_hat rows and cancel only in x - x_hat, so for wild weights
    (||J|| ~ 1e6) LAPACK's eigenvalues err by O(1) and a provably stable loop can come out uncertified; in
    (x, e, q) the Youla loop's Jacobian is block triangular with those gains above the diagonal, and
    balancing keeps the eigenvalues accurate.
    """
    if not policy.has_observer:
        return J
    T = np.eye(J.shape[-1])
    T[4:8, :4] = np.eye(4)
    T[4:8, 4:8] = -np.eye(4)
    T = xp.asarray(T, dtype=J.dtype)
    return T @ J @ T


def _margins(eig, form, dt):
    """Margin of each spectrum of ``eig`` (..., n): max Re (continuous) or log(max |lambda|)/dt (sampled);
    NaN for an empty spectrum."""
    eig = np.asarray(eig)
    if eig.shape[-1] == 0:
        return np.full(eig.shape[:-1], np.nan)
    if form == "continuous":
        return np.max(eig.real, axis=-1)
    rho = np.max(np.abs(eig), axis=-1)
    with np.errstate(divide="ignore"):
        return np.where(rho > 0, np.log(np.where(rho > 0, rho, 1.0)) / dt, -np.inf)


def verdict(policy: Policy, J, residual, form: str, dt: float):
    """The host side of the certificate for Jacobians ``J`` (..., n, n) and equilibrium residuals (..., n),
    any leading axes (seeds, grid points): ``(certified, margin, residual_norm)``, float64 arrays of shape
    (...). The eigenvalues come from LAPACK in float64 (``numpy.linalg.eigvals``), in the error coordinates
    of classes with an observer (:func:`_error_coordinates`); a non-finite Jacobian has margin NaN and is
    not certified. ``policy``: the class (its static part will do)."""
    J = np.asarray(J, np.float64)
    lead = J.shape[:-2]
    with np.errstate(over="ignore", invalid="ignore"):  # a wild residual's norm is inf: not certified
        residual_norm = np.linalg.norm(np.asarray(residual, np.float64).reshape(lead + (-1,)), axis=-1)
    flat = J.reshape((-1,) + J.shape[-2:])
    margin = np.full(flat.shape[0], np.nan)
    finite = np.all(np.isfinite(flat), axis=(1, 2))
    if finite.any():
        margin[finite] = _margins(np.linalg.eigvals(_error_coordinates(policy, flat[finite])), form, dt)
    margin = margin.reshape(lead)
    return np.isfinite(margin) & (margin < 0) & (residual_norm <= EQUILIBRIUM_TOL), margin, residual_norm


def certify(policy: Policy, ctx: Context, plant, params, *, form: str | None = None) -> Certificate:
    """Certificate of local exponential stability of the origin of the closed loop (see module docstring)."""
    J, res, exo, form = linearize(policy, ctx, plant, params, form=form)
    dt = plant.dt
    ok, margin, residual = (v[()] for v in verdict(policy, J, res, form, dt))
    eig = (np.linalg.eigvals(_error_coordinates(policy, J)) if np.all(np.isfinite(J))
           else np.full(J.shape[0], np.nan))
    exo_margin = (float(_margins(np.linalg.eigvals(exo), "sampled", dt)) if exo.size and np.all(np.isfinite(exo))
                  else float("nan"))
    return Certificate(bool(ok), float(margin), -float(margin), float(residual), form, eig, exo_margin)


def jacobian_fn(policy_static, ctx: Context, plant, *, form: str):
    """A jit/vmap-able ``(policy_arrays, plant_params) -> (J, residual)`` (:func:`jacobians`' verdict block);
    :func:`verdict` turns a batch of them into margins on the host.

    ``policy_static`` is the non-array part of an ``eqx.partition``-ed policy; ``form`` as :func:`resolve_form`
    (checked here: a continuous form would leave an in-loop LSTM state out of the verdict).
    """
    form = resolve_form(policy_static, plant, form)

    def f(arrays, params):
        J, res, _ = jacobians(eqx.combine(arrays, policy_static), ctx, plant, params, form)
        return J, res

    return f


def empirical_decay_rate(policy: Policy, ctx: Context, plant, params, *, key, n_steps=400, scale=1e-6,
                         n_trials=4):
    """Fit the decay rate [1/s] of ||z(t) - z*|| from small random perturbations of the origin.

    Simulates the closed loop (same step as the rollout) from z* + delta with ||delta|| ~ ``scale`` and fits
    the slope of log||z - z*|| over the second half of the horizon; returns the slowest rate of the trials.
    """
    dtype = ctx.K.dtype
    nc, nd = policy.n_cont, policy.n_disc
    in_loop = policy.disc_in_loop and nd > 0
    x0 = jnp.zeros((4,), dtype)
    disc_star = _fixed_point_disc(policy, x0, nd, dtype) if policy.disc_in_loop else jnp.zeros((nd,), dtype)
    n_z = 4 + nc + (nd if in_loop else 0)

    def simulate(delta):
        carry = (delta[:4], delta[4:4 + nc], disc_star + (delta[4 + nc:] if in_loop else 0.0))

        def body(c, _):
            c1, _ = closed_loop_step(policy, ctx, plant, params, c)
            z = jnp.concatenate([c1[0], c1[1]] + ([c1[2] - disc_star] if in_loop else []))
            return c1, jnp.linalg.norm(z)

        _, norms = jax.lax.scan(body, carry, None, length=n_steps)
        return norms

    deltas = scale * jax.random.normal(key, (n_trials, n_z), dtype)
    norms = np.asarray(jax.jit(jax.vmap(simulate))(deltas), np.float64)
    t = plant.dt * np.arange(1, n_steps + 1)
    half = n_steps // 2
    rates = [-np.polyfit(t[half:], np.log(n[half:]), 1)[0] for n in norms]
    return float(np.min(rates))
