"""Analytic input-affine cart-pole x_dot = f(x) + g(x) u (paper eq. (system), Section 4), its
linearization at the upright equilibrium, and the LQR gain K in the paper's convention u = K x.

State x = (p, p_dot, th, th_dot) [m, m/s, rad, rad/s]; u is the actuator command [N per unit gear].

Sign of the m g sin(th) cos(th) term. With the tip at (p + L sin th, L cos th), the Lagrangian
T = (M + m) p_dot^2 / 2 + m L p_dot th_dot cos th + m L^2 th_dot^2 / 2, V = m g L cos th gives

    p_ddot  = (u - b p_dot + m L sin th th_dot^2 - m g sin th cos th) / (M + m sin^2 th),
    th_ddot = ((M + m) g sin th - m L cos th sin th th_dot^2 + b p_dot cos th - u cos th)
              / (L (M + m sin^2 th)).

The paper prints ``+ m g sin th cos th`` in the p_ddot numerator (and ``+ g m / M`` in its linearization
(eq. (linearized))); Newton's laws for this geometry, and MuJoCo stepping ``models/cartpole.xml``, give the
minus sign used here (``tests/test_foundation.py`` checks this code against ``mujoco.mj_step`` to ~1e-12).
The th_ddot row and g(x) agree with the paper.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from youla_mjx.model import ModelError, PhysParams

# LQR weights of Section 4: Q = diag(10, 1, 100, 1), R = 0.1.
LQR_Q = np.diag([10.0, 1.0, 100.0, 1.0])
LQR_R = np.array([[0.1]])


def x64():
    """Context manager running JAX in float64 (``jax.enable_x64`` on new JAX, the experimental one before)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # JAX < 0.8

    return enable_x64()


def drift(x, phys: PhysParams):
    """f(x): shape ``(4,)`` drift of the cart-pole, SI units."""
    p, pd, th, thd = x[0], x[1], x[2], x[3]
    M, m, L, b, g = phys.cart_mass, phys.pole_mass, phys.pole_length, phys.damping, phys.gravity
    s, c = jnp.sin(th), jnp.cos(th)
    den = M + m * s * s
    pdd = (m * L * s * thd * thd - m * g * s * c - b * pd) / den
    thdd = ((M + m) * g * s - m * L * c * s * thd * thd + b * pd * c) / (L * den)
    return jnp.stack([pd, pdd, thd, thdd])


def input_gain(x, phys: PhysParams):
    """g(x): shape ``(4, 1)``, the input direction (gear included)."""
    M, m, L = phys.cart_mass, phys.pole_mass, phys.pole_length
    th = x[2]
    den = M + m * jnp.sin(th) ** 2
    zero = jnp.zeros_like(den)
    return phys.gear * jnp.stack([zero, 1.0 / den, zero, -jnp.cos(th) / (L * den)])[:, None]


def vector_field(x, u, phys: PhysParams):
    """x_dot = f(x) + g(x) u; ``x`` shape ``(4,)``, ``u`` shape ``(1,)``; returns shape ``(4,)``."""
    return drift(x, phys) + (input_gain(x, phys) @ jnp.reshape(u, (1,)))


def rk4_step(x, u, dt, phys: PhysParams):
    """One classical RK4 step of the analytic model with u held (the same scheme as MuJoCo's RK4)."""
    k1 = vector_field(x, u, phys)
    k2 = vector_field(x + 0.5 * dt * k1, u, phys)
    k3 = vector_field(x + 0.5 * dt * k2, u, phys)
    k4 = vector_field(x + dt * k3, u, phys)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def tip_position(x, tip_length):
    """Tip of the pendulum in the x-z plane, (p + L sin th, L cos th) [m], shape ``x.shape[:-1] + (2,)``."""
    return jnp.stack([x[..., 0] + tip_length * jnp.sin(x[..., 2]), tip_length * jnp.cos(x[..., 2])], -1)


def linearize(phys: PhysParams):
    """(A, B) = (df/dx at 0, g(0)) by ``jax.jacfwd``; numpy float64 arrays of shape (4, 4) and (4, 1).

    One compiled program on the CPU device, whatever the default platform: the same values on every
    machine, and one program to compile (and a few constants while tracing it) instead of one for each of
    the forty-odd operations run eagerly."""
    with x64():
        cpu = jax.local_devices(backend="cpu")[0]   # this process's own (with several, devices() lists all)
        # the state too is an argument: operations on a constant would run eagerly while tracing
        x0, p64 = jax.device_put((np.zeros(4), PhysParams(*(np.float64(v) for v in phys))), cpu)
        A, B = _linearization(x0, p64)
        return np.asarray(A), np.asarray(B)


@jax.jit
def _linearization(x0, phys: PhysParams):
    return jax.jacfwd(drift)(x0, phys), input_gain(x0, phys)


def linearization_closed_form(phys: PhysParams):
    """The linearization written out (eq. (linearized) with the sign discussed in the module docstring)."""
    M, m, L, b, g = phys.cart_mass, phys.pole_mass, phys.pole_length, phys.damping, phys.gravity
    A = np.array([[0, 1, 0, 0],
                  [0, -b / M, -g * m / M, 0],
                  [0, 0, 0, 1],
                  [0, b / (M * L), g * (M + m) / (M * L), 0]], dtype=float)
    B = phys.gear * np.array([[0.0], [1.0 / M], [0.0], [-1.0 / (M * L)]])
    return A, B


def lqr_gain(phys: PhysParams, Q=LQR_Q, R=LQR_R):
    """LQR gain K, shape ``(1, 4)``, with u = K x (paper convention), so that A + B K is Hurwitz, for the
    hand-written cart-pole's linearization (:func:`lqr_from`)."""
    return lqr_from(*linearize(phys), Q, R)


def lqr_from(A, B, Q, R):
    """LQR gain K, shape ``(m, n)``, u = K x, for ``(A, B)`` of shapes (n, n) and (n, m).

    Solves the continuous algebraic Riccati equation with ``scipy.linalg.solve_continuous_are``; raises
    :class:`ModelError` when the linearization is not stabilizable.
    """
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    n = A.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
    eig = np.linalg.eigvals(A)
    # PBH test on the unstable modes: (A, B) stabilizable iff rank [A - lam I, B] = n for Re(lam) >= 0.
    for lam in eig[eig.real >= 0]:
        if np.linalg.matrix_rank(np.hstack([A - lam * np.eye(n), B]), tol=1e-9) < n:
            raise ModelError(f"the linearization is not stabilizable (uncontrollable mode {lam:.4g}; "
                             f"controllability matrix rank {np.linalg.matrix_rank(ctrb)})")
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ModelError(f"LQR Riccati equation has no stabilizing solution: {err}") from None
    K = -np.linalg.solve(R, B.T @ P)
    if not np.all(np.linalg.eigvals(A + B @ K).real < 0):
        raise ModelError("LQR gain does not stabilize the linearization (A + B K not Hurwitz)")
    return K
