"""Rerun recordings and figures (viz/): written headless, read back, survive a killed run, non-trivial PNGs."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
pytest.importorskip("matplotlib")

from rerun.chunk import RrdReader  # noqa: E402

from _rrd import blueprint_views, entity_data, in_view  # noqa: E402

from youla_viz import figures  # noqa: E402
from youla_viz.recording import RunRecording  # noqa: E402
from youla_mjx.model import load  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
S, E, N, B = 3, 12, 40, 6  # seeds, epochs, samples per rollout, rollouts per seed (more than max_rollouts)


@pytest.fixture(scope="module")
def cartpole():
    return load()


def synthetic_rollouts(seed=0, n=N, s=S, b=B, dodge=1.0):
    """Plausible states: the cart moves from p = -2 to 0 while the pole tilts to pass under the obstacle."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 5.0, n + 1)
    sm = np.clip(t / 3.5, 0, 1)
    sm = sm * sm * (3 - 2 * sm)
    x = np.zeros((s, b, n + 1, 4))
    for i in range(s):
        for j in range(b):
            amp = dodge * (0.95 + 0.1 * rng.standard_normal()) * (1 + 0.3 * i)
            x[i, j, :, 0] = -2.0 + 0.05 * rng.standard_normal() + (2.0 + 0.02 * i) * sm
            x[i, j, :, 2] = -amp * np.sin(np.pi * sm) ** 2 * np.exp(-t / 4)
    x[..., 1] = np.gradient(x[..., 0], t, axis=-1)
    x[..., 3] = np.gradient(x[..., 2], t, axis=-1)
    u = 3.0 * np.diff(x[..., 1], axis=-1) / np.diff(t)[0] / 20.0
    return t, x, u


def synthetic_summary():
    ep = np.arange(60)
    pol = {}
    for k, (name, floor) in enumerate([("youla_mad", 2.0), ("youla", 2.3), ("residual_mlp", 9.0), ("mlp", 23.0)]):
        seeds = []
        for s in range(3):
            curve = floor + 30.0 * np.exp(-ep / (6 + 3 * s + k)) * (1 + 0.05 * s)
            failed = name == "residual_mlp" and s == 2
            curve = list(curve)
            if failed:
                curve[40:] = [float("nan")] * 20
            seeds.append({"seed": s, "final_loss": curve[-1], "loss_curve": curve, "failed": failed})
        pol[name] = {"n_params": 100, "final_loss": {"mean": floor, "min": floor, "max": floor}, "seeds": seeds}
    pol["lqr"] = {"n_params": 0, "final_loss": {"mean": 18.92, "min": 18.92, "max": 18.92}, "seeds": []}
    return {"config": {"plant": "analytic", "preset": "reference"}, "wall_s": 1.0, "policies": pol}


def mismatch_rows(two_d=False):
    rows = []
    grid = [0.5, 0.75, 1.0, 1.25, 1.5]
    for policy, slope in (("youla_mad", 0.3), ("mlp", 0.8)):
        for seed in range(2):
            for a in grid:
                for b in (grid if two_d else [None]):
                    params = {"pole_mass": a} | ({"damping": b} if b is not None else {})
                    margin = 0.4 - slope * abs(a - 1.0) - (0.1 * abs(b - 1) if b else 0) + 0.01 * seed
                    diverged = margin < 0.02 and policy == "mlp" and a > 1.4
                    rows.append({"policy": policy, "seed": seed, "params": params, "certified": margin > 0,
                                 "stability_margin": margin,
                                 "eval_cost": float("inf") if diverged else 2 + 5 * abs(a - 1) * slope,
                                 "collision_rate": 0.0, "goal_rate": 1.0 - abs(a - 1), "diverged": diverged})
    return rows


def temporal_rows(path):
    """Entity path -> (number of temporal rows, static?) over all chunks of the recording store."""
    rows, static = {}, set()
    for ch in RrdReader(path).stream():
        if ch.is_static:
            static.add(ch.entity_path)
        else:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    return rows, static


