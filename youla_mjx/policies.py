"""Policy classes: residual Youla (+ MAD) of Proposition 1 and baselines of matched size.

Every policy is an immutable ``equinox.Module`` whose array leaves are exactly its trainable parameters
(``K`` and the observer's nominal model travel in a :class:`Context`, never in the parameters). A policy
has internal state in two parts:

* ``cont``: shape ``(n_cont,)``, the *continuous-time* controller state (for the Youla classes
  ``(x_hat, Re q, Im q)``), integrated by RK4 together with the plant in the paper's neural ODE
  (:meth:`Policy.cont_field`) or advanced over one sample in sampled-data form (:meth:`Policy.cont_step`);
* ``disc``: shape ``(n_disc,)``, the *discrete* state of an LSTM cell, ``(h, c)``, updated once per control
  step from the measured x (:meth:`Policy.update_disc`), never inside RK stages.

One control step k of either closed loop (``youla_mjx.rollout``) is::

    disc_k = update_disc(disc_{k-1}, x_k)
    u      = action(cont, disc_k, x)                           # evaluated at each RK stage (continuous)
    continuous:   d(x, cont)/dt = (f(x) + g(x) u, cont_field(cont, disc_k, x, u))   integrated by RK4
    sampled data: x_{k+1} = plant.step(x_k, u_k);  cont_{k+1} = cont_step(cont_k, disc_k, x_k, u_k, dt)

Sampled-data discretization of the Youla controller (documented choice). With F_dt the *nominal analytic*
model's RK4 one-step prediction from the measured x_k and the held u_k, and e = x - x_hat,

    x_hat_{k+1} = F_dt(x_k, u_k) + exp(Lambda_x dt) (x_hat_k - x_k),
    q_{k+1}     = exp(Lambda_q dt) q_k + (exp(Lambda_q dt) - 1) / Lambda_q * Gamma B_q e_k   (zero-order hold),

so that e_{k+1} = exp(Lambda_x dt) e_k exactly whenever the plant equals the model (the Youla structure of
Theorem 1 holds step by step), and the diagonal q-modes are the exact ZOH discretization of eq. (LRU_b).
"""

import abc
import dataclasses
import math
from typing import Callable, ClassVar, NamedTuple, final

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from youla_mjx import system as system_lib

# The cart-pole's state and input sizes: the policies' defaults (a system gives its own, ``System.n_x``).
N_X = 4
N_U = 1
TARGET_PARAMS = 7300
# Fixed output gain [N] of every learned network (all classes alike): with the last layer started small
# (x 0.1) the initial residual is ~1 N, and Adam's per-parameter steps of ~lr move the force by newtons
# rather than tenths of a newton per epoch (the loss this gives: docs/benchmarks.md, "Design constants").
U_SCALE = 10.0
# RK4's stability region {z : |1 + z + z^2/2 + z^3/6 + z^4/24| <= 1} contains the closed left half-disk of
# radius 2.6156 (computed on a polar grid of 20001 angles); the Youla modes are kept in the square
# {-R/sqrt(2) <= Re(lambda) dt < 0, |Im(lambda)| dt <= R/sqrt(2)} with R = RK4_RADIUS inside it.
RK4_RADIUS = 2.5


def mode_bound(dt: float) -> float:
    """The largest |Re lambda| and |Im lambda| [1/s] of a controller mode whose RK4 step over ``dt`` is
    stable (:data:`RK4_RADIUS`): 70.7 1/s at dt = 0.025 s."""
    return RK4_RADIUS / (math.sqrt(2.0) * dt)


class Context(NamedTuple):
    """What a policy needs besides its parameters: ``K`` shape ``(n_u, n_x)`` (u = K x stabilizes the
    linearization), ``phys``, the parameters of the observer's *nominal* analytic model (never the true
    plant's): ``PhysParams`` of the hand-written cart-pole or the derived model's ``mjx.Model``
    (``youla_mjx.system.vector_field`` runs either), and ``dt``, the control sample time [s] of the
    simulated loop."""

    K: jnp.ndarray
    phys: object
    dt: float


