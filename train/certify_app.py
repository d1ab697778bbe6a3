"""``youla certify``: the stability certificate of many random parameter sets of one policy class.

Draws N parameter sets (a fresh initialization per key, then every array leaf multiplied by S so that
S > 1 includes wild weights), linearizes each closed loop at the origin (``youla_mjx.certificate``, one
``jit(vmap(jacobian_fn))`` program for all N, eigenvalues on the host: ``certificate.verdict``) and prints
one JSON object to stdout::

    {"policy", "plant", "form", "n", "scale", "fraction_certified", "worst_margin", "median_margin",
     "worst_map_margin", "median_map_margin", "max_equilibrium_residual", "n_params", "observer_model"}

``margin`` is the continuous-time rate of the certificate [1/s]: max Re(lambda) of the closed-loop Jacobian
(continuous form) or log(spectral radius)/dt of the one-step map (sampled form); negative is stable, and
``worst_margin`` is the largest one. ``map_margin`` is the margin of the loop as simulated: in the continuous
form the RK4 step of the neural ODE (fast modes can leave RK4's stability region), in the sampled form the
same as ``margin``. A draw is certified when both are < 0 and the origin is an equilibrium of its loop
(``equilibrium_residual <= certificate.EQUILIBRIUM_TOL``). Non-finite numbers are written as ``null`` (a
worst or median margin is ``null`` when some margin is not finite).

The observer of the Youla classes and K (LQR of Section 4) use the analytic model of the MJCF, or with
``--observer-model PATH`` that of another point-mass MJCF of the same timestep (e.g. the ``identified.xml``
of ``youla identify``; ``observer_model`` in the output, else null); the true plant is the analytic model
(``--plant analytic``) or MJX (``--plant mjx``) of ``--model``. ``--form sampled`` on
the analytic plant is the sampled-data loop (analytic RK4 step with u held, controller advanced over dt,
as with MJX), not the one-step map of the RK4 neural ODE.

Bad input raises ``ValueError`` with a one-line message naming the field (the CLI exits with code 2).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from youla_train import runio
from youla_mjx import certificate, dynamics, model, plant as plant_lib, sizes
from youla_mjx.policies import POLICIES, count_params, make_context, make_policy

PLANTS = ("analytic", "mjx")
_EAGER_DRAWS = 256


@dataclasses.dataclass(frozen=True)
class CertifyArgs:
    """Certify N random parameter sets of one policy class at the origin of the closed loop."""

    policy: str
    """Policy class: youla_mad, youla, residual_mlp, residual_lstm, mlp, lstm or lqr."""
    random: int = 200
    """N, the number of random parameter draws (>= 1)."""
    scale: float = 1.0
    """S > 0: every weight of a fresh initialization is multiplied by S (S > 1 includes wild weights)."""
    plant: str = "analytic"
    """True plant: analytic (the input-affine model) or mjx (MuJoCo MJX of the MJCF)."""
    form: str | None = None
    """continuous or sampled (default: continuous on the analytic plant but for an LSTM, sampled on mjx)."""
    seed: int = 0
    """Draw i is initialized from fold_in(PRNGKey(seed), i)."""
    model: Path | None = None
    """MJCF of the true plant (default models/cartpole.xml), also the observer's unless --observer-model."""
    observer_model: Path | None = None
    """MJCF whose analytic model the observer and K use (e.g. an identified.xml); default: --model's."""

    def validate(self) -> "CertifyArgs":
        """Raise ``ValueError`` naming the field and the allowed values for bad input."""
        if self.policy not in POLICIES:
            raise ValueError(f"policy: unknown '{self.policy}' (allowed: {', '.join(POLICIES)})")
        if self.plant not in PLANTS:
            raise ValueError(f"plant: unknown '{self.plant}' (allowed: {', '.join(PLANTS)})")
        if self.form is not None and self.form not in certificate.FORMS:
            raise ValueError(f"form: unknown '{self.form}' (allowed: {', '.join(certificate.FORMS)})")
        if self.form == "continuous" and self.plant != "analytic":
            raise ValueError(f"form: 'continuous' needs the analytic plant; the {self.plant} plant is "
                             "sampled-data (allowed: sampled)")
        if not isinstance(self.random, (int, np.integer)) or isinstance(self.random, bool) or self.random < 1:
            raise ValueError(f"random: must be an integer >= 1, got {self.random!r}")
        if (not isinstance(self.scale, (int, float, np.number)) or isinstance(self.scale, bool)
                or not math.isfinite(self.scale) or self.scale <= 0):
            raise ValueError(f"scale: must be a finite number > 0, got {self.scale!r}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}")
        return self


