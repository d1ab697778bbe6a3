"""Stability certificate (issue 3): the Youla classes are certified for every parameter draw, the baselines
are not, and the linearization has the structure Theorem 1 predicts.

All checks run in float64 (``conftest.py``). Random parameter sets are drawn as the CLI does (fresh
initialization, one key per draw), then made wild in two ways: every leaf of every draw multiplied by its own
factor in [1, 10] ("scaled"), or every leaf re-drawn from N(0, s^2) with s in [1, 10] per draw ("redrawn").
A third set, "extreme", is the redrawn one times 10 (weights up to ~1000, ||J|| up to ~1e7): it needs the
certificate's (x, x - x_hat, q) coordinates (``certificate._error_coordinates``). The 200-draw checks run as one ``jit(vmap(certificate.jacobian_fn))`` program per (class, form), eigenvalues on
the host (``certificate.verdict``); MJX compiles
are few (~20 s each on CPU) and their compiled functions are shared through module fixtures.
"""

from __future__ import annotations

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from mujoco import mjx

from youla_mjx import certificate, dynamics, plant as plant_lib
from youla_mjx.model import RIGID_POLE_MODEL, PhysParams
from youla_mjx.plant import MjxPlant
from youla_mjx.policies import make_policy
from youla_mjx.rollout import closed_loop_step

from youla_train.certify_app import CertifyArgs, run

YOULA = ("youla_mad", "youla")
N_DRAWS = 200
N_MJX = 8         # MJX draws (the first N_MJX of the analytic ones)
WILD = ("scaled", "redrawn", "extreme")
# Agreement of the certificate's margin with the slowest mode of Theorem 1 (LAPACK eigenvalues of 72 x 72
# Jacobians whose norm grows with the weights).
MARGIN_ATOL = {"scaled": 1e-7, "redrawn": 1e-7, "extreme": 1e-3}
FAST_MODES = {"rates": (4.0, 12.0), "q_rates": (3.0, 10.0)}  # every controller mode faster than A + g(0) K


# --------------------------------------------------------------------------------------------------------------
# helpers and shared compiled functions


def draw(name, n, seed, how):
    """``(arrays, static)``: ``n`` stacked random parameter sets of class ``name`` (see module docstring).

    "scaled": draw i is a fresh initialization from ``fold_in(PRNGKey(seed), i)`` (eager: ~10 ms a draw,
    where a vmapped initialization compiles for ~10 s), times the factors; "redrawn" needs only the shapes.
    The wild factors and re-drawn leaves come from numpy.
    """
    base = jax.random.PRNGKey(seed)
    rng = np.random.default_rng(seed)
    per_draw = lambda v, a: np.reshape(v, (n,) + (1,) * (a.ndim - 1))
    if how == "scaled":
        pols = [make_policy(name, key=jax.random.fold_in(base, i)) for i in range(n)]
        arrays = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]),
                              *[eqx.filter(p, eqx.is_inexact_array) for p in pols])
        arrays = jax.tree.map(lambda a: a * per_draw(rng.uniform(1.0, 10.0, n), a), arrays)
    elif how == "redrawn":
        pols = [make_policy(name, key=base)]
        s = rng.uniform(1.0, 10.0, n)
        arrays = jax.tree.map(lambda a: per_draw(s, a[None]) * rng.normal(size=(n,) + a.shape),
                              eqx.filter(pols[0], eqx.is_inexact_array))
    else:
        raise ValueError(how)
    return jax.tree.map(jnp.asarray, arrays), eqx.partition(pols[0], eqx.is_inexact_array)[1]


def one(arrays, static, i):
    return eqx.combine(jax.tree.map(lambda a: a[i], arrays), static)


