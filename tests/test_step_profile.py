"""scripts/mjx_step_profile.py's ``--trace``: ops read back from a jax.profiler trace are counted per call and
booked to the MJX pipeline stage named in their HLO ``op_name``."""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "mjx_step_profile.py"


def load_script():
    spec = importlib.util.spec_from_file_location("mjx_step_profile", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_stages_are_the_innermost_mjx_scope_of_an_op_name():
    prof = load_script()
    assert prof.stage_of("jit(vjp)/transpose(jvp(vmap(step)))/rungekutta4/fwd_velocity/mul") == "fwd_velocity"
    assert prof.stage_of("jit(step)/vmap(step)/rungekutta4/_advance/vmap(_integrate_pos)/mul") == "integrate"
    assert prof.stage_of("jit(step)/vmap(step)/rungekutta4/transpose") == "rk4 (between stages)"
    assert prof.stage_of("jit(step)/vmap()/gather") == "outside the MJX stages"
    assert prof.stage_of(None) == "no op_name in the optimized HLO"


def test_a_trace_counts_every_executed_op_of_the_program_and_books_it_to_its_scope():
    prof = load_script()

    @jax.jit
    def f(x):
        with jax.named_scope("fwd_position"):
            y = jnp.sin(x) * 2.0
        with jax.named_scope("fwd_acceleration"):
            z = (y @ y.T).sum()
        return z

    reps = 3
    x = jnp.ones((64, 64))
    t = prof.trace(f.lower(x).compile(), x, reps=reps)
    assert t["module"].startswith("jit_f")
    assert t["ops"] >= 1 and (t["ops"] * reps) == round(t["ops"] * reps)
    assert abs(sum(s["ops"] for s in t["by_stage"].values()) - t["ops"]) < 1e-9
    assert abs(sum(s["ms"] for s in t["by_stage"].values()) - t["busy_ms"]) < 1e-9
    assert "fwd_acceleration" in t["by_stage"]  # the matmul
    assert prof.NOT_IN_HLO not in t["by_stage"]  # every CPU op is an instruction of the HLO
    assert t["top"] and all(r["calls"] > 0 for r in t["top"])


def test_the_jacobian_variants_change_only_how_mjx_factors_the_mass_matrix():
    """``dense`` and ``sparse`` set the MJCF's ``<option jacobian>`` and nothing else; the models in
    ``models/`` leave it at MuJoCo's default (``auto``), which MJX resolves to dense for fewer than 60
    dofs. Dense, MJX's step calls LAPACK (custom calls); sparse, it compiles without any."""
    import mujoco
    import numpy as np

    from youla_mjx import model as model_lib
    from youla_mjx._mjx import allow_rank_promotion, mjx, put_model

    prof = load_script()
    path = model_lib.DEFAULT_MODEL
    kinds = mujoco.mjtJacobian
    models = {v: prof.variant(path, v) for v in ("as_is", "dense", "sparse")}
    assert models["as_is"].opt.jacobian == kinds.mjJAC_AUTO
    assert models["dense"].opt.jacobian == kinds.mjJAC_DENSE and models["sparse"].opt.jacobian == kinds.mjJAC_SPARSE
    for v in ("dense", "sparse"):  # every other number of the model is the MJCF's
        for field in ("body_mass", "body_inertia", "dof_damping", "actuator_gear", "site_pos", "qpos0"):
            np.testing.assert_array_equal(getattr(models[v], field), getattr(models["as_is"], field))
        assert models[v].opt.timestep == models["as_is"].opt.timestep
    calls = {}
    for v in ("dense", "sparse"):
        mx = put_model(models[v])

        def step(qpos, qvel, mx=mx):
            with allow_rank_promotion():
                return mjx.step(mx, mjx.make_data(mx).replace(qpos=qpos, qvel=qvel)).qvel

        text = jax.jit(step).lower(jnp.zeros(2), jnp.ones(2)).compile().as_text()
        calls[v] = text.count("custom-call(")
    assert calls["sparse"] == 0 < calls["dense"]
