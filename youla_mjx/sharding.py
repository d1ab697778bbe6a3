"""Spreading a training run over all visible devices with ``jax.sharding`` (one host or several).

A run vmaps over S seeds and, inside each seed, over a batch of B rollouts. :func:`plan` picks one axis to
put on a 1-D device mesh:

* ``"seeds"`` when ``S % n_devices == 0``: every device trains ``S / n`` whole seeds (no communication inside
  an epoch; the per-seed state -- params, optimizer state, loss history -- is sharded along the seed axis);
* ``"batch"`` otherwise, when ``B % n_devices == 0``: every seed's batch is split over the devices and the
  batch-mean loss and its gradient are all-reduced by XLA (the state is replicated);
* ``"replicated"`` otherwise: every device computes everything (correct, no speed-up).

On one device :func:`plan` returns ``None`` and nothing changes. The sharded program computes the same
function as the single-device one: seeds are independent, random draws are made per seed from keys that do
not depend on the layout (``jax_threefry_partitionable``), and only the order of the batch-mean reduction
can differ (float rounding).

Several hosts: start every process with ``jax.distributed.initialize()`` (``youla bench --distributed``;
docs/benchmarks.md gives the environment). ``jax.devices()`` then lists the devices of all processes, the
mesh spans them, and the state returned by a compiled chunk is replicated on every process
(``Plan.out_replicated``) so that host code (progress, checkpoints, evaluation) can read it. Host-side
decisions that must agree on every process go through :func:`broadcast_from_lead` (process 0's values, e.g. a
restored checkpoint), :func:`broadcast_json` (process 0's Python data) and :func:`any_process` (a flag raised
on any process, e.g. a stop signal); on one process they return their argument.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

MODES = ("seeds", "batch", "replicated")


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """How a run is laid out on ``mesh`` (1-D, axis named ``axis``); see the module docstring."""

    mesh: Mesh
    mode: str            # seeds | batch | replicated
    n_seeds: int
    batch: int

    @property
    def axis(self) -> str:
        return self.mesh.axis_names[0]

    @property
    def n_devices(self) -> int:
        return self.mesh.size

    @property
    def out_replicated(self) -> bool:
        """Whether chunk outputs are gathered on every device (several processes: host code must read them)."""
        return jax.process_count() > 1

    def describe(self) -> dict:
        return {"mode": self.mode, "n_devices": self.n_devices, "axis": self.axis,
                "processes": jax.process_count(), "devices": [str(d) for d in self.mesh.devices.flat]}

    # shardings -----------------------------------------------------------------------------------
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, P())

    def seed_sharding(self, ndim: int, seed_axis: int = 0) -> NamedSharding:
        """A leaf whose axis ``seed_axis`` is the seed axis: split along it in ``seeds`` mode."""
        if self.mode != "seeds" or ndim <= seed_axis:
            return self.replicated()
        # no trailing Nones: P('seeds', None) means the same layout as P('seeds'), which XLA returns, but jit's
        # cache tells them apart (a chunk fed its own output would compile a second time)
        return NamedSharding(self.mesh, P(*[None] * seed_axis, self.axis))

    def state_shardings(self, state) -> Any:
        """Shardings for a ``trainer.TrainState``: params/opt_state have the seed axis first, the (E, S)
        histories second, the epoch counter is a scalar."""
        lead = lambda leaf: self.seed_sharding(np.ndim(leaf), 0)
        return type(state)(
            params=jax.tree.map(lead, state.params), opt_state=jax.tree.map(lead, state.opt_state),
            epoch=self.replicated(), loss=self.seed_sharding(2, 1), grad_norm=self.seed_sharding(2, 1),
            skipped=self.seed_sharding(2, 1))

    # placing and constraining -------------------------------------------------------------------
    def place(self, state):
        """Put a host-side or single-device state onto the mesh (works with several processes: every
        process holds the same full values and supplies the shards it addresses). With several processes the
        state is placed replicated, the layout a compiled chunk returns (``output_state``), so that the first
        call and every later one share one program; the chunk splits it along the seeds inside."""
        shardings = self.state_shardings(state)
        if self.out_replicated:
            shardings = jax.tree.map(lambda _: self.replicated(), shardings)
        return jax.tree.map(put_global, state, shardings)

    def constrain_state(self, state):
        """Inside jit: keep the state in its sharded layout (the seed-parallel work follows it)."""
        return jax.lax.with_sharding_constraint(state, self.state_shardings(state))

    def output_state(self, state):
        """Inside jit, at the end of a compiled chunk: sharded layout, or replicated with several processes."""
        if self.out_replicated:
            return jax.lax.with_sharding_constraint(state, jax.tree.map(lambda _: self.replicated(), state))
        return self.constrain_state(state)

    def constrain_batch(self, x):
        """Inside jit (also under the vmap over seeds): split a batch-leading array over the devices in
        ``batch`` mode; a no-op otherwise."""
        if self.mode != "batch":
            return x
        return jax.lax.with_sharding_constraint(x, NamedSharding(self.mesh, P(self.axis)))


def put_global(leaf, sharding: NamedSharding):
    """A global ``jax.Array`` with ``sharding`` from a leaf every process holds in full."""
    host = np.asarray(leaf)
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def plan(n_seeds: int, batch: int, devices: Sequence | None = None, mode: str | None = None) -> Plan | None:
    """The layout of a run of ``n_seeds`` seeds x ``batch`` rollouts on ``devices`` (default: all devices
    of all processes). ``None`` on one device. ``mode`` forces a layout (``ValueError`` if it does not divide).
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if mode is not None and mode not in MODES:
        raise ValueError(f"sharding: unknown mode '{mode}' (allowed: {', '.join(MODES)})")
    if n <= 1:
        return None
    if mode is None:
        mode = "seeds" if n_seeds % n == 0 else "batch" if batch % n == 0 else "replicated"
    elif mode == "seeds" and n_seeds % n:
        raise ValueError(f"sharding: {n_seeds} seeds do not split over {n} devices")
    elif mode == "batch" and batch % n:
        raise ValueError(f"sharding: batch {batch} does not split over {n} devices")
    axis = "batch" if mode == "batch" else "seeds"
    return Plan(Mesh(np.asarray(devices), (axis,)), mode, n_seeds, batch)


