"""The cart double pendulum (models/cart_double_pendulum.xml) through the derived model (youla_mjx.derived).

float64 throughout (conftest.py). No hand-written model exists for this system, so MuJoCo C is the reference:
``mj_forward``'s ``qacc`` for the vector field, Richardson-extrapolated central differences of it for the
Jacobians that ``jax.jacfwd`` gives.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from _util import double_pendulum_states, session_compilation_cache
from youla_train import cli
from youla_mjx import derived, model

session_compilation_cache()

PATH = model.MODELS_DIR / "cart_double_pendulum.xml"
DT_RK4_BOUND = 2.5  # |lambda| dt below this keeps the closed loop's fastest mode inside RK4's stability region


@pytest.fixture(scope="module")
def dp():
    mj = model.compile_mjcf(PATH)
    return mj, derived.derive(mj, PATH)


def _qacc(mj, data, x, u):
    """MuJoCo C's q_ddot at (x, u) after mj_forward."""
    data.qpos[:], data.qvel[:], data.ctrl[:] = x[:mj.nq], x[mj.nq:], u
    mujoco.mj_forward(mj, data)
    return data.qacc.copy()


def _moment(mj):
    """B of the one motor: its gear at the dof of the joint it drives."""
    b = np.zeros(mj.nv)
    b[mj.jnt_dofadr[mj.actuator_trnid[0, 0]]] = mj.actuator_gear[0, 0]
    return b


def test_layout_and_geometry(dp):
    """The state layout, and the geometry models/README.md states: at the equilibrium (qpos0, both links up)
    the tip site is the goal site and coincides with the second link's point mass; the tip's position in
    the state; two obstacles of one radius."""
    mj, d = dp
    assert d.state_names == ("slider", "hinge1", "hinge2", "slider_dot", "hinge1_dot", "hinge2_dot")
    assert d.joint_kinds == ("slide", "hinge", "hinge") and d.nu == 1
    np.testing.assert_array_equal(d.x_star, np.zeros(6))
    data = mujoco.MjData(mj)
    mujoco.mj_forward(mj, data)
    tip = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, "tip")
    goal = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, "goal")
    link2 = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "link2")
    np.testing.assert_allclose(data.site_xpos[tip], data.site_xpos[goal], atol=1e-15)
    np.testing.assert_allclose(data.xipos[link2], data.site_xpos[tip], atol=1e-15)
    assert data.site_xpos[tip][2] > 0  # both links up
    # hinge2 is relative to link1: tip = (p + L1 sin th1 + L2 sin(th1 + th2), L1 cos th1 + L2 cos(th1 + th2))
    L1, L2 = float(mj.body_pos[link2][2]), float(mj.site_pos[tip][2])
    for p, th1, th2 in double_pendulum_states(8, seed=2)[0][:, :3]:
        data.qpos[:] = p, th1, th2
        mujoco.mj_kinematics(mj, data)
        want = [p + L1 * np.sin(th1) + L2 * np.sin(th1 + th2), 0.0, L1 * np.cos(th1) + L2 * np.cos(th1 + th2)]
        np.testing.assert_allclose(data.site_xpos[tip], want, atol=1e-14)
    obstacles = [i for i in range(mj.nsite) if model.OBSTACLE_SITE_PATTERN.match(mj.site(i).name)]
    assert len(obstacles) == 2 and len({float(mj.site_size[i][0]) for i in obstacles}) == 1