def blueprint_fields(path):
    """View origins, contents queries, container names and the time panel's timeline of the file's blueprint."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    out = {"origins": set(), "queries": set(), "names": set(), "timeline": None}
    for ch in reader.stream(store=store):
        batch = ch.to_record_batch()
        for col in batch.schema.names:
            if not col.endswith(("space_origin", "ViewContents:query", "display_name", "TimePanelBlueprint:timeline")):
                continue
            vals = [v for cell in batch.column(col).to_pylist() if cell for v in cell]
            if col.endswith("space_origin"):
                out["origins"].update(vals)
            elif col.endswith("ViewContents:query"):
                out["queries"].update(vals)
            elif col.endswith("display_name"):
                out["names"].update(vals)
            elif col == "TimePanelBlueprint:timeline":
                out["timeline"] = vals[-1]
    return out


def test_recording_round_trip(tmp_path, cartpole):
    path = tmp_path / "run" / "recording.rrd"
    rec = RunRecording(path, config={"policies": ["youla_mad", "mlp"], "lr": 0.005}, cartpole=cartpole)
    rng = np.random.default_rng(0)
    for start in range(0, E, 4):  # consecutive chunks of epochs, as the trainer's callback sends them
        ep = np.arange(start, start + 4)
        rec.log_training("youla_mad", ep, {"train/loss": rng.random((4, S)), "train/grad_norm": rng.random((4, S))})
        rec.log_training("mlp", ep, {"train/loss": rng.random((4, S)), "train/grad_norm": rng.random((4, S))})
    rec.log_eval("youla_mad", np.array([0, 5, 10]), {"eval/cost": rng.random((3, S)),
                                                     "eval/collision_rate": np.zeros((3, S)),
                                                     "eval/goal_rate": np.ones((3, S))})
    t, x, u = synthetic_rollouts()
    rec.log_rollouts("youla_mad", t, x, u, xhat=x + 0.01)
    rec.log_rollouts("residual_lstm", t, x, u)  # no observer: no x_hat curves
    rec.close()
    rec.close()  # idempotent

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    bps = reader.blueprints()
    assert bps and all(b.kind == "blueprint" and b.application_id == "youla_mjx" for b in bps)
    rows, static = temporal_rows(path)

    for seed in range(S):
        for policy in ("youla_mad", "mlp"):
            assert rows[f"/train/log10_loss/{policy}/each_seed/seed{seed}"] == E  # one row per epoch
            assert rows[f"/train/log10_grad_norm/{policy}/each_seed/seed{seed}"] == E
        assert rows[f"/eval/log10_cost/youla_mad/each_seed/seed{seed}"] == 3
    assert rows["/train/log10_loss/mlp/mean"] == E
    for p in ("/run/config", "/run/versions", "/run/mjcf"):
        assert p in static, p
    assert not any(p.startswith(("/world", "/signals")) for p in rows), "rollouts live in their own recording"

    rollouts = rec.rollouts_path
    assert rollouts == path.with_name("recording_rollouts.rrd")
    assert [r.application_id for r in RrdReader(rollouts).recordings()] == ["youla_mjx_rollouts"]
    rows, static = temporal_rows(rollouts)
    for seed in range(S):
        base = f"/world/rollouts/youla_mad/seed{seed}"
        for b in range(4):
            assert rows[f"{base}/b{b}/cart"] == N + 1  # one row per sample
            assert rows[f"{base}/b{b}/cart/pole"] == N + 1
            assert rows[f"{base}/b{b}/estimate/cart/pole"] == N + 1
            assert rows[f"/signals/theta/youla_mad/seed{seed}/b{b}"] == N + 1
            assert rows[f"/signals/theta/youla_mad/seed{seed}/b{b}/xhat"] == N + 1
            assert rows[f"/signals/u/youla_mad/seed{seed}/b{b}"] == N
            assert f"{base}/b{b}/tip_path" in static
        assert f"{base}/b4/cart" not in rows  # max_rollouts = 4 per seed
        assert f"/signals/theta/residual_lstm/seed{seed}/b0" in rows
        assert f"/signals/theta/residual_lstm/seed{seed}/b0/xhat" not in rows
    for p in ("/world/scene/geoms/rail", "/world/scene/sites/obstacle1", "/world/scene/sites/obstacle2",
              "/world/scene/sites/goal", "/world/scene/safety/obstacle1", "/world/scene/safety/obstacle2",
              "/world/rollouts/youla_mad/seed0/b0/cart/geom_cart",
              "/world/rollouts/youla_mad/seed0/b0/cart/pole/geom_rod", "/world/class_key"):
        assert p in static, p

    epochs = []
    for ch in RrdReader(path).stream():
        if ch.entity_path == "/train/log10_loss/youla_mad/each_seed/seed1" and not ch.is_static:
            epochs += ch.to_record_batch().column("epoch").to_pylist()
    assert sorted(epochs) == list(range(E))
    texts = {}
    for ch in RrdReader(path).stream():
        if ch.entity_path.startswith("/run/"):
            texts[ch.entity_path] = ch.to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    assert '"lr": 0.005' in texts["/run/config"]
    for pkg in ("jax", "mujoco-core", "mujoco-mjx", "optax", "rerun-sdk", "python"):
        assert f"| {pkg} |" in texts["/run/versions"]
    assert "<mujoco" in texts["/run/mjcf"]

    bp = blueprint_fields(path)
    assert bp["timeline"] == "epoch"
    for origin in ("/train/log10_loss", "/train/log10_grad_norm", "/eval/log10_cost", "/eval/collision_rate",
                   "/eval/goal_rate", "/eval/stability_margin", "/run/config"):
        assert origin in bp["origins"], origin
    assert {"Training", "Run"} <= bp["names"]
    bp = blueprint_fields(rollouts)
    assert bp["timeline"] == "sim_time"
    for origin in ("/signals/theta", "/signals/u/youla_mad", "/signals/p/residual_lstm", "/world"):
        assert origin in bp["origins"], origin
    assert "+ /world/rollouts/residual_lstm/**" in bp["queries"]
    assert {"all classes", "Youla + MAD", "residual LSTM"} <= bp["names"]


def test_scene_follows_the_mjcf(tmp_path, cartpole):
    """Body transforms come from MuJoCo kinematics: the tip is at (p + L sin th, 0, L cos th)."""
    rec = RunRecording(tmp_path / "r.rrd", config={}, cartpole=cartpole, kind="train")
    x = np.array([[-2.0, 0.0, 0.3, 0.0], [0.5, 1.0, -1.2, 2.0], [0.0, 0.0, np.pi, 0.0]])
    rel_pos, rel_quat, tip = rec.forward_kinematics(x)
    L = cartpole.task.tip_length
    np.testing.assert_allclose(tip, np.stack([x[:, 0] + L * np.sin(x[:, 2]), 0 * x[:, 0], L * np.cos(x[:, 2])], -1),
                               atol=1e-12)
    pole = cartpole.body_ids["pole"]
    # the pole turns about +y by theta: quaternion (cos th/2, 0, sin th/2, 0)
    np.testing.assert_allclose(rel_quat[pole], np.stack([np.cos(x[:, 2] / 2), 0 * x[:, 0], np.sin(x[:, 2] / 2),
                                                         0 * x[:, 0]], -1), atol=1e-12)
    np.testing.assert_allclose(rel_pos[cartpole.body_ids["cart"]][:, 0], x[:, 0], atol=1e-12)
    rec.close()


def _static_value(path, entity, column):
    for ch in RrdReader(path).stream():
        if ch.entity_path == entity and ch.is_static:
            batch = ch.to_record_batch()
            if column in batch.schema.names:
                return np.asarray(batch.column(column).to_pylist()[0])
    raise KeyError(entity)


def test_a_changed_mjcf_changes_the_picture(tmp_path):
    from youla_mjx.model import DEFAULT_MODEL

    xml = DEFAULT_MODEL.read_text()
    moved = xml.replace('name="obstacle1" pos="-1.5 0 0.5"', 'name="obstacle1" pos="-1.2 0 0.45"')
    moved = moved.replace('name="cart" type="box" size="0.1 0.05 0.05"', 'name="cart" type="box" size="0.2 0.05 0.08"')
    assert moved.count("-1.2 0 0.45") == 1 and moved.count("0.2 0.05 0.08") == 1
    model = tmp_path / "cartpole.xml"
    model.write_text(moved)
    t, x, u = synthetic_rollouts(n=10, s=1, b=1)
    for name, cp in (("default.rrd", load()), ("moved.rrd", load(model))):
        with RunRecording(tmp_path / name, config={}, cartpole=cp) as rec:
            rec.log_rollouts("youla_mad", t, x, u)
    for name, centre, half in (("default.rrd", [-1.5, 0, 0.5], [0.1, 0.05, 0.05]),
                               ("moved.rrd", [-1.2, 0, 0.45], [0.2, 0.05, 0.08])):
        rollouts = (tmp_path / name).with_name(f"{Path(name).stem}_rollouts.rrd")
        got = _static_value(rollouts, "/world/scene/sites/obstacle1", "Ellipsoids3D:centers")
        np.testing.assert_allclose(got.reshape(-1), centre, atol=1e-6)
        got = _static_value(rollouts, "/world/rollouts/youla_mad/seed0/b0/cart/geom_cart", "Boxes3D:half_sizes")
        np.testing.assert_allclose(got.reshape(-1), half, atol=1e-6)


def test_mismatch_recording(tmp_path, cartpole):
    path = tmp_path / "recording.rrd"
    with RunRecording(path, config={"swept": ["pole_mass", "damping"]}, cartpole=cartpole, kind="mismatch") as rec:
        rec.log_mismatch(mismatch_rows(two_d=True), ["pole_mass", "damping"])
    rows, _ = temporal_rows(path)
    # a curve over pole_mass at each damping value, and the other way round
    assert rows["/mismatch/stability_margin/pole_mass/youla_mad/at_damping_150pct/each_seed/seed0"] == 5
    assert rows["/mismatch/log10_eval_cost/damping/mlp/at_pole_mass_50pct/each_seed/seed1"] == 5
    assert rows["/mismatch/certified/damping/mlp/at_pole_mass_50pct/mean"] == 5
    assert not any(p.startswith("/train/") for p in rows)
    bp = blueprint_fields(path)
    assert bp["timeline"] == "scale_pct"
    assert "/mismatch/stability_margin/damping" in bp["origins"]
    assert "/train/log10_loss" not in bp["origins"]  # no empty training views in a mismatch-only recording
    assert not (tmp_path / "recording_rollouts.rrd").exists()  # nor an empty rollouts recording

    fine = [dict(r, params={"pole_mass": 1.0 + 0.001 * i}) for i, r in enumerate(mismatch_rows()[:5])]
    with RunRecording(tmp_path / "fine.rrd", config={}, cartpole=cartpole, kind="mismatch") as rec:
        rec.log_mismatch(fine, ["pole_mass"])  # scales not distinct at 1 %: grid index instead
    assert blueprint_fields(tmp_path / "fine.rrd")["timeline"] == "grid_index"


def test_killed_run_leaves_a_readable_recording(tmp_path):
    path = tmp_path / "recording.rrd"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from youla_mjx.model import load
        from youla_viz.recording import RunRecording
        rec = RunRecording({str(path)!r}, config={{"epochs": 300}}, cartpole=load())
        for start in range(0, 15, 5):
            ep = np.arange(start, start + 5)
            rec.log_training("youla_mad", ep, {{"train/loss": np.ones((5, 2)), "train/grad_norm": np.ones((5, 2))}})
        os._exit(3)  # killed mid-training: no close(), no footer
    """)
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 3, proc.stderr
    with pytest.warns(Warning, match="no footer"):
        reader = RrdReader(path)
    rows = {}
    for ch in reader.stream():
        if not ch.is_static:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    assert rows["/train/log10_loss/youla_mad/each_seed/seed0"] == 15
    assert rows["/train/log10_grad_norm/youla_mad/each_seed/seed1"] == 15
    assert reader.blueprints(), "the default blueprint is written at the start"


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_address_is_checked(tmp_path, cartpole):
    with pytest.raises(ValueError, match="loopback"):
        RunRecording(tmp_path / "a.rrd", config={}, cartpole=cartpole, connect="rerun+http://192.0.2.1:9876/proxy")
    with pytest.raises(ValueError, match="no Rerun viewer"):
        RunRecording(tmp_path / "b.rrd", config={}, cartpole=cartpole,
                     connect=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    assert not (tmp_path / "a.rrd").exists() and not (tmp_path / "b.rrd").exists()


def test_streams_to_a_loopback_server_and_still_writes_the_file(tmp_path, cartpole):
    port = _free_port()
    server = rr.RecordingStream("youla_test_server")
    server.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port))
    rec = RunRecording(tmp_path / "r.rrd", config={}, cartpole=cartpole,
                       connect=f"rerun+http://127.0.0.1:{port}/proxy")
    rec.log_training("youla", np.arange(5), {"train/loss": np.ones((5, 2))})
    rec.close()
    server.disconnect()
    rows, _ = temporal_rows(tmp_path / "r.rrd")
    assert rows["/train/log10_loss/youla/each_seed/seed1"] == 5


