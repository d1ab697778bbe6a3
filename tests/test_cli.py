"""`youla train` / `youla compare` through ``train.cli.main`` (issue 4's user-facing contract).

Tiny runs (MLP, 2 seeds x 4 epochs, 0.5 s horizon, batch 4) write summary.json (schema), table.md,
checkpoints/ and config.json; re-running the same command resumes without training again; bad input exits
with code 2 and one line on stderr that names the field, and writes nothing.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

from _util import CompileLog, session_compilation_cache, restore_jax_config, snapshot  # noqa: F401  (restore_jax_config is an autouse fixture)

from train import app, cli, runio


session_compilation_cache()

TINY = ["--preset", "reference", "--seeds", "2", "--epochs", "4", "--eval-every", "2", "--eval-batch", "8",
        "--batch", "4", "--chunk", "2", "--horizon-s", "0.5", "--no-cache", "--quiet"]
SEED_KEYS = {"seed", "final_loss", "loss_curve", "eval_cost", "collision_rate", "goal_rate", "failed", "certified",
             "stability_margin", "epochs_to_3"}


def run_main(capsys, argv):
    capsys.readouterr()
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def check_summary_schema(summary: dict, policies: list[str], seeds: int, epochs: int):
    assert set(summary) >= {"config", "wall_s", "policies"}
    assert isinstance(summary["wall_s"], float) and summary["wall_s"] > 0
    assert list(summary["policies"]) == policies
    for name, p in summary["policies"].items():
        assert isinstance(p["n_params"], int) and set(p["final_loss"]) == {"mean", "min", "max"}
        assert len(p["seeds"]) == seeds
        for i, s in enumerate(p["seeds"]):
            assert SEED_KEYS <= set(s), SEED_KEYS - set(s)
            assert s["seed"] == i and isinstance(s["failed"], bool) and isinstance(s["certified"], bool)
            assert isinstance(s["final_loss"], float)
            assert len(s["loss_curve"]) == (0 if name == "lqr" else epochs)
            assert s["epochs_to_3"] is None or isinstance(s["epochs_to_3"], int)
        finals = [s["final_loss"] for s in p["seeds"]]
        assert p["final_loss"]["min"] == min(finals) and p["final_loss"]["max"] == max(finals)
        assert p["final_loss"]["mean"] == pytest.approx(np.mean(finals), rel=1e-12)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One `youla train` run; returns (argv, out folder, stderr)."""
    out = tmp_path_factory.mktemp("train") / "run"
    argv = ["train", "--policy", "mlp", *TINY, "--out", str(out)]
    import io
    import contextlib

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(argv)
    assert code == 0, err.getvalue()
    return argv, out, err.getvalue()