def make_context(model, dtype=None, analytic: str = "auto") -> Context:
    """Context for a loaded model (a ``youla_mjx.system.System`` or a ``CartPole``): its LQR gain (Section 4's
    weights for the cart-pole) on its nominal ``analytic`` model (``youla_mjx.system.of``)."""
    dtype = dtype or jnp.zeros(()).dtype
    system = system_lib.of(model, analytic)
    return Context(K=jnp.asarray(system.K, dtype), phys=system_lib.cast_params(system.analytic_params, dtype),
                   dt=float(system.dt))


class PolicyState(NamedTuple):
    cont: jnp.ndarray  # (n_cont,)
    disc: jnp.ndarray  # (n_disc,)


def _inv_softplus(y):
    return y + jnp.log(-jnp.expm1(-y))


def softplus(x):
    return jax.nn.softplus(x)


class Policy(eqx.Module):
    """Abstract base of every policy class. Equinox's abstract-or-final pattern: a class is abstract (this one
    and the ``Abstract...`` classes below, which hold the code a family shares) or final (one entry of
    :data:`POLICIES`, never subclassed); a final class sets the abstract class attributes, and the registry
    gives it its name, label and colour.

    The class attributes are what the trainer, certificate, mismatch sweep and figures ask of a class; no
    code outside this module branches on a class's ``name``. The methods' defaults are those of a class
    without controller state."""

    # given by the registry (_REGISTRY below):
    name: ClassVar[str]                  # the CLI's and the checkpoints' name
    label: ClassVar[str]                 # the name in tables, legends and recordings
    colour: ClassVar[str]                # one fixed colour per class in every figure and recording
    learnable: ClassVar[bool] = True     # has parameters to train (False: evaluated once, never trained)
    in_default_compare: ClassVar[bool] = True  # one of `youla compare`'s classes when none are named
    has_observer: ClassVar[bool] = False  # cont[:n_x] is x_hat
    disc_in_loop: ClassVar[bool] = True   # whether the LSTM state drives u at the origin (certificate)

    @property
    def n_cont(self) -> int:
        return 0

    @property
    def n_disc(self) -> int:
        return 0

    def init_state(self, x0, ctx: Context) -> PolicyState:
        """Controller state at t = 0 for the initial plant state ``x0`` (shape ``(n_x,)``)."""
        return PolicyState(jnp.zeros((self.n_cont,), x0.dtype), jnp.zeros((self.n_disc,), x0.dtype))

    def update_disc(self, disc, x):
        return disc

    @abc.abstractmethod
    def action(self, cont, disc, x, ctx: Context):
        """u, shape ``(n_u,)``."""

    def cont_field(self, cont, disc, x, u, ctx: Context):
        return jnp.zeros_like(cont)

    def cont_step(self, cont, disc, x, u, dt, ctx: Context):
        return cont

    def gate(self, disc):
        """The MAD direction factor D in [-1, 1] (1 for classes without MAD); diagnostics only."""
        return jnp.ones((1,), disc.dtype)


# --------------------------------------------------------------------------------------------- building blocks


class LSTM(eqx.Module):
    """An LSTM cell (equinox) with a linear read-out, run once per control step; state ``[h; c]``."""

    cell: eqx.nn.LSTMCell
    readout: eqx.nn.Linear

    def __init__(self, in_size, hidden, out_size=1, *, key, readout_scale=1.0, readout_bias=0.0):
        k1, k2 = jax.random.split(key)
        self.cell = eqx.nn.LSTMCell(in_size, hidden, key=k1)
        ro = eqx.nn.Linear(hidden, out_size, key=k2)
        self.readout = eqx.tree_at(lambda l: (l.weight, l.bias), ro,
                                   (ro.weight * readout_scale, jnp.full_like(ro.bias, readout_bias)))

    @property
    def hidden(self):
        return self.cell.hidden_size

    def step(self, disc, x):
        H = self.hidden
        h, c = self.cell(x, (disc[:H], disc[H:]))
        return jnp.concatenate([h, c])

    def out(self, disc):
        return self.readout(disc[: self.hidden])


def _mlp(in_size, out_size, width, depth, *, key, bias, last_scale=1.0):
    mlp = eqx.nn.MLP(in_size, out_size, width, depth, activation=jnp.tanh, use_bias=bias,
                     use_final_bias=bias, key=key)
    last = mlp.layers[-1]
    new = [last.weight * last_scale] + ([last.bias * last_scale] if bias else [])
    where = (lambda m: (m.layers[-1].weight, m.layers[-1].bias)) if bias else (lambda m: (m.layers[-1].weight,))
    return eqx.tree_at(where, mlp, tuple(new))


