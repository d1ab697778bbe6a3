"""The GPU script's probes (scripts/hang_probe.py, scripts/concurrency_probe.py) at tiny sizes, in
subprocesses as scripts/gpu_bench.sh runs them: they run, write what they say, and refuse bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--seeds", "1", "--batch", "2", "--horizon-s", "0.25"]


def run(script, *args, cache):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu", "YOULA_CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


def test_hang_probe_locked_control_finishes_and_reports(tmp_path):
    """With ``--lock`` (trainer.EVALUATION_LOCK, as train holds it) evaluations at once never hang."""
    out = tmp_path / "hang.json"
    res = run("hang_probe.py", "--policies", "youla,youla", "--lqr", "1", "--trials", "2", "--eval-batch", "4",
              "--lock", *TINY, "--out", str(out), cache=tmp_path / "cache")
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["lock"] and not doc["hung"] and doc["policies"] == ["youla", "youla"] and doc["lqr_threads"] == 1
    assert [t["finished"] for t in doc["trials"]] == [3, 3] and doc["platform"] == "cpu"
    assert "locked" in res.stdout


def test_hang_probe_refuses_bad_input(tmp_path):
    for args, msg in ((["--policies", "nope"], "nope"), (["--policies", "lqr"], "lqr"), (["--trials", "0"], "--trials")):
        res = run("hang_probe.py", *args, "--out", str(tmp_path / "x.json"), cache=tmp_path / "cache")
        assert res.returncode != 0 and msg in res.stderr, (args, res.stderr[-1000:])
        assert not (tmp_path / "x.json").exists()


def test_concurrency_probe_identical_losses(tmp_path):
    out = tmp_path / "probe.json"
    res = run("concurrency_probe.py", "--policies", "youla,mlp", "--epochs", "2", *TINY, "--out", str(out),
              cache=tmp_path / "cache")
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["identical_losses"] is True and doc["policies"] == ["youla", "mlp"]
    assert doc["sequential_s"] > 0 and doc["concurrent_s"] > 0