def _check_png(path, min_kb=20):
    import matplotlib.image as mpimg

    path = Path(path)
    assert path.exists() and path.stat().st_size > min_kb * 1024, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) > 300
    assert float(np.var(img[..., :3])) > 1e-3, "image is nearly uniform"


def test_figures_are_written_without_a_display(tmp_path, cartpole):
    import matplotlib

    assert matplotlib.get_backend().lower() == "agg"
    rollouts = {}
    for k, name in enumerate(["youla_mad", "youla", "residual_mlp", "mlp"]):
        t, x, u = synthetic_rollouts(seed=k, dodge=1.0 + 0.15 * k)
        rollouts[name] = {"t": t, "x": x, "u": u}
    rollouts["mlp"]["x"][1, 0, 30:] = np.nan  # a diverged rollout must not break the figure
    out = figures.tip_paths(rollouts, cartpole, tmp_path / "figures" / "tip_paths.png", best_seed={"youla_mad": 0})
    _check_png(out)
    _check_png(figures.training_curves(synthetic_summary(), tmp_path / "figures" / "training_curves.png"))
    paths = figures.mismatch_figures(mismatch_rows(), tmp_path / "figures")
    assert [p.name for p in paths] == ["mismatch_pole_mass.png"]
    paths2 = figures.mismatch_figures(mismatch_rows(two_d=True), tmp_path / "figures2")
    assert sorted(p.name for p in paths2) == ["mismatch_damping.png", "mismatch_pole_mass.png",
                                              "mismatch_pole_mass_damping.png"]
    for p in paths + paths2:
        _check_png(p)