# --------------------------------------------------------------------------------------------------- Youla (+MAD)


class AbstractYoula(Policy):
    """Residual Youla policy of Proposition 1, eqs. (LRU_a)-(LRU_c): u = K x_hat + D * h_q, with D = I
    (``mad_gate`` False) or the MAD direction D = tanh(LSTM(x)) (``mad_gate`` True).

    Parameters: ``mu_x`` (n_x,), ``mu_re``/``mu_im`` (n_q,), ``B_q`` (n_q, n_x), the bias-free MLP ``h``
    ([Re q; x - x_hat] -> u, tanh, so h(0) = 0 exactly), the bias-free initial-state map ``r``
    (x0 -> (dx_hat0, Re q0, Im q0)) with x_hat(0) = x0 + dx_hat0(x0) and q(0) = q0(x0), so r(0) = 0 and a loop
    started at the origin stays there (eq. (param_Youla)), and ``mad``, the gate's LSTM (None without it).
    ``width`` defaults to the class's ``default_width``, ``lstm_hidden`` to 16 and ``gate_bias`` to 1 (the
    last two only with the gate). ``n_x``, ``n_u``: the system's state and input sizes (the cart-pole's by
    default).
    """

    has_observer: ClassVar[bool] = True
    disc_in_loop: ClassVar[bool] = False
    mad_gate: eqx.AbstractClassVar[bool]
    default_width: eqx.AbstractClassVar[int]  # h's width: ~TARGET_PARAMS parameters in all

    mu_x: jnp.ndarray
    mu_re: jnp.ndarray
    mu_im: jnp.ndarray
    B_q: jnp.ndarray
    h: eqx.nn.MLP
    r: eqx.nn.MLP
    eps: float = eqx.field(static=True)
    u_scale: float = eqx.field(static=True)
    n_x: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    mad: LSTM | None

    def __init__(self, *, key, n_q=32, width=None, depth=2, r_width=16, lstm_hidden=None, gate_bias=None,
                 eps=0.05, rates=(1.0, 10.0), q_rates=(0.5, 10.0), q_freq=6.0, last_scale=0.1, r_q_scale=1.0,
                 u_scale=U_SCALE, n_x=N_X, n_u=N_U):
        self.n_x, self.n_u = int(n_x), int(n_u)
        if self.mad_gate:
            key, k_mad = jax.random.split(key)
            # Start the gate O(1): tanh(1) ~ 0.76, so neither factor of D * h is near zero.
            self.mad = LSTM(n_x, 16 if lstm_hidden is None else lstm_hidden, n_u, key=k_mad, readout_scale=0.1,
                            readout_bias=1.0 if gate_bias is None else gate_bias)
        elif lstm_hidden is not None or gate_bias is not None:
            raise TypeError(f"{self.name}: lstm_hidden and gate_bias size the MAD gate, which this class has not")
        else:
            self.mad = None
        width = self.default_width if width is None else width
        keys = jax.random.split(key, 6)
        self.eps = float(eps)
        self.u_scale = float(u_scale)
        # Spread observer and LRU decay rates over a range around the closed-loop poles of A + g(0) K
        # (|Re| ~ 1.3-7.8 for the nominal cart-pole), with distinct frequencies per mode.
        obs = np.geomspace(rates[0], rates[1], n_x)
        self.mu_x = (_inv_softplus(jnp.asarray(obs - self.eps)) +
                                0.1 * jax.random.normal(keys[0], (n_x,)))
        qr = jnp.exp(jax.random.uniform(keys[1], (n_q,), minval=math.log(q_rates[0]), maxval=math.log(q_rates[1])))
        self.mu_re = _inv_softplus(qr - self.eps)
        self.mu_im = q_freq * jax.random.uniform(keys[2], (n_q,), minval=-1.0, maxval=1.0)
        # B_q ~ N(0, 1/n) so that q is of the order of e (Gamma / |lambda| <= 1).
        self.B_q = jax.random.normal(keys[3], (n_q, n_x)) / math.sqrt(n_x)
        self.h = _mlp(n_q + n_x, n_u, width, depth, key=keys[4], bias=False, last_scale=last_scale)
        # r's rows for x_hat(0) start small (K x_hat ~ K x: close to LQR); its rows for q(0) are scaled by
        # r_q_scale, so the LRU modes' free response can carry signal from the first epoch.
        r = _mlp(n_x, n_x + 2 * n_q, r_width, 1, key=keys[5], bias=False, last_scale=1.0)
        row_scale = jnp.concatenate([jnp.full((n_x,), last_scale), jnp.full((2 * n_q,), r_q_scale)])
        self.r = eqx.tree_at(lambda m: m.layers[-1].weight, r, r.layers[-1].weight * row_scale[:, None])

    @property
    def n_q(self) -> int:
        return self.mu_re.shape[0]

    @property
    def n_cont(self) -> int:
        return self.n_x + 2 * self.n_q

    @property
    def n_disc(self) -> int:
        return 0 if self.mad is None else 2 * self.mad.hidden

    def update_disc(self, disc, x):
        return disc if self.mad is None else self.mad.step(disc, x)

    def gate(self, disc):
        """D: tanh(LSTM(x)) in (-1, 1) (``||D|| <= 1``, Theorem 1), or 1 without the gate."""
        return jnp.ones((1,), disc.dtype) if self.mad is None else jnp.tanh(self.mad.out(disc))

    # Proposition 1 matrices -----------------------------------------------------------------------------
    # With a sample time dt, every mode is also kept inside RK4's stability region (mode_bound(dt): Re lambda
    # no lower and |Im lambda| no larger), so that the simulated RK4 step of the neural ODE is as stable as the
    # ODE that Proposition 1 certifies. The bound is the identity inside it: a mode slower than 70 1/s at
    # dt = 0.025 s is exactly the paper's.
    def lambda_x(self, dt: float | None = None):
        """Diagonal of Lambda_x_hat, shape (n_x,): -eps - softplus(mu_x) < -eps (eq. (LRU_a)), and no lower
        than -mode_bound(dt) when ``dt`` is given."""
        lam = -self.eps - softplus(self.mu_x)
        return lam if dt is None else jnp.maximum(lam, -mode_bound(dt))

    def lambda_q(self, dt: float | None = None):
        """(Re, Im) of the LRU eigenvalues, each shape (n_q,): Re = -eps - softplus(mu_re), Im = mu_im
        (eq. (LRU_b)), each bounded by mode_bound(dt) when ``dt`` is given."""
        re, im = -self.eps - softplus(self.mu_re), self.mu_im
        if dt is None:
            return re, im
        b = mode_bound(dt)
        return jnp.maximum(re, -b), jnp.clip(im, -b, b)

    def gamma(self, dt: float | None = None):
        """Gamma = -Re(Lambda_q) (eq. (LRU_b))."""
        return -self.lambda_q(dt)[0]

    def split(self, cont):
        n, nx = self.n_q, self.n_x
        return cont[:nx], cont[nx:nx + n], cont[nx + n:]

    def init_state(self, x0, ctx):
        r = self.r(x0)
        cont = jnp.concatenate([x0 + r[:self.n_x], r[self.n_x:]])
        return PolicyState(cont.astype(x0.dtype), jnp.zeros((self.n_disc,), x0.dtype))

    def residual(self, cont, x):
        """h_q(q, x_hat, x) = MLP_nb([Re q; x - x_hat]), shape (n_u,)."""
        xh, qr, _ = self.split(cont)
        return self.u_scale * self.h(jnp.concatenate([qr, x - xh]))

    def action(self, cont, disc, x, ctx):
        xh = cont[:self.n_x]
        return ctx.K @ xh + self.gate(disc) * self.residual(cont, x)

    def cont_field(self, cont, disc, x, u, ctx):
        xh, qr, qi = self.split(cont)
        e = x - xh
        # eq. (LRU_a) on the nominal analytic model: x_hat_dot = f(x) - Lambda_x (x - x_hat) + g(x) u.
        xh_dot = system_lib.vector_field(ctx.phys, x, u) - self.lambda_x(ctx.dt) * e
        # eq. (LRU_b): q_dot = Lambda_q q + Gamma B_q (x - x_hat), complex q as (Re, Im).
        a, w = self.lambda_q(ctx.dt)
        drive = -a * (self.B_q @ e)
        qr_dot = a * qr - w * qi + drive
        qi_dot = w * qr + a * qi
        return jnp.concatenate([xh_dot, qr_dot, qi_dot])

    def cont_step(self, cont, disc, x, u, dt, ctx):
        xh, qr, qi = self.split(cont)
        e = x - xh
        xh_next = system_lib.rk4_step(ctx.phys, x, u, dt) - jnp.exp(self.lambda_x(ctx.dt) * dt) * e
        a, w = self.lambda_q(ctx.dt)
        lam = a + 1j * w
        ed = jnp.exp(lam * dt)
        q = qr + 1j * qi
        q_next = ed * q + (ed - 1.0) / lam * (-a * (self.B_q @ e))
        return jnp.concatenate([xh_next, jnp.real(q_next), jnp.imag(q_next)]).astype(cont.dtype)


