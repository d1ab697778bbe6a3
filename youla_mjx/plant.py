"""Plants with one interface (:class:`Plant`): the analytic RK4 model and the MuJoCo MJX true plant.

A plant is a frozen (hashable, jit-static) object; its *physical parameters* travel separately as a pytree
(``PhysParams`` for the analytic plant, ``mjx.Model`` for MJX), so that many parameter variants vmap in one
compiled program:

    x_next = plant.step(params, x, u)        # x: shape (4,), u: shape (1,), one step of plant.dt, u held
    L_tip  = plant.tip_length(params)        # hinge-to-tip distance of *this* plant [m]

``plant.continuous`` tells the rollout how to close the loop: the analytic plant integrates plant and
controller together by RK4 (the paper's neural ODE), the MJX plant is sampled-data (the controller advances
over the same dt with the control held).

Parameter variants (mismatch studies, domain randomization) are scale factors of the nominal values:
``pole_mass``, ``pole_length``, ``cart_mass``, ``damping`` (slider), ``gear`` (actuator). For MJX they are
applied to a copy of the ``mujoco.MjModel`` and MuJoCo's own ``mj_setConst`` recomputes every derived field
(``body_subtreemass``, ``dof_M0``, ``actuator_acc0``, ...), so that a variant equals a re-compiled edited MJCF;
only the fields that differ between variants are batched (:func:`mjx_variants`).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Mapping, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from youla_mjx import dynamics
from youla_mjx._mjx import allow_rank_promotion, mjx
from youla_mjx.model import CartPole, ModelError, PhysParams

PARAM_NAMES = ("pole_mass", "pole_length", "cart_mass", "damping", "gear")


def check_scales(scales: Mapping[str, object]) -> dict[str, np.ndarray]:
    """Validate ``{name: scale or array of scales}``; returns float64 arrays. Raises ``ValueError``."""
    out = {}
    for name, s in scales.items():
        if name not in PARAM_NAMES:
            raise ValueError(f"unknown plant parameter '{name}' (allowed: {', '.join(PARAM_NAMES)})")
        a = np.asarray(s, dtype=np.float64)
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(f"plant parameter '{name}': scale factors must be finite and > 0, got {a.tolist()}")
        out[name] = a
    return out


def scale_phys(phys: PhysParams, scales: Mapping[str, object]) -> PhysParams:
    """Analytic-model parameters with the given scale factors applied (arrays broadcast: variants)."""
    scales = check_scales(scales)
    return phys._replace(**{k: getattr(phys, k) * v for k, v in scales.items()})


def scale_mjmodel(cartpole: CartPole, scales: Mapping[str, float]) -> mujoco.MjModel:
    """A copy of ``cartpole.mj`` with scale factors applied and derived fields recomputed by MuJoCo."""
    scales = {k: float(v) for k, v in check_scales(scales).items()}
    m = copy.copy(cartpole.mj)
    cart, pole, tip = cartpole.body_ids["cart"], cartpole.body_ids["pole"], cartpole.body_ids["tip_site"]
    if "pole_mass" in scales:
        m.body_mass[pole] *= scales["pole_mass"]
        m.body_inertia[pole] *= scales["pole_mass"]
    if "pole_length" in scales:
        s = scales["pole_length"]
        m.body_ipos[pole] *= s
        m.body_inertia[pole] *= s * s
        m.site_pos[tip] *= s
        # The rod geom (massless, contacts off) is left as it is: geom sizes are static metadata of the
        # mjx.Model pytree, so variants that differ there could not be stacked and vmapped.
    if "cart_mass" in scales:
        m.body_mass[cart] *= scales["cart_mass"]
        m.body_inertia[cart] *= scales["cart_mass"]
    if "damping" in scales:
        m.dof_damping[cartpole.qvel_adr[0]] *= scales["damping"]
    if "gear" in scales:
        m.actuator_gear[cartpole.actuator_id, 0] *= scales["gear"]
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def mjx_variants(cartpole: CartPole, scales: Mapping[str, object]):
    """Stacked MJX models for G variants, and the ``in_axes`` tree that batches only the changed fields.

    ``scales``: ``{name: array of shape (G,)}`` (all the same length). Returns ``(model, in_axes)`` where
    ``model`` is an ``mjx.Model`` whose changed leaves have a leading axis G and ``in_axes`` is a matching
    tree of ``0``/``None`` for ``jax.vmap``.
    """
    scales = check_scales(scales)
    sizes = {a.shape for a in scales.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 1:
        raise ValueError(f"mjx_variants needs 1-D scale arrays of one length, got shapes {sorted(sizes)}")
    G = next(iter(sizes))[0]
    nominal = mjx.put_model(cartpole.mj)
    models = [mjx.put_model(scale_mjmodel(cartpole, {k: v[i] for k, v in scales.items()})) for i in range(G)]
    leaves0, treedef = jax.tree.flatten(nominal)
    all_leaves = [jax.tree.leaves(mdl) for mdl in models]
    out, axes = [], []
    for j, leaf in enumerate(leaves0):
        col = [np.asarray(lv[j]) for lv in all_leaves]
        if any(not np.array_equal(c, np.asarray(leaf)) for c in col):
            out.append(jnp.stack([jnp.asarray(c) for c in col]))
            axes.append(0)
        else:
            out.append(leaf)
            axes.append(None)
    return jax.tree.unflatten(treedef, out), jax.tree.unflatten(treedef, axes)


def index_variants(model, in_axes, idx):
    """Select variants ``idx`` (int array) from a stacked model: only the batched leaves are gathered."""
    return jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[idx], model, in_axes,
                        is_leaf=lambda x: x is None)


def concat_variants(models, in_axes):
    """Stacked models (same ``in_axes``) one after the other: the batched leaves concatenated, the others
    taken from the first (they are the same in all)."""
    return jax.tree.map(lambda ax, *leaves: leaves[0] if ax is None else jnp.concatenate(leaves), in_axes,
                        *models, is_leaf=lambda x: x is None)


@runtime_checkable
class Plant(Protocol):
    """What the rollout, trainer, certificate and mismatch sweep ask of a plant (module docstring); both
    :class:`AnalyticPlant` and :class:`MjxPlant` satisfy it. Plants are frozen and hashable (jit-static)."""

    @property
    def dt(self) -> float:
        """Sample time [s]: one :meth:`step`."""

    @property
    def continuous(self) -> bool:
        """True: the rollout integrates plant and controller together by RK4 (:class:`ContinuousPlant`'s
        ``vector_field``); False: sampled data, the controller advances over ``dt`` with u held."""

    @property
    def name(self) -> str:
        """The plant's name in configurations and messages (``analytic``, ``mjx``)."""

    @property
    def runs_model_code(self) -> bool:
        """True: the plant runs the observer model's own code (``dynamics.rk4_step``, ``vector_field``), and
        the certificate differentiates the whole loop as it is (x - x_hat then cancels to the last bit);
        False: the certificate goes through one linearization of :meth:`step`."""

    def step(self, params, x, u):
        """x_next, shape ``(4,)``: one step of ``dt`` from ``x`` (4,) with ``u`` (1,) held."""

    def tip_length(self, params):
        """Hinge-to-tip distance of this plant with ``params`` [m]."""


