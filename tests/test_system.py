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

from _util import double_pendulum_states
from youla_train import cli
from youla_mjx import cost, dynamics, model, system, trainer
from youla_mjx import plant as plant_lib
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


def test_a_plant_steps_under_jit_before_its_system_was_ever_built():
    """A model whose System is first asked for inside a trace (scripts/mjx_step_profile.py jits
    ``MjxPlant(cp).step`` on a fresh CartPole): the System is built with concrete arrays, and the jitted step
    equals MuJoCo C's ``mj_step`` to 1e-10."""
    import mujoco

    from _util import c_step
    from youla_mjx._mjx import put_model
    from youla_mjx.plant import MjxPlant

    cp = model.load()  # a new object: nothing of it is cached yet
    plant = MjxPlant(cp)
    x, u = np.array([-2.0, 0.1, 0.05, -0.2]), np.array([0.3])
    stepped = jax.jit(plant.step)(put_model(cp.mj), jnp.asarray(x), jnp.asarray(u))
    assert isinstance(plant.system.K, np.ndarray)
    want = c_step(cp, cp.mj, mujoco.MjData(cp.mj), x, u)
    np.testing.assert_allclose(np.asarray(stepped), want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("path", [model.DEFAULT_MODEL, model.MODELS_DIR / "cart_double_pendulum.xml"],
                         ids=["cartpole", "double_pendulum"])
def test_a_system_loaded_inside_a_trace_is_the_eager_one(path):
    """``system.load`` (hand-written and derived models alike) called inside ``jax.jit`` builds the System
    with concrete arrays: the same gain and start state as outside any trace."""
    eager = system.load(path)
    seen = {}

    def f(x):
        seen["sys"] = system.load(path)
        return x + seen["sys"].K.sum()

    jax.jit(f)(jnp.zeros(()))
    traced = seen["sys"]
    assert isinstance(traced.K, np.ndarray) and isinstance(traced.x_start, np.ndarray)
    np.testing.assert_array_equal(traced.K, eager.K)
    np.testing.assert_array_equal(traced.x_start, eager.x_start)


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
        closed = lambda x: dynamics.tip_position(x, cartpole.task.tip_length)

        def both():  # one compiled program: the trainer's loss and the closed-form cost of its rollouts
            got = problem.batch_losses([LQR()], x0s, problem.nominal_params)
            (tr,), _, _ = problem._joint([LQR()], x0s, problem.nominal_params, None, problem.n_steps)
            want = jnp.mean(jax.vmap(lambda x, u: cost.trajectory_cost(x, u, problem.plant.dt, cartpole.task,
                                                                       closed, problem.weights))(tr.x, tr.u))
            return got[0], want

        got, want = jax.jit(both)()
        np.testing.assert_allclose(float(got), float(want), rtol=1e-12)


def test_an_mjx_step_of_the_double_pendulum_is_the_derived_models_rk4_step_with_u_held(dp):
    """``mjx.step`` of the double pendulum's MJCF (RK4, ctrl held over the step) equals the derived model's RK4
    step with u held, the analytic plant's sampled-data form, at random states over the whole circle and large
    inputs (1e-10): the MJX plant is that loop. The analytic plant's default, the paper's neural ODE,
    re-evaluates u at every RK4 stage, which this system's LQR gain (up to 375 per rad) makes another loop
    (docs/results.md)."""
    mjx_plant, mjx_params = plant_lib.make_plant("mjx", dp)
    sampled = plant_lib.analytic_plant(dp, continuous=False)
    xs, us = (jnp.asarray(a) for a in double_pendulum_states(16, seed=2))
    step = jax.jit(jax.vmap(lambda x, u: (mjx_plant.step(mjx_params, x, u), sampled.step(dp.analytic_params, x, u))))
    x_mjx, x_rk4 = step(xs, us)
    assert np.abs(np.asarray(x_mjx - xs)).max() > 0.1  # the steps move
    np.testing.assert_allclose(x_mjx, x_rk4, rtol=1e-10, atol=1e-10)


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


DP_SCALES = {"mass:link1": 1.7, "length:link1": 1.3, "length:link2": 0.8, "mass:cart": 1.2,
             "damping:hinge2": 3.0, "gear:force": 0.6}


def _edited_double_pendulum(scales):
    """DP_SCALES applied by editing the MJCF (MjSpec) and re-compiling it: link1's length moves its point mass
    and the second link's body; link2's moves its point mass and the tip site."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(DP))
    l1, l2, cart = spec.body("link1"), spec.body("link2"), spec.body("cart")
    l1.mass *= scales["mass:link1"]
    l1.inertia = np.maximum(np.asarray(l1.inertia) * scales["mass:link1"] * scales["length:link1"] ** 2,
                            mujoco.mjMINVAL)
    l1.ipos = np.asarray(l1.ipos) * scales["length:link1"]
    l2.pos = np.asarray(l2.pos) * scales["length:link1"]
    l2.ipos = np.asarray(l2.ipos) * scales["length:link2"]
    l2.inertia = np.maximum(np.asarray(l2.inertia) * scales["length:link2"] ** 2, mujoco.mjMINVAL)
    spec.site("tip").pos = np.asarray(spec.site("tip").pos) * scales["length:link2"]
    cart.mass *= scales["mass:cart"]
    cart.inertia = np.asarray(cart.inertia) * scales["mass:cart"]
    hinge2 = spec.joint("hinge2")
    damping = np.array(hinge2.damping, dtype=float) if np.ndim(hinge2.damping) else None
    if damping is None:
        hinge2.damping = hinge2.damping * scales["damping:hinge2"]
    else:
        damping[0] *= scales["damping:hinge2"]
        hinge2.damping = damping
    act = spec.actuator("force")
    gear = np.array(act.gear, dtype=float)
    gear[0] *= scales["gear:force"]
    act.gear = gear
    return spec.compile()


def test_scale_factors_by_element_name_equal_the_edited_mjcf(cartpole, dp):
    """Mismatch and randomization of any system: scale factors of named bodies, joints and actuators equal
    the MJCF edited and re-compiled (derived fields by mj_setConst included), and the cart-pole's names are
    those of its elements, bit for bit."""
    from youla_mjx import plant

    scaled, edited = plant.scale_mjmodel(dp, DP_SCALES), _edited_double_pendulum(DP_SCALES)
    for field in ("body_mass", "body_inertia", "body_ipos", "body_pos", "site_pos", "dof_damping", "actuator_gear",
                  "body_subtreemass", "dof_M0", "actuator_acc0"):
        np.testing.assert_allclose(getattr(scaled, field), getattr(edited, field), rtol=1e-12, atol=1e-14,
                                   err_msg=field)
    assert np.isclose(scaled.site_pos[dp.tip_site, 2], 0.4)
    for name, generic in (("pole_mass", "mass:pole"), ("pole_length", "length:pole"), ("cart_mass", "mass:cart"),
                          ("damping", "damping:slider"), ("gear", "gear:force")):
        a, b = plant.scale_mjmodel(cartpole, {name: 1.37}), plant.scale_mjmodel(cartpole, {generic: 1.37})
        for field in ("body_mass", "body_inertia", "body_ipos", "site_pos", "dof_damping", "actuator_gear"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{name}: {field}")
    with pytest.raises(ValueError, match="has no body named 'link3'"):
        plant.scale_mjmodel(dp, {"mass:link3": 2.0})
    with pytest.raises(ValueError, match="unknown plant parameter 'inertia:link1'"):
        plant.check_scales({"inertia:link1": 2.0})


def test_the_recording_and_the_figure_draw_the_double_pendulum(dp, tmp_path):
    rr = pytest.importorskip("rerun")
    pytest.importorskip("matplotlib")
    from youla_viz import figures
    from youla_viz.recording import RunRecording

    x = np.random.default_rng(3).normal(size=(2, 1, 11, 6))
    x[..., 0] -= 2.0
    with RunRecording(tmp_path / "recording.rrd", config={}, cartpole=dp, kind="train") as rec:
        _, _, tip = rec.forward_kinematics(x)
        np.testing.assert_allclose(tip[..., [0, 2]], _double_pendulum_tip(x), atol=1e-12)
        rec.log_rollouts("youla", np.arange(11) * dp.dt, x, np.zeros((2, 1, 10)))
    assert rec.rollouts_path.stat().st_size > 0 and rr is not None
    out = figures.tip_paths({"youla": {"t": np.arange(11) * dp.dt, "x": x, "u": np.zeros((2, 1, 10))}}, dp,
                            tmp_path / "tip_paths.png")
    assert out.stat().st_size > 0


def test_the_double_pendulums_stacked_variants_are_its_edited_mjcf(dp):
    """The models a mismatch sweep of the new system vmaps over (issue 22 item 5): the variant DP_SCALES of
    ``mismatch.stack_models`` equals the MJCF edited and re-compiled, stacked beside it, in every batched
    field to 1e-12, and the variant at all scales 1 is the nominal model bit for bit. ``stat`` (MuJoCo's mean
    mass, inertia and size of the model, which only scale the constraint solver and the viewer: this model
    has no constraints) is what the variant leaves at its nominal value. The sweep's metrics on these models
    are compared by the slow test below."""
    from youla_mjx import mismatch
    from youla_mjx._mjx import put_model

    scales = {k: np.array([v, 1.0]) for k, v in DP_SCALES.items()}
    models, axes, n = mismatch.stack_models(dp, scales, [put_model(_edited_double_pendulum(DP_SCALES))])
    assert n == 3
    flat = jax.tree_util.tree_leaves_with_path(models)
    batched = [(jax.tree_util.keystr(p), np.asarray(a), np.asarray(b)) for (p, a), ax, b in
               zip(flat, jax.tree.leaves(axes, is_leaf=lambda x: x is None), jax.tree.leaves(put_model(dp.mj)))
               if ax == 0]
    names = {name for name, _, _ in batched}
    assert {".body_mass", ".body_ipos", ".body_pos", ".site_pos", ".dof_damping", ".actuator_gear", ".dof_M0"} <= names
    for name, a, nominal in batched:
        np.testing.assert_array_equal(a[1], nominal, err_msg=name)
        if not name.startswith(".stat."):
            np.testing.assert_allclose(a[0], a[2], rtol=1e-12, atol=1e-14, err_msg=name)


@pytest.mark.slow  # lqr ~7 min, youla and lqr ~8 min of a loaded 2-core CPU, nearly all compiling
@pytest.mark.parametrize("classes", [("lqr",), ("youla", "lqr")])
def test_a_mismatch_sweep_of_the_double_pendulum_equals_its_edited_mjcf(dp, classes):
    """Mismatch works for the new system (issue 22 item 5): in one vmapped program on MJX, the point DP_SCALES
    (named bodies, joints and the actuator) equals the MJCF edited and re-compiled, stacked as a further model
    of the same program, in every metric; the mismatch moves LQR's sampled-data margin off the nominal
    point's, and the rows name the scale factors. One case sweeps lqr, the other a six-state Youla class (two
    seeds) with it."""
    import equinox as eqx

    from youla_mjx import mismatch
    from youla_mjx._mjx import put_model

    problem = mismatch.mjx_problem(TrainConfig(policy="lqr", plant="mjx", eval_batch=4, horizon_s=0.25,
                                               goal_factor=1), dp)
    youla = eqx.filter_vmap(lambda k: make_policy("youla", key=k, n_x=6, n_u=1, n_q=4, width=8, r_width=4))(
        jax.vmap(jax.random.PRNGKey)(jnp.arange(2)))
    parts = {"youla": eqx.partition(youla, eqx.is_inexact_array), "lqr": eqx.partition(LQR(), eqx.is_inexact_array)}
    parts = {n: parts[n] for n in classes}
    scales = {k: np.array([v, 1.0]) for k, v in DP_SCALES.items()}
    models, axes, n = mismatch.stack_models(dp, scales, [put_model(_edited_double_pendulum(DP_SCALES))])
    assert n == 3
    out = mismatch.Sweep(problem, {c: st for c, (_, st) in parts.items()})(
        {c: ps for c, (ps, _) in parts.items()}, models, axes)
    for name in classes:
        S = 2 if name == "youla" else 1
        for k in mismatch.METRICS:
            assert out[name][k].shape == (3, S), (name, k)
            np.testing.assert_allclose(out[name][k][0], out[name][k][2], rtol=1e-9, atol=1e-12, err_msg=k)
        assert np.all(np.isfinite(out[name]["eval_cost"])) and np.all(out[name]["equilibrium_residual"] < 1e-9)
    margin = out["lqr"]["stability_margin"][:, 0]
    assert margin[1] < 0 and abs(margin[0] - margin[1]) > 1e-3, margin
    rows = mismatch.to_rows("lqr", scales, {k: v[:2] for k, v in out["lqr"].items()}, DP.name)
    assert [r["params"] for r in rows] == [dict(DP_SCALES), {k: 1.0 for k in DP_SCALES}]
