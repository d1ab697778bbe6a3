"""Any supported MJCF as the plant of a task: its state layout, equilibrium, LQR gain, analytic model and
task sites, in one object (:class:`System`).

A system is an MJCF of hinge and slide joints with motor actuators (``youla_mjx.derived.check_supported``)
and the task's sites and numerics (``youla_mjx.model.read_task``: ``tip``, ``goal``, ``obstacle<N>``,
``eps_safe``, ``kappa``, ``beta``). What the trainer, rollout, certificate and policies ask of it:

* ``n_x``, ``n_u``: state and input sizes; ``state_names``: the state layout;
* ``x_star``: the equilibrium (zero: the cost, the goal and the certificate are about the origin);
  ``x_start``: the mean of the initial states unless a run gives one: the keyframe ``start`` as a state,
  else x* with every slide joint at :data:`START_SLIDE_OFFSET`;
* ``K`` (n_u, n_x): the LQR gain, u = K x, that stabilizes the linearization at x* (paper convention);
* the *analytic* model x_dot = f(x) + g(x) u (paper eq. (system)) the observer runs and the analytic plant
  integrates: the hand-written cart-pole of :mod:`youla_mjx.dynamics` (``PhysParams``, state
  (p, p_dot, th, th_dot)) or the model derived from MuJoCo's own equations (:mod:`youla_mjx.derived`, an
  ``mjx.Model``, MuJoCo's state layout (q, q_dot)); ``analytic_params`` holds its parameters and
  :func:`vector_field` / :func:`rk4_step` dispatch on their type;
* ``tip``: the ``tip`` site's position from the state (:class:`youla_mjx.kinematics.Tip`).

Which analytic model (``analytic`` of :func:`of`): ``handwritten`` (the cart-pole's; the MJCF must be one,
``youla_mjx.model.from_mjmodel``), ``derived`` (any supported MJCF), or ``auto``: hand-written where the MJCF
is a cart-pole, derived otherwise; a file that names the cart-pole's joints ``slider`` and ``hinge`` is meant
as one, and ``auto`` refuses it with the cart-pole reader's error when it is not a valid one. The cart-pole's
runs, with the hand-written model, compute what they computed with the closed-form tip (to rounding).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from youla_mjx import derived, dynamics, kinematics, model as model_lib
from youla_mjx._mjx import mjx, put_model
from youla_mjx.model import CartPole, ModelError, PhysParams, Task

ANALYTIC_MODELS = ("auto", "handwritten", "derived")
START_KEYFRAME = "start"
# Section 4's initial state where the MJCF has no ``start`` keyframe: every slide joint this far from the
# equilibrium [m] (the cart 2 m left of the goal), every other state entry at x*.
START_SLIDE_OFFSET = -2.0
_UNITS = {"slide": ("m", "m/s"), "hinge": ("rad", "rad/s")}


@dataclasses.dataclass(frozen=True, eq=False)
class System:
    """A loaded MJCF as a task's plant (module docstring). Arrays are float64 numpy; ``analytic_params`` is
    ``PhysParams`` (hand-written) or an ``mjx.Model`` with constraints off (derived), in JAX's default dtype
    when the system was made.

    ``qpos_index``/``qvel_index``: for each qpos/qvel entry, the state entry that holds it; ``state_index``:
    for each state entry, its index in concat(qpos, qvel). ``cartpole``: the cart-pole reading of the MJCF
    (``youla_mjx.model.CartPole``) where it is one, else None. ``analytic_exact``: whether the analytic model
    is the MJCF's dynamics (False for a cart-pole whose pole is not a point mass with the hand-written
    model)."""

    path: Path
    mj: mujoco.MjModel
    dt: float
    task: Task
    analytic: str
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    x_star: np.ndarray
    x_start: np.ndarray
    K: np.ndarray
    analytic_params: object
    analytic_exact: bool
    qpos_index: tuple[int, ...]
    qvel_index: tuple[int, ...]
    state_index: tuple[int, ...]
    actuators: tuple[int, ...]
    tip: kinematics.Tip
    cartpole: CartPole | None

    @property
    def n_x(self) -> int:
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        return len(self.actuators)

    @property
    def tip_site(self) -> int:
        return self.tip.site

    def kinematic_model(self):
        """The nominal ``mjx.Model`` the tip's kinematics read (the analytic plant's bodies are the MJCF's)."""
        return _nominal_mjx(self)

    def qpos(self, x) -> np.ndarray:
        """MuJoCo's qpos of states ``x`` (..., n_x), numpy (..., nq)."""
        return np.asarray(x)[..., list(self.qpos_index)]

    def tip_world(self, x) -> np.ndarray:
        """The ``tip`` site's world position [m] of states ``x`` (..., n_x) by MuJoCo C's ``mj_kinematics``,
        float64 numpy (..., 3) (figures and recordings)."""
        flat = np.asarray(x, np.float64).reshape(-1, self.n_x)
        d = mujoco.MjData(self.mj)
        out = np.empty((len(flat), 3))
        for k, xk in enumerate(flat):
            d.qpos[:] = xk[list(self.qpos_index)]
            mujoco.mj_kinematics(self.mj, d)
            out[k] = d.site_xpos[self.tip.site]
        return out.reshape(np.shape(x)[:-1] + (3,))

    def fingerprint(self) -> dict:
        """What identifies the model's physics and task (``youla_mjx.model.fingerprint`` for a cart-pole, the
        same keys it shares otherwise)."""
        if self.cartpole is not None:
            return model_lib.fingerprint(self.cartpole)
        t = self.task
        return {"sha256": model_lib.mjb_sha256(self.mj), "dt": self.dt, "obstacles": np.asarray(t.obstacles).tolist(),
                "radius": t.radius, "eps_safe": t.eps_safe, "kappa": t.kappa, "beta": t.beta,
                "goal": np.asarray(t.goal).tolist(), "state": list(self.state_names)}