@final
class Youla(AbstractYoula):
    """Proposition 1 with D = I (no MAD term)."""

    mad_gate: ClassVar[bool] = False
    default_width: ClassVar[int] = 61


@final
class YoulaMAD(AbstractYoula):
    """Proposition 1 as written: u = K x_hat + tanh(LSTM(x)) * MLP_nb([Re q; x - x_hat]) (eq. (LRU_c)).

    The gate's LSTM state is exogenous to the stability verdict: since h_q(0) = 0 it does not move
    (x, x_hat, q) at the origin.
    """

    mad_gate: ClassVar[bool] = True
    default_width: ClassVar[int] = 52


# ------------------------------------------------------------------------------------------------------ baselines


@final
class LQR(Policy):
    """u = K x (no parameters)."""

    learnable: ClassVar[bool] = False
    disc_in_loop: ClassVar[bool] = False

    def __init__(self, *, key=None, n_x=N_X, n_u=N_U):
        pass

    def action(self, cont, disc, x, ctx):
        return ctx.K @ x


class AbstractNetPolicy(Policy):
    """u = u_scale * net output, alone or added to K x (``residual_k``)."""

    residual_k: eqx.AbstractClassVar[bool]
    u_scale: eqx.AbstractVar[float]

    @abc.abstractmethod
    def net_output(self, disc, x):
        """The network's output, shape ``(n_u,)``."""

    def action(self, cont, disc, x, ctx):
        u = self.u_scale * self.net_output(disc, x)
        return ctx.K @ x + u if self.residual_k else u


