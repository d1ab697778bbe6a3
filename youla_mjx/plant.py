"""Plants with one interface (:class:`Plant`): the analytic RK4 model and the MuJoCo MJX true plant.

A plant is a frozen (hashable, jit-static) object; its *physical parameters* travel separately as a pytree
(``PhysParams`` for the analytic plant, ``mjx.Model`` for MJX), so that many parameter variants vmap in one
compiled program:

    x_next = plant.step(params, x, u)        # x: shape (n_x,), u: shape (n_u,), one step of plant.dt, u held
    m_kin  = plant.kinematics(params)        # the mjx.Model placing *this* plant's tip (None: the MJCF's)

``plant.continuous`` tells the rollout how to close the loop: the analytic plant integrates plant and
controller together by RK4 (the paper's neural ODE), the MJX plant is sampled-data (the controller advances
over the same dt with the control held).

Parameter variants (mismatch studies, domain randomization) are scale factors of the nominal values, by
the name of the MJCF element they apply to: ``mass:BODY``, ``length:BODY``, ``damping:JOINT``,
``gear:ACTUATOR`` for any system (models/README.md names them for each shipped MJCF), and the cart-pole's
``pole_mass``, ``pole_length``, ``cart_mass``, ``damping`` (slider), ``gear`` (actuator), which are these on
its bodies, joint and actuator (:data:`CARTPOLE_NAMES`). For MJX they are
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

from youla_mjx import system as system_lib
from youla_mjx._mjx import allow_rank_promotion, mjx, put_model
from youla_mjx.model import ModelError, PhysParams

PARAM_NAMES = ("pole_mass", "pole_length", "cart_mass", "damping", "gear")
# Scale factors of any system, by the name of the MJCF element: ``mass:BODY``, ``length:BODY``,
# ``damping:JOINT``, ``gear:ACTUATOR`` (:func:`scale_mjmodel`).
KINDS = ("mass", "length", "damping", "gear")
# The cart-pole's names as named elements of models/cartpole.xml (``gear``: its one actuator).
CARTPOLE_NAMES = {"pole_mass": ("mass", "pole"), "pole_length": ("length", "pole"), "cart_mass": ("mass", "cart"),
                  "damping": ("damping", "slider"), "gear": ("gear", None)}


def _split(name: str):
    """``(kind, element)`` of a scale-factor name (``KIND:ELEMENT`` or a cart-pole name), else None."""
    if name in CARTPOLE_NAMES:
        return CARTPOLE_NAMES[name]
    kind, sep, element = str(name).partition(":")
    return (kind, element) if sep and kind in KINDS and element else None


def check_scales(scales: Mapping[str, object]) -> dict[str, np.ndarray]:
    """Validate ``{name: scale or array of scales}``: names of :data:`PARAM_NAMES` or ``KIND:ELEMENT``
    (:data:`KINDS`; the element is looked up in the model by :func:`scale_mjmodel`); returns float64 arrays.
    Raises ``ValueError``."""
    out = {}
    for name, s in scales.items():
        if _split(name) is None:
            raise ValueError(f"unknown plant parameter '{name}' (allowed: {', '.join(PARAM_NAMES)}, or "
                             "mass:BODY, length:BODY, damping:JOINT, gear:ACTUATOR by MJCF name)")
        a = np.asarray(s, dtype=np.float64)
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(f"plant parameter '{name}': scale factors must be finite and > 0, got {a.tolist()}")
        out[name] = a
    return out


def scale_phys(phys: PhysParams, scales: Mapping[str, object]) -> PhysParams:
    """Analytic-model parameters with the given scale factors applied (arrays broadcast: variants); the
    hand-written cart-pole's :data:`PARAM_NAMES` only."""
    scales = check_scales(scales)
    other = [k for k in scales if k not in PARAM_NAMES]
    if other:
        raise ValueError(f"plant parameter '{other[0]}': the hand-written cart-pole model has "
                         f"{', '.join(PARAM_NAMES)} only")
    return phys._replace(**{k: getattr(phys, k) * v for k, v in scales.items()})


