"""Several processes (`youla train --distributed`): two CPU processes of two devices each, started as a cluster
would start them (JAX_COORDINATOR_ADDRESS, YOULA_NUM_PROCESSES, YOULA_PROCESS_ID), train one run together.

Checked: the losses equal a one-process run's; process 0 alone writes --out (process 1 is given another
--out, which must stay absent); a re-run resumes from process 0's checkpoint, which process 0 sends to the
others; a stop signal on process 1 alone stops both at the same chunk boundary, and process 0 saves the
checkpoint. Each process has two forced CPU devices, so the mesh spans both processes (batch layout: two
seeds on four devices).
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

ARGS = ["train", "--policy", "residual_mlp", "--seeds", "2", "--batch", "4", "--horizon-s", "0.25",
        "--eval-batch", "4", "--no-recording", "--no-cache", "--quiet"]
DEVICES = 2  # forced CPU devices per process: the mesh spans both processes' devices
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(devices=DEVICES, **extra):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env.update(PYTHONPATH=ROOT + os.pathsep + env.get("PYTHONPATH", ""), JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", **extra)
    return env


def _start(outs, args, logs, extra_env=lambda i: {}):
    """One process per folder of ``outs``; ``extra_env(i)``: more environment for process i."""
    port = _free_port()
    procs = []
    for i, out in enumerate(outs):
        env = _env(JAX_COORDINATOR_ADDRESS=f"localhost:{port}", YOULA_NUM_PROCESSES=str(len(outs)),
                   YOULA_PROCESS_ID=str(i), **extra_env(i))
        log = open(logs / f"p{i}.log", "w")
        procs.append(subprocess.Popen([sys.executable, "-m", "youla_train.cli", *args, "--distributed", "--out", str(out)],
                                      cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT))
    return procs


def _wait(procs, logs, timeout=300):
    t_end = time.time() + timeout
    codes = []
    try:
        for p in procs:
            codes.append(p.wait(timeout=max(1, t_end - time.time())))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return codes, [(logs / f"p{i}.log").read_text() for i in range(len(procs))]


def _final_losses(out):
    summary = json.loads((out / "summary.json").read_text())
    return [s["final_loss"] for s in summary["policies"]["residual_mlp"]["seeds"]]


@pytest.mark.slow  # ~75 s; two processes coordinating a stop stay in the default suite
def test_two_processes_train_like_one_and_only_process_0_writes(tmp_path):
    args = ARGS + ["--epochs", "4", "--eval-every", "2"]
    single = subprocess.run([sys.executable, "-m", "youla_train.cli", *args, "--out", str(tmp_path / "single")],
                            cwd=ROOT, env=_env(devices=1), capture_output=True, text=True, timeout=300)
    assert single.returncode == 0, single.stderr[-2000:]
    a, b = tmp_path / "a", tmp_path / "b"
    codes, logs = _wait(_start([a, b], args, tmp_path), tmp_path)
    assert codes == [0, 0], logs
    assert not b.exists(), "process 1 wrote its --out"
    assert {"checkpoints", "config.json", "summary.json", "table.md"} <= {p.name for p in a.iterdir()}
    want = _final_losses(tmp_path / "single")
    got = _final_losses(a)
    assert len(got) == 2 and all(abs(g - w) <= 1e-5 * abs(w) for g, w in zip(got, want)), (got, want)
    assert "results written by process 0" in logs[1]
    devices = json.loads((a / "summary.json").read_text())["versions"]["devices"]
    assert len(devices) == 2 * DEVICES, devices  # one mesh over both processes' devices

    # Re-run: process 0 resumes from its checkpoint (the run is finished) and sends it to process 1,
    # whose own --out holds nothing; both then agree (a mismatch would hang or fail the evaluation).
    codes, logs = _wait(_start([a, b], args, tmp_path), tmp_path)
    assert codes == [0, 0], logs
    assert "resuming the run" in logs[0] and "from epoch 4/4" in logs[0]
    assert not b.exists()
    assert _final_losses(a) == got


def test_stop_signal_on_one_process_stops_all_and_process_0_checkpoints(tmp_path):
    from youla_train import runio

    args = ARGS + ["--epochs", "20000", "--eval-every", "10000", "--chunk", "1"]
    a, b = tmp_path / "a", tmp_path / "b"
    procs = _start([a, b], args, tmp_path)
    ckpt = a / "checkpoints" / "residual_mlp.ckpt"
    # training has begun once process 0 claimed its folder and the first chunk ran: wait for the config,
    # then give the compile time to pass (20000 epochs take minutes; the stop comes at the next chunk)
    t_end = time.time() + 200
    while not (a / "config.json").exists() and time.time() < t_end and procs[0].poll() is None:
        time.sleep(0.2)
    time.sleep(8)
    procs[1].send_signal(signal.SIGTERM)
    codes, logs = _wait(procs, tmp_path, timeout=200)
    assert codes == [130, 128 + signal.SIGTERM], logs  # process 0 had no signal itself: SIGINT's code
    assert "stopped with the other processes" in logs[1]
    assert "checkpoint saved" in logs[0]
    header = runio.check_checkpoint(ckpt, {"policy": "residual_mlp"})
    assert 0 <= header["epoch"] < 20000
    assert not b.exists()


@pytest.mark.slow  # ~60 s on 2 cores; one process reading its stored programs is in test_cli and test_aot
def test_a_second_run_reads_its_programs_from_each_process_store(tmp_path):
    """The program store with several processes: a second run reads its traced programs back, with the same
    losses; each process may have its own cache (another host's disk), and a process whose store lost them
    traces again while process 0 reads them, with no deadlock and the same results."""
    import shutil

    args = [a for a in ARGS if a != "--no-cache"] + ["--epochs", "4", "--eval-every", "2"]

    def run(name):
        logs = tmp_path / name
        logs.mkdir()
        outs = [tmp_path / f"{name}_{i}" for i in range(2)]
        codes, logs = _wait(_start(outs, args, logs, lambda i: {"YOULA_CACHE_DIR": str(tmp_path / f"cache{i}")}),
                            logs)
        assert codes == [0, 0], logs
        return json.loads((outs[0] / "summary.json").read_text())["policies"]["residual_mlp"]

    first = run("first")
    shutil.rmtree(tmp_path / "cache1" / "youla_programs")  # process 1 traces again, process 0 reads
    second = run("second")
    assert first["programs"] == {"train_chunk": "exported", "references": "exported", "evaluate": "exported"}
    assert second["programs"] == {"train_chunk": "loaded", "references": "loaded", "evaluate": "loaded"}
    assert len(list((tmp_path / "cache1" / "youla_programs").glob("*.jaxexport"))) == 3
    assert [s["final_loss"] for s in second["seeds"]] == [s["final_loss"] for s in first["seeds"]]