_NOMINAL: dict = {}


def _nominal_mjx(s: System):
    key = (id(s), str(jnp.zeros(()).dtype))
    if key not in _NOMINAL:
        with jax.ensure_compile_time_eval():  # concrete arrays, also when first asked for inside a trace
            _NOMINAL[key] = (s, put_model(s.mj))
    return _NOMINAL[key][1]


def _start_state(mj, qpos_index, qvel_index, n_x) -> np.ndarray:
    x = np.zeros(n_x)
    k = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, START_KEYFRAME)
    if k >= 0:
        x[list(qpos_index)] = mj.key_qpos[k]
        x[list(qvel_index)] = mj.key_qvel[k]
        return x
    for j in range(mj.njnt):
        if int(mj.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
            x[qpos_index[int(mj.jnt_qposadr[j])]] = START_SLIDE_OFFSET
    return x


def _handwritten(mj, path, cp: CartPole) -> System:
    nq = mj.nq
    qpos_index, qvel_index = [0] * nq, [0] * mj.nv
    qpos_index[cp.qpos_adr[0]], qpos_index[cp.qpos_adr[1]] = 0, 2
    qvel_index[cp.qvel_adr[0]], qvel_index[cp.qvel_adr[1]] = 1, 3
    state_index = (cp.qpos_adr[0], nq + cp.qvel_adr[0], cp.qpos_adr[1], nq + cp.qvel_adr[1])
    K = dynamics.lqr_gain(cp.phys)
    return System(
        path=Path(path), mj=mj, dt=cp.dt, task=cp.task, analytic="handwritten",
        state_names=("p", "p_dot", "theta", "theta_dot"), state_units=("m", "m/s", "rad", "rad/s"),
        x_star=np.zeros(4), x_start=_start_state(mj, qpos_index, qvel_index, 4), K=K,
        analytic_params=cp.phys, analytic_exact=cp.point_mass, qpos_index=tuple(qpos_index),
        qvel_index=tuple(qvel_index), state_index=state_index, actuators=(cp.actuator_id,),
        tip=kinematics.Tip(cp.body_ids["tip_site"], tuple(qpos_index)), cartpole=cp)


def _derived(mj, path, cp: CartPole | None, task: Task) -> System:
    with dynamics.x64():  # K from the float64 linearization, as `youla model` prints it
        d = derived.derive(mj, path)
        K = derived.lqr_gain(d)
    if np.any(d.x_star != 0):
        raise ModelError(f"{path}: the equilibrium (qpos0) must be the origin, got {d.x_star[:d.nq].tolist()}: "
                         "the cost, the goal and the certificate are about x = 0")
    nq = d.nq
    qpos_index, qvel_index = tuple(range(nq)), tuple(range(nq, 2 * nq))
    tip = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, model_lib.TIP_SITE)
    units = [_UNITS[k][0] for k in d.joint_kinds] + [_UNITS[k][1] for k in d.joint_kinds]
    return System(
        path=Path(path), mj=mj, dt=float(mj.opt.timestep), task=task, analytic="derived",
        state_names=d.state_names, state_units=tuple(units), x_star=np.asarray(d.x_star, np.float64),
        x_start=_start_state(mj, qpos_index, qvel_index, 2 * nq), K=np.asarray(K, np.float64),
        analytic_params=put_model(derived.unconstrained(mj)), analytic_exact=True, qpos_index=qpos_index,
        qvel_index=qvel_index, state_index=tuple(range(2 * nq)), actuators=tuple(range(mj.nu)),
        tip=kinematics.Tip(tip, qpos_index), cartpole=cp)