def shard_leading(tree, mesh: Mesh, axis: str | None = None):
    """Split every array leaf of ``tree`` along its first axis over a 1-D ``mesh`` (e.g. the points of a
    mismatch grid); leaves whose first axis does not divide are replicated."""
    axis = axis or mesh.axis_names[0]

    def put(leaf):
        a = np.asarray(leaf)
        ok = a.ndim >= 1 and a.shape[0] % mesh.size == 0
        return put_global(a, NamedSharding(mesh, P(axis) if ok else P()))

    return jax.tree.map(put, tree)


def n_devices_of(x) -> int:
    """How many devices hold a part of array ``x``."""
    return len(x.sharding.device_set)


def initialize_distributed() -> dict:
    """``jax.distributed.initialize`` for a multi-host run; call once per process before any JAX work.

    On SLURM, Open MPI, Kubernetes (JobSet) or Cloud TPU JAX finds the coordinator, process count and index
    itself. Elsewhere set ``JAX_COORDINATOR_ADDRESS=host:port`` (process 0's host) and, per process,
    ``YOULA_NUM_PROCESSES`` and ``YOULA_PROCESS_ID`` (0 .. N-1). Returns the resulting layout.
    """
    kwargs = {}
    if os.environ.get("YOULA_NUM_PROCESSES"):
        kwargs["num_processes"] = int(os.environ["YOULA_NUM_PROCESSES"])
    if os.environ.get("YOULA_PROCESS_ID"):
        kwargs["process_id"] = int(os.environ["YOULA_PROCESS_ID"])
    jax.distributed.initialize(**kwargs)
    return {"process_index": jax.process_index(), "process_count": jax.process_count(),
            "local_devices": jax.local_device_count(), "devices": jax.device_count()}


# several processes: host-side agreement ------------------------------------------------------------------
def is_lead() -> bool:
    """Whether this is process 0, the one that writes a run's files (always True on one process)."""
    return jax.process_index() == 0


def broadcast_from_lead(tree):
    """Process 0's values of ``tree`` (arrays) on every process; the others pass a tree of the same shapes
    and dtypes (e.g. zeros). On one process, ``tree`` itself."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(tree))


def broadcast_json(obj):
    """Process 0's JSON-able ``obj`` on every process (the others' argument is ignored)."""
    if jax.process_count() == 1:
        return obj
    data = np.frombuffer(json.dumps(obj).encode(), np.uint8) if is_lead() else np.zeros(0, np.uint8)
    n = int(broadcast_from_lead(np.int32(data.size)))
    buf = broadcast_from_lead(data if is_lead() else np.zeros(n, np.uint8))
    return json.loads(bytes(np.asarray(buf, np.uint8)).decode())


def any_process(flag: bool) -> bool:
    """True on every process when ``flag`` is True on at least one (all processes must call it together)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray(bool(flag)))))