class AbstractMLPPolicy(AbstractNetPolicy):
    """u = MLP(x) or u = K x + MLP(x); tanh MLP with biases."""

    disc_in_loop: ClassVar[bool] = False
    net: eqx.nn.MLP
    u_scale: float = eqx.field(static=True)

    def __init__(self, *, key, width=82, depth=2, last_scale=0.1, u_scale=U_SCALE, n_x=N_X, n_u=N_U):
        self.net = _mlp(n_x, n_u, width, depth, key=key, bias=True, last_scale=last_scale)
        self.u_scale = float(u_scale)

    def net_output(self, disc, x):
        return self.net(x)


@final
class MLPPolicy(AbstractMLPPolicy):
    """u = u_scale MLP(x): the plain MLP baseline, no linear part."""

    residual_k: ClassVar[bool] = False


@final
class ResidualMLP(AbstractMLPPolicy):
    """u = K x + u_scale MLP(x): the residual MLP baseline."""

    residual_k: ClassVar[bool] = True


class AbstractLSTMPolicy(AbstractNetPolicy):
    """u = LSTM(x) or u = K x + LSTM(x); the recurrent state is carried through the rollout (one cell update
    per control step), or reset to zero before every update (``memoryless``)."""

    memoryless: eqx.AbstractClassVar[bool]
    net: LSTM
    u_scale: float = eqx.field(static=True)

    def __init__(self, *, key, hidden=40, readout_scale=0.1, u_scale=U_SCALE, n_x=N_X, n_u=N_U):
        self.net = LSTM(n_x, hidden, n_u, key=key, readout_scale=readout_scale)
        self.u_scale = float(u_scale)

    @property
    def n_disc(self) -> int:
        return 2 * self.net.hidden

    def update_disc(self, disc, x):
        return self.net.step(jnp.zeros_like(disc) if self.memoryless else disc, x)

    def net_output(self, disc, x):
        return self.net.out(disc)