def _element(mj, kind: str, name, path) -> int:
    if kind == "gear" and name is None:  # the cart-pole's `gear`: its one actuator
        return 0
    obj = {"mass": mujoco.mjtObj.mjOBJ_BODY, "length": mujoco.mjtObj.mjOBJ_BODY,
           "damping": mujoco.mjtObj.mjOBJ_JOINT, "gear": mujoco.mjtObj.mjOBJ_ACTUATOR}[kind]
    i = mujoco.mj_name2id(mj, obj, name)
    if i < 0 or (obj == mujoco.mjtObj.mjOBJ_BODY and i == 0):
        what = {"mass": "body", "length": "body", "damping": "joint", "gear": "actuator"}[kind]
        raise ValueError(f"plant parameter '{kind}:{name}': {path} has no {what} named '{name}'")
    return i


def scale_mjmodel(model, scales: Mapping[str, float]) -> mujoco.MjModel:
    """A copy of ``model.mj`` (a system or a ``CartPole``) with scale factors applied and derived fields
    recomputed by MuJoCo (``mj_setConst``).

    ``mass:BODY`` scales the body's mass and inertia; ``length:BODY`` the distance of everything the body
    carries from its frame's origin: its inertial position, its sites' and child bodies' positions, and its
    inertia by s^2 (geoms are left as they are: their sizes are static metadata of the ``mjx.Model`` pytree, so
    variants that differ there could not be stacked and vmapped; contacts are off); ``damping:JOINT`` the
    joint's damping; ``gear:ACTUATOR`` the actuator's gear. The cart-pole's names are these on its elements
    (:data:`CARTPOLE_NAMES`). Masses apply first, then lengths, dampings and gears."""
    scales = {k: float(v) for k, v in check_scales(scales).items()}
    m = copy.copy(model.mj)
    path = getattr(model, "path", "<MjModel>")
    parts = sorted(((_split(k), v) for k, v in scales.items()), key=lambda kv: KINDS.index(kv[0][0]))
    for (kind, name), s in parts:
        i = _element(m, kind, name, path)
        if kind == "mass":
            m.body_mass[i] *= s
            m.body_inertia[i] *= s
        elif kind == "length":
            m.body_ipos[i] *= s
            m.body_inertia[i] *= s * s
            m.site_pos[m.site_bodyid == i] *= s
            children = np.flatnonzero((m.body_parentid == i) & (np.arange(m.nbody) != i))
            m.body_pos[children] *= s
        elif kind == "damping":
            m.dof_damping[m.jnt_dofadr[i]] *= s
        else:
            m.actuator_gear[i, 0] *= s
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def mjx_variants(model, scales: Mapping[str, object]):
    """Stacked MJX models for G variants of ``model`` (a system or a ``CartPole``), and the ``in_axes`` tree
    that batches only the changed fields.

    ``scales``: ``{name: array of shape (G,)}`` (all the same length). Returns ``(model, in_axes)`` where
    ``model`` is an ``mjx.Model`` whose changed leaves have a leading axis G and ``in_axes`` is a matching
    tree of ``0``/``None`` for ``jax.vmap``.
    """
    scales = check_scales(scales)
    sizes = {a.shape for a in scales.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 1:
        raise ValueError(f"mjx_variants needs 1-D scale arrays of one length, got shapes {sorted(sizes)}")
    G = next(iter(sizes))[0]
    nominal = put_model(model.mj)
    models = [put_model(scale_mjmodel(model, {k: v[i] for k, v in scales.items()})) for i in range(G)]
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
        """x_next, shape ``(n_x,)``: one step of ``dt`` from ``x`` (n_x,) with ``u`` (n_u,) held."""

    def kinematics(self, params):
        """The ``mjx.Model`` whose kinematics place this plant's bodies with ``params`` (the task's tip,
        ``youla_mjx.kinematics``), or None where the plant has none of its own (the analytic model: the
        system's MJCF then)."""


@runtime_checkable
class ContinuousPlant(Plant, Protocol):
    """A plant with a vector field (``continuous`` True): x_dot = vector_field(params, x, u)."""

    def vector_field(self, params, x, u):
        """x_dot, shape ``(n_x,)``."""


@dataclasses.dataclass(frozen=True)
class AnalyticPlant:
    """The analytic input-affine model stepped by RK4 (``params``: its parameters, ``PhysParams`` of the
    hand-written cart-pole or the derived model's ``mjx.Model``; ``youla_mjx.system.vector_field``).

    ``continuous=True`` (default): the rollout integrates plant and controller together by RK4 (paper);
    ``False``: sampled data, like the MJX plant.
    """

    dt: float
    continuous: bool = True
    name: str = "analytic"
    runs_model_code: bool = True  # the observer's own model code (system.rk4_step, vector_field)

    def step(self, params, x, u):
        return system_lib.rk4_step(params, x, u, self.dt)

    def vector_field(self, params, x, u):
        return system_lib.vector_field(params, x, u)

    def kinematics(self, params):
        return None


@dataclasses.dataclass(frozen=True, eq=False)
class MjxPlant:
    """The true plant: ``mjx.step`` of the MJCF with ``ctrl = u`` held over one step (``params``: ``mjx.Model``).

    ``model``: a ``youla_mjx.system.System`` (or a ``CartPole``, taken as its system). The state is mapped to
    the system's layout by joint name (``System.qpos_index``, ``qvel_index``, ``state_index``: for the
    cart-pole x = (p, p_dot, th, th_dot)). Each step starts from a template ``mjx.Data`` whose
    ``qpos``/``qvel``/``ctrl`` are replaced, so the rollout carries only x and the template's ``time`` never
    changes dtype or weak type (no recompiles).
    """

    model: object
    continuous: bool = False
    name: str = "mjx"
    runs_model_code: bool = False

    @property
    def system(self) -> system_lib.System:
        return system_lib.of(self.model)

    @property
    def dt(self) -> float:
        return self.system.dt

    def nominal_params(self):
        return put_model(self.system.mj)

    def step(self, params, x, u):
        sy = self.system
        dtype = x.dtype
        data = mjx.make_data(params)
        qpos = x[jnp.asarray(sy.qpos_index)]
        qvel = x[jnp.asarray(sy.qvel_index)]
        ctrl = data.ctrl.at[jnp.asarray(sy.actuators)].set(jnp.reshape(u, (-1,)))
        with allow_rank_promotion():
            data = mjx.step(params, data.replace(qpos=qpos.astype(data.qpos.dtype),
                                                 qvel=qvel.astype(data.qvel.dtype), ctrl=ctrl))
        # Read qpos/qvel, never derived positions: after mjx.step those belong to an RK stage.
        return jnp.concatenate([data.qpos, data.qvel])[jnp.asarray(sy.state_index)].astype(dtype)

    def kinematics(self, params):
        return params

    def __hash__(self):
        return id(self)


def analytic_plant(model, continuous: bool = True, analytic: str = "auto") -> AnalyticPlant:
    """The analytic plant of ``model`` (a system or a ``CartPole``); refused where the analytic model is not
    the MJCF's dynamics (a cart-pole whose pole is not a point mass, with the hand-written model)."""
    sy = system_lib.of(model, analytic)
    if not sy.analytic_exact:
        raise ModelError(f"{sy.path}: the analytic plant needs a point-mass pole at the tip "
                         "(use it as an MJX true plant instead, or --analytic-model derived)")
    return AnalyticPlant(dt=sy.dt, continuous=continuous)


ANALYTIC_FORMS = ("continuous", "sampled")  # AnalyticPlant.continuous True / False


def make_plant(name: str, model, analytic: str = "auto", form: str = "continuous") -> tuple[Plant, object]:
    """``(plant, nominal_params)`` for ``name`` in ``{"analytic", "mjx"}`` of ``model`` (a system or a
    ``CartPole``; ``analytic``: which analytic model, ``youla_mjx.system.of``; ``form``: the analytic plant's
    loop, one of ``ANALYTIC_FORMS``)."""
    if name == "analytic":
        if form not in ANALYTIC_FORMS:
            raise ValueError(f"unknown analytic form '{form}' (allowed: {', '.join(ANALYTIC_FORMS)})")
        sy = system_lib.of(model, analytic)
        return analytic_plant(sy, continuous=form == "continuous", analytic=analytic), sy.analytic_params
    if name == "mjx":
        plant = MjxPlant(system_lib.of(model, analytic))
        return plant, plant.nominal_params()
    raise ValueError(f"unknown plant '{name}' (allowed: analytic, mjx)")