def test_library_and_figures_do_not_import_rerun():
    code = "import sys, youla_mjx, youla_mjx.model, youla_viz.figures; assert 'rerun' not in sys.modules, 'rerun imported'"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


# -- what a person sees at first open: read back from the files and their one blueprint -----------------------

def compare_like_recording(path, cartpole, policies=("youla_mad", "lstm", "lqr")):
    """A compare run's calls, as train/app.py makes them: training chunks, evaluations, then the rollouts."""
    rng = np.random.default_rng(1)
    rec = RunRecording(path, config={"policies": list(policies)}, cartpole=cartpole)
    t, x, u = synthetic_rollouts(n=20, s=2, b=2)
    for k, policy in enumerate(policies):
        for start in range(1, 13, 4):
            ep = np.arange(start, start + 4)
            loss = 2.0 + k + rng.random((4, 2))
            if policy == "lstm" and start == 5:
                loss[1, 0] = 130.0  # one seed's spike
            rec.log_training(policy, ep, {"train/loss": loss, "train/grad_norm": rng.random((4, 2))})
        rec.log_eval(policy, np.array([12]), {"eval/cost": rng.random((1, 2)), "eval/collision_rate": np.zeros((1, 2)),
                                              "eval/goal_rate": np.ones((1, 2)),
                                              "eval/stability_margin": -rng.random((1, 2))})
    for policy in policies:
        rec.log_rollouts(policy, t, x, u, xhat=x + 0.01 if policy.startswith("youla") else None)
    rec.close()
    return rec


