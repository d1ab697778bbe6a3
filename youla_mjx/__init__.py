"""youla_mjx: learned controllers that are locally exponentially stabilizing by construction, trained by
differentiating through rollouts of an analytic RK4 cart-pole model or the MuJoCo MJX plant.

The public API, in the order of a run: ``load_model`` (the MJCF: physics and task), ``TrainConfig``,
``train`` (one class) or ``train_classes`` (several in one compiled program), ``trained_policy``,
``Problem`` (plant, context and task of a config), ``certify`` and ``rollout``. README.md, "Library", runs
them in ten lines (``tests/test_api.py`` runs that example); shapes and units are in each docstring.
``sweep`` evaluates trained classes on perturbed MJX true plants (``mismatch_grid`` makes the scales) and
``identify`` fits the observer's analytic model to closed-loop MJX data (``collect``).

The submodules are the library's parts (``model``, ``dynamics``, ``plant``, ``policies``, ``cost``,
``rollout``, ``certificate``, ``trainer``, ``mismatch``, ``identify``, ``sharding``, ``sizes``, ``aot``);
none of them imports ``train/`` or ``viz/``.
"""

# The submodules first, then the names: a name that is also a submodule's (``rollout``, ``identify``) must be
# bound after that submodule's import, which would otherwise rebind it to the module.
from youla_mjx import certificate, identify, mismatch, model, plant, policies, rollout, trainer  # noqa: F401

from youla_mjx.certificate import Certificate, certify
from youla_mjx.identify import collect
from youla_mjx.identify import fit as identify
from youla_mjx.mismatch import grid as mismatch_grid
from youla_mjx.mismatch import sweep
from youla_mjx.model import CartPole, ModelError
from youla_mjx.model import load as load_model
from youla_mjx.plant import make_plant
from youla_mjx.policies import DEFAULT_COMPARE, POLICIES, Policy, count_params, make_context, make_policy
from youla_mjx.rollout import rollout
from youla_mjx.trainer import Problem, TrainConfig, TrainResult, train, train_classes, trained_policy

__all__ = [
    "load_model", "CartPole", "ModelError",
    "Policy", "POLICIES", "DEFAULT_COMPARE", "make_policy", "make_context", "count_params",
    "make_plant", "Problem", "TrainConfig", "TrainResult", "train", "train_classes", "trained_policy",
    "rollout", "Certificate", "certify",
    "sweep", "mismatch_grid", "identify", "collect",
]
