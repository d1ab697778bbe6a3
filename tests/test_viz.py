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

from viz import figures  # noqa: E402
from viz.recording import RunRecording  # noqa: E402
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


def latest_blueprint(reader):
    """The blueprint store sent last (the one the viewer ends up using); ``blueprints()`` is not in file order."""
    import pyarrow as pa

    def sent_at(store):
        return max(max(ch.to_record_batch().column("log_time").cast(pa.int64()).to_pylist())
                   for ch in reader.stream(store=store))

    return max(reader.blueprints(), key=sent_at)


def blueprint_fields(path):
    """View origins, contents queries, container names and the time panel's timeline of the last blueprint."""
    reader = RrdReader(path)
    out = {"origins": set(), "queries": set(), "names": set(), "timeline": None}
    for ch in reader.stream(store=latest_blueprint(reader)):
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
    rec.log_rollouts("residual_lstm", t, x, u)  # a class the blueprint did not know: the blueprint is re-sent
    rec.log_mismatch(mismatch_rows(), ["pole_mass"])
    rec.close()
    rec.close()  # idempotent

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    bps = reader.blueprints()
    assert bps and all(b.kind == "blueprint" and b.application_id == "youla_mjx" for b in bps)
    rows, static = temporal_rows(path)

    for seed in range(S):
        for policy in ("youla_mad", "mlp"):
            assert rows[f"/train/loss/{policy}/seed{seed}"] == E  # one row per epoch
            assert rows[f"/train/grad_norm/{policy}/seed{seed}"] == E
        assert rows[f"/eval/cost/youla_mad/seed{seed}"] == 3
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
    for seed in range(2):
        assert rows[f"/mismatch/stability_margin/pole_mass/youla_mad/seed{seed}"] == 5
        assert rows[f"/mismatch/eval_cost/pole_mass/mlp/seed{seed}"] == 5
    for p in ("/world/scene/geoms/rail", "/world/scene/sites/obstacle1", "/world/scene/sites/obstacle2",
              "/world/scene/sites/goal", "/world/scene/safety/obstacle1", "/world/scene/safety/obstacle2",
              "/world/rollouts/youla_mad/seed0/b0/cart/geom_cart",
              "/world/rollouts/youla_mad/seed0/b0/cart/pole/geom_rod",
              "/run/config", "/run/versions", "/run/mjcf"):
        assert p in static, p

    epochs = []
    for ch in RrdReader(path).stream():
        if ch.entity_path == "/train/loss/youla_mad/seed1" and not ch.is_static:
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
    for origin in ("/train/loss", "/train/grad_norm", "/eval/cost", "/eval/collision_rate", "/eval/goal_rate",
                   "/signals/theta", "/signals/u/youla_mad", "/signals/p/residual_lstm", "/world",
                   "/mismatch/stability_margin/pole_mass", "/run/config"):
        assert origin in bp["origins"], origin
    assert "+ /world/rollouts/residual_lstm/**" in bp["queries"]
    assert {"Training (timeline: epoch)", "Rollouts (timeline: sim_time)"} <= bp["names"]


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
        got = _static_value(tmp_path / name, "/world/scene/sites/obstacle1", "Ellipsoids3D:centers")
        np.testing.assert_allclose(got.reshape(-1), centre, atol=1e-6)
        got = _static_value(tmp_path / name, "/world/rollouts/youla_mad/seed0/b0/cart/geom_cart", "Boxes3D:half_sizes")
        np.testing.assert_allclose(got.reshape(-1), half, atol=1e-6)


def test_mismatch_recording(tmp_path, cartpole):
    path = tmp_path / "recording.rrd"
    with RunRecording(path, config={"swept": ["pole_mass", "damping"]}, cartpole=cartpole, kind="mismatch") as rec:
        rec.log_mismatch(mismatch_rows(two_d=True), ["pole_mass", "damping"])
    rows, _ = temporal_rows(path)
    # a curve over pole_mass at each damping value, and the other way round
    assert rows["/mismatch/stability_margin/pole_mass/youla_mad/seed0/at_damping_150pct"] == 5
    assert rows["/mismatch/eval_cost/damping/mlp/seed1/at_pole_mass_50pct"] == 5
    assert not any(p.startswith("/train/") for p in rows)
    bp = blueprint_fields(path)
    assert bp["timeline"] == "scale_pct"
    assert "/mismatch/stability_margin/damping" in bp["origins"]
    assert "/train/loss" not in bp["origins"]  # no empty training views in a mismatch-only recording

    fine = [dict(r, params={"pole_mass": 1.0 + 0.001 * i}) for i, r in enumerate(mismatch_rows()[:5])]
    with RunRecording(tmp_path / "fine.rrd", config={}, cartpole=cartpole, kind="mismatch") as rec:
        rec.log_mismatch(fine, ["pole_mass"])  # scales not distinct at 1 %: grid index instead
    assert blueprint_fields(tmp_path / "fine.rrd")["timeline"] == "grid_index"


def test_killed_run_leaves_a_readable_recording(tmp_path):
    path = tmp_path / "recording.rrd"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from youla_mjx.model import load
        from viz.recording import RunRecording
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
    assert rows["/train/loss/youla_mad/seed0"] == 15
    assert rows["/train/grad_norm/youla_mad/seed1"] == 15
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
    assert rows["/train/loss/youla/seed1"] == 5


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
    code = "import sys, youla_mjx, youla_mjx.model, viz.figures; assert 'rerun' not in sys.modules, 'rerun imported'"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