def test_every_view_has_data_on_the_timeline_it_opens_with(tmp_path, cartpole):
    rec = compare_like_recording(tmp_path / "run" / "recording.rrd", cartpole)
    with RunRecording(tmp_path / "sweep" / "recording.rrd", config={}, cartpole=cartpole, kind="mismatch") as sweep:
        sweep.log_mismatch(mismatch_rows(two_d=True), ["pole_mass", "damping"])
    files = [rec.path, rec.rollouts_path, sweep.path]
    opens = {}
    for path in files:
        timeline, views = blueprint_views(path)
        opens[path.name if path.parent.name == "run" else "sweep"] = timeline
        data = entity_data(path)
        assert views
        for view in views:
            selected = in_view(view, data)
            if view["class"] == "TextDocument":
                assert any(data[e]["static"] for e in selected), view
            else:  # time series and the animated 3D scene
                assert any(timeline in data[e]["timelines"] for e in selected), (path.name, view["origin"], timeline)
    assert opens == {"recording.rrd": "epoch", "recording_rollouts.rrd": "sim_time", "sweep": "scale_pct"}


def test_legend_entries_per_plot_are_at_most_the_classes(tmp_path, cartpole):
    policies = ("youla_mad", "lstm", "lqr")
    rec = compare_like_recording(tmp_path / "recording.rrd", cartpole, policies)
    with RunRecording(tmp_path / "sweep.rrd", config={}, cartpole=cartpole, kind="mismatch") as sweep:
        sweep.log_mismatch(mismatch_rows(two_d=True), ["pole_mass", "damping"])
    shown = 0
    for path, n_classes in ((rec.path, 3), (rec.rollouts_path, 3), (sweep.path, 2)):
        _, views = blueprint_views(path)
        data = entity_data(path)
        for view in views:
            if view["class"] != "TimeSeries" or not view["legend"]:
                continue
            names = set().union(*(data[e]["names"] for e in in_view(view, data)))
            assert 0 < len(names) <= n_classes, (path.name, view["origin"], sorted(names))
            shown += 1
    assert shown == 6 + 6 * 2  # training metrics and sweep quantities x parameters; not the short rollout plots


