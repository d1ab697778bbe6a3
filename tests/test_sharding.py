"""Sharding over devices (youla_mjx.sharding): the sharded run equals the single-device run, and really
runs on every device. CPU with 4 forced host devices, in a subprocess (the device count is fixed at JAX's
start)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(r"""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from youla_mjx import aot, model, sharding, trainer

    class Store(dict):
        put = dict.__setitem__

    assert len(jax.devices()) == 4, jax.devices()
    cp = model.load()
    out = {}
    # 4 seeds x 4 rollouts, one single-device reference for both layouts (each forced; the automatic choice
    # is test_plan_modes')
    cfg = trainer.TrainConfig(policy="residual_mlp", plant="analytic", seeds=4, batch=4, epochs=3, chunk=3,
                              horizon_s=0.25, policy_kwargs=(("width", 8),))
    problem = trainer.Problem(cfg, cp)
    statics, state0 = {}, {}
    for policy in ("residual_mlp", "mlp"):  # two classes in one program
        params, statics[policy] = trainer.init_policies(problem, policy=policy)
        state0[policy] = trainer.init_state(problem, params)
    one = trainer.make_train_chunk(problem, statics)(state0, jnp.int32(3))
    for name in ("seeds", "batch"):
        plan = sharding.plan(4, 4, mode=name)
        assert plan is not None and plan.mode == name, (plan and plan.mode, name)
        placed = {k: plan.place(v) for k, v in state0.items()}
        chunk = trainer.make_train_chunk(problem, statics, plan)
        sharded = chunk(placed, jnp.int32(3))
        again = chunk(sharded, jnp.int32(0))  # fed its own output: the same program (no silent recompile)
        hlo = chunk.lower(placed, jnp.int32(3)).compile().as_text()
        store = Store()
        stored = [trainer.stored_chunk(chunk, placed, store, {"plan": plan.describe()}) for _ in range(2)]
        from_store = stored[1][0](placed, jnp.int32(3))
        leaf = jax.tree.leaves(sharded["residual_mlp"].params)[0]
        loss = lambda st: np.stack([np.asarray(st[k].loss) for k in ("residual_mlp", "mlp")]).tolist()
        out[name] = {
            "loss_one": loss(one), "loss_sharded": loss(sharded),
            "params_devices": sharding.n_devices_of(leaf),
            "shard_rows": sorted({s.data.shape[0] for s in leaf.addressable_shards}),
            "loss_devices": sharding.n_devices_of(sharded["mlp"].loss),
            "all_reduce": "all-reduce" in hlo,
            # collectives that move data between devices (an all-reduce only sums the gradient)
            "moves": sorted({op for op in ("all-gather", "all-to-all", "collective-permute", "reduce-scatter")
                             if op + "(" in hlo or op + "-start(" in hlo}),
            "programs": chunk._cache_size(),
            "stored": [how for _, how in stored],
            "store_loss": loss(from_store),
            "store_devices": sharding.n_devices_of(jax.tree.leaves(from_store["mlp"].params)[0]),
            "max_param_diff": max(float(jnp.max(jnp.abs(a - b))) for a, b in
                                  zip(jax.tree.leaves({k: v.params for k, v in one.items()}),
                                      jax.tree.leaves({k: v.params for k, v in sharded.items()}))),
        }
    # one device: no plan, nothing changes
    out["one_device_plan"] = sharding.plan(4, 4, devices=jax.devices()[:1])
    print("RESULT" + json.dumps(out))
