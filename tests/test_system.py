"""Any MJCF as the plant (youla_mjx.system) and the task's tip from site kinematics (youla_mjx.kinematics).

float64 throughout (conftest.py). The cart-pole's system is the hand-written model, and its loss computed
through MJX site kinematics equals the closed-form tip's to 1e-12; the tip of both shipped systems equals
the closed form and MuJoCo C's mj_kinematics to 1e-12; the double pendulum is a task of its own (derived
model, six states), and the commands that are cart-pole-only refuse it in one line.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from youla_train import cli
from youla_mjx import cost, dynamics, model, system, trainer
from youla_mjx.policies import LQR, make_policy
from youla_mjx.trainer import TrainConfig

DP = model.MODELS_DIR / "cart_double_pendulum.xml"


@pytest.fixture(scope="module")
def dp() -> system.System:
    return system.load(DP)


def test_the_cart_pole_is_the_hand_written_model_and_auto_picks_derived_elsewhere(cartpole, dp):
    sy = system.of(cartpole)
    assert sy is system.of(cartpole) and sy.analytic == "handwritten" and sy.cartpole is cartpole
    assert (sy.n_x, sy.n_u, sy.state_names) == (4, 1, ("p", "p_dot", "theta", "theta_dot"))
    np.testing.assert_array_equal(sy.K, dynamics.lqr_gain(cartpole.phys))
    np.testing.assert_array_equal(sy.x_start, [-2.0, 0.0, 0.0, 0.0])
    assert sy.analytic_params == cartpole.phys and sy.fingerprint() == model.fingerprint(cartpole)
    assert (dp.analytic, dp.n_x, dp.n_u, dp.cartpole) == ("derived", 6, 1, None)
    assert dp.state_names == ("slider", "hinge1", "hinge2", "slider_dot", "hinge1_dot", "hinge2_dot")
    np.testing.assert_array_equal(dp.x_start, [-2.0, 0, 0, 0, 0, 0])
    # models/README.md's gain (derived.lqr_gain of the file's lqr_q, lqr_r)
    np.testing.assert_allclose(dp.K, [[-10, -99.46, -375.4, -15.55, -51.31, -59.82]], rtol=1e-3)
    with pytest.raises(model.ModelError, match="hand-written model is the cart-pole's, and .*missing joint"):
        system.of(dp, "handwritten")
    with pytest.raises(ValueError, match="analytic_model: unknown 'nope'"):
        system.of(cartpole, "nope")


def _double_pendulum_tip(x, L1=0.5, L2=0.5):
    p, th1, th2 = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([p + L1 * np.sin(th1) + L2 * np.sin(th1 + th2), L1 * np.cos(th1) + L2 * np.cos(th1 + th2)], -1)


def test_tip_from_site_kinematics_is_the_closed_form_and_mujoco_c(cartpole, dp):
    rng = np.random.default_rng(0)
    for sy, closed in ((system.of(cartpole), lambda x: np.asarray(dynamics.tip_position(x, 0.5))),
                       (dp, _double_pendulum_tip)):
        xs = rng.normal(size=(24, sy.n_x)) * 2.0  # angles over more than the full circle
        got = np.asarray(jax.jit(lambda x, sy=sy: sy.tip(sy.kinematic_model(), x))(jnp.asarray(xs)))
        np.testing.assert_allclose(got, closed(xs), rtol=0, atol=1e-12)
        np.testing.assert_allclose(got, sy.tip_world(xs)[:, [0, 2]], rtol=0, atol=1e-12)


def test_the_cart_pole_loss_through_kinematics_is_the_closed_form_loss(cartpole):
    """The cart-pole's numbers do not change: the trainer's loss (tip from MJX site kinematics) equals the
    cost with the closed-form tip (p + L sin th, L cos th) on the same rollouts to 1e-12, on both plants."""
    for plant in ("analytic", "mjx"):
        problem = trainer.Problem(TrainConfig(policy="lqr", plant=plant, horizon_s=0.5, goal_factor=1, batch=4),
                                  cartpole)
        x0s = problem.epoch_x0(problem.seed_key(0), 0)
        got = jax.jit(lambda: problem.batch_losses([LQR()], x0s, problem.nominal_params))()
        (tr,), _, _ = problem._joint([LQR()], x0s, problem.nominal_params, None, problem.n_steps)
        closed = lambda x: dynamics.tip_position(x, cartpole.task.tip_length)
        want = jnp.mean(jax.vmap(lambda x, u: cost.trajectory_cost(x, u, problem.plant.dt, cartpole.task, closed,
                                                                   problem.weights))(tr.x, tr.u))
        np.testing.assert_allclose(float(got[0]), float(want), rtol=1e-12)


def test_a_problem_on_the_double_pendulum_samples_its_states_and_refuses_wrong_sizes(dp):
    problem = trainer.Problem(TrainConfig(policy="lqr", plant="mjx", eval_batch=3), dp)
    assert problem.eval_x0.shape == (3, 6) and problem.ctx.K.shape == (1, 6)
    np.testing.assert_allclose(np.asarray(problem.eval_x0).mean(0)[0], -2.0, atol=0.2)
    with pytest.raises(ValueError, match=r"x0_mean: must be 6 finite numbers \(state slider, hinge1"):
        trainer.Problem(TrainConfig(policy="lqr", x0_mean=(-2.0, 0.0, 0.0, 0.0)), dp)


def test_youla_on_the_double_pendulum_is_certified_at_initialization(dp):
    """A Youla policy sized by the system (six states) on the derived analytic plant: the closed loop's
    certificate (continuous form, the observer's model the plant's) holds, and its margin is the slowest of
    the LQR loop's (-1.312 1/s, models/README.md) and the controller's modes."""
    from youla_mjx import certificate

    problem = trainer.Problem(TrainConfig(policy="youla"), dp)
    pol = make_policy("youla", key=jax.random.PRNGKey(0), n_x=6, n_u=1, n_q=4, width=8, r_width=4)
    cert = certificate.certify(pol, problem.ctx, problem.plant, problem.nominal_params)
    assert cert.form == "continuous" and cert.certified and cert.equilibrium_residual == 0.0
    modes = max(float(np.max(pol.lambda_x(dp.dt))), float(np.max(pol.lambda_q(dp.dt)[0])))
    np.testing.assert_allclose(cert.margin, max(-1.312, modes), rtol=1e-3)


@pytest.mark.parametrize("argv", [["certify", "--policy", "youla", "--model", str(DP)], ["identify", "--model", str(DP)],
                                  ["train", "--model", str(DP), "--analytic-model", "handwritten"]])
def test_cart_pole_only_commands_refuse_another_system_in_one_line(argv, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(argv + ["--out", str(out)] if argv[0] != "certify" else argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cart-pole" in err[0] and str(DP) in err[0], err
    assert not out.exists()


@pytest.mark.slow  # ~280 s (analytic) and ~600 s (mjx) on a shared 2-core CPU, nearly all of it compiling
@pytest.mark.parametrize("plant", ["analytic", "mjx"])
def test_compare_trains_the_double_pendulum_and_certifies_every_youla_seed(plant, tmp_path, capsys):
    """`youla compare --model models/cart_double_pendulum.xml` at tiny sizes: every class trains on the
    derived analytic plant or MJX, the summary has six-state rollouts, and every Youla seed is certified."""
    import json

    out = tmp_path / "run"
    argv = ["compare", "--model", str(DP), "--plant", plant, "--policies", "youla_mad,youla,lqr", "--seeds", "2",
            "--epochs", "2", "--batch", "2", "--eval-batch", "2", "--eval-every", "2", "--chunk", "2",
            "--horizon-s", "0.25", "--goal-factor", "1", "--no-recording", "--quiet", "--out", str(out)]
    assert cli.main(argv) == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    config = json.loads((out / "config.json").read_text())
    assert config["x0_mean"] == [-2.0, 0.0, 0.0, 0.0, 0.0, 0.0] and config["model_content"]["state"][0] == "slider"
    for name in ("youla_mad", "youla"):
        seeds = summary["policies"][name]["seeds"]
        assert len(seeds) == 2 and all(s["certified"] for s in seeds), seeds
        assert all(np.isfinite(s["final_loss"]) for s in seeds)
    assert (out / "figures" / "tip_paths.png").stat().st_size > 0
