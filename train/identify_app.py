"""``youla identify``: identify the observer's analytic model from closed-loop data of the MJX true plant.

    youla identify --out DIR [--true NAME=SCALE ...] [--model PATH] [--fix NAME=SCALE ...] [--noise STD]

The true plant is MJX of ``--model`` (default: the nominal MJCF) with the ``--true`` scale factors applied
(``pole_mass``, ``pole_length``, ``cart_mass``, ``damping``, ``gear``; 1 = the MJCF value). It is run in
closed loop with the nominal LQR plus a multi-sine excitation near the upright, and the five scale factors of
the analytic model of ``--nominal`` (default ``models/cartpole.xml``) are fitted to the data by multi-step
prediction error (``youla_mjx.identify``: the experiment, the fit and what "identifiable" means). ``--fix``
holds a parameter at a known scale instead of fitting it: cart mass, pole mass, damping and gear are
identifiable only up to one common factor, so with all four free they are reported as not identifiable
(their ratios and the pole length are).

Writes into ``DIR`` (new or empty, or one holding this same identification): ``config.json``,
``identified.json`` (``scales``, ``std``, ``identifiable``, ``null_space``, ``covariance_log``, ``true`` (the
scales of the true plant when ``--model`` is the nominal MJCF, else null), ``error`` (identified / true - 1
of the identifiable parameters), ``linearization_error``, ``fit`` (residual, estimated noise, steps,
convergence), ``prediction_error``, ``data``, ``wall_s``), ``identified.xml`` (the nominal MJCF with the
identified parameters: every command accepts it as ``--model``), ``figures/prediction_error.png`` and
``recording.rrd`` (both need the ``viz`` extra and are skipped with a message without it).

Every input is checked, and the data are recorded and fitted, before anything is written; bad input raises
``ValueError`` naming the field (the CLI prints one line and exits with code 2).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import tyro

from youla_train import runio
from youla_train.cli import MATMUL_PRECISION, Cache, CacheArgs
from youla_mjx.identify import MAX_STEPS, Experiment

KIND = "identify"
MAX_ANGLE = 1.0  # [rad]: data whose pole leaves |theta| <= this are not "near the upright"


@dataclasses.dataclass
class Args:
    """Identify the analytic model's five parameters from closed-loop data of the MJX true plant."""

    out: Path
    """Output folder (new or empty, or one holding this same identification)."""
    true: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """NAME=SCALE of the true plant, repeatable (pole_mass, pole_length, cart_mass, damping, gear)."""
    model: Optional[Path] = None
    """MJCF of the true plant (default: the nominal one), e.g. models/cartpole_rigid_pole.xml."""
    nominal: Optional[Path] = None
    """Point-mass MJCF of the observer's nominal model (default models/cartpole.xml); scales are relative to it."""
    fix: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """NAME=SCALE held at this scale instead of fitted, repeatable."""
    max_steps: int = MAX_STEPS
    """Levenberg-Marquardt steps at most."""
    recording: bool = True
    """Write the Rerun recording DIR/recording.rrd."""
    experiment: Annotated[Experiment, tyro.conf.OmitArgPrefixes] = Experiment()
    cache: CacheArgs = Cache()


def parse_scales(items, field: str) -> dict[str, float]:
    """``["NAME=SCALE", ...]`` -> ``{name: scale}``; ``ValueError`` naming ``field`` for a bad item."""
    from youla_mjx.plant import check_scales

    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        try:
            scale = float(value)
        except ValueError:
            scale = None
        if not sep or scale is None or not name:
            raise ValueError(f"{field}: expected NAME=SCALE (e.g. cart_mass=2), got '{item}'")
        if name in out:
            raise ValueError(f"{field}: '{name}' is given twice")
        try:
            check_scales({name: scale})
        except ValueError as err:
            raise ValueError(f"{field}: {err}") from None
        out[name] = scale
    return out


@dataclasses.dataclass
class Plan:
    nominal: object  # CartPole
    true_model: object  # CartPole
    true_scales: dict
    fixed: dict
    experiment: object
    true_known: bool
    config: dict


