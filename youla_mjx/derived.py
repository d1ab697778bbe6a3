"""The input-affine model x_dot = f(x) + g(x) u of an MJCF, derived from MuJoCo's own equations of motion.

For joints that are hinges or slides and actuators that are motors, MuJoCo's dynamics are exactly
input-affine (the paper's eq. (system)):

    M(q) q_ddot + c(q, q_dot) = tau_passive(q, q_dot) + B u,        x = (q, q_dot),

so f(x) = (q_dot, M^-1 (tau_passive - c)) and g(x) = (0, M^-1 B). Both come from MJX's smooth-dynamics
stages in float64 (:func:`model_field`; the constraint solver disabled: with hinges, slides and motors the
unconstrained dynamics are the whole model): f is the state derivative at u = 0 and g its Jacobian in u, exact because ``qacc`` is affine in the
controls of motors without limits. Everything is pure JAX: differentiable and vmappable.

The state layout is MuJoCo's, positions then velocities (``state_names``: joint names, then ``NAME_dot``);
the hand-written cart-pole of :mod:`youla_mjx.dynamics` orders it (p, p_dot, theta, theta_dot), and the tests
check that the two agree state by state to 1e-12.

The equilibrium is a keyframe's ``qpos`` (default: ``qpos0``) with zero velocity and zero control. LQR weights
come from the MJCF's custom numerics ``lqr_q`` (one per state) and ``lqr_r`` (one per actuator), else from the
cart-pole's choice of Section 4 by joint kind: a slide's position 10, a hinge's angle 100, every velocity 1,
every control 0.1 (for the cart-pole exactly ``dynamics.LQR_Q`` and ``LQR_R``).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from youla_mjx import dynamics
from youla_mjx._mjx import allow_rank_promotion, mjx, put_model
from youla_mjx.model import ModelError

_JOINTS = {int(mujoco.mjtJoint.mjJNT_SLIDE): "slide", int(mujoco.mjtJoint.mjJNT_HINGE): "hinge"}
Q_BY_KIND = {"slide": 10.0, "hinge": 100.0, "velocity": 1.0}
R_DEFAULT = 0.1


def _name(mj, obj, i) -> str:
    return mujoco.mj_id2name(mj, obj, i) or f"#{i}"


def check_supported(mj: mujoco.MjModel, path: str | Path = "<MjModel>") -> None:
    """Refuse, naming the element, what the derivation does not cover: joints other than hinges and slides,
    no actuator, actuators other than motors on a joint, control or force limits (not input-affine), and
    equality constraints. Raises :class:`ModelError`."""
    for j in range(mj.njnt):
        if int(mj.jnt_type[j]) not in _JOINTS:
            kind = mujoco.mjtJoint(int(mj.jnt_type[j])).name.removeprefix("mjJNT_").lower()
            raise ModelError(f"{path}: joint '{_name(mj, mujoco.mjtObj.mjOBJ_JOINT, j)}' is a {kind} joint; "
                             "only hinge and slide joints are supported")
    if mj.nu == 0:
        raise ModelError(f"{path}: the model has no actuator; give it a <motor> on a joint")
    for a in range(mj.nu):
        name = _name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
        motor = (int(mj.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)
                 and int(mj.actuator_dyntype[a]) == int(mujoco.mjtDyn.mjDYN_NONE)
                 and int(mj.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
                 and int(mj.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE))
        if not motor:
            raise ModelError(f"{path}: actuator '{name}' is not a motor on a joint (a position, velocity or "
                             "other actuator is not input-affine in its control); use <motor joint=...>")
        if mj.actuator_ctrllimited[a] or mj.actuator_forcelimited[a]:
            raise ModelError(f"{path}: actuator '{name}' has control or force limits, which clip u: the model "
                             "would not be input-affine; remove ctrlrange/forcerange")
    if mj.neq:
        raise ModelError(f"{path}: equality constraints are not supported "
                         f"('{_name(mj, mujoco.mjtObj.mjOBJ_EQUALITY, 0)}')")


@dataclasses.dataclass(frozen=True, eq=False)
class Derived:
    """The derived model of one MJCF: ``m`` the float64 ``mjx.Model`` (constraints off), the state layout and
    the equilibrium ``x_star`` (``u_star`` = 0). Build it with :func:`derive`."""

    m: object
    state_names: tuple[str, ...]
    joint_kinds: tuple[str, ...]
    nq: int
    nu: int
    x_star: np.ndarray
    Q: np.ndarray
    R: np.ndarray

    @functools.cached_property
    def field(self):
        """:func:`vector_field` of this model, jitted once: ``(x, u) -> x_dot``."""
        return jax.jit(lambda x, u: vector_field(self, x, u))

    @functools.cached_property
    def jacobians(self):
        """``(x, u) -> (df/dx + dg/dx u, g(x))``, the Jacobians of :func:`vector_field`, jitted once."""
        return jax.jit(jax.jacfwd(lambda x, u: vector_field(self, x, u), argnums=(0, 1)))


def _custom(mj, name: str, size: int, path) -> np.ndarray | None:
    i = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0:
        return None
    adr, n = int(mj.numeric_adr[i]), int(mj.numeric_size[i])
    v = np.asarray(mj.numeric_data[adr:adr + n], np.float64)
    if n != size or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ModelError(f"{path}: custom numeric '{name}' must hold {size} finite numbers >= 0, got {v.tolist()}")
    return v


def unconstrained(mj: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``mj`` with the constraint solver disabled (with hinges, slides and motors the unconstrained
    dynamics are the whole model)."""
    m = copy.copy(mj)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return m