@runtime_checkable
class ContinuousPlant(Plant, Protocol):
    """A plant with a vector field (``continuous`` True): x_dot = vector_field(params, x, u)."""

    def vector_field(self, params, x, u):
        """x_dot, shape ``(4,)``."""


@dataclasses.dataclass(frozen=True)
class AnalyticPlant:
    """The analytic input-affine model stepped by RK4 (``params``: ``PhysParams``).

    ``continuous=True`` (default): the rollout integrates plant and controller together by RK4 (paper);
    ``False``: sampled data, like the MJX plant.
    """

    dt: float
    continuous: bool = True
    name: str = "analytic"
    runs_model_code: bool = True  # the observer's own model code (dynamics.rk4_step, vector_field)

    def step(self, params: PhysParams, x, u):
        return dynamics.rk4_step(x, u, self.dt, params)

    def vector_field(self, params: PhysParams, x, u):
        return dynamics.vector_field(x, u, params)

    def tip_length(self, params: PhysParams):
        return params.pole_length


@dataclasses.dataclass(frozen=True, eq=False)
class MjxPlant:
    """The true plant: ``mjx.step`` of the MJCF with ``ctrl = u`` held over one step (``params``: ``mjx.Model``).

    The state is mapped to x = (p, p_dot, th, th_dot) by joint name. Each step starts from a template
    ``mjx.Data`` whose ``qpos``/``qvel``/``ctrl`` are replaced, so the rollout carries only x and the
    template's ``time`` never changes dtype or weak type (no recompiles).
    """

    cartpole: CartPole
    continuous: bool = False
    name: str = "mjx"
    runs_model_code: bool = False

    @property
    def dt(self) -> float:
        return self.cartpole.dt

    def nominal_params(self):
        return mjx.put_model(self.cartpole.mj)

    def step(self, params, x, u):
        cp = self.cartpole
        dtype = x.dtype
        data = mjx.make_data(params)
        qpos = data.qpos.at[cp.qpos_adr[0]].set(x[0]).at[cp.qpos_adr[1]].set(x[2])
        qvel = data.qvel.at[cp.qvel_adr[0]].set(x[1]).at[cp.qvel_adr[1]].set(x[3])
        ctrl = data.ctrl.at[cp.actuator_id].set(jnp.reshape(u, ()))
        with allow_rank_promotion():
            data = mjx.step(params, data.replace(qpos=qpos, qvel=qvel, ctrl=ctrl))
        # Read qpos/qvel, never derived positions: after mjx.step those belong to an RK stage.
        return jnp.stack([data.qpos[cp.qpos_adr[0]], data.qvel[cp.qvel_adr[0]],
                          data.qpos[cp.qpos_adr[1]], data.qvel[cp.qvel_adr[1]]]).astype(dtype)

    def tip_length(self, params):
        return params.site_pos[self.cartpole.body_ids["tip_site"], 2]

    def __hash__(self):
        return id(self)


def analytic_plant(cartpole: CartPole, continuous: bool = True) -> AnalyticPlant:
    if not cartpole.point_mass:
        raise ModelError(f"{cartpole.path}: the analytic plant needs a point-mass pole at the tip "
                         "(use it as an MJX true plant instead)")
    return AnalyticPlant(dt=cartpole.dt, continuous=continuous)


def make_plant(name: str, cartpole: CartPole) -> tuple[Plant, object]:
    """``(plant, nominal_params)`` for ``name`` in ``{"analytic", "mjx"}``."""
    if name == "analytic":
        return analytic_plant(cartpole), cartpole.phys
    if name == "mjx":
        plant = MjxPlant(cartpole)
        return plant, plant.nominal_params()
    raise ValueError(f"unknown plant '{name}' (allowed: analytic, mjx)")