_SYSTEMS: dict = {}


def _declares_cartpole(mj) -> bool:
    """Whether the MJCF names the cart-pole's joints (``slider`` and ``hinge``): then it is meant as one."""
    J = mujoco.mjtObj.mjOBJ_JOINT
    return all(mujoco.mj_name2id(mj, J, n) >= 0 for n in (model_lib.SLIDER_JOINT, model_lib.HINGE_JOINT))


def from_mjmodel(mj: mujoco.MjModel, path: str | Path = "<MjModel>", analytic: str = "auto", *,
                 cartpole: CartPole | None = None) -> System:
    """The :class:`System` of a compiled MJCF with the ``analytic`` model (:data:`ANALYTIC_MODELS`); raises
    :class:`ModelError` naming the element at fault (``ValueError`` for an unknown ``analytic``). Built with
    concrete arrays also when called inside a trace (e.g. ``jax.jit(MjxPlant(cp).step)`` on a fresh model):
    its gain and equilibrium are computed on the host."""
    with jax.ensure_compile_time_eval():
        return _from_mjmodel(mj, path, analytic, cartpole)


def _from_mjmodel(mj, path, analytic, cartpole) -> System:
    if analytic not in ANALYTIC_MODELS:
        raise ValueError(f"analytic_model: unknown '{analytic}' (allowed: {', '.join(ANALYTIC_MODELS)})")
    path = Path(path)
    model_lib.check_numbers(mj, path)
    task = model_lib.read_task(mj, path)
    not_cartpole = None
    if cartpole is None:
        try:
            cartpole = model_lib.from_mjmodel(mj, path)
        except ModelError as err:
            if analytic == "auto" and _declares_cartpole(mj):  # meant as a cart-pole: its own error says why not
                raise
            not_cartpole = err
    if analytic == "handwritten" and cartpole is None:
        raise ModelError(f"analytic_model: the hand-written model is the cart-pole's, and {not_cartpole}")
    if analytic == "handwritten" or (analytic == "auto" and cartpole is not None):
        return _handwritten(mj, path, cartpole)
    return _derived(mj, path, cartpole, task)


def of(model, analytic: str = "auto") -> System:
    """``model`` (a :class:`System`, a ``youla_mjx.model.CartPole``) as a :class:`System` with the
    ``analytic`` model; made once per (model, analytic, dtype) and kept (:func:`from_mjmodel`)."""
    if isinstance(model, System) and analytic in ("auto", model.analytic):
        return model
    key = (id(model), analytic, str(jnp.zeros(()).dtype))
    if key not in _SYSTEMS:
        cp = model if isinstance(model, CartPole) else model.cartpole
        _SYSTEMS[key] = (model, from_mjmodel(model.mj, model.path, analytic, cartpole=cp))
    return _SYSTEMS[key][1]


def load(path: str | Path | None = None, analytic: str = "auto") -> System:
    """Load an MJCF (default ``models/cartpole.xml``) as a :class:`System`."""
    path = Path(path) if path is not None else model_lib.DEFAULT_MODEL
    return from_mjmodel(model_lib.compile_mjcf(path), path, analytic)


# ------------------------------------------------------------------------------------- the analytic model


def vector_field(params, x, u):
    """x_dot = f(x) + g(x) u of the analytic model whose parameters are ``params``: ``PhysParams`` (the
    hand-written cart-pole, :func:`youla_mjx.dynamics.vector_field`) or an ``mjx.Model`` (derived,
    :func:`youla_mjx.derived.model_field`). ``x`` (n_x,), ``u`` (n_u,); returns (n_x,)."""
    if isinstance(params, PhysParams):
        return dynamics.vector_field(x, u, params)
    return derived.model_field(params, x, jnp.reshape(u, (-1,)))


def rk4_step(params, x, u, dt):
    """One classical RK4 step of :func:`vector_field` over ``dt`` [s] with u held (MuJoCo's RK4 scheme)."""
    if isinstance(params, PhysParams):
        return dynamics.rk4_step(x, u, dt, params)
    k1 = vector_field(params, x, u)
    k2 = vector_field(params, x + 0.5 * dt * k1, u)
    k3 = vector_field(params, x + 0.5 * dt * k2, u)
    k4 = vector_field(params, x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def cast_params(params, dtype):
    """``params`` in ``dtype``: a ``PhysParams``' scalars; an ``mjx.Model``'s floating arrays are left as
    made (they are in JAX's default dtype)."""
    if isinstance(params, PhysParams):
        return PhysParams(*(jnp.asarray(v, dtype) for v in params))
    return params


__all__ = ["System", "ANALYTIC_MODELS", "from_mjmodel", "of", "load", "vector_field", "rk4_step", "cast_params"]
