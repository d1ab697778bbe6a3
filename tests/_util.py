"""Helpers shared by the test modules (imported as ``_util``; pytest puts tests/ on sys.path)."""

from __future__ import annotations

import atexit
import hashlib
import logging
import shutil
import tempfile
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

JAX_CLI_OPTIONS = ("jax_default_matmul_precision", "jax_compilation_cache_dir",
                   "jax_persistent_cache_min_compile_time_secs", "jax_persistent_cache_min_entry_size_bytes")


def session_compilation_cache() -> str:
    """One persistent compilation cache per test session (set before anything compiles), removed at exit."""
    if not jax.config.jax_compilation_cache_dir:
        path = tempfile.mkdtemp(prefix="youla_test_jax_cache_")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return jax.config.jax_compilation_cache_dir


@pytest.fixture(autouse=True)
def restore_jax_config():
    """``cli.main`` sets process-wide JAX options (matmul precision, cache); give other tests theirs back."""
    saved = {n: getattr(jax.config, n) for n in JAX_CLI_OPTIONS}
    yield
    for n, v in saved.items():
        jax.config.update(n, v)


def snapshot(folder: Path) -> dict:
    """{relative path: sha256} of every file under ``folder`` ({} when it does not exist)."""
    folder = Path(folder)
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def compiled(messages, name: str) -> list[str]:
    """The 'Compiling ...' records of function ``name`` (JAX writes ``jit(name)``; releases before 0.7 the bare
    name)."""
    return [m for m in messages if m.startswith((f"Compiling jit({name})", f"Compiling {name} "))]


class CompileLog(logging.Handler):
    """The 'Compiling ...' records that ``jax.log_compiles`` emits while active (``with CompileLog() as log``)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.messages = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            self.messages.append(msg)

    @property
    def names(self) -> list[str]:
        """The compiled functions' names, e.g. ``jit(chunk)``."""
        return [m.split()[1] for m in self.messages]

    def count(self, name) -> int:
        return len(compiled(self.messages, name))

    def __enter__(self):
        logging.getLogger("jax").addHandler(self)
        self._ctx = jax.log_compiles(True)
        self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        self._ctx.__exit__(*exc)
        logging.getLogger("jax").removeHandler(self)


# MuJoCo C's state of a cart-pole (``youla_mjx.model.CartPole``) as x = (p, p_dot, th, th_dot)


def get_state(cp, data: mujoco.MjData) -> np.ndarray:
    """x = (p, p_dot, th, th_dot) read from MjData by the joint addresses of ``cp``."""
    (ps, ph), (vs, vh) = cp.qpos_adr, cp.qvel_adr
    return np.array([data.qpos[ps], data.qvel[vs], data.qpos[ph], data.qvel[vh]])


def set_state(cp, data: mujoco.MjData, x, u=0.0) -> None:
    (ps, ph), (vs, vh) = cp.qpos_adr, cp.qvel_adr
    data.qpos[ps], data.qvel[vs], data.qpos[ph], data.qvel[vh] = x
    data.ctrl[cp.actuator_id] = np.reshape(u, ())


def c_step(cp, mj: mujoco.MjModel, data: mujoco.MjData, x, u) -> np.ndarray:
    """One MuJoCo C step of ``mj`` from x with u held."""
    set_state(cp, data, x, u)
    mujoco.mj_step(mj, data)
    return get_state(cp, data)


def double_pendulum_states(n, seed):
    """``(x (n, 6), u (n, 1))`` of the cart double pendulum: random states over the whole circle of both hinges,
    fast velocities, and large forces."""
    rng = np.random.default_rng(seed)
    q = np.column_stack([rng.normal(size=n), rng.uniform(-np.pi, np.pi, size=(n, 2))])
    return np.hstack([q, rng.normal(size=(n, 3)) * [1.0, 3.0, 3.0]]), rng.normal(size=(n, 1)) * 10.0
