"""Reading the cart-pole MJCF: physical constants and task geometry, by name, with clear errors.

The MJCF (``models/cartpole.xml``) is the single source of truth. Nothing in Python repeats a physical
constant: :func:`load` reads every one of them from the compiled ``mujoco.MjModel`` and fails with a
:class:`ModelError` naming the problem when the file is missing, malformed or lacks a required element.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import math
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np


def _models_dir() -> Path:
    """The folder of the shipped MJCF files: ``youla_mjx/models`` in an installed wheel (pyproject.toml maps
    the top-level ``models/`` there), else the top-level ``models/`` of a source checkout or editable install."""
    installed = Path(str(importlib.resources.files("youla_mjx") / "models"))
    return installed if installed.is_dir() else Path(__file__).resolve().parent.parent / "models"


MODELS_DIR = _models_dir()
DEFAULT_MODEL = MODELS_DIR / "cartpole.xml"
RIGID_POLE_MODEL = MODELS_DIR / "cartpole_rigid_pole.xml"

# Names the code looks up in the MJCF (the only "addresses" in Python).
CART_BODY, POLE_BODY = "cart", "pole"
SLIDER_JOINT, HINGE_JOINT = "slider", "hinge"
GOAL_SITE, TIP_SITE = "goal", "tip"
OBSTACLE_SITE_PATTERN = re.compile(r"^obstacle\d+$")
TASK_NUMERICS = ("eps_safe", "kappa", "beta")

# A pole body whose rotational inertia about the hinge is below this fraction of m L^2 is a point mass.
_POINT_MASS_RTOL = 1e-9

# Ranges of the numbers the physics and the task read from the MJCF (:func:`check_numbers`). The floor on the
# timestep keeps a horizon's step count and the rollout's memory within what a run can hold; the mass ceiling
# keeps M + m sin^2(th) and the LQR's Riccati solve well inside float32's range.
TIMESTEP_MIN = 1e-6  # [s]
MASS_MAX = 1e6  # [kg]


class ModelError(ValueError):
    """The MJCF cannot be used: the message names the file and the element at fault."""


class ModelWarning(UserWarning):
    """Something MuJoCo noticed while compiling an MJCF (the message names the file)."""


class PhysParams(NamedTuple):
    """Physical parameters of the analytic input-affine cart-pole, SI units (all scalars).

    ``cart_mass`` M [kg], ``pole_mass`` m [kg] (point mass at the tip), ``pole_length`` L [m] (hinge to
    point mass), ``damping`` b [N s/m] (viscous, slider), ``gravity`` g [m/s^2], ``gear`` [N per unit u].
    A NamedTuple of arrays is a pytree, so variants vmap.
    """

    cart_mass: float
    pole_mass: float
    pole_length: float
    damping: float
    gravity: float
    gear: float


class Task(NamedTuple):
    """Task geometry of Section 4 in the x-z plane (metres).

    ``obstacles``: shape ``(n_obs, 2)`` centres c_i; ``radius`` R; ``eps_safe``, ``kappa``, ``beta`` of the
    penalty phi; ``goal``: shape ``(2,)``, the tip target; ``tip_length``: hinge-to-tip distance that the tip
    position (p + L sin th, L cos th) uses.
    """

    obstacles: np.ndarray
    radius: float
    eps_safe: float
    kappa: float
    beta: float
    goal: np.ndarray
    tip_length: float


@dataclasses.dataclass(frozen=True)
class CartPole:
    """A loaded, validated cart-pole MJCF.

    ``mj``: the compiled model (the MJX plant is built from it); ``phys``: the parameters the analytic model
    uses, read from ``mj``; ``task``: the task geometry; ``dt``: the MJCF timestep [s]; ``qpos_adr``/
    ``qvel_adr``: addresses of (slider, hinge) so that x = (p, p_dot, th, th_dot) is mapped by joint name;
    ``point_mass``: whether the pole is a point mass at the tip (the analytic model is exact only then).
    """

    path: Path
    mj: mujoco.MjModel
    phys: PhysParams
    task: Task
    dt: float
    qpos_adr: tuple[int, int]
    qvel_adr: tuple[int, int]
    actuator_id: int
    body_ids: dict
    point_mass: bool


def compile_mjcf(path: str | Path) -> mujoco.MjModel:
    """Compile an MJCF file, turning MuJoCo's compiler errors into :class:`ModelError`. MuJoCo's warnings
    while compiling (e.g. "XML contains a 'NaN'") become Python warnings naming the file, instead of going to
    MuJoCo's default handler, which writes ``MUJOCO_LOG.TXT`` into the working folder."""
    path = Path(path)
    if not path.exists():
        raise ModelError(f"model file not found: {path}")
    if not path.is_file():
        raise ModelError(f"model path is not a file: {path}")
    caught = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: caught.append(" ".join(str(msg).split())))
    try:
        mj = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:  # MuJoCo reports XML and compiler errors as ValueError
        msg = " ".join(str(err).split())
        raise ModelError(f"cannot compile MJCF {path}: {msg}") from None
    finally:
        mujoco.set_mju_user_warning(previous)
    for msg in dict.fromkeys(caught):
        warnings.warn(f"{path}: MuJoCo: {msg}", ModelWarning, stacklevel=2)
    return mj


