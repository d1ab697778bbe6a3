"""`youla identify` and ``youla_mjx.identify``: the fitted scales against the ground truth of the data.

The default tests record their data on the sampled-data analytic plant (MJX steps the same RK4 scheme to
~1e-14 per step, ``tests/test_foundation.py``), small: 3 episodes of 2 s, and every fit of the default suite goes through one compiled program (the grid
fixture's: gear held at 1). The tests with all five parameters free (another program: the unidentifiable
common scaling) and the end-to-end command on MJX are in the slow suite.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from _util import restore_jax_config, snapshot  # noqa: F401  (restore_jax_config is an autouse fixture)
from youla_train import cli
from youla_mjx import dynamics, identify, model, plant as plant_lib
from youla_mjx.model import PhysParams

SMALL = identify.Experiment(episodes=3, duration_s=2.0, horizon=20)
NOISE = 1e-3
# Grid of true plants, gear at its nominal value (it is held fixed at 1 in the fit, so the other four are
# identifiable); the last two are measured with noise.
GRID = [dict(pole_mass=0.5, cart_mass=2.0, pole_length=1.5, damping=3.0),
        dict(pole_mass=2.0, cart_mass=0.5, pole_length=0.7, damping=0.3),
        dict(pole_mass=1.0, cart_mass=1.0, pole_length=1.0, damping=1.0),
        dict(pole_mass=1.5, cart_mass=1.25, pole_length=0.8, damping=2.0)]
NOISY = [dict(pole_mass=1.0, cart_mass=1.0, pole_length=1.0, damping=1.0),
         dict(pole_mass=1.5, cart_mass=0.8, pole_length=1.2, damping=0.5)]


def _collect(cartpole, truths, exp):
    """Data of every true plant in ``truths`` (vmapped analytic sampled-data plant, nominal LQR)."""
    plant = plant_lib.AnalyticPlant(cartpole.dt, continuous=False)
    params = PhysParams(*(jnp.asarray([plant_lib.scale_phys(cartpole.phys, t)[i] for t in truths])
                          for i in range(len(PhysParams._fields))))
    K = jnp.asarray(dynamics.lqr_gain(cartpole.phys))
    return identify.collect(plant, params, K, exp, in_axes=0)


@pytest.fixture(scope="module")
def grid_data(cartpole):
    """Data of the noise-free grid and the noisy points, in that order (a leading axis over the points)."""
    data = _collect(cartpole, GRID + NOISY, SMALL)
    # Measurement noise added to the recorded states of the last points (the fit takes u as recorded, so
    # whether the loop saw the noise does not matter to it; one compiled experiment serves all points).
    noise = NOISE * jax.random.normal(jax.random.PRNGKey(1), data.y[len(GRID):].shape)
    return data._replace(y=data.y.at[len(GRID):].add(noise))


@pytest.fixture(scope="module")
def grid_fits(cartpole, grid_data):
    """One vmapped fit (gear fixed at 1) over the noise-free grid and the noisy points."""
    fits = identify.fit_many(cartpole.phys, cartpole.dt, grid_data, horizon=SMALL.horizon, fixed={"gear": 1.0})
    return fits[:len(GRID)], fits[len(GRID):]


def test_noise_free_data_give_every_scale_within_1_percent_over_a_grid_of_mismatches(grid_fits):
    for truth, fit in zip(GRID, grid_fits[0]):
        assert fit.converged
        assert all(fit.identifiable.values()) and not fit.null_space
        for name, s in truth.items():
            assert abs(fit.scales[name] / s - 1) < 0.01, (truth, fit.scales)
            assert abs(fit.scales[name] / s - 1) < 1e-6  # in fact to the solver's tolerance
        assert fit.scales["gear"] == 1.0 and fit.std["gear"] == 0.0
        assert fit.rms < 1e-10


def test_with_noise_the_truth_lies_within_the_reported_3_sigma(grid_fits):
    for truth, fit in zip(NOISY, grid_fits[1]):
        assert fit.converged
        # the estimated noise level is the one applied (RSS / degrees of freedom)
        assert abs(fit.sigma / NOISE - 1) < 0.1
        for name, s in truth.items():
            std = fit.std[name]
            assert 0 < std < 0.1 * s  # informative, not vacuous
            assert abs(fit.scales[name] - s) <= 3 * std, (name, fit.scales[name], s, std)


def test_the_recording_opens_on_sim_time_with_a_legend_per_family_and_each_scale_in_its_view(
        cartpole, grid_data, grid_fits, tmp_path):
    """The recording of `youla identify` (its own functions, on the data and fit of the second noisy point),
    read back: one default blueprint, every view with data on the timeline it opens on, at most one legend
    entry per series family, each parameter's y range holding the identified scale +/- 1 std and the true one,
    and the errors before and after on one log10 scale."""
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from _rrd import blueprint_views, entity_data, in_view
    from youla_train.identify_app import recording_series, report
    from youla_viz.identify_recording import identification_recording

    data = jax.tree.map(lambda a: a[len(GRID) + 1], grid_data)
    fit, truth = grid_fits[1][1], {**NOISY[1], "gear": 1.0}
    result = {**fit.to_dict(), "true": truth}
    t, measured, preds = recording_series(data, cartpole.phys, fit.phys, cartpole.dt, SMALL.horizon)
    path = identification_recording(tmp_path / "id" / "recording.rrd", result, t, measured, preds,
                                    report=report(result), mjcf_path=cartpole.path)

    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == ["youla_identify"] and len(reader.blueprints()) == 1
    timeline, views = blueprint_views(path)
    ents = entity_data(path)
    assert timeline == "sim_time"
    kinds = {}
    for view in views:
        selected = in_view(view, ents)
        kinds.setdefault(view["class"], []).append(view)
        if view["class"] == "TextDocument":
            assert any(ents[e]["static"] for e in selected), view
            continue
        assert any("sim_time" in ents[e]["timelines"] for e in selected), view["origin"]
        names = set().union(*(ents[e]["names"] for e in selected))
        family, leaf = view["origin"].split("/")[2], view["origin"].rsplit("/", 1)[1]
        fixed = {"identified ± 1 std"} if leaf in fit.fixed else set()  # std 0: no band
        assert names == {"scales": {"identified", "identified ± 1 std", "true"} - fixed,
                         "states": {"measured", "nominal model", "identified model"},
                         "log10_error": {"nominal model", "identified model"}}[family], (view["origin"], names)
    assert len(kinds["TimeSeries"]) == 5 + 4 + 4 and len(kinds["TextDocument"]) == 3
    # the five scale views share one legend: the first's (pole_mass, free here)
    assert [v["origin"] for v in kinds["TimeSeries"] if v["legend"] and "/scales/" in v["origin"]] == \
        ["/identify/scales/pole_mass"]

    for view in kinds["TimeSeries"]:
        if not view["origin"].startswith("/identify/scales/"):
            continue
        name = view["origin"].rsplit("/", 1)[1]
        s, std, lo, hi = fit.scales[name], fit.std[name], *view["y_range"]
        assert lo < min(s - std, truth[name]) and max(s + std, truth[name]) < hi, (name, view["y_range"])
        # tight enough to tell them apart: at most 1.5 x their spread plus 0.2 % of the scale
        assert hi - lo <= 1.5 * (max(s + std, truth[name]) - min(s - std, truth[name])) + 2e-3 * s + 1e-12
        assert view["name"] == (f"{name}: {s:.4g}" if name != "gear" else "gear: fixed at 1")

    def series(entity):
        return np.concatenate([np.ravel(v) for ch in RrdReader(path).stream() if ch.entity_path == entity
                               and not ch.is_static for v in ch.to_record_batch().column("Scalars:scalars").to_pylist()])

    for k, state in enumerate(("p", "p_dot", "theta", "theta_dot")):
        before = series(f"/identify/log10_error/{state}/nominal")
        after = series(f"/identify/log10_error/{state}/identified")
        with np.errstate(divide="ignore"):
            want = np.log10(np.abs(preds["identified"][:, k] - measured[:, k]))
        ok = np.isfinite(want)  # a window's first sample (error 0) and its last (no prediction) are gaps
        np.testing.assert_allclose(after[ok], want[ok])
        assert np.isnan(after[~ok]).all() and ok.mean() > 0.85
        # the identified model predicts the measured states better than the nominal one, typically and at worst
        assert np.nanmedian(after) < np.nanmedian(before) and np.nanmax(after) < np.nanmax(before), state


COMMON = dict(pole_mass=1.5, cart_mass=2.0, pole_length=0.8, damping=3.0, gear=0.75)


@pytest.mark.slow
def test_at_the_exact_solution_the_common_scaling_of_masses_damping_and_gear_is_the_null_direction(cartpole):
    data = jax.tree.map(lambda a: a[0], _collect(cartpole, [COMMON], SMALL))
    problem = identify.make_problem(cartpole.phys, cartpole.dt)
    Y, U = identify.windows(data.y, data.u, SMALL.horizon)
    exact = identify.Solution(jnp.log(jnp.asarray([COMMON[n] for n in problem.free])), Y[:, 0], 0, True)
    res = identify.analyse(problem, exact, Y, U)
    assert res.identifiable == {"pole_mass": False, "pole_length": True, "cart_mass": False, "damping": False,
                                "gear": False}
    (v,) = res.null_space
    assert set(v) == {"pole_mass", "cart_mass", "damping", "gear"}
    assert np.allclose(np.abs(list(v.values())), 0.5, atol=1e-6)
    assert all(math.isinf(res.std[n]) for n in v) and math.isfinite(res.std["pole_length"])
    assert res.singular_values[-1] < identify.RCOND * res.singular_values[0] < res.singular_values[-2]


@pytest.mark.slow
def test_masses_damping_and_gear_all_free_are_reported_not_identifiable_and_their_ratios_are_exact(cartpole):
    truth = COMMON
    data = jax.tree.map(lambda a: a[0], _collect(cartpole, [truth], SMALL))
    fit = identify.fit(cartpole.phys, cartpole.dt, data, horizon=SMALL.horizon)
    assert fit.converged
    assert fit.identifiable == {"pole_mass": False, "pole_length": True, "cart_mass": False, "damping": False,
                                "gear": False}
    assert abs(fit.scales["pole_length"] / 0.8 - 1) < 0.01 and math.isfinite(fit.std["pole_length"])
    assert all(math.isinf(fit.std[n]) for n in ("pole_mass", "cart_mass", "damping", "gear"))
    # the one direction: the four log-scales together (unit vector, components 1/2, sign free)
    (v,) = fit.null_space
    assert set(v) == {"pole_mass", "cart_mass", "damping", "gear"}
    assert np.allclose(np.abs(list(v.values())), 0.5, atol=1e-6)
    for name in ("pole_mass", "cart_mass", "damping"):  # ratios to the gear are identified
        assert abs((fit.scales[name] / fit.scales["gear"]) / (truth[name] / truth["gear"]) - 1) < 0.01
    # along the direction the fit stays at its start (sum of the four log-scales 0), and the model is exact
    assert abs(sum(math.log(fit.scales[n]) for n in v)) < 1e-9
    assert identify.linearization_error(fit.phys, plant_lib.scale_phys(cartpole.phys, truth)) < 1e-9


def test_identified_mjcf_reproduces_the_identified_models_one_step_prediction(cartpole, tmp_path):
    scales = dict(pole_mass=1.37, pole_length=0.81, cart_mass=2.3, damping=2.9, gear=0.77)
    path = tmp_path / "identified.xml"
    path.write_text(identify.identified_mjcf(cartpole, scales))
    cp = model.load(path)  # what every command does with --model
    phys = plant_lib.scale_phys(cartpole.phys, scales)
    assert cp.point_mass
    np.testing.assert_allclose(np.array(cp.phys), np.array(phys), rtol=1e-15, atol=0)
    dynamics.lqr_gain(cp.phys)
    rng = np.random.default_rng(0)
    data = mujoco.MjData(cp.mj)
    worst = 0.0
    for _ in range(20):
        x, u = rng.normal(0, [0.5, 0.5, 0.3, 0.5]), rng.normal(0, 2.0, 1)
        data.qpos[list(cp.qpos_adr)], data.qvel[list(cp.qvel_adr)], data.ctrl[:] = x[[0, 2]], x[[1, 3]], u
        mujoco.mj_step(cp.mj, data)
        mj_next = np.array([data.qpos[cp.qpos_adr[0]], data.qvel[cp.qvel_adr[0]], data.qpos[cp.qpos_adr[1]],
                            data.qvel[cp.qvel_adr[1]]])
        worst = max(worst, float(np.max(np.abs(mj_next - np.asarray(dynamics.rk4_step(jnp.asarray(x), jnp.asarray(u),
                                                                                        cp.dt, phys))))))
    assert worst < 1e-12


BAD = {
    "unknown parameter": (["--true", "pole_mas=2"], "true: unknown plant parameter 'pole_mas'"),
    "not NAME=SCALE": (["--true", "cart_mass"], "true: expected NAME=SCALE"),
    "scale <= 0": (["--true", "gear=0"], "true: plant parameter 'gear': scale factors must be finite and > 0"),
    "repeated": (["--fix", "gear=1", "--fix", "gear=2"], "fix: 'gear' is given twice"),
    "all fixed": ([a for n in plant_lib.PARAM_NAMES for a in ("--fix", f"{n}=1")], "fix: every parameter is fixed"),
    "negative noise": (["--noise", "-1e-3"], "noise: must be >= 0"),
    "window longer than episode": (["--duration-s", "0.2"], "duration_s:"),
    "missing model": (["--model", "/nonexistent/cartpole.xml"], "model: model file not found"),
    "nominal not a point mass": (["--nominal", str(model.RIGID_POLE_MODEL)], "model:"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, tmp_path, capsys):
    flags, message = BAD[case]
    out = tmp_path / "out"
    code = cli.main(["identify", "--out", str(out), *flags])
    _, err = capsys.readouterr()
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("youla: error: ") and message in lines[0], err
    assert not out.exists() and snapshot(tmp_path) == {}


@pytest.mark.slow
def test_the_command_on_mjx_writes_a_model_every_command_accepts(tmp_path, capsys):
    out = tmp_path / "id"
    argv = ["identify", "--out", str(out), "--true", "cart_mass=2", "--true", "pole_length=0.8", "--true",
            "gear=0.75", "--fix", "gear=0.75", "--episodes", "3", "--duration-s", "2", "--no-cache"]
    assert cli.main(argv) == 0
    res = json.loads((out / "identified.json").read_text())
    assert res["true"] == {"pole_mass": 1.0, "pole_length": 0.8, "cart_mass": 2.0, "damping": 1.0, "gear": 0.75}
    assert all(abs(e) < 1e-6 for e in res["error"].values()) and res["fit"]["converged"]
    assert all(res["identifiable"].values())
    assert (out / "figures" / "prediction_error.png").stat().st_size > 0 and (out / "recording.rrd").is_file()
    capsys.readouterr()
    assert cli.main(["certify", "--policy", "lqr", "--random", "1", "--plant", "mjx", "--model",
                     str(out / "identified.xml")]) == 0
    assert json.loads(capsys.readouterr().out)["fraction_certified"] == 1.0