def match_spectra(got, want):
    """Largest distance between two multisets of eigenvalues under their best one-to-one pairing."""
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, (got.shape, want.shape)
    d = np.abs(got[:, None] - want[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(d)
    return float(np.max(d[rows, cols]))


def youla_spectrum(pol, A, B, K, dt):
    """Theorem 1: spec(A + g(0) K) together with Lambda_x and Lambda_q (and conj Lambda_q: q is (Re, Im)), the
    modes as the policy runs them at sample time ``dt`` (``policies.mode_bound``)."""
    a, w = (np.asarray(v) for v in pol.lambda_q(dt))
    return np.concatenate([np.linalg.eigvals(A + B @ K), np.asarray(pol.lambda_x(dt)), a + 1j * w, a - 1j * w])


@pytest.fixture(scope="module")
def mjx_plant(cartpole):
    pl = MjxPlant(cartpole)
    return pl, pl.nominal_params()


@pytest.fixture(scope="module")
def lqr_margin(cartpole, ctx, analytic_plants):
    """The certificate margin of u = K x: the plant modes that every Youla loop contains."""
    return {form: certificate.certify(make_policy("lqr", key=None), ctx, pl, cartpole.phys).margin
            for form, pl in analytic_plants.items()}


@pytest.fixture(scope="module")
def youla_draws():
    """``{(name, how): (arrays, static)}`` for the Youla classes, N_DRAWS each."""
    out = {}
    for i, name in enumerate(YOULA):
        for j, how in enumerate(WILD[:2]):
            out[name, how] = draw(name, N_DRAWS, 10 * i + j, how)
        arrays, static = out[name, "redrawn"]
        out[name, "extreme"] = (jax.tree.map(lambda a: 10.0 * a, arrays), static)
    return out


def margins(static, ctx, plant, form, batched=True):
    """``(arrays, params, simulated=False) -> (margin, residual)``: ``jit([vmap](certificate.jacobian_fn))`` on
    the device, then ``certificate.verdict`` on the host (numpy arrays; 0-d for one draw); ``simulated``: the
    margin of the simulated map (``map_margin``) instead of the form's."""
    f = certificate.jacobian_fn(static, ctx, plant, form=form)
    f = jax.jit(jax.vmap(f, in_axes=(0, None)) if batched else f)

    def g(arrays, params, simulated=False):
        _, margin, map_margin, residual = certificate.verdict(static, *f(arrays, params), form, plant.dt)
        return (map_margin if simulated else margin), residual

    return g


@pytest.fixture(scope="module")
def analytic_margin_fns(ctx, analytic_plants, youla_draws):
    """``{(name, form): margins(...)}`` on the analytic plants, batched over parameter sets."""
    return {(name, form): margins(youla_draws[name, WILD[0]][1], ctx, pl, form)
            for name in YOULA for form, pl in analytic_plants.items()}


@pytest.fixture(scope="module")
def analytic_margins(cartpole, analytic_margin_fns, youla_draws):
    """``{(name, form, how): (margin, residual)}`` numpy arrays over the N_DRAWS draws."""
    out = {}
    for (name, form), f in analytic_margin_fns.items():
        for how in WILD:
            m, r = f(youla_draws[name, how][0], cartpole.phys)
            out[name, form, how] = (np.asarray(m), np.asarray(r))
    return out


@pytest.fixture(scope="module")
def analytic_map_margins(cartpole, ctx, analytic_plants, youla_draws, analytic_margin_fns):
    """``{(name, how, bounded): (map_margin, residual)}``: the margin of the RK4 one-step map of the continuous
    loop over the N_DRAWS draws, with the policy's mode bound at the loop's dt (``bounded``: the compiled
    functions of ``analytic_margin_fns``) and, for the extreme draws, loosened 100x (a context of dt / 100:
    the modes as Proposition 1 alone gives them)."""
    out = {}
    for name in YOULA:
        for how in WILD:
            out[name, how, True] = analytic_margin_fns[name, "continuous"](youla_draws[name, how][0], cartpole.phys,
                                                                             simulated=True)
        loose = margins(youla_draws[name, WILD[0]][1], ctx._replace(dt=ctx.dt / 100), analytic_plants["continuous"],
                        "continuous")
        out[name, "extreme", False] = loose(youla_draws[name, "extreme"][0], cartpole.phys, simulated=True)
    return out


@pytest.fixture(scope="module")
def mjx_margin_fns(ctx, mjx_plant, youla_draws):
    """Lazily jitted MJX ``margins`` per Youla class (one compile each, reused for every draw and model)."""
    cache = {}

    def get(name):
        if name not in cache:
            static = youla_draws[name, WILD[0]][1]
            cache[name] = margins(static, ctx, mjx_plant[0], "sampled", batched=False)
        return cache[name]

    return get


# --------------------------------------------------------------------------------------------------------------
# the paper's claim: certified for every parameter draw


@pytest.mark.parametrize("form", ["continuous", "sampled"])
@pytest.mark.parametrize("name", YOULA)
def test_youla_certified_for_every_draw(name, form, analytic_margins, youla_draws, lqr_margin):
    """100% of 3 x 200 wild draws are certified on the nominal analytic plant (exact equilibrium, margin < 0),
    and the margin is exactly the slowest of the plant modes (u = K x), Lambda_x and Re Lambda_q."""
    for how in WILD:
        margin, residual = analytic_margins[name, form, how]
        assert margin.shape == (N_DRAWS,)
        assert np.all(np.isfinite(margin)) and np.all(margin < 0), (how, np.max(margin))
        np.testing.assert_array_equal(residual, 0.0)
        assert np.all(residual <= certificate.EQUILIBRIUM_TOL)
        arrays, static = youla_draws[name, how]
        eps = static.eps
        slowest_obs = np.max(-eps - jax.nn.softplus(arrays.mu_x), axis=1)
        slowest_q = np.max(-eps - jax.nn.softplus(arrays.mu_re), axis=1)
        want = np.maximum(lqr_margin[form], np.maximum(slowest_obs, slowest_q))
        np.testing.assert_allclose(margin, want, rtol=0, atol=MARGIN_ATOL[how])
        assert np.all(margin <= -eps + MARGIN_ATOL[how])  # Proposition 1: Re(lambda) < -eps for controller modes
    # The draws are wild: factors up to 10 reach the bounds of the softplus parameterization.
    assert np.max(analytic_margins[name, form, "redrawn"][0]) > -eps - 1e-3


@pytest.mark.parametrize("name", YOULA)
def test_the_simulated_rk4_map_is_certified_for_every_draw(name, analytic_map_margins):
    """The loop as simulated on the analytic plant, one RK4 step of the neural ODE per sample, is certified for
    every wild draw too: the policy keeps every mode inside RK4's stability region (``mode_bound``). Without
    the bound, the extreme draws' fast modes leave the region and their simulated loops are unstable."""
    for how in WILD:
        margin, residual = analytic_map_margins[name, how, True]
        assert np.all(np.isfinite(margin)) and np.all(margin < 0), (how, np.max(margin))
        assert np.all(residual <= certificate.EQUILIBRIUM_TOL)
    unbounded, _ = analytic_map_margins[name, "extreme", False]
    assert np.mean(unbounded < 0) < 0.5, np.mean(unbounded < 0)


def test_batched_margins_agree_with_certify(cartpole, ctx, analytic_plants, youla_draws, analytic_margins):
    """The batched Jacobians with ``verdict`` and ``certify`` give one verdict and margin for the same draw."""
    arrays, static = youla_draws["youla_mad", "scaled"]
    for i in range(2):
        cert = certificate.certify(one(arrays, static, i), ctx, analytic_plants["continuous"], cartpole.phys)
        assert cert.certified and cert.form == "continuous"
        np.testing.assert_allclose(cert.margin, analytic_margins["youla_mad", "continuous", "scaled"][0][i],
                                   rtol=1e-12, atol=1e-12)
        assert cert.decay_rate == -cert.margin and cert.equilibrium_residual == 0.0
        assert np.isfinite(cert.exo_margin)
    # Extreme weights: certify agrees with the batched path and the verdict stays right.
    arrays, static = youla_draws["youla_mad", "extreme"]
    want = analytic_margins["youla_mad", "continuous", "extreme"][0]
    for i in range(2):
        cert = certificate.certify(one(arrays, static, i), ctx, analytic_plants["continuous"], cartpole.phys)
        assert cert.certified and abs(cert.margin - want[i]) < MARGIN_ATOL["extreme"]


@pytest.mark.parametrize("name", ["youla_mad", pytest.param("youla", marks=pytest.mark.slow)])
def test_youla_certified_on_mjx(name, cartpole, ctx, mjx_plant, mjx_margin_fns, youla_draws, analytic_margins):
    """Sampled-data form on the MJX true plant: wild draws are certified, with the margins of the exact
    analytic sampled-data loop (MJX and the analytic model are one system for the point-mass pole)."""
    pl, params = mjx_plant
    f = mjx_margin_fns(name)
    for how in WILD[:2]:
        arrays, static = youla_draws[name, how]
        for i in range(N_MJX // 2):
            m, r = f(jax.tree.map(lambda a: a[i], arrays), params)
            assert float(m) < 0 and float(r) <= certificate.EQUILIBRIUM_TOL, (how, i, float(m), float(r))
            # MJX and the model agree to ~1e-12 per step; a wild draw's gains (the MAD gate at its fixed point
            # among them) amplify that in near-degenerate modes at -eps (seen: 2.1e-6)
            np.testing.assert_allclose(float(m), analytic_margins[name, "sampled", how][0][i], rtol=0, atol=1e-5)


def test_model_mismatch_changes_the_certificate(cartpole, ctx, mjx_plant, mjx_margin_fns, analytic_margin_fns,
                                                lqr_margin):
    """The certificate is computed on the true plant: an MJX plant with pole_mass x 3 (the MJCF edited by
    ``plant.scale_mjmodel``; the observer keeps the nominal model) has another margin, the one of the
    analytic sampled-data loop with the same change."""
    pl, nominal = mjx_plant
    heavy = mjx.put_model(plant_lib.scale_mjmodel(cartpole, {"pole_mass": 3.0}))  # same compiled program
    f = mjx_margin_fns("youla_mad")
    pol = make_policy("youla_mad", key=jax.random.PRNGKey(3), **FAST_MODES)
    arrays = eqx.filter(pol, eqx.is_inexact_array)
    m_nom, r_nom = (float(v) for v in f(arrays, nominal))
    m_heavy, r_heavy = (float(v) for v in f(arrays, heavy))
    # Nominal: every controller mode is faster, so the margin is the plant's under u = K x.
    np.testing.assert_allclose(m_nom, lqr_margin["sampled"], rtol=0, atol=1e-7)
    assert r_nom == 0.0 and r_heavy == 0.0  # the origin stays an equilibrium
    assert abs(m_heavy - m_nom) > 0.1, (m_nom, m_heavy)
    heavy_phys = PhysParams(*(float(v) for v in plant_lib.scale_phys(cartpole.phys, {"pole_mass": 3.0})))
    batch = jax.tree.map(lambda a: jnp.broadcast_to(a, (N_DRAWS,) + a.shape), arrays)  # the compiled batch size
    m_analytic = float(analytic_margin_fns["youla_mad", "sampled"](batch, heavy_phys)[0][0])
    np.testing.assert_allclose(m_heavy, m_analytic, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(ctx.phys.pole_mass, cartpole.phys.pole_mass)


# --------------------------------------------------------------------------------------------------------------
# baselines are not certified by construction


def test_residual_mlp_not_certified_for_wild_weights(cartpole, ctx, analytic_plants):
    """residual_mlp: with wild weights the origin is no equilibrium (biases), and even with the biases removed
    the linearization is unstable for many draws: stability is not built in."""
    pl = analytic_plants["continuous"]
    arrays, static = draw("residual_mlp", N_DRAWS, 5, "redrawn")
    f = margins(static, ctx, pl, "continuous")
    margin, residual = f(arrays, cartpole.phys)
    certified = (margin < 0) & (residual <= certificate.EQUILIBRIUM_TOL)
    assert certified.mean() < 1.0
    assert np.all(residual > certificate.EQUILIBRIUM_TOL)
    assert np.mean(margin > 0) > 0.1

    no_bias = eqx.tree_at(lambda a: [layer.bias for layer in a.net.layers], arrays,
                          [jnp.zeros_like(layer.bias) for layer in arrays.net.layers])
    margin, residual = f(no_bias, cartpole.phys)
    np.testing.assert_array_equal(residual, 0.0)
    assert 0.1 < np.mean(margin > 0) < 1.0

    # Scaled (the CLI's S x init): the biases alone break the equilibrium for every draw.
    arrays, _ = draw("residual_mlp", 50, 6, "scaled")
    margin, residual = (np.asarray(v) for v in f(arrays, cartpole.phys))
    assert np.all(residual > certificate.EQUILIBRIUM_TOL)


# --------------------------------------------------------------------------------------------------------------
# the structure of the linearization


@pytest.mark.parametrize("name", YOULA)
def test_continuous_spectrum_is_theorem_1(name, cartpole, ctx, analytic_plants):
    """With the MAD gate held, the closed-loop Jacobian at the origin has exactly the eigenvalues of
    A + g(0) K, Lambda_x and Lambda_q (continuous time), also for wild weights."""
    A, B = dynamics.linearize(cartpole.phys)
    K = np.asarray(ctx.K)
    for i in range(4):
        pol = make_policy(name, key=jax.random.PRNGKey(i))
        if i >= 2:
            arrays, static = draw(name, 1, 40 + i, "scaled")
            pol = one(arrays, static, 0)
        J, res, _, form = certificate.linearize(pol, ctx, analytic_plants["continuous"], cartpole.phys)
        assert form == "continuous" and J.shape == (4 + pol.n_cont,) * 2
        np.testing.assert_array_equal(res, 0.0)
        want = youla_spectrum(pol, A, B, K, ctx.dt)
        assert match_spectra(np.linalg.eigvals(J), want) <= 1e-7 * np.max(np.abs(want))


def test_spectrum_does_not_depend_on_the_gate(cartpole, ctx, analytic_plants):
    """Whatever value the MAD gate's LSTM state holds, the spectrum is that of Theorem 1: D enters the
    Jacobian only through D dh_q, which couples (q, x - x_hat) into x but never x into (q, x - x_hat)."""
    pl = analytic_plants["continuous"]
    A, B = dynamics.linearize(cartpole.phys)
    pol = make_policy("youla_mad", key=jax.random.PRNGKey(0))
    z0 = jnp.zeros(4 + pol.n_cont)

    @jax.jit
    def jac(disc):
        def field(z):
            x, c = z[:4], z[4:]
            u = pol.action(c, disc, x, ctx)
            return jnp.concatenate([pl.vector_field(cartpole.phys, x, u), pol.cont_field(c, disc, x, u, ctx)])
        return jax.jacfwd(field)(z0)

    want = youla_spectrum(pol, A, B, np.asarray(ctx.K), ctx.dt)
    rng = np.random.default_rng(0)
    jacs = [np.asarray(jac(jnp.asarray(rng.normal(size=pol.n_disc) * 3))) for _ in range(3)]
    assert np.max(np.abs(jacs[0] - jacs[1])) > 1e-3  # the gate does change the Jacobian ...
    for J in jacs:                                    # ... but not its spectrum
        assert match_spectra(np.linalg.eigvals(J), want) <= 1e-7 * np.max(np.abs(want))


@pytest.mark.parametrize("form", [pytest.param("continuous", marks=pytest.mark.slow), "sampled"])
def test_mad_lstm_block_is_exogenous(form, cartpole, ctx, analytic_plants):
    """youla_mad: the Jacobian of the full one-step map over (x, cont, lstm_state) is block lower triangular:
    the LSTM state does not move (x, x_hat, q) at the origin (h_q(0) = 0), while x drives the LSTM. The
    verdict block is the certificate's, and the LSTM block's spectrum is reported apart (exo_margin)."""
    pl = analytic_plants[form]
    pol = make_policy("youla_mad", key=jax.random.PRNGKey(1))
    nz = 4 + pol.n_cont

    @jax.jit
    def full_jacobian(disc):
        def step(z):
            (x1, c1, d1), _ = closed_loop_step(pol, ctx, pl, cartpole.phys, (z[:4], z[4:nz], z[nz:]))
            return jnp.concatenate([x1, c1, d1])
        return jax.jacfwd(step)(jnp.concatenate([jnp.zeros(nz), disc]))

    cert = certificate.certify(pol, ctx, analytic_plants["sampled"], cartpole.phys, form="sampled")
    J_cert, _, exo_cert, _ = certificate.linearize(pol, ctx, analytic_plants["sampled"], cartpole.phys, form="sampled")
    disc_star = np.asarray(certificate._fixed_point_disc(pol, jnp.zeros(4), pol.n_disc, jnp.float64))
    rng = np.random.default_rng(2)
    for fixed, disc in [(True, disc_star), (False, rng.normal(size=pol.n_disc))]:
        J = np.asarray(full_jacobian(jnp.asarray(disc)))
        assert J.shape == (nz + pol.n_disc,) * 2
        np.testing.assert_array_equal(J[:nz, nz:], 0.0)       # LSTM state does not move (x, x_hat, q)
        assert np.max(np.abs(J[nz:, :4])) > 1e-3              # x drives the LSTM: triangular, not diagonal
        np.testing.assert_array_equal(J[nz:, 4:nz], 0.0)      # the LSTM reads x only
        if form == "sampled" and fixed:   # the certificate linearizes at the LSTM's fixed point
            np.testing.assert_allclose(J[:nz, :nz], J_cert, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(J[nz:, nz:], exo_cert, rtol=1e-13, atol=1e-15)
    assert cert.certified and cert.eigenvalues.shape == (nz,)
    rho_exo = np.max(np.abs(np.linalg.eigvals(exo_cert)))
    assert np.isfinite(cert.exo_margin)
    np.testing.assert_allclose(cert.exo_margin, np.log(rho_exo) / cartpole.dt, rtol=1e-12)
    np.testing.assert_allclose(cert.margin, np.log(np.max(np.abs(np.linalg.eigvals(J_cert)))) / cartpole.dt,
                               rtol=1e-12)


def _gated_mad(ctx):
    """A youla_mad policy whose LSTM moves far from zero before it settles: with x = 0 its gate is
    D = +0.81 one update from zero and D* = -0.99 at the fixed point (forget and output gates open, the cell
    state accumulates to ~10x its first value and the read-out flips sign)."""
    pol = make_policy("youla_mad", key=jax.random.PRNGKey(0))
    H = pol.mad.hidden
    bias = np.concatenate([np.full(H, 3.0), np.full(H, 3.0), np.full(H, 0.2), np.full(H, 5.0)])  # i, f, g, o
    pol = eqx.tree_at(lambda p: (p.mad.cell.bias, p.mad.cell.weight_hh, p.mad.readout.weight, p.mad.readout.bias),
                      pol, (jnp.asarray(bias), jnp.zeros((4 * H, H)), jnp.full((1, H), -0.3), jnp.asarray([2.0])))
    zero = jnp.zeros(4)
    one_step = float(pol.gate(pol.update_disc(jnp.zeros(pol.n_disc), zero))[0])
    star = float(pol.gate(certificate._fixed_point_disc(pol, zero, pol.n_disc, jnp.float64))[0])
    return pol, one_step, star


def _youla_with_gate(mad, D):
    """The Youla policy of ``mad``'s observer and LRU with the gate frozen at ``D``: h scaled by D."""
    y = make_policy("youla", key=jax.random.PRNGKey(0))
    h = eqx.tree_at(lambda m: m.layers[-1].weight, mad.h, mad.h.layers[-1].weight * D)
    return eqx.tree_at(lambda q: (q.mu_x, q.mu_re, q.mu_im, q.B_q, q.h, q.r), y,
                       (mad.mu_x, mad.mu_re, mad.mu_im, mad.B_q, h, mad.r))


def test_mad_is_linearized_at_the_lstm_fixed_point(cartpole, ctx, analytic_plants):
    """Under model mismatch the MAD gate's value enters the spectrum (u = K x_hat + D h_q): the certificate
    of youla_mad is that of the loop with D frozen at its fixed point D*, not at its value one update from
    zero, and the two verdicts differ on a plant where only one of them holds. The LSTM's own fixed point is
    reported (exo_margin: log of the spectral radius of the cell's Jacobian there, / dt)."""
    pol, one_step, star = _gated_mad(ctx)
    assert one_step > 0.8 and star < -0.9
    pl = analytic_plants["continuous"]
    found = []
    mad = eqx.tree_at(lambda p: p.h.layers[-1].weight, pol, pol.h.layers[-1].weight * 100.0)  # strong residual
    for name, factor in (("cart_mass", 2.0), ("gear", 0.5), ("pole_length", 2.0), ("cart_mass", 0.5)):
        params = jax.tree.map(jnp.asarray, cartpole.phys._replace(**{name: getattr(cartpole.phys, name) * factor}))
        cert = certificate.certify(mad, ctx, pl, params)
        at_star = certificate.certify(_youla_with_gate(mad, star), ctx, pl, params)
        at_one = certificate.certify(_youla_with_gate(mad, one_step), ctx, pl, params)
        np.testing.assert_allclose(cert.margin, at_star.margin, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(cert.map_margin, at_star.map_margin, rtol=1e-6, atol=1e-9)
        assert cert.certified == at_star.certified
        assert abs(cert.margin - at_one.margin) > 1e-3, (name, factor)  # D enters the mismatched spectrum
        if at_star.certified != at_one.certified:
            found.append((name, factor))
    assert found == [("cart_mass", 2.0), ("gear", 0.5)], found  # seen: margin +1.0 and +1.2 1/s at D*, < 0 at D
    cert = certificate.certify(pol, ctx, pl, cartpole.phys)
    cell = jax.jacfwd(lambda d: pol.update_disc(d, jnp.zeros(4)))(
        certificate._fixed_point_disc(pol, jnp.zeros(4), pol.n_disc, jnp.float64))
    np.testing.assert_allclose(cert.exo_margin, np.log(np.max(np.abs(np.linalg.eigvals(cell)))) / cartpole.dt,
                               rtol=1e-10)


def test_the_rk4_map_is_in_the_verdict(cartpole, ctx, analytic_plants):
    """The analytic loop is simulated by RK4 at dt = 0.025 s. A Youla draw with observer and LRU modes of
    300-400 1/s (lambda dt ~ -8, outside RK4's stability region) and the policy's mode bound loosened 100x
    (a context of dt / 100): its ODE is certified, its RK4 map is not, so the loop is not certified -- and
    simulated, a small perturbation grows. With the bound at the loop's own dt the same parameters run modes
    of at most ``mode_bound(dt)``: both verdicts hold and the simulated perturbation decays."""
    pl = analytic_plants["continuous"]
    pol = make_policy("youla", key=jax.random.PRNGKey(0), rates=(300.0, 400.0), q_rates=(300.0, 400.0))
    loose = ctx._replace(dt=ctx.dt / 100)
    cert = certificate.certify(pol, loose, pl, cartpole.phys)
    assert cert.margin < 0 and cert.map_margin > 0 and not cert.certified
    # the map margin, from R(lambda dt) of the ODE's spectrum, is that of the RK4 map linearized directly
    direct = certificate.certify(pol, loose, pl, cartpole.phys, form="sampled")
    assert direct.form == "sampled" and direct.map_margin == direct.margin
    np.testing.assert_allclose(cert.map_margin, direct.margin, rtol=1e-9)
    rate = certificate.empirical_decay_rate(pol, loose, pl, cartpole.phys, key=jax.random.PRNGKey(1), n_steps=10,
                                            scale=1e-30)  # grows ~300x a step: stays linear
    assert rate < 0  # it grows, as the map margin says
    np.testing.assert_allclose(-rate, cert.map_margin, rtol=0.05)
    bounded = certificate.certify(pol, ctx, pl, cartpole.phys)
    assert bounded.certified and bounded.margin < 0 and bounded.map_margin < 0
    np.testing.assert_allclose(bounded.map_margin, certificate.certify(pol, ctx, pl, cartpole.phys,
                                                                       form="sampled").margin, rtol=1e-9)
    rate = certificate.empirical_decay_rate(pol, ctx, pl, cartpole.phys, key=jax.random.PRNGKey(1))
    assert rate == pytest.approx(-bounded.map_margin, rel=0.07)


@pytest.mark.parametrize("name", ["residual_lstm", "lstm"])
def test_lstm_state_is_in_the_verdict(name, cartpole, ctx, analytic_plants):
    """residual_lstm / lstm: the LSTM state drives u, so the verdict's Jacobian includes it (sampled form,
    linearized at the cell's fixed point for x = 0); a continuous form is refused."""
    pol = make_policy(name, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="LSTM state in the loop"):
        certificate.resolve_form(pol, analytic_plants["continuous"], "continuous")
    assert certificate.resolve_form(pol, analytic_plants["continuous"]) == "sampled"
    J, res, exo, form = certificate.linearize(pol, ctx, analytic_plants["sampled"], cartpole.phys)
    n = 4 + pol.n_disc
    assert form == "sampled" and J.shape == (n, n) and exo.size == 0
    assert np.max(np.abs(J[:4, 4:])) > 1e-4   # the LSTM state moves the plant
    assert np.max(np.abs(J[4:, :4])) > 1e-4   # and the plant moves the LSTM
    cert = certificate.certify(pol, ctx, analytic_plants["sampled"], cartpole.phys)
    assert cert.eigenvalues.shape == (n,) and np.isnan(cert.exo_margin)
    # At the cell's fixed point for x = 0 the read-out is not 0 (biases): the origin is no equilibrium of
    # the loop, so the baseline is not certified even at default weights.
    assert cert.equilibrium_residual > certificate.EQUILIBRIUM_TOL and not cert.certified
    np.testing.assert_allclose(np.linalg.norm(res), cert.equilibrium_residual, rtol=1e-12)


def test_resolve_form(cartpole, ctx, analytic_plants, mjx_plant):
    pol = make_policy("youla_mad", key=jax.random.PRNGKey(0))
    assert certificate.resolve_form(pol, analytic_plants["continuous"]) == "continuous"
    assert certificate.resolve_form(pol, analytic_plants["sampled"]) == "sampled"
    assert certificate.resolve_form(pol, mjx_plant[0]) == "sampled"
    with pytest.raises(ValueError, match="allowed: continuous, sampled"):
        certificate.resolve_form(pol, analytic_plants["continuous"], "discrete")
    with pytest.raises(ValueError, match="sampled-data"):
        certificate.resolve_form(pol, mjx_plant[0], "continuous")
    with pytest.raises(ValueError, match="LSTM state in the loop"):
        _, static = eqx.partition(make_policy("lstm", key=jax.random.PRNGKey(0)), eqx.is_inexact_array)
        certificate.jacobian_fn(static, ctx, analytic_plants["continuous"], form="continuous")


STACKED = ("youla_mad", "residual_mlp", "lstm", "lqr")  # exogenous LSTM block; u* != 0; LSTM in the loop; no leaves


def _loop_jacobians(pol, ctx, plant, params):
    """The sampled-form ``(J, residual, exo_J)`` of one closed loop, straight through the true plant: one
    ``jax.jacfwd`` of the whole one-step map per block and the map called again for the residual (the
    reference for :func:`certificate.jacobians_stacked`, which linearizes the plant once for all loops and
    takes each Jacobian and value from one pass)."""
    nx, nc, nd = ctx.K.shape[-1], pol.n_cont, pol.n_disc
    in_loop = pol.disc_in_loop and nd > 0
    d_star = certificate._fixed_point_disc(pol, jnp.zeros(nx), nd, jnp.float64)

    def step(z, d):
        d = z[nx + nc:] if in_loop else d
        (x1, c1, d1), _ = closed_loop_step(pol, ctx, plant, params, (z[:nx], z[nx:nx + nc], d))
        return jnp.concatenate([x1, c1] + ([d1] if in_loop else [])), d1

    z_star = jnp.concatenate([jnp.zeros(nx + nc)] + ([d_star] if in_loop else []))
    J = jax.jacfwd(lambda z: step(z, d_star)[0])(z_star)
    exo = jax.jacfwd(lambda d: step(z_star, d)[1])(d_star) if nd and not in_loop else jnp.zeros((0, 0))
    return J, step(z_star, d_star)[0] - z_star, exo


@pytest.mark.parametrize("which", ["linearized", "as_is", pytest.param("mjx", marks=pytest.mark.slow)])
def test_stacked_jacobians_equal_each_loop_on_its_own(which, cartpole, ctx, mjx_plant, analytic_plants):
    """``jacobians_stacked`` of four classes x two seeds (scaled wild draws: a biased residual, so u* != 0 and
    the residual is not zero) equals every loop's Jacobian, residual and exogenous LSTM block taken on its
    own straight through the true plant, in float64. A plant that does not run the observer's code (MJX;
    "linearized": the analytic sampled plant flagged so, which takes MJX's path at a fraction of its compile)
    is linearized once, vmapped over all eight (class, seed) pairs, and each loop's Jacobian is taken through
    that linearization; "as_is": the analytic plant, differentiated as it is. The MJX case compiles for
    ~2.5 minutes on the 2-core CPU (slow)."""
    plant, params = {"mjx": mjx_plant, "as_is": (analytic_plants["sampled"], cartpole.phys),
                     "linearized": (dataclasses.replace(analytic_plants["sampled"], runs_model_code=False),
                                    cartpole.phys)}[which]
    n = 2
    draws = [draw(name, n, 50 + k, "scaled") for k, name in enumerate(STACKED)]
    arrays, statics = [a for a, _ in draws], [st for _, st in draws]
    assert not jax.tree.leaves(arrays[-1])  # lqr: the same policy n times

    @jax.jit
    def both(arrays):
        got = certificate.jacobians_stacked(arrays, statics, ctx, plant, params, ["sampled"] * len(STACKED), n)
        want = [jax.vmap(lambda a, st=st: _loop_jacobians(eqx.combine(a, st), ctx, plant, params))(ar)
                if jax.tree.leaves(ar) else jax.tree.map(lambda v: jnp.stack([v] * n),
                                                         _loop_jacobians(eqx.combine(ar, st), ctx, plant, params))
                for ar, st in zip(arrays, statics)]
        return got, want

    got, want = both(arrays)
    for name, g, w in zip(STACKED, got, want):
        for part, a, b in zip(("J", "residual", "exo"), g, w):
            assert a.shape == b.shape and a.shape[0] == n, (name, part, a.shape, b.shape)
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * max(1.0, float(np.max(np.abs(b), initial=0))),
                                       err_msg=f"{name} {part}")
    assert float(np.max(np.abs(got[1][1]))) > 1e-3   # the biased residual is off the origin: u* != 0 was used
    assert got[0][2].shape[-1] > 0 and got[2][2].shape[-1] == 0  # youla_mad's exogenous block; lstm's in the loop


def test_lqr_certificate_is_the_linear_design(cartpole, ctx, analytic_plants, lqr_margin):
    """u = K x: continuous margin = max Re eig(A + g(0) K); sampled = log rho(d/dx RK4 step(x, K x)) / dt."""
    A, B = dynamics.linearize(cartpole.phys)
    K = np.asarray(ctx.K)
    np.testing.assert_allclose(lqr_margin["continuous"], np.max(np.linalg.eigvals(A + B @ K).real), rtol=1e-12)
    Phi = jax.jacfwd(lambda x: dynamics.rk4_step(x, ctx.K @ x, cartpole.dt, cartpole.phys))(jnp.zeros(4))
    rho = np.max(np.abs(np.linalg.eigvals(np.asarray(Phi))))
    np.testing.assert_allclose(lqr_margin["sampled"], np.log(rho) / cartpole.dt, rtol=1e-12)


# --------------------------------------------------------------------------------------------------------------
# empirical check beside the eigenvalues


@pytest.mark.parametrize("name", YOULA + ("lqr",))
def test_empirical_decay_matches_margin_analytic(name, cartpole, ctx, analytic_plants):
    """From small random perturbations of the origin, the fitted decay rate is -margin (continuous form)."""
    pol = make_policy(name, key=jax.random.PRNGKey(0))
    cert = certificate.certify(pol, ctx, analytic_plants["continuous"], cartpole.phys)
    rate = certificate.empirical_decay_rate(pol, ctx, analytic_plants["continuous"], cartpole.phys,
                                            key=jax.random.PRNGKey(1))
    assert cert.certified
    assert rate == pytest.approx(cert.decay_rate, rel=0.07)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) for n in ("youla_mad", "youla", "lqr")])
def test_empirical_decay_matches_margin_mjx(name, cartpole, ctx, mjx_plant, mjx_margin_fns):
    """The same on the MJX true plant (sampled data)."""
    pl, params = mjx_plant
    pol = make_policy(name, key=jax.random.PRNGKey(0))
    if name == "lqr":
        margin = certificate.certify(pol, ctx, pl, params).margin
    else:
        margin = float(mjx_margin_fns(name)(eqx.filter(pol, eqx.is_inexact_array), params)[0])
    rate = certificate.empirical_decay_rate(pol, ctx, pl, params, key=jax.random.PRNGKey(1))
    assert margin < 0
    assert rate == pytest.approx(-margin, rel=0.07)


# --------------------------------------------------------------------------------------------------------------
# the `youla certify` application


def test_certify_app_youla_mad_wild_weights(capsys):
    out = run(CertifyArgs(policy="youla_mad", random=20, scale=10.0))
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == out
    assert set(out) == {"policy", "plant", "form", "n", "scale", "fraction_certified", "worst_margin",
                        "median_margin", "worst_map_margin", "median_map_margin", "max_equilibrium_residual",
                        "n_params", "observer_model"}
    assert out["fraction_certified"] == 1.0
    assert out["worst_map_margin"] < 0 and out["median_map_margin"] <= out["worst_map_margin"]
    assert out["policy"] == "youla_mad" and out["plant"] == "analytic" and out["form"] == "continuous"
    assert out["n"] == 20 and out["scale"] == 10.0 and out["n_params"] > 7000
    assert out["worst_margin"] < 0 and out["median_margin"] <= out["worst_margin"]
    assert out["max_equilibrium_residual"] == 0.0 and out["observer_model"] is None


def test_certify_app_residual_mlp_wild_weights(capsys):
    out = run(CertifyArgs(policy="residual_mlp", random=20, scale=10.0))
    assert out["fraction_certified"] < 1.0
    assert out["max_equilibrium_residual"] > certificate.EQUILIBRIUM_TOL


def test_certify_app_lqr_both_forms(capsys, lqr_margin):
    """No parameters: N identical loops; --form sampled is the sampled-data loop (u held over dt)."""
    for form in ("continuous", "sampled"):
        out = run(CertifyArgs(policy="lqr", random=3, form=form))
        assert out["form"] == form and out["fraction_certified"] == 1.0 and out["n_params"] == 0
        assert out["worst_margin"] == pytest.approx(lqr_margin[form], abs=1e-12)
        if form == "sampled":   # the sampled-data loop is itself the simulated map
            assert out["worst_map_margin"] == out["worst_margin"]


@pytest.mark.parametrize("kwargs,field", [
    ({"policy": "nope"}, "policy"),
    ({"policy": "youla", "plant": "brax"}, "plant"),
    ({"policy": "youla", "form": "discrete"}, "form"),
    ({"policy": "youla", "plant": "mjx", "form": "continuous"}, "form"),
    ({"policy": "lstm", "form": "continuous"}, "form"),
    ({"policy": "youla", "random": 0}, "random"),
    ({"policy": "youla", "random": 2.5}, "random"),
    ({"policy": "youla", "scale": 0.0}, "scale"),
    ({"policy": "youla", "scale": -1.0}, "scale"),
    ({"policy": "youla", "scale": float("nan")}, "scale"),
    ({"policy": "youla", "scale": float("inf")}, "scale"),
    ({"policy": "youla", "seed": -1}, "seed"),
    ({"policy": "youla", "model": "/nonexistent.xml"}, "model"),
    ({"policy": "youla", "observer_model": "/nonexistent.xml"}, "observer_model"),
    ({"policy": "youla", "observer_model": RIGID_POLE_MODEL}, "observer_model"),
])
def test_certify_app_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}: ") as err:
        run(CertifyArgs(**kwargs))
    assert "\n" not in str(err.value)


# --------------------------------------------------------------------------------------------------------------
# the identified model in the observer (issue 21)

TRUE_SCALES = dict(cart_mass=2.0, gear=0.5, pole_length=0.8)


@pytest.mark.parametrize("common", [1.0, 1.7])
def test_an_exactly_identified_observer_restores_the_nominal_block_triangular_spectrum(common, cartpole,
                                                                                         analytic_plants):
    """Theorem 1 on a mismatched true plant: with the observer's model equal to the plant's and K = LQR of
    it, the closed loop's eigenvalues are spec(A + B K_id) with Lambda_x and Lambda_q (eq. (CL_e_proof): the
    error obeys e_dot = s(e) again). ``common``: the identified model off the truth by a common factor of
    cart mass, pole mass, damping and gear (the direction no data identify): the same dynamics, the same
    spectrum. With the nominal observer the spectrum is another one."""
    from youla_mjx.policies import Context

    true_phys = plant_lib.scale_phys(cartpole.phys, TRUE_SCALES)
    ident = plant_lib.scale_phys(cartpole.phys, {**TRUE_SCALES, "cart_mass": 2.0 * common, "gear": 0.5 * common,
                                                 "pole_mass": common, "damping": common})
    K_id = np.asarray(dynamics.lqr_gain(ident))
    ctx_id = Context(jnp.asarray(K_id), PhysParams(*(jnp.asarray(v) for v in ident)), float(cartpole.dt))
    A, B = dynamics.linearize(true_phys)
    pl = analytic_plants["continuous"]
    pol = make_policy("youla", key=jax.random.PRNGKey(3))
    J, _, _, form = certificate.linearize(pol, ctx_id, pl, true_phys, form="continuous")
    want = youla_spectrum(pol, np.asarray(A), np.asarray(B), K_id, cartpole.dt)
    assert match_spectra(np.linalg.eigvals(J), want) < 1e-8
    K_nom = np.asarray(dynamics.lqr_gain(cartpole.phys))
    ctx_nom = Context(jnp.asarray(K_nom), PhysParams(*(jnp.asarray(v) for v in cartpole.phys)), float(cartpole.dt))
    J_nom, _, _, _ = certificate.linearize(pol, ctx_nom, pl, true_phys, form="continuous")
    assert match_spectra(np.linalg.eigvals(J_nom), youla_spectrum(pol, np.asarray(A), np.asarray(B), K_nom,
                                                                  cartpole.dt)) > 1e-2


def test_certify_app_observer_model_is_the_observers_and_ks_model(cartpole, tmp_path, capsys):
    """True plant gear x0.5 (its MJCF written as `youla identify` writes an identified model): Youla draws
    with the nominal model in the observer are not all certified there, with the plant's own model
    (--observer-model) they all are."""
    from youla_mjx import identify

    true_xml = tmp_path / "gear_half.xml"
    true_xml.write_text(identify.identified_mjcf(cartpole, {"gear": 0.5}))
    common = dict(policy="youla", random=8, model=true_xml)
    nominal = run(CertifyArgs(**common, observer_model=cartpole.path))
    exact = run(CertifyArgs(**common, observer_model=true_xml))
    assert nominal["observer_model"] == str(cartpole.path) and exact["observer_model"] == str(true_xml)
    assert nominal["fraction_certified"] < 1.0 and nominal["worst_margin"] > 0
    assert exact["fraction_certified"] == 1.0 and exact["worst_margin"] < 0
    assert exact == {**run(CertifyArgs(**common)), "observer_model": str(true_xml)}  # default: --model's