def test_each_file_holds_one_default_blueprint(tmp_path, cartpole):
    rec = compare_like_recording(tmp_path / "recording.rrd", cartpole)
    with RunRecording(tmp_path / "sweep.rrd", config={}, cartpole=cartpole, kind="mismatch") as sweep:
        for rows, names in ((mismatch_rows(), ["pole_mass"]), (mismatch_rows(two_d=True), ["pole_mass", "damping"])):
            sweep.log_mismatch(rows, names)  # several sweeps, one layout
    for path in (rec.path, rec.rollouts_path, sweep.path):
        reader = RrdReader(path)
        assert len(reader.recordings()) == 1, path
        assert len(reader.blueprints()) == 1, path


def _series(path, entity):
    for ch in RrdReader(path).stream():
        if ch.entity_path == entity and not ch.is_static:
            batch = ch.to_record_batch()
            return np.concatenate([np.ravel(v) for v in batch.column("Scalars:scalars").to_pylist()])
    raise KeyError(entity)


def _style(path, entity):
    data = {}
    for ch in RrdReader(path).stream():
        if ch.entity_path == entity and ch.is_static:
            batch = ch.to_record_batch()
            for col in ("SeriesLines:colors", "SeriesLines:widths"):
                if col in batch.schema.names:
                    data[col] = batch.column(col).to_pylist()[0][0]
    return data