""")


SWEEP_SCRIPT = textwrap.dedent(r"""
    import json
    import equinox as eqx, jax, jax.numpy as jnp, numpy as np
    from youla_mjx import mismatch, model, plant
    from youla_mjx.policies import make_policy
    from youla_mjx.trainer import TrainConfig

    assert len(jax.devices()) == 4, jax.devices()
    cfg = TrainConfig(policy="residual_mlp", plant="mjx", preset="reference", seeds=2, epochs=1, eval_batch=4,
                      horizon_s=0.25, goal_factor=1)
    problem = mismatch.mjx_problem(cfg, model.load())
    pols = eqx.filter_vmap(lambda k: make_policy("residual_mlp", key=k, width=8))(
        jax.vmap(jax.random.PRNGKey)(jnp.arange(2)))
    params, static = eqx.partition(pols, eqx.is_inexact_array)
    lqr_params, lqr_static = eqx.partition(make_policy("lqr", key=None), eqx.is_inexact_array)
    models, axes = plant.mjx_variants(problem.cartpole, {"pole_mass": np.array([0.5, 1.0, 2.0, 3.0, 4.0])})
    out = {}
    for name, devices in (("four", None), ("one", jax.devices()[:1])):
        runner = mismatch.Sweep(problem, {"residual_mlp": static, "lqr": lqr_static}, devices=devices)
        m = runner({"residual_mlp": params, "lqr": lqr_params}, models, axes, chunk=2)   # chunk 2 -> 4 on 4 devices: 2 calls, the last padded
        out[name] = {"metrics": {c: {k: np.asarray(v).tolist() for k, v in mc.items()} for c, mc in m.items()},
                     "devices": runner.last_devices}
    print("RESULT" + json.dumps(out))
""")


def _run_4_devices(script):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT"))
    return json.loads(line[len("RESULT"):])


@pytest.fixture(scope="module")
def result():
    return _run_4_devices(SCRIPT)


def test_seed_sharding_matches_single_device(result):
    r = result["seeds"]
    assert r["params_devices"] == 4 and r["loss_devices"] == 4
    assert r["shard_rows"] == [1]  # 4 seeds over 4 devices: one seed each
    assert not r["all_reduce"] and r["moves"] == []  # seeds are independent: no communication in an epoch
    import numpy as np

    np.testing.assert_allclose(r["loss_sharded"], r["loss_one"], rtol=1e-5, atol=1e-6)
    assert np.isfinite(r["loss_one"]).all()
    assert r["max_param_diff"] < 1e-5


def test_batch_sharding_matches_single_device(result):
    r = result["batch"]
    assert r["loss_devices"] == 4  # the state is replicated over the 4 devices; the batch is split
    assert r["shard_rows"] == [4]  # every device holds all 4 seeds' parameters
    assert r["all_reduce"]  # the batch-mean loss and gradient are summed across the devices
    # the two classes' rollouts are stacked with each class's batch inner, split like the batch: no data
    # moves between devices (concatenated, they did so at every step)
    assert r["moves"] == []
    import numpy as np

    np.testing.assert_allclose(r["loss_sharded"], r["loss_one"], rtol=1e-5, atol=1e-6)
    assert r["max_param_diff"] < 1e-4


@pytest.mark.parametrize("mode", ["seeds", "batch"])
def test_sharded_chunk_compiles_once_and_keeps_in_the_program_store(mode, result):
    r = result[mode]
    assert r["programs"] == 1  # its own output has the layout it was compiled for
    assert r["stored"] == ["exported", "loaded"]
    assert r["store_devices"] == 4
    assert r["store_loss"] == r["loss_sharded"]  # the same program, bit for bit


def test_one_device_changes_nothing(result):
    assert result["one_device_plan"] is None


def test_plan_modes():
    import jax

    from youla_mjx import sharding

    devs = jax.devices()[:1] * 4  # only the count matters for the mode choice
    assert sharding.plan(8, 16, devices=devs).mode == "seeds"
    assert sharding.plan(5, 16, devices=devs).mode == "batch"
    assert sharding.plan(5, 6, devices=devs).mode == "replicated"
    with pytest.raises(ValueError, match="seeds do not split"):
        sharding.plan(5, 16, devices=devs, mode="seeds")


@pytest.mark.slow  # two MJX sweep compiles (~110 s on 2 cores); the device split of training is checked above
def test_mismatch_grid_points_are_split_over_the_devices_with_the_same_numbers():
    import numpy as np

    r = _run_4_devices(SWEEP_SCRIPT)
    assert r["four"]["devices"] == 4 and r["one"]["devices"] == 1
    assert list(r["one"]["metrics"]) == ["residual_mlp", "lqr"]
    for c, seeds in (("residual_mlp", 2), ("lqr", 1)):  # a class without parameters is one seed
        for k, one in r["one"]["metrics"][c].items():
            assert np.shape(one) == (5, seeds), (c, k)   # 5 grid points, padding dropped
            # float32; the margin comes from eigenvalues of two differently compiled programs (seen: 1.2e-5)
            np.testing.assert_allclose(r["four"]["metrics"][c][k], one, rtol=1e-4, atol=1e-6, err_msg=(c, k))
