"""Shared test set-up: float64 everywhere, implicit rank promotion an error, and the cart-pole models loaded
once per session.

float64 is switched on at import, before any test module builds an ``mjx.Model`` or traces a function:
the agreement checks (MuJoCo C vs MJX vs the analytic model to 1e-10, ~1e-14 measured) fail in float32,
which is what tests that float64 is on. Implicit rank promotion (``(n,)`` against ``(m, n)``) raises, so
that every broadcast in the library is written out; MuJoCo MJX promotes ranks internally, and the library
allows it around its calls into MJX only (``youla_mjx._mjx.allow_rank_promotion``).
"""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import pytest  # noqa: E402

from youla_mjx import model  # noqa: E402
from youla_mjx.plant import AnalyticPlant  # noqa: E402
from youla_mjx.policies import make_context  # noqa: E402


@pytest.fixture(scope="session")
def cartpole() -> model.CartPole:
    """The nominal point-mass cart-pole, ``models/cartpole.xml``."""
    return model.load()


@pytest.fixture(scope="session")
def rigid_cartpole() -> model.CartPole:
    """The structural-mismatch variant with a uniform rigid pole, ``models/cartpole_rigid_pole.xml``."""
    return model.load(model.RIGID_POLE_MODEL)


@pytest.fixture(scope="session")
def ctx(cartpole):
    """The nominal controller context (K and the observer's model)."""
    return make_context(cartpole)


@pytest.fixture(scope="session")
def analytic_plants(cartpole) -> dict:
    """``{form: plant}`` for the analytic model, exact: the RK4 neural ODE (continuous) and the sampled-data loop."""
    return {"continuous": AnalyticPlant(cartpole.dt), "sampled": AnalyticPlant(cartpole.dt, continuous=False)}