def _id(mj, obj, name, path, what):
    i = mujoco.mj_name2id(mj, obj, name)
    if i < 0:
        raise ModelError(f"{path}: missing {what} named '{name}'")
    return i


def _finite(values) -> bool:
    return bool(np.all(np.isfinite(np.asarray(values, dtype=float))))


def check_numbers(mj: mujoco.MjModel, path: str | Path = "<MjModel>") -> None:
    """Every number the dynamics or the task reads from ``mj`` is finite and in its range, else a
    :class:`ModelError` naming the file, the element and the rule: timestep in [``TIMESTEP_MIN``, inf) s,
    gravity finite, body masses in (0, ``MASS_MAX``] kg (the world body aside), inertias and inertial
    positions finite and >= 0, joint damping finite and >= 0, actuator gear finite and nonzero, every site's
    position and size and every custom numeric finite."""
    dt = float(mj.opt.timestep)
    if not (math.isfinite(dt) and dt >= TIMESTEP_MIN):
        raise ModelError(f"{path}: option timestep must be a finite number >= {TIMESTEP_MIN:g} s, got {dt:g}")
    if not _finite(mj.opt.gravity):
        raise ModelError(f"{path}: option gravity must be finite, got {mj.opt.gravity.tolist()}")
    for i in range(1, mj.nbody):
        name, m = mj.body(i).name or f"#{i}", float(mj.body_mass[i])
        if not (math.isfinite(m) and 0 < m <= MASS_MAX):
            raise ModelError(f"{path}: body '{name}' mass must be finite and in (0, {MASS_MAX:g}] kg, got {m:g}")
        if not (_finite(mj.body_inertia[i]) and np.all(mj.body_inertia[i] >= 0)):
            raise ModelError(f"{path}: body '{name}' inertia must be finite and >= 0, "
                             f"got {mj.body_inertia[i].tolist()}")
        if not (_finite(mj.body_ipos[i]) and _finite(mj.body_pos[i])):
            raise ModelError(f"{path}: body '{name}' position and inertial position must be finite")
    for j in range(mj.njnt):
        name, b = mj.joint(j).name or f"#{j}", float(mj.dof_damping[mj.jnt_dofadr[j]])
        if not (math.isfinite(b) and b >= 0):
            raise ModelError(f"{path}: joint '{name}' damping must be finite and >= 0, got {b:g}")
    for a in range(mj.nu):
        name, gear = mj.actuator(a).name or f"#{a}", float(mj.actuator_gear[a, 0])
        if not (math.isfinite(gear) and gear != 0):
            raise ModelError(f"{path}: actuator '{name}' gear must be finite and nonzero, got {gear:g}")
    for i in range(mj.nsite):
        if not (_finite(mj.site_pos[i]) and _finite(mj.site_size[i])):
            raise ModelError(f"{path}: site '{mj.site(i).name or f'#{i}'}' position and size must be finite, got "
                             f"pos {mj.site_pos[i].tolist()}, size {mj.site_size[i].tolist()}")
    for i in range(mj.nnumeric):
        values = mj.numeric_data[mj.numeric_adr[i]: mj.numeric_adr[i] + mj.numeric_size[i]]
        if not _finite(values):
            raise ModelError(f"{path}: custom numeric '{mj.numeric(i).name}' must be finite, got {values.tolist()}")