def plan(args: Args) -> Plan:
    """Check every input (no JAX work, nothing written). Raises ``ValueError``."""
    from youla_mjx import model as model_lib, plant as plant_lib

    true_scales = parse_scales(args.true, "true")
    fixed = parse_scales(args.fix, "fix")
    if len(fixed) == 5:
        raise ValueError("fix: every parameter is fixed; nothing to identify")
    for name in ("max_steps",):
        v = getattr(args, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
    try:
        nominal = runio.load_cartpole(args.nominal, "identify")
        plant_lib.analytic_plant(nominal)
        true_model = runio.load_cartpole(args.model, "identify") if args.model is not None else nominal
    except model_lib.ModelError as err:
        raise ValueError(f"model: {err}") from None
    if true_model.dt != nominal.dt:
        raise ValueError(f"model: timestep {true_model.dt:g} s of {true_model.path} differs from the nominal "
                         f"model's {nominal.dt:g} s ({nominal.path})")
    exp = args.experiment.validate(nominal.dt)
    true_known = model_lib.mjb_sha256(true_model.mj) == model_lib.mjb_sha256(nominal.mj)
    config = {"kind": KIND, "nominal": str(nominal.path), "model": str(true_model.path),
              "model_content": model_lib.fingerprint(true_model), "true": true_scales, "fix": fixed,
              "experiment": dataclasses.asdict(exp), "max_steps": args.max_steps}
    return Plan(nominal, true_model, true_scales, fixed, exp, true_known, config)


def run(args: Args) -> dict:
    """Validate, record, fit, write (module docstring). Returns the ``identified.json`` object."""
    p = plan(args)
    from youla_train.app import versions
    from youla_train.cli import setup_jax

    setup_jax(cache=args.cache, matmul_precision=MATMUL_PRECISION)
    import jax.numpy as jnp

    from youla_mjx import _mjx, dynamics, identify, model as model_lib, plant as plant_lib

    with dynamics.x64():  # the fit resolves the scales far below float32's precision
        t0 = time.perf_counter()
        K = jnp.asarray(dynamics.lqr_gain(p.nominal.phys))
        plant = plant_lib.MjxPlant(p.true_model)
        params = _mjx.put_model(plant_lib.scale_mjmodel(p.true_model, p.true_scales))
        data = identify.collect(plant, params, K, p.experiment)
        t_data = time.perf_counter() - t0
        x = np.asarray(data.x)
        worst = float(np.max(np.abs(x[..., 2]))) if np.all(np.isfinite(x)) else math.inf
        if not worst <= MAX_ANGLE:
            raise ValueError(f"true: the nominal LQR loop does not keep the true plant near the upright (max "
                             f"|theta| = {worst:.3g} rad > {MAX_ANGLE:g}); lower --amplitude or --duration-s")
        t1 = time.perf_counter()
        ident = identify.fit(p.nominal.phys, p.nominal.dt, data, horizon=p.experiment.horizon, fixed=p.fixed,
                             max_steps=args.max_steps)
        t_fit = time.perf_counter() - t1
        Y, U = identify.windows(data.y, data.u, p.experiment.horizon)
        err_nom = identify.prediction_error(p.nominal.phys, p.nominal.dt, Y, U)
        err_id = identify.prediction_error(ident.phys, p.nominal.dt, Y, U)
        try:
            xml = identify.identified_mjcf(p.nominal, ident.scales)
        except model_lib.ModelError as err:
            raise ValueError(f"nominal: {err}") from None
        true_full = {n: float(p.true_scales.get(n, 1.0)) for n in plant_lib.PARAM_NAMES} if p.true_known else None
        result = {
            **ident.to_dict(), "true": true_full,
            "error": None if true_full is None else {
                n: (ident.scales[n] / true_full[n] - 1.0 if ident.identifiable[n] else None) for n in true_full},
            "linearization_error": None if true_full is None else identify.linearization_error(
                ident.phys, plant_lib.scale_phys(p.nominal.phys, true_full)),
            "prediction_error": {"horizon_s": p.experiment.horizon * p.nominal.dt,
                                 "rms_at_horizon": {"nominal": err_nom[-1].tolist(), "identified": err_id[-1].tolist()},
                                 "rms_per_step": {"nominal": err_nom.tolist(), "identified": err_id.tolist()}},
            "data": {**dataclasses.asdict(p.experiment), "dt": p.nominal.dt, "windows": int(Y.shape[0]),
                     "max_abs_state": np.max(np.abs(x), axis=(0, 1)).tolist(),
                     "u_rms": float(np.sqrt(np.mean(np.asarray(data.u) ** 2))), "model": str(p.true_model.path),
                     "nominal": str(p.nominal.path)},
            "wall_s": {"data": t_data, "fit": t_fit}, "config": p.config, "versions": versions()}
        rec = recording_series(data, p.nominal.phys, ident.phys, p.nominal.dt, p.experiment.horizon)
    out = Path(args.out)
    with runio.FolderLock(out) as lock:
        if runio.claim_folder(out, p.config, lock):
            print(f"youla identify: {out} holds this identification already; rewriting it", file=sys.stderr)
        runio.write_json(out / "identified.json", result)
        runio.atomic_write(out / "identified.xml", xml.encode())
        write_viz(out, result, rec, p, args)
    if not result["fit"]["converged"]:
        print(f"youla identify: warning: the fit did not converge in {args.max_steps} steps "
              "(identified.json says so); raise --max-steps or look at the data", file=sys.stderr)
    print(report(result))
    print(f"youla identify: results in {out}/ (identified.json, identified.xml, figures/, recording.rrd)")
    return result


def write_viz(out: Path, result: dict, rec: tuple, p: Plan, args: Args) -> None:
    figures = runio.optional_viz("figures", "identify", "figure")
    if figures is not None:
        pe = result["prediction_error"]["rms_per_step"]
        figures.prediction_error_figure(np.array(pe["nominal"]), np.array(pe["identified"]), p.nominal.dt,
                                        out / "figures" / "prediction_error.png")
    if not args.recording:
        return
    recording = runio.optional_viz("identify_recording", "identify", "Rerun recording")
    if recording is None:
        return
    recording.identification_recording(out / "recording.rrd", {k: v for k, v in result.items() if k != "versions"},
                                       *rec, report=report(result), mjcf_path=out / "identified.xml")


def recording_series(data, nominal, identified, dt: float, horizon: int):
    """``(t, measured, {"nominal": prediction, "identified": prediction})`` of episode 0 of ``data`` for the
    recording; ``nominal``/``identified``: the two models' ``PhysParams``. Each window of ``horizon`` steps is
    predicted from its measured first sample, NaN at each window's last sample so that windows are not joined."""
    from youla_mjx import identify

    H = horizon
    Y, U = identify.windows(data.y[:1], data.u[:1], H)
    n = Y.shape[0] * (H + 1)
    preds = {}
    for name, phys in (("nominal", nominal), ("identified", identified)):
        pr = np.asarray(identify.predict(phys, dt, Y[:, 0], U)).reshape(n, 4)
        preds[name] = np.where((np.arange(n) % (H + 1) == H)[:, None], np.nan, pr)
    return np.arange(n) * dt, np.asarray(data.y[0, :n]), preds


def _f(v, spec=".4g"):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def report(result: dict) -> str:
    """A table of the identified scales for stdout."""
    lines = ["| parameter | identified scale | std | true | error | identifiable |", "|---|---|---|---|---|---|"]
    true, err = result.get("true") or {}, result.get("error") or {}
    for n, s in result["scales"].items():
        fixed = n in result["fixed"]
        lines.append(f"| {n} | {_f(s)} | {'fixed' if fixed else _f(result['std'][n], '.2g')} | "
                     f"{_f(true.get(n))} | {_f(err.get(n), '+.2e')} | "
                     f"{'yes' if result['identifiable'][n] else 'no'} |")
    fit = result["fit"]
    lines.append("")
    lines.append(f"fit: {fit['steps']} Levenberg-Marquardt steps, {'converged' if fit['converged'] else 'NOT converged'}, "
                 f"RMS residual {fit['rms_residual']:.3g} over {fit['n_residuals']} residuals")
    if result["null_space"]:
        for v in result["null_space"]:
            names = ", ".join(v)
            lines.append(f"not identifiable from these data: {names} only together (direction in log-scales "
                         + ", ".join(f"{k} {c:+.3f}" for k, c in v.items())
                         + "); along it the fit keeps its start, the nominal values; fix one with --fix NAME=SCALE")
    if result.get("linearization_error") is not None:
        lines.append(f"linearization (A, B) relative error against the true plant: {result['linearization_error']:.3g}")
    return "\n".join(lines)


__all__ = ["Args", "run", "plan", "parse_scales", "report"]
