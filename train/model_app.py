"""``youla model``: the input-affine model an MJCF defines (``youla_mjx.derived``), without training.

Prints the state layout (joint names, positions then velocities), the timestep, the equilibrium, A, B, the
LQR gain K (u = K (x - x*)) and the eigenvalues of A + B K, and x_dot = f(x) + g(x) u at ``--x``/``--u``
(default: the equilibrium and u = 0). With ``--json`` it prints one object instead::

    {"model", "state", "x", "u", "xdot", "A", "B", "K", "eig"}      # eig: [[re, im], ...]

Bad input (an unsupported MJCF, one without a ``tip`` site, a wrong number of values) raises ``ValueError``
with one line naming the field; the CLI exits with code 2.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np

from youla_mjx import derived, dynamics, model


@dataclasses.dataclass(frozen=True)
class Args:
    """The model an MJCF defines: state layout, equilibrium, linearization, LQR gain, and f(x) + g(x) u."""

    model: Path | None = None
    """MJCF file (default models/cartpole.xml): hinge and slide joints, motor actuators, a site named tip."""
    x: str | None = None
    """State at which to evaluate x_dot, comma-separated in the printed layout (default: the equilibrium)."""
    u: str | None = None
    """Control, comma-separated, one value per actuator (default: 0)."""
    keyframe: str | None = None
    """Name of the MJCF keyframe that holds the equilibrium (default: qpos0)."""
    json: bool = False
    """Print one JSON object instead of the text report."""


def _values(text: str | None, n: int, field: str, default: np.ndarray) -> np.ndarray:
    if text is None:
        return default
    try:
        v = np.array([float(t) for t in text.split(",")], np.float64)
    except ValueError:
        raise ValueError(f"{field}: expected {n} comma-separated numbers, got '{text}'") from None
    if v.size != n:
        raise ValueError(f"{field}: expected {n} values, got {v.size} ('{text}')")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{field}: values must be finite, got '{text}'")
    return v


def _matrix(a) -> str:
    return "\n".join("  [" + ", ".join(f"{v: .6g}" for v in row) + "]" for row in np.atleast_2d(a))


def run(args: Args) -> dict:
    """Derive the model of ``args.model`` and print it; returns the JSON object."""
    path = Path(args.model) if args.model is not None else model.DEFAULT_MODEL
    try:
        mj = model.compile_mjcf(path)
        model.check_numbers(mj, path)
        with dynamics.x64():
            d = derived.derive(mj, path, keyframe=args.keyframe)
            if mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, model.TIP_SITE) < 0:  # the task's tip
                raise model.ModelError(f"{path}: missing site named '{model.TIP_SITE}' (the point whose path "
                                       "the task's cost scores)")
            x = _values(args.x, len(d.state_names), "x", d.x_star)  # checked before anything compiles
            u = _values(args.u, d.nu, "u", np.zeros(d.nu))
            A, B = derived.linearize(d)
            K = derived.lqr_gain(d)
            xdot = np.asarray(d.field(jnp.asarray(x), jnp.asarray(u)), np.float64)
    except model.ModelError as err:
        raise ValueError(f"model: {err}") from None
    eig = np.linalg.eigvals(A + B @ K)
    eig = eig[np.lexsort((eig.imag, eig.real))]
    result = {"model": str(path), "state": list(d.state_names), "x": x.tolist(), "u": u.tolist(),
              "xdot": xdot.tolist(), "A": A.tolist(), "B": B.tolist(), "K": K.tolist(),
              "eig": [[float(e.real), float(e.imag)] for e in eig]}
    if not all(math.isfinite(v) for v in xdot):
        raise ValueError(f"x: x_dot is not finite at x = {x.tolist()}, u = {u.tolist()}")
    if args.json:
        print(json.dumps(result, allow_nan=False), flush=True)
        return result
    lines = [f"model: {path}", f"timestep: {float(mj.opt.timestep):g} s",
             "state: " + ", ".join(f"{i}: {s}" for i, s in enumerate(d.state_names)),
             "joints: " + ", ".join(f"{s} ({k})" for s, k in zip(d.state_names, d.joint_kinds)),
             "equilibrium x*: " + ", ".join(f"{v:g}" for v in d.x_star),
             "A (df/dx at x*):", _matrix(A), "B (g(x*)):", _matrix(B),
             "LQR Q diag: " + ", ".join(f"{v:g}" for v in np.diag(d.Q)) + "; R diag: "
             + ", ".join(f"{v:g}" for v in np.diag(d.R)),
             "K (u = K (x - x*)):", _matrix(K),
             "eig(A + B K): " + ", ".join(f"{e.real:.4g}{e.imag:+.4g}j" for e in eig),
             "at x = [" + ", ".join(f"{v:g}" for v in x) + "], u = [" + ", ".join(f"{v:g}" for v in u) + "]:",
             "x_dot = f(x) + g(x) u = [" + ", ".join(f"{v:.6g}" for v in xdot) + "]"]
    print("\n".join(lines), flush=True)
    return result


__all__ = ["Args", "run"]
