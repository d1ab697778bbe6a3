"""The compile-timing scripts (scripts/precompile_time.py, scripts/compile_concurrency.py) refuse what would
spoil or overwrite a measurement before any JAX work: an existing output, a cache that is not empty."""

import importlib.util
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load(name):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_compile_concurrency_keeps_an_existing_output(tmp_path, capsys):
    out = tmp_path / "times.json"
    out.write_text("earlier")
    with pytest.raises(SystemExit) as stop:
        load("compile_concurrency").main(["--mode", "seq", "--out", str(out)])
    assert stop.value.code == 2 and "exists (nothing was overwritten)" in capsys.readouterr().err
    assert out.read_text() == "earlier"
    with pytest.raises(SystemExit):
        load("compile_concurrency").main(["--mode", "both"])
    assert "invalid choice: 'both'" in capsys.readouterr().err
    for args in (["--mode", "part"], ["--mode", "seq", "--part", "plant"]):
        with pytest.raises(SystemExit):
            load("compile_concurrency").main(args)
        assert "--part goes with --mode part" in capsys.readouterr().err


def test_precompile_time_refuses_a_warm_cache_and_an_existing_run(tmp_path, capsys):
    script = load("precompile_time")
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "entry").write_text("a program")
    with pytest.raises(SystemExit):
        script.main(["--cache-dir", str(cache)])
    assert "not empty (the measurement is of a cold start)" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(SystemExit):
        script.main(["--out", str(run), "--cache-dir", str(tmp_path / "new")])
    assert "exists (nothing was overwritten)" in capsys.readouterr().err
    assert list(run.iterdir()) == [] and not (tmp_path / "new").exists()