def read_task(mj: mujoco.MjModel, path: str | Path = "<MjModel>") -> Task:
    """The task of Section 4 read from any MJCF by name: sites ``goal``, ``tip`` and ``obstacle<N>`` (sorted by
    N, one shared radius ``size[0]``), custom numerics ``eps_safe``, ``kappa``, ``beta``. Centres and the goal
    are the sites' world (x, z) [m] (sites of the world body); ``tip_length`` is the tip site's offset along
    its body's z axis [m] (the hinge-to-tip distance of a cart-pole). Raises :class:`ModelError` naming the
    element at fault."""
    path = Path(path)
    S, N = mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_NUMERIC
    goal = _id(mj, S, GOAL_SITE, path, "site")
    tip = _id(mj, S, TIP_SITE, path, "site")
    obstacle_names = sorted((mj.site(i).name for i in range(mj.nsite)
                             if OBSTACLE_SITE_PATTERN.match(mj.site(i).name)), key=lambda s: int(s[8:]))
    if not obstacle_names:
        raise ModelError(f"{path}: missing obstacle sites (named 'obstacle1', 'obstacle2', ...)")
    obs_ids = [_id(mj, S, n, path, "site") for n in obstacle_names]
    radii = mj.site_size[obs_ids, 0]
    if not np.allclose(radii, radii[0]):
        raise ModelError(f"{path}: obstacle sites must share one radius (size[0]), got {radii.tolist()}")
    numerics = {}
    for name in TASK_NUMERICS:
        i = _id(mj, N, name, path, "custom numeric")
        numerics[name] = float(mj.numeric_data[mj.numeric_adr[i]])
    task = Task(
        obstacles=np.array([[mj.site_pos[i][0], mj.site_pos[i][2]] for i in obs_ids]),
        radius=float(radii[0]), eps_safe=numerics["eps_safe"], kappa=numerics["kappa"],
        beta=numerics["beta"], goal=np.array([mj.site_pos[goal][0], mj.site_pos[goal][2]]),
        tip_length=float(mj.site_pos[tip][2]))
    if not (task.radius > 0 and task.eps_safe > 0 and task.kappa > 0 and task.beta >= 0):
        raise ModelError(f"{path}: need obstacle radius > 0, eps_safe > 0, kappa > 0, beta >= 0, got "
                         f"R={task.radius}, eps_safe={task.eps_safe}, kappa={task.kappa}, beta={task.beta}")
    return task