def test_train_writes_the_run_folder(trained):
    argv, out, _ = trained
    for name in ("summary.json", "table.md", "config.json", "checkpoints/mlp.ckpt", "rollouts.npz",
                 "recording.rrd"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    check_summary_schema(summary, ["mlp"], seeds=2, epochs=4)
    assert summary["policies"]["mlp"]["n_params"] == 7299
    config = json.loads((out / "config.json").read_text())
    assert summary["config"] == config
    assert (config["policies"], config["epochs"], config["horizon_s"], config["lr"]) == (["mlp"], 4, 0.5, 5e-3)
    assert config["cost_weights"] == {"state": 0.1, "obstacle": 50.0, "control": 0.0, "terminal": 0.0}
    header = runio.check_checkpoint(out / "checkpoints" / "mlp.ckpt", {"policy": "mlp"})
    assert header["epoch"] == 4 and header["history"]["epochs"] == [2, 4]
    table = (out / "table.md").read_text()
    assert "| mlp | 7299 |" in table
    f = summary["policies"]["mlp"]["final_loss"]
    assert f"{f['mean']:.3f} ({f['min']:.3f}-{f['max']:.3f})" in table


def test_rerun_resumes_without_training(trained, capsys, monkeypatch):
    from train import app

    argv, out, _ = trained
    before = json.loads((out / "summary.json").read_text())
    ckpt_before = (out / "checkpoints" / "mlp.ckpt").read_bytes()
    precompiled, prepare = [], app.prepare
    monkeypatch.setattr(app, "prepare", lambda *a, **k: precompiled.append(k["precompile"]) or prepare(*a, **k))
    with CompileLog() as compiles:
        code, _, err = run_main(capsys, argv)
    assert code == 0, err
    assert "resuming the run" in err and "mlp from epoch 4/4" in err
    assert "jit(chunk)" not in compiles.names  # nothing trained again
    assert precompiled == [False]  # and no training chunk compiled ahead for the finished class
    after = json.loads((out / "summary.json").read_text())
    for a, b in zip(after["policies"]["mlp"]["seeds"], before["policies"]["mlp"]["seeds"]):
        assert a == b
    assert (out / "checkpoints" / "mlp.ckpt").read_bytes() == ckpt_before


def test_resume_says_when_the_checkpoint_was_written_by_other_code(tmp_path, capsys, monkeypatch):
    from youla_mjx import aot

    argv = ["train", "--policy", "mlp", *TINY, "--out", str(tmp_path / "run")]
    code, _, err = run_main(capsys, argv)
    assert code == 0, err
    code, _, err = run_main(capsys, argv)  # same code: resumes without a word about it
    assert code == 0 and "resuming the run" in err and "other code" not in err
    now = aot.code_version()
    monkeypatch.setattr(aot, "code_version", lambda: {**now, "youla_mjx": "0123456789abcdef", "jax": "0.0.1"})
    code, _, err = run_main(capsys, argv)
    assert code == 0, err
    line = next(l for l in err.splitlines() if "other code" in l)
    assert "mlp.ckpt" in line and f"youla_mjx {now['youla_mjx']} -> 0123456789abcdef" in line
    assert f"jax {now['jax']} -> 0.0.1" in line and "resuming with this code" in line


def test_compare_trains_every_class_and_writes_the_table(tmp_path, capsys):
    out = tmp_path / "cmp"
    code, stdout, err = run_main(capsys, ["compare", "--policies", "mlp,lqr", *TINY, "--out", str(out),
                                          "--no-recording"])
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    check_summary_schema(summary, ["mlp", "lqr"], seeds=2, epochs=4)
    assert summary["policies"]["lqr"]["n_params"] == 0
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["mlp.ckpt"]
    assert json.loads((out / "config.json").read_text())["policies"] == ["mlp", "lqr"]
    table = (out / "table.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| policy")]
    assert [r.split("|")[1].strip() for r in rows] == ["mlp", "lqr"]
    assert table.strip() in stdout  # also printed
    # The LQR row: its loss on every seed's batch, the same as each trained seed's LQR bar.
    lqr = [s["final_loss"] for s in summary["policies"]["lqr"]["seeds"]]
    mlp = summary["policies"]["mlp"]["seeds"]
    assert lqr == pytest.approx([s["lqr_loss"] for s in mlp], rel=1e-12)


