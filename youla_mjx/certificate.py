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

The loop that is simulated is a map in both cases: on the analytic plant one RK4 step of the neural ODE per
sample (``youla_mjx.rollout``). RK4 is stable only for modes with lambda dt inside its stability region
(on the real axis lambda > -2.785/dt, about -111 1/s at dt = 0.025 s), and nothing bounds the observer or LRU
rates of Proposition 1, so an ODE that is certified can still diverge as simulated. The verdict therefore
needs the simulated map too (``map_margin``): in the continuous form the RK4 step of the ODE, whose spectrum
is R(lambda dt) of the ODE's (:func:`_map_margins`); in the sampled form the map is the verdict's own. The
Youla classes keep every mode inside RK4's region by construction (``policies.mode_bound``).

Which state enters the verdict: for the Youla classes (x, x_hat, q). The MAD gate's LSTM is exogenous
(Theorem 1: D may depend on external signals with ||D|| <= 1); because h_q(0) = 0 its state does not move
(x, x_hat, q) at the origin, so the Jacobian is block triangular and the LSTM block's spectrum is reported
apart (``exo_margin``, the stability of the LSTM's own fixed point), not in the verdict. The gate's value
does enter the verdict block -- u = K x_hat + D h_q, so dh_q is scaled by D -- and with a true plant that is
not the observer's model the spectrum depends on it; the loop is therefore linearized at the equilibrium of
the whole state, with the LSTM at its fixed point D* = D(disc*) for x = 0, never one update from zero. For
``residual_lstm`` and ``lstm`` the LSTM state drives u and is part of the verdict, linearized at the same
fixed point.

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
    exo_margin: float        # margin of the exogenous (MAD LSTM) block at its fixed point, nan if none
    map_margin: float        # margin of the simulated one-step map (RK4 of the ODE on the analytic plant)


# the certificate's forms: the ODE's spectrum, or the one-step map's (a sampled-data loop)
FORMS = ("continuous", "sampled")


def _fixed_point_disc(policy: Policy, x, n_disc, dtype):
    disc = jnp.zeros((n_disc,), dtype)
    if n_disc == 0:
        return disc
    return jax.lax.fori_loop(0, _FIXED_POINT_ITERS, lambda _, d: policy.update_disc(d, x), disc)


def resolve_form(policy: Policy, plant, form: str | None = None) -> str:
    """``continuous`` for the analytic plant without an LSTM in the loop, else ``sampled``."""
    if form is None:
        return "continuous" if (plant.continuous and not (policy.disc_in_loop and policy.n_disc)) else "sampled"
    if form not in FORMS:
        raise ValueError(f"unknown certificate form '{form}' (allowed: {', '.join(FORMS)})")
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
    and u at (x*, u*); forward mode, n_x + n_u tangents, the value from the same pass (:func:`_jac_and_value`)."""
    fn = plant.vector_field if form == "continuous" else plant.step
    (px, pu), f0 = _jac_and_value(lambda x, u: fn(params, x, u), (0, 1))(x_star, u_star)
    return f0, px, pu, x_star, u_star


def _jac_and_value(fn, argnums=0):
    """``(jacfwd(fn, argnums), fn)`` of the same arguments, from one forward-mode pass: the value is the
    pass's primal (``has_aux``). A second, separate call of ``fn`` for the value would trace and compile all of
    it once more: XLA does not merge it with the tangents' batched pass, and on the MJX plant ``fn`` is the
    whole pipeline."""

    def value_twice(*args):
        y = fn(*args)
        return y, y

    return jax.jacfwd(value_twice, argnums=argnums, has_aux=True)


def _equilibrium(policy: Policy, ctx: Context):
    """``(x*, disc*, u*)``: the origin, the LSTM state there (its fixed point for x = 0, whether it drives u or
    only the MAD gate) and the control the policy applies there."""
    dtype = ctx.K.dtype
    x0 = jnp.zeros((ctx.K.shape[-1],), dtype)
    nd = policy.n_disc
    disc_star = _fixed_point_disc(policy, x0, nd, dtype)
    disc = policy.update_disc(disc_star, x0) if nd else disc_star
    return x0, disc_star, policy.action(jnp.zeros((policy.n_cont,), dtype), disc, x0, ctx)


def _jacobians_at(policy: Policy, ctx: Context, plant, params, form: str, disc_star):
    dtype = ctx.K.dtype
    nx = ctx.K.shape[-1]
    x0 = jnp.zeros((nx,), dtype)
    nc, nd = policy.n_cont, policy.n_disc
    in_loop = policy.disc_in_loop and nd > 0
    no_exo = jnp.zeros((0, 0), dtype)
    if form == "continuous":
        disc = policy.update_disc(disc_star, x0) if nd else disc_star

        def F(z):
            x, c = z[:nx], z[nx:]
            u = policy.action(c, disc, x, ctx)
            return jnp.concatenate([plant.vector_field(params, x, u), policy.cont_field(c, disc, x, u, ctx)])

        z_star = jnp.zeros((nx + nc,), dtype)
        exo = jax.jacfwd(lambda d: policy.update_disc(d, x0))(disc_star) if nd else no_exo
        J, F_star = _jac_and_value(F)(z_star)
        return J, F_star, exo

    def step(z, d_exo):
        x, c = z[:nx], z[nx:nx + nc]
        d = z[nx + nc:] if in_loop else d_exo
        (x1, c1, d1), _ = closed_loop_step(policy, ctx, plant, params, (x, c, d))
        return jnp.concatenate([x1, c1] + ([d1] if in_loop else [])), d1

    z_star = jnp.concatenate([x0, jnp.zeros((nc,), dtype)] + ([disc_star] if in_loop else []))
    if nd and not in_loop:  # the exogenous LSTM block d -> d1 from the same pass as the verdict block z -> z1
        ((J, _), (_, exo)), (z1, _) = _jac_and_value(step, (0, 1))(z_star, disc_star)
    else:
        (J, _), (z1, _) = _jac_and_value(lambda z: step(z, disc_star))(z_star)
        exo = no_exo
    return J, z1 - z_star, exo


def jacobians_stacked(arrays: Sequence, statics: Sequence, ctx: Context, plant, params, forms: Sequence[str],
                      n: int) -> list:
    """:func:`jacobians` of several classes, each with ``n`` parameter sets (seeds) on one true plant: class i
    is ``eqx.combine(a, statics[i])`` for the slices ``a`` of ``arrays[i]`` along their leading axis of ``n``
    (a class without array leaves is the same policy ``n`` times). Returns one ``(J, residual, exo_J)`` per
    class, each with that leading axis.

    A plant other than the analytic model (MJX) meets the loop once per step (its sampled-data step at
    (x*, u*)), so it is linearized once for all of them: one forward-mode pass, vmapped over every (class,
    seed) pair's (x*, u*) at once -- one batching level, not one for the seeds and another for the classes:
    every level is one more pass over the MJX pipeline's Jacobian when it is traced -- and each closed loop's
    Jacobian is taken through that linearization (:class:`_Linearized`): on the MJX plant, one small Jacobian
    of ``mjx.step`` (n_x + n_u tangents per pair) instead of one per pair with as many tangents as the loop has
    states."""

    def over(fn, *trees):  # fn mapped over the leading axis of n (a class may have no leaf to map)
        return jax.vmap(lambda _, *t: fn(*t))(jnp.arange(n), *trees)

    eqs = [over(lambda a, st=st: _equilibrium(eqx.combine(a, st), ctx), ar) for ar, st in zip(arrays, statics)]
    out = [None] * len(statics)
    linear = _Linearized(plant.dt, plant.continuous, plant.name)
    for form in dict.fromkeys(forms):
        idx = [i for i, f in enumerate(forms) if f == form]
        if plant.runs_model_code or (form == "sampled" and plant.continuous):
            # The analytic plant runs the observer model's own code: differentiated as it is, its rows and the
            # observer's agree to the last bit, so x - x_hat cancels exactly (_error_coordinates); and the
            # one-step map of the RK4 neural ODE meets the plant at four stages, off (x*, u*) when the origin
            # is no equilibrium.
            for i in idx:
                out[i] = over(lambda a, d, i=i: _jacobians_at(eqx.combine(a, statics[i]), ctx, plant, params, form,
                                                              d), arrays[i], eqs[i][1])
            continue
        u_stars = jnp.concatenate([eqs[i][2] for i in idx])  # (len(idx) * n, n_u): class-major
        batch = jax.vmap(lambda u: _linearize_plant(plant, params, eqs[idx[0]][0][0], u, form))(u_stars)
        for k, i in enumerate(idx):
            lin = jax.tree.map(lambda a: a[k * n:(k + 1) * n], batch)
            out[i] = over(lambda a, li, d, i=i: _jacobians_at(eqx.combine(a, statics[i]), ctx, linear, li, form, d),
                          arrays[i], lin, eqs[i][1])
    return out


def jacobians(policy: Policy, ctx: Context, plant, params, form: str):
    """Pure-JAX (jit/vmap-able) Jacobian pieces at the origin for a resolved ``form``.

    Returns ``(J, residual, exo_J)``: ``J`` the verdict block (n_z, n_z); ``residual`` F(z*) (continuous) or
    z+ - z* (sampled) on the verdict block; ``exo_J`` the exogenous LSTM block's Jacobian ((0, 0) if none).
    The true plant enters through its linearization at the equilibrium (:func:`jacobians_stacked`).
    """
    arrays, static = eqx.partition(policy, eqx.is_array)
    out = jacobians_stacked([jax.tree.map(lambda a: a[None], arrays)], [static], ctx, plant, params, [form], 1)
    return jax.tree.map(lambda a: a[0], out[0])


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
    n = policy.n_x
    T = np.eye(J.shape[-1])
    T[n:2 * n, :n] = np.eye(n)
    T[n:2 * n, n:2 * n] = -np.eye(n)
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


def rk4_factor(z):
    """RK4's stability function R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24: one RK4 step of z' = lambda z
    multiplies z by R(lambda dt)."""
    return 1.0 + z * (1.0 + z / 2.0 * (1.0 + z / 3.0 * (1.0 + z / 4.0)))


def _map_margins(eig, form, dt):
    """Margin of the simulated one-step map for spectra ``eig`` (..., n) of the certificate's ``form``.

    Sampled: the spectrum is the map's own. Continuous: the loop is simulated by one RK4 step of the ODE
    per sample; at an equilibrium z* of z' = F(z) the stages all sit at z*, so the RK4 map's Jacobian is
    exactly R(dt J) with J = DF(z*), and its spectrum is R(dt lambda) for the eigenvalues lambda of J
    (spectral mapping). Computed from the ODE's eigenvalues -- accurate in the error coordinates even where
    ||J|| ~ 1e7 and the entries of R(dt J) reach ~1e20 -- not from a second Jacobian."""
    if form != "continuous":
        return _margins(eig, form, dt)
    with np.errstate(over="ignore", invalid="ignore"):
        return _margins(rk4_factor(np.asarray(eig) * dt), "sampled", dt)


def verdict(policy: Policy, J, residual, form: str, dt: float):
    """The host side of the certificate for Jacobians ``J`` (..., n, n) and equilibrium residuals (..., n),
    any leading axes (seeds, grid points): ``(certified, margin, map_margin, residual_norm)``, float64 arrays
    of shape (...). ``margin`` is the ``form``'s and ``map_margin`` that of the loop as simulated
    (:func:`_map_margins`: the RK4 step of the ODE in the continuous form, the same as ``margin`` in the
    sampled one); ``certified`` needs both < 0 and the residual <= ``EQUILIBRIUM_TOL``. The eigenvalues come
    from LAPACK in float64 (``numpy.linalg.eigvals``), in the error coordinates of classes with an observer
    (:func:`_error_coordinates`); a non-finite Jacobian has margins NaN and is not certified. ``policy``: the
    class (its static part will do)."""
    J = np.asarray(J, np.float64)
    lead = J.shape[:-2]
    with np.errstate(over="ignore", invalid="ignore"):  # a wild residual's norm is inf: not certified
        residual_norm = np.linalg.norm(np.asarray(residual, np.float64).reshape(lead + (-1,)), axis=-1)
    flat = J.reshape((-1,) + J.shape[-2:])
    margin = np.full(flat.shape[0], np.nan)
    map_margin = np.full(flat.shape[0], np.nan)
    finite = np.all(np.isfinite(flat), axis=(1, 2))
    if finite.any():
        eig = np.linalg.eigvals(_error_coordinates(policy, flat[finite]))
        margin[finite] = _margins(eig, form, dt)
        map_margin[finite] = _map_margins(eig, form, dt)
    margin, map_margin = margin.reshape(lead), map_margin.reshape(lead)
    certified = (np.isfinite(margin) & (margin < 0) & np.isfinite(map_margin) & (map_margin < 0)
                 & (residual_norm <= EQUILIBRIUM_TOL))
    return certified, margin, map_margin, residual_norm


def certify(policy: Policy, ctx: Context, plant, params, *, form: str | None = None) -> Certificate:
    """Certificate of local exponential stability of the origin of the closed loop (see module docstring)."""
    J, res, exo, form = linearize(policy, ctx, plant, params, form=form)
    dt = plant.dt
    ok, margin, map_margin, residual = (v[()] for v in verdict(policy, J, res, form, dt))
    eig = (np.linalg.eigvals(_error_coordinates(policy, J)) if np.all(np.isfinite(J))
           else np.full(J.shape[0], np.nan))
    exo_margin = (float(_margins(np.linalg.eigvals(exo), "sampled", dt)) if exo.size and np.all(np.isfinite(exo))
                  else float("nan"))
    return Certificate(bool(ok), float(margin), -float(margin), float(residual), form, eig, exo_margin,
                       float(map_margin))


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
    nx = ctx.K.shape[-1]
    x0 = jnp.zeros((nx,), dtype)
    disc_star = _fixed_point_disc(policy, x0, nd, dtype)
    n_z = nx + nc + (nd if in_loop else 0)

    def simulate(delta):
        carry = (delta[:nx], delta[nx:nx + nc], disc_star + (delta[nx + nc:] if in_loop else 0.0))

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