def derive(mj: mujoco.MjModel, path: str | Path = "<MjModel>", keyframe: str | None = None) -> Derived:
    """The derived model of ``mj`` (validated by :func:`check_supported`); ``keyframe``: the name of the
    equilibrium's keyframe (default ``qpos0``). Needs float64 (``dynamics.x64()``) to match MuJoCo C."""
    check_supported(mj, path)
    if mj.nq != mj.nv:
        raise ModelError(f"{path}: nq {mj.nq} != nv {mj.nv}")  # unreachable with hinges and slides only
    m = unconstrained(mj)
    names = [_name(mj, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(mj.njnt)]
    kinds = tuple(_JOINTS[int(t)] for t in mj.jnt_type)
    if keyframe is None:
        q_star = np.asarray(mj.qpos0, np.float64)
    else:
        k = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, keyframe)
        if k < 0:
            raise ModelError(f"{path}: no keyframe named '{keyframe}'")
        q_star = np.asarray(mj.key_qpos[k], np.float64)
    n = 2 * mj.nv
    q_diag = _custom(mj, "lqr_q", n, path)
    if q_diag is None:
        q_diag = np.array([Q_BY_KIND[k] for k in kinds] + [Q_BY_KIND["velocity"]] * mj.nv)
    r_diag = _custom(mj, "lqr_r", mj.nu, path)
    if r_diag is None:
        r_diag = np.full(mj.nu, R_DEFAULT)
    if np.any(r_diag <= 0):
        raise ModelError(f"{path}: custom numeric 'lqr_r' must be > 0, got {r_diag.tolist()}")
    return Derived(put_model(m), tuple(names + [f"{nm}_dot" for nm in names]), kinds, int(mj.nq),
                   int(mj.nu), np.concatenate([q_star, np.zeros(mj.nv)]), np.diag(q_diag), np.diag(r_diag))


def vector_field(d: Derived, x, u):
    """x_dot = f(x) + g(x) u of the derived model: (q_dot, q_ddot), shape (2 nv,) (:func:`model_field`)."""
    return model_field(d.m, x, u)


def model_field(m, x, u):
    """x_dot = f(x) + g(x) u of an ``mjx.Model`` ``m`` with constraints off (:func:`unconstrained`): ``x``
    shape (2 nv,) = (qpos, qvel), ``u`` shape (nu,); returns (qvel, qacc), shape (2 nv,).

    Only the stages the unconstrained dynamics of hinges, slides and motors read run: kinematics, com, the
    composite rigid bodies and the factored mass matrix M(q), the actuator moments (position stages), com
    velocities, passive forces and the bias c(q, q_dot) by RNE (velocity stages), the actuator forces, and
    q_ddot = M^-1 (tau_passive - c + qfrc_actuator). It equals MJX's whole ``forward`` (which adds cameras,
    tendons, collision and constraint assembly) to rounding (``tests/test_derived.py``). For these models it
    costs what ``forward`` does: XLA drops the stages that have nothing to do (on the double pendulum, the
    Jacobians of 16 states compile in 7.7 s against forward's 7.6 s and run in 0.7 ms both, a shared 2-core
    CPU)."""
    data = mjx.make_data(m).replace(qpos=x[:m.nq], qvel=x[m.nq:], ctrl=u)
    with allow_rank_promotion():
        for stage in (mjx.kinematics, mjx.com_pos, mjx.crb, mjx.factor_m, mjx.transmission, mjx.com_vel,
                      mjx.passive, mjx.rne, mjx.fwd_actuation, mjx.fwd_acceleration):
            data = stage(m, data)
    return jnp.concatenate([data.qvel, data.qacc_smooth])


def forward_field(d: Derived, x, u):
    """:func:`vector_field` through MJX's whole ``forward`` (the reference :func:`model_field` is checked
    against)."""
    data = mjx.make_data(d.m).replace(qpos=x[:d.nq], qvel=x[d.nq:], ctrl=u)
    with allow_rank_promotion():
        data = mjx.forward(d.m, data)
    return jnp.concatenate([data.qvel, data.qacc])


def drift(d: Derived, x):
    """f(x): the state derivative at u = 0."""
    return vector_field(d, x, jnp.zeros((d.nu,), x.dtype))


def input_gain(d: Derived, x):
    """g(x), shape (2 nv, nu): the Jacobian of the state derivative in u (exact: affine in u)."""
    return jax.jacfwd(lambda u: vector_field(d, x, u))(jnp.zeros((d.nu,), x.dtype))


def linearize(d: Derived):
    """(A, B) at the equilibrium by ``jax.jacfwd``; numpy float64 arrays (2 nv, 2 nv) and (2 nv, nu)."""
    with dynamics.x64():
        x = jnp.asarray(d.x_star, jnp.float64)
        u = jnp.zeros((d.nu,), jnp.float64)
        A, B = d.jacobians(x, u)
        return np.asarray(A), np.asarray(B)


def lqr_gain(d: Derived):
    """LQR gain K (nu, 2 nv), u = K (x - x*), with the model's Q and R (:func:`dynamics.lqr_from`)."""
    A, B = linearize(d)
    return dynamics.lqr_from(A, B, d.Q, d.R)


__all__ = ["Derived", "derive", "unconstrained", "model_field", "forward_field", "check_supported", "vector_field", "drift", "input_gain", "linearize", "lqr_gain"]