BAD_INPUT = {
    "unknown policy": (["train", "--policy", "nope"], "policy", "allowed"),
    "unknown policy in list": (["compare", "--policies", "mlp,nope"], "policies", "allowed"),
    "duplicate policy": (["compare", "--policies", "mlp,mlp"], "policies", "duplicate"),
    "no policy": (["compare", "--policies", " , "], "policies", "at least one"),
    "two policies for train": (["train", "--policy", "mlp,lstm"], "policy", "youla compare"),
    "unknown plant": (["train", "--plant", "mujoco"], "plant", "allowed"),
    "unknown preset": (["train", "--preset", "nope"], "preset", "allowed"),
    "zero epochs": (["train", "--epochs", "0"], "epochs", ">= 1"),
    "negative epochs": (["train", "--epochs", "-3"], "epochs", ">= 1"),
    "zero seeds": (["train", "--seeds", "0"], "seeds", ">= 1"),
    "negative seeds": (["compare", "--seeds", "-2"], "seeds", ">= 1"),
    "zero batch": (["train", "--batch", "0"], "batch", ">= 1"),
    "negative batch": (["train", "--batch", "-4"], "batch", ">= 1"),
    "zero eval batch": (["train", "--eval-batch", "0"], "eval_batch", ">= 1"),
    "zero eval every": (["train", "--eval-every", "0"], "eval_every", ">= 1"),
    "zero chunk": (["train", "--chunk", "0"], "chunk", ">= 1"),
    "negative seed": (["train", "--seed", "-1"], "seed", ">= 0"),
    "NaN lr": (["train", "--lr", "nan"], "lr", "finite"),
    "infinite lr": (["train", "--lr", "inf"], "lr", "finite"),
    "zero lr": (["train", "--lr", "0"], "lr", "> 0"),
    "negative lr": (["train", "--lr", "-0.01"], "lr", "> 0"),
    "zero clip norm": (["train", "--clip-norm", "0"], "clip_norm", "> 0"),
    "NaN clip norm": (["train", "--clip-norm", "nan"], "clip_norm", "finite"),
    "negative divergence bound": (["train", "--divergence-bound", "-1"], "divergence_bound", "> 0"),
    "zero horizon": (["train", "--horizon-s", "0"], "horizon_s", "> 0"),
    "NaN horizon": (["train", "--horizon-s", "nan"], "horizon_s", "finite"),
    "horizon below dt": (["train", "--horizon-s", "0.01"], "horizon_s", "dt"),
    "NaN weight": (["train", "--w-state", "nan"], "weights", "finite"),
    "negative weight": (["train", "--w-obstacle", "-1"], "weights", ">= 0"),
    "randomize syntax": (["train", "--plant", "mjx", "--randomize", "pole_mass"], "randomize", "NAME=LO:HI"),
    "randomize not a number": (["train", "--plant", "mjx", "--randomize", "pole_mass=a:2"], "randomize",
                               "NAME=LO:HI"),
    "randomize LO > HI": (["train", "--plant", "mjx", "--randomize", "pole_mass=1.5:0.5"], "randomize", "lo > hi"),
    "randomize unknown name": (["train", "--plant", "mjx", "--randomize", "pole_mas=0.5:1.5"], "randomize",
                               "allowed"),
    "randomize scale <= 0": (["train", "--plant", "mjx", "--randomize", "pole_mass=0:1.5"], "randomize", "> 0"),
    "randomize twice": (["train", "--plant", "mjx", "--randomize", "pole_mass=0.5:1", "--randomize", "pole_mass=1:2"],
                        "randomize", "twice"),
    "randomize on the analytic plant": (["train", "--randomize", "pole_mass=0.5:1.5"], "randomize", "mjx"),
    "matmul precision": (["train", "--matmul-precision", "fast"], "matmul_precision", "allowed"),
    "negative cache size": (["train", "--cache-max-mb", "-1"], "cache_max_mb", ">= 0"),
    "zero parallel": (["compare", "--policies", "mlp,lqr", "--parallel", "0"], "parallel", ">= 1"),
    "not an integer": (["train", "--epochs", "abc"], "--epochs", "abc"),
    "unknown flag": (["train", "--epoch", "5"], "--epoch", "perhaps you meant --epochs"),
    "unknown subcommand": (["trian"], "trian", "train"),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, tmp_path, capsys):
    args, field, hint = BAD_INPUT[case]
    out = tmp_path / "out"
    argv = args + (["--out", str(out), "--no-cache"] if args[0] in ("train", "compare") else [])
    if args[0] == "train" and "--policy" not in args:
        argv += ["--policy", "mlp"]
    code, stdout, err = run_main(capsys, argv)
    assert code == 2, (stdout, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("youla: error: ") and field in lines[0] and hint in lines[0], lines[0]
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_folder_of_another_run_is_refused_untouched(trained, capsys):
    argv, out, _ = trained
    before = snapshot(out)
    i = argv.index("--epochs")
    other = argv[:i] + ["--epochs", "5"] + argv[i + 2:]
    code, _, err = run_main(capsys, other)
    assert code == 2
    line = err.strip().splitlines()
    assert len(line) == 1 and "holds another run" in line[0] and "'epochs'" in line[0], err
    code, _, err = run_main(capsys, ["compare", "--policies", "mlp,lqr", *argv[3:]])
    assert code == 2 and "'policies'" in err and len(err.strip().splitlines()) == 1
    assert snapshot(out) == before


def test_non_empty_folder_without_a_run_is_refused(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my thesis")
    code, _, err = run_main(capsys, ["train", "--policy", "mlp", *TINY, "--out", str(out)])
    assert code == 2 and "not empty" in err and len(err.strip().splitlines()) == 1
    assert snapshot(out) == {"notes.txt": hashlib.sha256(b"my thesis").hexdigest()}


def test_compare_parallel_gives_the_results_of_one_class_after_the_other(tmp_path, capsys):
    """``--parallel 3``: three classes train at once in threads; summary, table order and every loss curve
    are those of the sequential run (the classes share nothing)."""
    runs = {}
    for p in (1, 3):
        out = tmp_path / f"p{p}"
        code, _, err = run_main(capsys, ["compare", "--policies", "mlp,residual_mlp,lqr", *TINY, "--out", str(out),
                                         "--no-recording", "--parallel", str(p)])
        assert code == 0, err
        runs[p] = json.loads((out / "summary.json").read_text())
        assert sorted(c.name for c in (out / "checkpoints").iterdir()) == ["mlp.ckpt", "residual_mlp.ckpt"]
    check_summary_schema(runs[3], ["mlp", "residual_mlp", "lqr"], seeds=2, epochs=4)
    for name in ("mlp", "residual_mlp", "lqr"):
        a, b = runs[1]["policies"][name], runs[3]["policies"][name]
        assert [s["loss_curve"] for s in a["seeds"]] == [s["loss_curve"] for s in b["seeds"]], name
        assert [s["eval_cost"] for s in a["seeds"]] == [s["eval_cost"] for s in b["seeds"]], name


def _train_event(first, n, loss):
    return {"kind": "train", "policy": "youla", "epochs": np.arange(first, first + n),
            "loss": np.full((n, 2), loss), "grad_norm": np.ones((n, 2)), "skipped": np.zeros((n, 2), bool)}


def test_progress_in_a_log_is_whole_lines(capsys):
    """stderr not a terminal (a headless run's log): one plain line per tenth of the epochs, with that chunk's
    loss, never tqdm's carriage returns or cursor moves; a run stopped early says where; quiet: warnings only."""
    prog = app.Progress("youla", 100, lines=True)
    for first in range(1, 61, 5):  # 12 chunks of 5 epochs, then stopped at 60 / 100
        prog(_train_event(first, 5, loss=100.0 / first))
    prog.close()
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    lines = err.splitlines()
    assert len(lines) == 7, lines  # epochs 10, 20, ..., 60, then "stopped"
    assert lines[0].startswith("youla: epoch 10/100, loss 16.667, gnorm 1, skipped 0, ")  # the chunk of epochs 6-10
    assert lines[5].startswith("youla: epoch 60/100") and lines[6] == "youla: stopped at epoch 60/100"
    resumed = app.Progress("youla", 100, lines=True)  # resumed at epoch 90: counts from there
    resumed.bar.n = 89
    resumed(_train_event(90, 11, loss=1.0))
    resumed.close()
    assert capsys.readouterr().err.splitlines()[0].startswith("youla: epoch 100/100, loss 1.000")
    quiet = app.Progress("youla", 100, quiet=True, lines=True)  # quiet: no progress, but warnings still
    ev = _train_event(1, 50, loss=1.0)
    ev["skipped"][3, 1] = True
    quiet(ev)
    quiet.close()
    assert capsys.readouterr().err.splitlines() == [
        "youla: youla seed 1: non-finite loss or gradient at epoch 4; update skipped, parameters kept "
        "(--debug-nans locates the step)"]


def test_train_classes_yields_in_order_and_one_failure_stops_the_others():
    """``app.train_classes``: results come back in class order whatever order they finish in; an error (or
    an interrupted class, None) makes ``stop()`` true for the running ones and keeps the rest from starting;
    the error reaches the caller once every worker has stopped."""
    import threading
    import time

    from train import app

    def one(i, position, stop):
        time.sleep(0.05 * (3 - i))  # class 0 finishes last
        return (i, position)

    got = list(app.train_classes(3, 3, one))
    assert [r[0] for r in got] == [0, 1, 2] and sorted(r[1] for r in got) == [0, 1, 2]
    assert [r[1] for r in app.train_classes(2, 1, one)] == [None, None]  # sequential: no threads, no slots

    started, stopped = [], []
    release = threading.Event()

    def failing(i, position, stop):
        started.append(i)
        if i == 1:
            release.wait(5)
            raise RuntimeError("class 1 broke")
        if i == 0:  # runs until told to stop, as a training loop polling between chunks
            release.set()
            deadline = time.monotonic() + 10
            while not stop() and time.monotonic() < deadline:
                time.sleep(0.01)
            stopped.append(stop())
            return None
        return i

    results = []
    with pytest.raises(RuntimeError, match="class 1 broke"):  # not class 0's None: it stopped for class 1
        for res in app.train_classes(4, 2, failing):
            results.append(res)
    assert results == [] and stopped == [True] and sorted(started) == [0, 1]  # classes 2 and 3 never started

    finished, running = [], threading.Event()

    def interrupted(i, position, stop):  # class 0 sees the signal; class 1 stops at its next chunk boundary
        if i == 0:
            running.wait(5)
            return None
        running.set()
        while not stop():
            time.sleep(0.01)
        finished.append(i)
        return None

    assert next(app.train_classes(3, 2, interrupted)) is None and finished == [1]  # after the others stopped


def test_compare_prepares_ahead_in_order_and_reraises_errors_in_the_main_thread(cartpole):
    """``app.Ahead``: class i's programs are built while class i-1 trains (up to ``depth`` ahead, in order); a
    failure while preparing reaches the caller of ``take`` as the original exception."""
    from train import app
    from youla_mjx.trainer import TrainConfig

    good = [TrainConfig(policy=p, seeds=1, epochs=2, batch=2, eval_batch=4, eval_every=2, horizon_s=0.25)
            for p in ("mlp", "lqr", "mlp")]
    ahead = app.Ahead(good, cartpole, depth=2)
    waited = []  # the CLI says "preparing ..." there: a cold first class is otherwise silent for up to minutes
    first = ahead.take(0, on_wait=lambda: waited.append(0))
    assert waited == [0]
    assert first.config == good[0] and first.chunk_fn is not None and first.lqr is not None
    assert sorted(ahead.pending) == [1, 2]
    assert ahead.take(1).config.policy == "lqr" and ahead.take(2).config == good[2] and not ahead.pending
    bad = [TrainConfig(policy="mlp", horizon_s=1e-4)]  # shorter than one step: prepare raises
    with pytest.raises(ValueError, match="horizon_s"):
        app.Ahead(bad, cartpole).take(0)


def test_a_second_run_reads_its_traced_programs_from_the_cache(capsys, tmp_path):
    """With the persistent cache on (the default), the traced chunk and evaluator are kept beside it
    (``<cache>/youla_programs``): a second run of the same config reads them back, with the same results."""
    argv = [a for a in TINY if a != "--no-cache"] + ["--cache-dir", str(tmp_path / "cache")]
    runs = []
    for name in ("first", "second"):
        code, _, err = run_main(capsys, ["train", "--policy", "mlp", *argv, "--no-recording", "--out",
                                         str(tmp_path / name)])
        assert code == 0, err
        runs.append(json.loads((tmp_path / name / "summary.json").read_text())["policies"]["mlp"])
    assert runs[0]["programs"] == {"train_chunk": "exported", "evaluate": "exported"}
    assert runs[1]["programs"] == {"train_chunk": "loaded", "evaluate": "loaded"}
    assert len(list((tmp_path / "cache" / "youla_programs").glob("*.jaxexport"))) == 2
    assert [s["loss_curve"] for s in runs[0]["seeds"]] == [s["loss_curve"] for s in runs[1]["seeds"]]


def test_the_cache_size_limit_evicts_old_entries_of_an_unlimited_cache(tmp_path):
    """``--cache-max-mb`` on a cache that an unlimited run filled (entries without JAX's access-time files):
    the oldest entries are evicted to make room and the new program is written, without JAX's 'Error writing
    persistent compilation cache entry' warning (a fresh process, since JAX sets its cache up once)."""
    import os
    import subprocess
    import sys

    cache = tmp_path / "cache"
    cache.mkdir()
    old = [cache / f"jit_old{i}-{i:064x}-cache" for i in range(3)]
    for i, entry in enumerate(old):
        entry.write_bytes(bytes(512 * 1024))
        os.utime(entry, ns=(10**18 + i, 10**18 + i))     # old0 is the oldest
    user_file = cache / "notes.txt"
    user_file.write_text("not a cache entry")
    code = (
        "import sys, jax, jax.numpy as jnp\n"
        "from train.cli import setup_jax\n"
        "info = setup_jax(cache_dir=sys.argv[1], no_cache=False, matmul_precision='highest', cache_max_mb=1)\n"
        "assert info['cache_max_mb'] == 1 and info['xla_cache_limited'] is True, info\n"
        "print(float(jax.jit(lambda x: jnp.sin(x) * 3.0)(1.0)))\n")
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "JAX_PLATFORMS": "cpu"}
    res = subprocess.run([sys.executable, "-c", code, str(cache)], cwd=root, env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "Error writing persistent compilation cache" not in res.stderr, res.stderr
    left = sorted(p.name for p in cache.glob("*-cache"))
    assert not old[0].exists() and not old[1].exists(), left   # 1.5 MiB + new > 1 MiB: the two oldest went
    assert any(name.startswith("jit_") and "old" not in name for name in left), left  # the new program is kept
    assert sum(p.stat().st_size for p in cache.glob("*-cache")) <= 2**20
    assert user_file.read_text() == "not a cache entry"


def test_cache_limit_without_filelock_is_reported_as_it_applies(tmp_path):
    """Without ``filelock`` XLA's cache cannot be size-limited: one warning, and the run's record says
    ``xla_cache_limited: False`` (the program store keeps ``cache_max_mb``)."""
    import os
    import subprocess
    import sys

    code = ("import sys\nsys.modules['filelock'] = None  # as if not installed\n"
            "from train.cli import setup_jax\n"
            "info = setup_jax(cache_dir=sys.argv[1], no_cache=False, matmul_precision='highest', cache_max_mb=5)\n"
            "assert info['cache_max_mb'] == 5 and info['xla_cache_limited'] is False, info\n")
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "JAX_PLATFORMS": "cpu"}
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "cache")], cwd=root, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("'filelock' package is missing") == 1, res.stderr


@pytest.mark.slow
def test_mjx_classes_side_by_side_finish(tmp_path):
    """The case that hung before evaluations were serialized: `youla compare --plant mjx --quick --parallel 3`
    (3 classes training at once, their evaluations, the LQR row); in a subprocess, so a hang fails the test."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "JAX_PLATFORMS": "cpu"}
    res = subprocess.run([sys.executable, "-m", "train.cli", "compare", "--plant", "mjx", "--quick", "--no-recording",
                          "--parallel", "3", "--quiet", "--out", str(tmp_path / "run")], cwd=root, env=env,
                         capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert list(summary["policies"]) == list(cli.CompareArgs().policies.split(","))
