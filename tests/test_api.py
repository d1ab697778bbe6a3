"""The public library API (``youla_mjx/__init__.py``): every documented name imports, and the README's
library example runs through it alone, at a tiny size."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import youla_mjx as ym

ROOT = Path(__file__).resolve().parent.parent
TINY = 'ym.TrainConfig(policy="youla", plant="analytic", seeds=1, epochs=2, batch=2, eval_every=2, ' \
       'eval_batch=2, horizon_s=0.25, chunk=2)'


# where each public name lives in the library
HOMES = {"load_model": "youla_mjx.model", "identify_model": "youla_mjx.identify",
         "mismatch_grid": "youla_mjx.mismatch", "simulate": "youla_mjx.rollout", "certify": "youla_mjx.certificate", "sweep": "youla_mjx.mismatch",
         "train": "youla_mjx.trainer", "train_classes": "youla_mjx.trainer", "TrainConfig": "youla_mjx.trainer",
         "make_policy": "youla_mjx.policies"}


def test_every_public_name_is_the_library_object():
    """Each name of ``__all__`` is the function or class of its module, and no name shadows a submodule:
    ``from youla_mjx import rollout, identify`` still gives the modules."""
    for name in ym.__all__:
        value = getattr(ym, name)
        assert not isinstance(value, type(ym)), f"{name} is a module"
        assert getattr(value, "__module__", HOMES.get(name, "youla_mjx")).startswith("youla_mjx"), name
    for name, home in HOMES.items():
        assert getattr(ym, name).__module__ == home, name
    from youla_mjx import identify, rollout

    assert isinstance(rollout, type(ym)) and isinstance(identify, type(ym))
    assert ym.simulate is rollout.rollout and ym.identify_model is identify.fit
    assert ym.load_model is sys.modules["youla_mjx.model"].load


def test_the_package_imports_neither_the_applications_nor_the_viewers():
    code = ("import sys, youla_mjx; bad = [m for m in ('youla_train', 'youla_viz', 'rerun', 'matplotlib', 'tyro') "
            "if m in sys.modules]; assert not bad, bad")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr


def test_the_readme_library_example_runs_at_a_tiny_size():
    text = (ROOT / "README.md").read_text()
    (example,) = re.findall(r"## Library\n.*?```python\n(.*?)```", text, flags=re.S)
    assert "import youla_mjx as ym" in example and "from youla_mjx." not in example  # the public API only
    config_line = re.search(r"ym\.TrainConfig\(.*?\)", example)
    assert config_line is not None
    scope: dict = {}
    exec(compile(example.replace(config_line.group(0), TINY).replace("print(", "(lambda *a: a)("),
                 "README.md", "exec"), scope)
    result, cert, traj = scope["result"], scope["cert"], scope["traj"]
    assert result.policy == "youla" and len(result.seeds) == 1
    assert np.isfinite(result.seeds[0].final_loss)
    # The trained seed's certificate through the public API is the one the trainer computed for it.
    assert cert.certified and result.seeds[0].certified
    assert cert.margin == pytest.approx(result.seeds[0].stability_margin, rel=1e-6, abs=1e-9)
    assert traj.x.shape == (201, 4) and np.all(np.isfinite(traj.x))