def test_loss_is_log10_and_the_seed_mean_is_drawn_over_faint_seeds(tmp_path, cartpole):
    path = tmp_path / "recording.rrd"
    loss = np.array([[1.0, 100.0], [10.0, 10.0], [np.inf, 1000.0], [np.nan, np.nan]])
    with RunRecording(path, config={}, cartpole=cartpole, kind="train") as rec:
        rec.log_training("youla", np.arange(4), {"train/loss": loss, "train/grad_norm": np.zeros((4, 2))})
    np.testing.assert_allclose(_series(path, "/train/log10_loss/youla/each_seed/seed1"), [2, 1, 3, np.nan])
    # log10 of the mean over the seeds with a finite value; NaN (a gap) where none has one
    np.testing.assert_allclose(_series(path, "/train/log10_loss/youla/mean"), np.log10([50.5, 10, 1000, np.nan]))
    mean, seed = _style(path, "/train/log10_loss/youla/mean"), _style(path, "/train/log10_loss/youla/each_seed/seed0")
    assert mean["SeriesLines:widths"] > seed["SeriesLines:widths"]
    assert mean["SeriesLines:colors"] & 0xFF == 255 and seed["SeriesLines:colors"] & 0xFF < 128  # RGBA: alpha
    assert not any(e.startswith("/train/log10_grad_norm") for e in entity_data(path)), "no finite value: no curve"


def test_scene_view_frames_the_task_region_and_the_tip_paths(tmp_path, cartpole):
    """The eye stored in the blueprint sees the rail, obstacles, goal, the tip's swing at both rail ends and
    every logged tip path (one runs past the rail's end), for the view's field of view and shape that the eye
    is placed for."""
    rec = RunRecording(tmp_path / "recording.rrd", config={}, cartpole=cartpole)
    t, x, u = synthetic_rollouts(n=20, s=2, b=2)
    rec.log_rollouts("youla_mad", t, x, u)
    far = x.copy()
    far[..., 0] += np.linspace(0.0, 3.5, len(t))  # ends at p = 3.5 m, 2 m past the rail
    rec.log_rollouts("lstm", t, far, u)
    rec.close()
    lo, hi = rec.task_region()
    L = cartpole.task.tip_length
    np.testing.assert_allclose([lo[0], hi[0]], [-3.51 - L, 1.51 + L], atol=1e-9)  # models/cartpole.xml's rail
    assert lo[1] <= -L and hi[1] >= max(L, *(cartpole.task.obstacles[:, 1] + cartpole.task.radius))
    tips = np.concatenate([rec.forward_kinematics(s)[2].reshape(-1, 3) for s in (x, far)])
    reader = RrdReader(rec.rollouts_path)
    eyes = []
    for ch in reader.stream(store=reader.blueprints()[0]):
        if ch.entity_path.endswith("/EyeControls3D"):
            batch = ch.to_record_batch()
            eyes.append((np.ravel(batch.column("EyeControls3D:position").to_pylist()[0]),
                         np.ravel(batch.column("EyeControls3D:look_target").to_pylist()[0])))
    assert len(eyes) == 3  # all classes, youla_mad, lstm
    tan_y = np.tan(rec._FOV_Y / 2)
    corners = np.array([[x, 0.0, z] for x in (lo[0], hi[0]) for z in (lo[1], hi[1])])
    for eye, target in eyes:
        depth = target[1] - eye[1]  # looking along +y at the x-z plane
        assert depth > 0 and np.allclose(eye[[0, 2]], target[[0, 2]])
        for pts in (corners, tips):
            assert np.all(np.abs(pts[:, 0] - eye[0]) <= depth * tan_y * rec._ASPECT)
            assert np.all(np.abs(pts[:, 2] - eye[2]) <= depth * tan_y)