@final
class LSTMPolicy(AbstractLSTMPolicy):
    """u = u_scale LSTM(x), the cell's state carried through the rollout."""

    residual_k: ClassVar[bool] = False
    memoryless: ClassVar[bool] = False


@final
class ResidualLSTM(AbstractLSTMPolicy):
    """u = K x + u_scale LSTM(x), the cell's state carried through the rollout."""

    residual_k: ClassVar[bool] = True
    memoryless: ClassVar[bool] = False


@final
class ResidualLSTMMemoryless(AbstractLSTMPolicy):
    """u = K x + LSTM(x) with the cell's state reset at every control step: the residual LSTM of the paper's
    public code, which calls the cell on each input from a zero state, so the policy is a static map of x
    (an LSTM cell used as a gated feed-forward layer). Its parameters are ``residual_lstm``'s (7,241 by
    default), but with a zero state the hidden-to-hidden weights and the forget gate never reach u: 6,600 of
    them (4 H^2 + H (4 + 1), H = 40) have zero gradient, so 641 do the work. Opt-in (not in the default
    compare), for reproducing the paper's comparison as published."""

    in_default_compare: ClassVar[bool] = False
    residual_k: ClassVar[bool] = True
    memoryless: ClassVar[bool] = True


# The registry of every class, in the order of tables and legends: (class, name, label, colour).
_REGISTRY = (
    (YoulaMAD, "youla_mad", "Youla + MAD", "#d62728"),  # red: the paper's method
    (Youla, "youla", "Youla", "#ff7f0e"),
    (ResidualMLP, "residual_mlp", "residual MLP", "#1f77b4"),
    (ResidualLSTM, "residual_lstm", "residual LSTM", "#17becf"),
    (ResidualLSTMMemoryless, "residual_lstm_memoryless", "residual LSTM (memoryless)", "#bcbd22"),
    (MLPPolicy, "mlp", "MLP", "#2ca02c"),
    (LSTMPolicy, "lstm", "LSTM", "#9467bd"),
    (LQR, "lqr", "LQR", "#7f7f7f"),
)


def _register(entries) -> dict[str, type[Policy]]:
    """Give each final class its registry name, label and colour; each of the three is unique."""
    for i, field in enumerate(("name", "label", "colour"), start=1):
        values = [entry[i] for entry in entries]
        if len(set(values)) != len(values):
            raise ValueError(f"policy registry: a {field} is given to two classes: {values}")
    for cls, name, label, colour in entries:
        cls.name, cls.label, cls.colour = name, label, colour
    return {entry[1]: entry[0] for entry in entries}


POLICIES: dict[str, type[Policy]] = _register(_REGISTRY)
LEARNABLE = tuple(n for n, cls in POLICIES.items() if cls.learnable)
DEFAULT_COMPARE = tuple(n for n, cls in POLICIES.items() if cls.in_default_compare)
# The class whose loss on each seed's training batch is the bar a trained seed must beat (a seed above it
# is failed): u = K x, the linear part every residual class starts from.
REFERENCE: type[Policy] = LQR


def make_policy(name: str, *, key, **sizes) -> Policy:
    """Build policy ``name`` with default sizes (~7,300 parameters) unless ``sizes`` override them; ``n_x``
    and ``n_u`` (in ``sizes``) size it for a system's state and input (default: the cart-pole's 4 and 1)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy '{name}' (allowed: {', '.join(POLICIES)})")
    return POLICIES[name](key=key, **sizes)


def count_params(policy: Policy) -> int:
    """Number of trainable scalars: the inexact array leaves of the policy pytree (all of them are used)."""
    return int(sum(x.size for x in jax.tree.leaves(eqx.filter(policy, eqx.is_inexact_array))))


def count_params_of(name: str, **sizes) -> int:
    """:func:`count_params` of ``make_policy(name, **sizes)`` from its shapes alone (``eqx.filter_eval_shape``:
    nothing is initialized, so it costs a trace, not the eager initialization)."""
    shapes = eqx.filter_eval_shape(lambda: make_policy(name, key=jax.random.PRNGKey(0), **sizes))
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(shapes)
                   if isinstance(x, jax.ShapeDtypeStruct) and jnp.issubdtype(x.dtype, jnp.inexact)))