def test_derived_f_and_g_equal_mujoco_c(dp):
    """f(x), g(x) and f(x) + g(x) u against mj_forward's qacc at random states and inputs (1e-10)."""
    mj, d = dp
    data = mujoco.MjData(mj)
    xs, us = double_pendulum_states(32, seed=0)
    f_and_g = jax.jit(jax.vmap(lambda x: (derived.drift(d, x), derived.input_gain(d, x))))
    f, g = (np.asarray(a) for a in f_and_g(jnp.asarray(xs)))
    xdot = [np.asarray(d.field(jnp.asarray(x), jnp.asarray(u))) for x, u in zip(xs, us)]  # what `youla model` calls
    for x, u, f_x, g_x, xdot_x in zip(xs, us, f, g, xdot):
        qacc0 = _qacc(mj, data, x, [0.0])
        gain = np.zeros((1, mj.nv))  # M(q)^-1 B, with B the motor's gear at its joint's dof
        mujoco.mj_solveM(mj, data, gain, _moment(mj)[None])
        gain = gain[0]
        np.testing.assert_allclose(xdot_x, np.concatenate([x[3:], _qacc(mj, data, x, u)]), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(f_x, np.concatenate([x[3:], qacc0]), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(g_x[:, 0], np.concatenate([np.zeros(3), gain]), rtol=1e-10, atol=1e-10)


def _richardson(fun, z, h):
    """d fun / dz by central differences at steps h and h/2, Richardson-extrapolated (error O(h^4))."""
    cols = []
    for e in np.eye(z.size):
        c = [(fun(z + s * e) - fun(z - s * e)) / (2 * s) for s in (h, h / 2)]
        cols.append((4 * c[1] - c[0]) / 3)
    return np.stack(cols, axis=1)


def test_linearization_against_finite_differences(dp):
    """jax.jacfwd's Jacobians of the derived field against Richardson-extrapolated central differences of
    MuJoCo C's mj_forward, at the equilibrium (derived.linearize, A and B) and at random states and inputs."""
    mj, d = dp
    data = mujoco.MjData(mj)

    def field(z):  # z = (x, u), MuJoCo C
        return np.concatenate([z[3:6], _qacc(mj, data, z[:6], z[6:])])

    A, B = derived.linearize(d)
    fd = _richardson(field, np.zeros(7), 1e-3)
    np.testing.assert_allclose(A, fd[:, :6], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(B, fd[:, 6:], rtol=1e-9, atol=1e-9)
    xs, us = double_pendulum_states(4, seed=1)
    for x, u in zip(xs, us):
        jx, ju = (np.asarray(j) for j in d.jacobians(jnp.asarray(x), jnp.asarray(u)))  # compiled by linearize
        fd = _richardson(field, np.concatenate([x, u]), 1e-3)
        np.testing.assert_allclose(jx, fd[:, :6], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ju, fd[:, 6:], rtol=1e-9, atol=1e-9)


def test_youla_model_json_is_a_stable_loop(dp, capsys):
    """`youla model --json` on the double pendulum: the LQR loop is Hurwitz, its fastest mode is inside
    RK4's stability region at the MJCF's timestep, and x_dot at the given point is MuJoCo C's."""
    mj, d = dp
    x = [0.1, 0.2, -0.3, 0.0, 0.5, -0.5]
    assert cli.main(["model", "--model", str(PATH), "--json", "--x", ",".join(map(str, x)), "--u", "2"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["state"] == list(d.state_names) and out["x"] == x and out["u"] == [2.0]
    np.testing.assert_allclose(out["xdot"], np.concatenate([x[3:], _qacc(mj, mujoco.MjData(mj), np.array(x), [2.0])]),
                               rtol=1e-10, atol=1e-10)
    A, B, K = (np.asarray(out[k]) for k in ("A", "B", "K"))
    assert A.shape == (6, 6) and B.shape == (6, 1) and K.shape == (1, 6)
    eig = np.array([complex(*e) for e in out["eig"]])
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(np.linalg.eigvals(A + B @ K)), rtol=1e-9)
    assert np.all(eig.real < 0)
    assert np.max(np.abs(eig)) * float(mj.opt.timestep) < DT_RK4_BOUND


def test_youla_model_refuses_a_model_without_a_tip_site(tmp_path, capsys):
    """The double pendulum with its tip site removed: one line naming the site, exit 2."""
    text = PATH.read_text()
    line = next(s for s in text.splitlines() if '<site name="tip"' in s)
    path = tmp_path / "no_tip.xml"
    path.write_text(text.replace(line, ""))
    assert cli.main(["model", "--model", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing site named 'tip'" in err[0] and str(path) in err[0]