def from_mjmodel(mj: mujoco.MjModel, path: str | Path = "<MjModel>") -> CartPole:
    """Validate a compiled model (its structure by name, and :func:`check_numbers`) and read the cart-pole
    parameters and task geometry from it by name."""
    path = Path(path)
    check_numbers(mj, path)
    J, B, S, A, N = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE,
                     mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_NUMERIC)
    slider = _id(mj, J, SLIDER_JOINT, path, "joint")
    hinge = _id(mj, J, HINGE_JOINT, path, "joint")
    if mj.jnt_type[slider] != mujoco.mjtJoint.mjJNT_SLIDE:
        raise ModelError(f"{path}: joint '{SLIDER_JOINT}' must be a slide joint")
    if mj.jnt_type[hinge] != mujoco.mjtJoint.mjJNT_HINGE:
        raise ModelError(f"{path}: joint '{HINGE_JOINT}' must be a hinge joint")
    if not np.allclose(mj.jnt_axis[slider], [1, 0, 0]):
        raise ModelError(f"{path}: joint '{SLIDER_JOINT}' must slide along +x, got axis {mj.jnt_axis[slider]}")
    if not np.allclose(mj.jnt_axis[hinge], [0, 1, 0]):
        raise ModelError(f"{path}: joint '{HINGE_JOINT}' must turn about +y, got axis {mj.jnt_axis[hinge]}")
    cart = _id(mj, B, CART_BODY, path, "body")
    pole = _id(mj, B, POLE_BODY, path, "body")
    if mj.jnt_bodyid[slider] != cart or mj.jnt_bodyid[hinge] != pole or mj.body_parentid[pole] != cart:
        raise ModelError(f"{path}: expected joint '{SLIDER_JOINT}' on body '{CART_BODY}' and joint "
                         f"'{HINGE_JOINT}' on its child body '{POLE_BODY}'")
    if mj.nu != 1:
        raise ModelError(f"{path}: expected exactly one actuator (a motor on '{SLIDER_JOINT}'), found {mj.nu}")
    if (mj.actuator_trntype[0] != mujoco.mjtTrn.mjTRN_JOINT or mj.actuator_trnid[0, 0] != slider):
        raise ModelError(f"{path}: the actuator must drive joint '{SLIDER_JOINT}'")
    task = read_task(mj, path)
    tip = _id(mj, S, TIP_SITE, path, "site")

    m = float(mj.body_mass[pole])
    L = float(mj.body_ipos[pole][2])
    tip_length = float(mj.site_pos[tip][2])
    if not L > 0 or not tip_length > 0:
        raise ModelError(f"{path}: the pole must have positive length (inertial pos z = {L}, "
                         f"site '{TIP_SITE}' z = {tip_length})")
    if not np.allclose(mj.body_ipos[pole][:2], 0) or not np.allclose(mj.site_pos[tip][:2], 0):
        raise ModelError(f"{path}: the pole's mass and site '{TIP_SITE}' must lie on the pole axis (+z)")
    M = float(mj.body_mass[cart])
    if mj.body_mass[0] != 0 or mj.nbody != 3:
        raise ModelError(f"{path}: expected exactly the bodies '{CART_BODY}' and '{POLE_BODY}'")
    gravity = float(-mj.opt.gravity[2])
    if not np.allclose(mj.opt.gravity[:2], 0):
        raise ModelError(f"{path}: gravity must point along -z, got {mj.opt.gravity}")
    point_mass = bool(np.max(mj.body_inertia[pole]) <= _POINT_MASS_RTOL * m * L * L
                      and np.isclose(L, tip_length))
    phys = PhysParams(
        cart_mass=M, pole_mass=m, pole_length=L, damping=float(mj.dof_damping[mj.jnt_dofadr[slider]]),
        gravity=gravity, gear=float(mj.actuator_gear[0, 0]))
    if mj.dof_damping[mj.jnt_dofadr[hinge]] != 0 or np.any(mj.dof_armature != 0) or np.any(
            mj.dof_frictionloss != 0):
        raise ModelError(f"{path}: hinge damping, armature and friction loss must be zero "
                         "(the analytic model has none)")
    if mj.jnt_limited[slider] or mj.jnt_limited[hinge]:
        raise ModelError(f"{path}: joints must be unlimited (the analytic model has no limits)")
    if mj.actuator_ctrllimited[0] or mj.actuator_forcelimited[0]:
        raise ModelError(f"{path}: the actuator must be unlimited (u enters the analytic model linearly)")
    return CartPole(
        path=path, mj=mj, phys=phys, task=task, dt=float(mj.opt.timestep),
        qpos_adr=(int(mj.jnt_qposadr[slider]), int(mj.jnt_qposadr[hinge])),
        qvel_adr=(int(mj.jnt_dofadr[slider]), int(mj.jnt_dofadr[hinge])),
        actuator_id=0, body_ids={"cart": cart, "pole": pole, "tip_site": tip}, point_mass=point_mass)


def mjb_sha256(mj: mujoco.MjModel) -> str:
    """sha256 of a compiled model's MJB bytes: every constant of the model (and so every constant a program
    may bake in), independent of the file's path, comments and formatting."""
    mjb = np.zeros(mujoco.mj_sizeModel(mj), np.uint8)
    mujoco.mj_saveModel(mj, None, mjb)
    return hashlib.sha256(mjb.tobytes()).hexdigest()


def fingerprint(cp: CartPole) -> dict:
    """What identifies a loaded model's physics and task: ``sha256`` (:func:`mjb_sha256`) and, to say how two
    models differ, the numbers the dynamics and the task read (timestep, :class:`PhysParams`, :class:`Task`,
    whether the pole is a point mass). The same model reached by another path has the same fingerprint."""
    return {"sha256": mjb_sha256(cp.mj), "dt": cp.dt, **{k: float(v) for k, v in cp.phys._asdict().items()},
            "obstacles": np.asarray(cp.task.obstacles).tolist(), "radius": cp.task.radius,
            "eps_safe": cp.task.eps_safe, "kappa": cp.task.kappa, "beta": cp.task.beta,
            "goal": np.asarray(cp.task.goal).tolist(), "tip_length": cp.task.tip_length,
            "point_mass": cp.point_mass}


def load(path: str | Path | None = None) -> CartPole:
    """Load and validate a cart-pole MJCF (default ``models/cartpole.xml``)."""
    path = Path(path) if path is not None else DEFAULT_MODEL
    return from_mjmodel(compile_mjcf(path), path)