def _draw(name: str, keys):
    """``(arrays, static)``: fresh initializations of ``name``, one per key, stacked along axis 0.

    Eager initialization costs ~10 ms a draw on CPU, a vmapped one compiles for ~10 s (random numbers of
    many shapes): loop for a few hundred draws, vmap beyond.
    """
    if len(keys) <= _EAGER_DRAWS:
        pols = [make_policy(name, key=k) for k in keys]
        stacked = jax.tree.map(lambda *a: jnp.asarray(np.stack([np.asarray(x) for x in a])),
                               *[eqx.filter(p, eqx.is_inexact_array) for p in pols])
        return stacked, eqx.partition(pols[0], eqx.is_inexact_array)[1]
    draws = eqx.filter_jit(eqx.filter_vmap(lambda k: make_policy(name, key=k)))(keys)
    return eqx.partition(draws, eqx.is_inexact_array)


def _json_number(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def run(args: CertifyArgs) -> dict:
    """Certify ``args.random`` draws; prints the summary as one JSON line and returns it (a dict).

    Runs in float64 whatever the global JAX setting (eigenvalues near -eps_lambda need it).
    """
    args.validate()
    with dynamics.x64():
        try:
            cp = runio.load_cartpole(args.model, "certify")
        except model.ModelError as err:
            raise ValueError(f"model: {err}") from None
        observer = cp
        if args.observer_model is not None:
            try:
                observer = runio.load_cartpole(args.observer_model, "certify")
                plant_lib.analytic_plant(observer)
            except model.ModelError as err:
                raise ValueError(f"observer_model: {err}") from None
            if observer.dt != cp.dt:
                raise ValueError(f"observer_model: timestep {observer.dt:g} s of {observer.path} differs from "
                                 f"the plant's {cp.dt:g} s ({cp.path})")
        try:
            ctx = make_context(observer)
        except model.ModelError as err:
            raise ValueError(f"observer_model: {err}") from None
        try:
            true_plant, params = plant_lib.make_plant(args.plant, cp)
        except model.ModelError as err:
            raise ValueError(f"plant: {err}") from None

        n = int(args.random)
        base = jax.random.PRNGKey(int(args.seed))
        one = make_policy(args.policy, key=jax.random.fold_in(base, 0))  # draw 0
        sizes.check_draws(n, count_params(one))  # before the n keys and draws are allocated
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))
        try:
            form = certificate.resolve_form(one, true_plant, args.form)
        except ValueError as err:
            raise ValueError(f"form: {err}") from None
        if form == "sampled" and true_plant.continuous:
            # The sampled-data loop (u held over dt), not the one-step map of the RK4 neural ODE.
            true_plant = plant_lib.analytic_plant(cp, continuous=False)

        arrays, static = _draw(args.policy, keys)
        arrays = jax.tree.map(lambda leaf: leaf * jnp.asarray(args.scale, leaf.dtype), arrays)
        f = certificate.jacobian_fn(static, ctx, true_plant, form=form)
        if jax.tree.leaves(arrays):
            J, res = jax.jit(jax.vmap(f, in_axes=(0, None)))(arrays, params)
        else:  # no parameters (lqr): every draw is the same loop
            J, res = (jnp.broadcast_to(a, (n,) + a.shape) for a in jax.jit(f)(arrays, params))
        certified, margin, map_margin, residual = certificate.verdict(static, J, res, form, true_plant.dt)

    def worst_and_median(m):
        return (_json_number(np.max(m)), _json_number(np.median(m))) if np.all(np.isfinite(m)) else (None, None)

    (worst, median), (worst_map, median_map) = worst_and_median(margin), worst_and_median(map_margin)
    result = {
        "policy": args.policy,
        "plant": args.plant,
        "form": form,
        "n": n,
        "scale": float(args.scale),
        "fraction_certified": float(np.mean(certified)),
        "worst_margin": worst,
        "median_margin": median,
        "worst_map_margin": worst_map,
        "median_map_margin": median_map,
        "max_equilibrium_residual": _json_number(np.max(residual)),
        "n_params": count_params(one),
        "observer_model": None if args.observer_model is None else str(observer.path),
    }
    print(json.dumps(result, allow_nan=False), flush=True)
    return result


if __name__ == "__main__":
    import sys

    import tyro

    try:
        run(tyro.cli(CertifyArgs))
    except ValueError as err:
        print(f"youla certify: {err}", file=sys.stderr)
        sys.exit(2)
