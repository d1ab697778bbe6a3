"""``youla mismatch``: trained classes of a run on true MJX plants that differ from the observer's model.

    youla mismatch --runs DIR --out DIR2 --param NAME=LO:HI:N [--param ...] [--star] [--no-rigid-pole] [--identify]

``DIR`` is a ``youla train``/``youla compare`` folder (``config.json``, ``checkpoints/{policy}.ckpt``).
Every class and seed is evaluated on the run's held-out initial states on the full product grid of the
``--param`` scale factors (1 = the MJCF value; ``LO:HI:N`` = N values from LO to HI inclusive; with
``--star`` each parameter alone, the others at 1), on the
nominal point, and (unless ``--no-rigid-pole``) on the structural variant ``models/cartpole_rigid_pole.xml``
(a uniform rod of the same mass and length). The observer and K keep the nominal model; with
``--identify`` every point is evaluated once more with the model identified from that plant's own data
(``youla_mjx.identify``'s experiment, ``--identify-episodes`` x ``--identify-duration-s``, measured with
``--identify-noise``, all five scales free) in the observer and K = LQR of it, the trained parameters unchanged. See ``youla_mjx.mismatch`` for
what is computed and for the criterion of the range table.

Writes into ``DIR2``: ``config.json`` (the sweep's resolved configuration; a folder holding another sweep or
anything else is refused), ``mismatch.json`` (``{"config", "versions", "wall_s", "swept", "grid_points",
"rows", "nominal", "reproduces_run", "summary", "summary_identified"}``; ``rows``: one per grid point x class
x seed with ``in_grid`` true, then the nominal point if the grid lacks it and the structural variant's,
``in_grid`` false, each with ``observer`` ``nominal``, and with ``--identify`` all of them again with
``observer`` ``identified`` and ``identification`` (the fit of that point); ``summary_identified``: the
ranges of the identified-observer rows, or null; ``reproduces_run``: whether the nominal point gives the run's own held-out figures of summary.json),
``mismatch.md`` (the range table), ``figures/mismatch_*.png`` and ``recording.rrd`` (both need the ``viz``
extra and are skipped with a message without it).

Every input is checked before anything is computed or written; bad input raises ``ValueError`` naming the
field and the allowed values (the CLI prints one line and exits with code 2).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Annotated, Optional

import tyro

from youla_train import runio
from youla_train.cli import MATMUL_PRECISION, Cache, CacheArgs
from youla_mjx.identify import Experiment

SWEEP_KIND = "mismatch"
RUN_KINDS = ("train", "compare")


@dataclasses.dataclass
class Args:
    """Evaluate a run's trained classes on true MJX plants whose parameters differ from the observer's."""

    runs: Path
    """Folder of a `youla train`/`youla compare` run (config.json and checkpoints/)."""
    out: Path
    """Output folder of the sweep (new or empty, or one holding this same sweep)."""
    param: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """NAME=LO:HI:N scale factors of pole_mass, pole_length, cart_mass, damping or gear (a cart-pole), or mass:BODY, length:BODY, damping:JOINT, gear:ACTUATOR by MJCF name; repeatable (a grid)."""
    star: bool = False
    """One parameter at a time: each --param swept with the others at 1, instead of the full product grid."""
    rigid_pole: bool = True
    """Also evaluate the structural variant models/cartpole_rigid_pole.xml (distributed-mass pole)."""
    policies: Optional[str] = None
    """Comma-separated classes of the run to evaluate (default: all of the run's)."""
    eval_batch: Optional[int] = None
    """Held-out initial states per point (default: the run's eval_batch; another draws another set of them)."""
    chunk: Optional[int] = None
    """Grid points per compiled call (default: as many as keep a call under 32768 rollouts)."""
    recording: bool = True
    """Write the Rerun recording DIR2/recording.rrd."""
    rerun_connect: Optional[str] = None
    """Also stream the recording to a viewer at this loopback address (e.g. rerun+http://127.0.0.1:9876/proxy)."""
    matmul_precision: str = MATMUL_PRECISION
    """highest, high or default (as the run used: see its config.json)."""
    identify: bool = False
    """Also evaluate every point with the observer's model identified from its data, K = LQR of it."""
    identify_episodes: int = Experiment.episodes
    """Episodes of the identification experiment at every point (youla_mjx.identify.Experiment)."""
    identify_duration_s: float = Experiment.duration_s
    """Length of each identification episode [s]."""
    identify_noise: float = Experiment.noise
    """Standard deviation of the identification data's measurement noise on every state component (SI units)."""
    cache: CacheArgs = Cache()


def identify_experiment(args: Args) -> Experiment:
    """The identification experiment of ``--identify``: youla_mjx.identify.Experiment with the three flags'."""
    return Experiment(episodes=args.identify_episodes, duration_s=args.identify_duration_s,
                      noise=args.identify_noise)


# ------------------------------------------------------------------------------------------- validation


def parse_param(text: str) -> tuple[str, float, float, int]:
    """``NAME=LO:HI:N`` -> ``(name, lo, hi, n)`` (format only; values are checked by ``check_specs``)."""
    name, sep, rng = text.partition("=")
    parts = rng.split(":")
    if not sep or len(parts) != 3 or not name.strip():
        raise ValueError(f"param: expected NAME=LO:HI:N (e.g. pole_mass=0.5:3:6), got '{text}'")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"param: LO and HI must be numbers in '{text}'") from None
    try:
        n = int(parts[2])
    except ValueError:
        raise ValueError(f"param: N must be an integer >= 1 in '{text}'") from None
    return name.strip(), lo, hi, n


def _train_config(run_cfg: dict, runs: Path):
    from youla_mjx.trainer import TrainConfig

    fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"policy"}
    d = {k: v for k, v in run_cfg.items() if k in fields}
    for k in ("x0_mean", "weights"):
        if d.get(k) is not None:
            d[k] = tuple(d[k])
    for k in ("randomize", "policy_kwargs"):
        if k in d:
            d[k] = tuple(tuple(item) for item in d[k])
    try:
        return TrainConfig(**d)
    except TypeError as err:
        raise ValueError(f"runs: {runs}/config.json is not a youla_mjx run config ({err})") from None


@dataclasses.dataclass
class Plan:
    """Everything validated before the sweep runs."""

    specs: list
    policies: list
    run_cfg: dict
    base: object          # TrainConfig of the run (policy field: the first class)
    model_path: Path
    eval_batch: int
    config: dict          # the sweep's resolved configuration (DIR2/config.json)
    experiment: object = None  # youla_mjx.identify.Experiment of --identify, or None


def plan(args: Args) -> Plan:
    """Check every input (no JAX work, nothing written). Raises ``ValueError``."""
    from youla_train.app import parse_policies
    from youla_mjx import mismatch
    from youla_mjx.policies import LEARNABLE

    specs = mismatch.check_specs([parse_param(p) for p in args.param])
    if not specs and not args.rigid_pole:
        raise ValueError("param: give at least one NAME=LO:HI:N (or keep the rigid-pole variant)")
    if args.matmul_precision not in ("highest", "high", "default"):
        raise ValueError(f"matmul_precision: unknown '{args.matmul_precision}' (allowed: highest, high, default)")
    for name in ("eval_batch", "chunk"):
        v = getattr(args, name)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
            raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
    runs = Path(args.runs)
    cfg_path = runs / "config.json"
    if not runs.is_dir():
        raise ValueError(f"runs: {runs} is not a folder (give the --out folder of `youla train` or `youla compare`)")
    if not cfg_path.is_file():
        raise ValueError(f"runs: {runs} has no config.json (not a `youla train`/`youla compare` run folder)")
    run_cfg = runio.read_json(cfg_path)
    if not isinstance(run_cfg, dict) or "policies" not in run_cfg:
        raise ValueError(f"runs: {cfg_path} is not a training run's config (no 'policies')")
    if run_cfg.get("kind") not in RUN_KINDS:
        raise ValueError(f"runs: {runs} holds a '{run_cfg.get('kind')}' folder, not a training run "
                         f"(allowed kinds: {', '.join(RUN_KINDS)})")
    available = list(run_cfg["policies"])
    policies = parse_policies(args.policies) if args.policies is not None else available
    for p in policies:
        if p not in available:
            raise ValueError(f"policies: '{p}' is not in the run {runs} (allowed: {', '.join(available)})")
    missing = [p for p in policies if p in LEARNABLE and not (runs / "checkpoints" / f"{p}.ckpt").is_file()]
    if missing:
        raise ValueError(f"runs: {runs}/checkpoints has no checkpoint of {', '.join(missing)} "
                         "(the run did not get that far; re-run it to finish, or pick --policies)")
    base = dataclasses.replace(_train_config(run_cfg, runs), policy=policies[0]).validate()
    model_path = Path(run_cfg.get("model") or "")
    if not model_path.is_file():
        raise ValueError(f"runs: the run's model '{run_cfg.get('model')}' is not a file")
    eval_batch = args.eval_batch or base.eval_batch
    experiment = None
    if args.identify:
        from youla_mjx import model as model_lib

        try:
            dt = model_lib.load(model_path).dt
        except model_lib.ModelError as err:
            raise ValueError(f"model: {err}") from None
        try:
            experiment = identify_experiment(args).validate(dt)
        except ValueError as err:
            raise ValueError(f"identify_{err}") from None
    out = Path(args.out)
    if out.resolve() == runs.resolve():
        raise ValueError("out: must differ from --runs (the sweep gets its own folder)")
    config = {
        "kind": SWEEP_KIND, "runs": str(runs.resolve()), "params": [list(s) for s in specs],
        "design": "star" if args.star else "grid", "rigid_pole": bool(args.rigid_pole), "policies": policies, "eval_batch": eval_batch,
        "time_inside_slack": {"rtol": mismatch.TIME_INSIDE_RTOL, "atol_s": mismatch.TIME_INSIDE_ATOL},
        "matmul_precision": args.matmul_precision,
        "identify": None if experiment is None else dataclasses.asdict(experiment),
        "model": str(model_path), "run_config": run_cfg}
    return Plan(specs, policies, run_cfg, base, model_path, eval_batch, config, experiment)


# ----------------------------------------------------------------------------------------------- the run


def load_class(problem, cfg, runs: Path):
    """``(params stacked over seeds, static)`` of one class from its checkpoint (a class without parameters,
    ``lqr``, has no checkpoint: its fresh params have no leaves)."""
    import jax

    from youla_mjx import trainer

    params, static = trainer.init_policies(problem, policy=cfg.policy, policy_kwargs=cfg.policy_kwargs)
    if not jax.tree.leaves(params):
        return params, static
    template = trainer.init_state(problem, params)
    expect = {"policy": cfg.policy, "config": cfg.to_dict()}
    state, header = runio.load_checkpoint(runs / "checkpoints" / f"{cfg.policy}.ckpt", template, expect)
    if int(header.get("epoch", -1)) < cfg.epochs:
        print(f"youla mismatch: warning: {cfg.policy} checkpoint is at epoch {header.get('epoch')} of "
              f"{cfg.epochs} (an interrupted run): evaluating it as it is", file=sys.stderr)
    return state.params, static


def run(args: Args) -> dict:
    """Validate, load, sweep, write (module docstring). Returns the ``mismatch.json`` object."""
    p = plan(args)
    from youla_train.app import versions
    from youla_train.cli import setup_jax

    jax_info = setup_jax(cache=args.cache, matmul_precision=args.matmul_precision)
    store = runio.program_store(jax_info["compilation_cache"], jax_info["cache_max_mb"])  # traced sweeps kept between runs
    from youla_mjx import mismatch, model as model_lib

    from youla_mjx import plant as plant_lib
    from youla_mjx import system as system_lib

    try:
        cp = system_lib.load(p.model_path, p.base.analytic_model)
        if cp.cartpole is None and p.experiment is not None:
            raise model_lib.ModelError(f"{p.model_path}: --identify fits the hand-written cart-pole model, and "
                                       "this MJCF is another system")
        if cp.cartpole is None and args.rigid_pole:
            print(f"youla mismatch: {p.model_path} is not a cart-pole: the rigid-pole variant (a cart-pole's) is "
                  "left out", file=sys.stderr)
        rigid = (model_lib.load(model_lib.RIGID_POLE_MODEL) if args.rigid_pole and cp.cartpole is not None
                 else None)
        for name, *_ in p.specs:  # every swept parameter names an element of the run's MJCF
            plant_lib.scale_mjmodel(cp, {name: 1.0})
    except model_lib.ModelError as err:
        raise ValueError(f"model: {err}") from None
    except ValueError as err:
        raise ValueError(f"param: {err}") from None
    if "model_content" in p.run_cfg:  # the run's model file, read again: it must still be the model trained on
        have = {"model_content": p.run_cfg["model_content"]}
        now = {"model_content": cp.fingerprint()}
        diffs = runio.differences(have, now)
        if diffs:
            raise ValueError(f"runs: the run's model {p.model_path} has changed since the run ('{diffs[0]}': "
                             f"{runio.field_value(have, diffs[0])} then, {runio.field_value(now, diffs[0])} now); "
                             "restore the file the run was trained on")
    check_size(p, args, cp)
    runs = Path(args.runs)
    problem = mismatch.mjx_problem(dataclasses.replace(p.base, eval_batch=p.eval_batch), cp)
    params, statics = {}, {}
    for name in p.policies:
        params[name], statics[name] = load_class(problem, dataclasses.replace(p.base, policy=name).validate(), runs)
    out = Path(args.out)
    with runio.FolderLock(out) as lock:  # no second sweep writes this folder meanwhile
        resumed = runio.claim_folder(out, p.config, lock)
        if resumed:
            print(f"youla mismatch: {out} holds this sweep already; recomputing it", file=sys.stderr)

        swept = [s[0] for s in p.specs]
        design = mismatch.star if args.star else mismatch.grid
        scales = design(p.specs) if p.specs else {}
        G = len(next(iter(scales.values()))) if scales else 1
        others = [rigid] if rigid is not None else []
        plus_others = " + " + ", ".join(o.path.name for o in others) if others else ""
        print(f"youla mismatch: sweeping {', '.join(p.policies)} over {G} grid point(s){plus_others}"
              f"{' with both observers' if p.experiment is not None else ''} (the first call traces and compiles "
              "one program: up to minutes the first time, seconds once it is cached)", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        rows_all = mismatch.sweep(problem, statics, params, scales, others=others, chunk=args.chunk, store=store,
                                  identify=p.experiment,
                                  progress_fn=lambda e: print(progress_line(e, time.perf_counter() - t0),
                                                              file=sys.stderr, flush=True))
        n_seeds = len({r["seed"] for r in rows_all})
        print(f"youla mismatch: {', '.join(p.policies)}: {n_seeds} seed(s) x {G} grid point(s){plus_others} x "
              f"{int(problem.eval_x0.shape[0])} initial states in {time.perf_counter() - t0:.1f} s (one program)",
              file=sys.stderr, flush=True)
        wall = time.perf_counter() - t0
        grid_rows = [r for r in rows_all if r["in_grid"] and r["observer"] == "nominal"]
        nominal_obs = [r for r in rows_all if r["observer"] == "nominal"]
        nominal = list(mismatch.nominal_rows(nominal_obs, cp.path.name).values())
        summary = mismatch.summarize(nominal_obs, swept, plant_model=cp.path.name)
        summary_id = (mismatch.summarize(rows_all, swept, plant_model=cp.path.name, observer="identified")
                      if p.experiment is not None else None)
        check = reproduces_run(nominal, runs, p)
        if check["ok"] is False:
            print(f"youla mismatch: warning: the nominal point does not reproduce the run's held-out figures "
                  f"({check['note']})", file=sys.stderr)
        result = {"config": p.config, "versions": versions(), "wall_s": wall, "swept": swept,
                  "grid_points": G, "rows": rows_all, "nominal": nominal, "reproduces_run": check,
                  "summary": summary, "summary_identified": summary_id}
        runio.write_json(out / "mismatch.json", result)
        runio.atomic_write(out / "mismatch.md", report(result).encode())
        write_viz(out, result, grid_rows, swept, cp, args)
        print(report(result))
        print(f"youla mismatch: results in {out}/ (mismatch.json, mismatch.md, figures/, recording.rrd)")
        return result


def progress_line(event: dict, elapsed_s: float) -> str:
    """One stderr line per event of ``mismatch.sweep``'s ``progress_fn``: where the sweep is, and since when."""
    if event["stage"] == "identification":
        what = ("identifying the observer's model at" if event["points_done"] == 0 else "identified the model at")
        return f"youla mismatch: {what} {event['points']} point(s), {elapsed_s:.0f} s"
    return (f"youla mismatch: {event['stage']}: {event['points_done']}/{event['points']} point(s) evaluated "
            f"(call {event['calls_done']} of {event['calls']}), {elapsed_s:.0f} s")


def check_size(p: Plan, args: Args, cp) -> float:
    """The sweep's memory estimate against the device (``youla_mjx.sizes.check_sweep``), before the grid, the
    held-out states or any file is made; ``ValueError`` naming the flag to lower when it cannot fit."""
    from youla_mjx import mismatch, sizes

    cfg = p.base
    eval_steps = sizes.n_steps(cfg.horizon_s, cp.dt, factor=cfg.goal_factor) * cfg.goal_factor
    # the design, the nominal point when the grid lacks it, and the structural variant
    n_points = (mismatch.design_size(p.specs, star=args.star) if p.specs else 0) + 1 + int(args.rigid_pole)
    k = len(p.policies)
    return sizes.check_sweep(n_points, k, cfg.seeds, p.eval_batch, eval_steps,
                             mismatch.points_per_call(n_points, cfg.seeds, p.eval_batch, k, args.chunk))


REPRODUCE_RTOL = 1e-4  # float32 runs: the same program compiled in another process, fused differently


def reproduces_run(nominal: list, runs: Path, p: Plan) -> dict:
    """Compare the nominal point with the run's own held-out figures (``summary.json``).

    Returns ``{"ok": True | False | None, "note", "max_rel_cost_diff"}``: None when there is nothing to
    compare (no summary.json, another --eval-batch, a run trained on the analytic plant). A False means the
    checkpoints were evaluated differently than when the run ended, e.g. the policy code changed since.
    """
    path = runs / "summary.json"
    if not path.is_file():
        return {"ok": None, "note": "the run has no summary.json (unfinished)"}
    if p.eval_batch != p.base.eval_batch:
        return {"ok": None, "note": f"--eval-batch {p.eval_batch} differs from the run's {p.base.eval_batch}"}
    if p.base.plant != "mjx":
        return {"ok": None, "note": f"the run's held-out figures are on the {p.base.plant} plant"}
    summ = runio.read_json(path).get("policies", {})
    worst, bad = 0.0, []
    for r in nominal:
        seeds = summ.get(r["policy"], {}).get("seeds", [])
        if r["seed"] >= len(seeds):
            continue
        s = seeds[r["seed"]]
        rel = abs(r["eval_cost"] - s["eval_cost"]) / max(abs(s["eval_cost"]), 1e-12)
        worst = max(worst, rel)
        if (rel > REPRODUCE_RTOL or abs(r["collision_rate"] - s["collision_rate"]) > 1e-6
                or abs(r["goal_rate"] - s["goal_rate"]) > 1e-6 or r["certified"] != s["certified"]):
            bad.append(f"{r['policy']} seed {r['seed']}: cost {r['eval_cost']:.6g} vs {s['eval_cost']:.6g}, "
                       f"collision {r['collision_rate']:.3g} vs {s['collision_rate']:.3g}, goal "
                       f"{r['goal_rate']:.3g} vs {s['goal_rate']:.3g}")
    if bad:
        return {"ok": False, "max_rel_cost_diff": worst,
                "note": "; ".join(bad) + " -- was the run made with other code (policies, cost, plant)?"}
    return {"ok": True, "max_rel_cost_diff": worst, "note": "cost, collision and goal rates of every seed"}


def write_viz(out: Path, result: dict, grid_rows: list, swept: list, cartpole, args: Args) -> None:
    figures = runio.optional_viz("figures", "mismatch", "figures")
    if figures is not None:
        if swept:
            (out / "figures").mkdir(exist_ok=True)
            for rows, names in _views(grid_rows, swept, result["config"].get("design")):
                figures.mismatch_figures(rows, out / "figures", swept=names)
    if not args.recording:
        return
    recording = runio.optional_viz("recording", "mismatch", "Rerun recording")
    if recording is None:
        return
    rec = recording.RunRecording(out / "recording.rrd", config=result["config"], cartpole=cartpole, kind=SWEEP_KIND,
                       connect=args.rerun_connect)
    try:
        for rows, names in _views(grid_rows, swept, result["config"].get("design")):
            rec.log_mismatch(rows, names)
    finally:
        rec.close()


def _views(grid_rows: list, swept: list, design: str | None):
    """``[(rows, swept)]`` to draw: the whole grid, or for a star design each axis on its own (the other
    parameters at 1), so that no curve is a single point."""
    if design != "star" or len(swept) < 2:
        return [(grid_rows, swept)]
    return [([r for r in grid_rows if all(math.isclose(r["params"][o], 1.0) for o in swept if o != name)],
             [name]) for name in swept]


# -------------------------------------------------------------------------------------------- the report


def _f(v, spec=".3g"):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _point(st: dict) -> str:
    return (f"{st['certified']}/{st['n_seeds']} cert., margin {_f(st['worst_margin'], '.3f')}, "
            f"coll. {_f(st['collision_rate'], '.2f')}, goal {_f(st['goal_rate'], '.2f')}, "
            f"cost {_f(st['eval_cost'], '.3f')}" + (f", {st['diverged']} diverged" if st["diverged"] else ""))


def _range(entry: dict, key: str, values: list) -> str:
    r = entry[key]
    if r is None:
        return "none (fails at nominal" + (f": {entry['at_nominal']})" if key == "range" and entry.get(
            "at_nominal") else ")")
    lo = f"≤ {_f(r[0])}" if r[0] == values[0] and r[0] < 1 else _f(r[0])
    hi = f"≥ {_f(r[1])}" if r[1] == values[-1] and r[1] > 1 else _f(r[1])
    return f"{lo} – {hi}"


def _break(b) -> str:
    return "not reached" if b is None else f"{_f(b['scale'])}: {b['reason']}"


def report(result: dict) -> str:
    """``mismatch.md``: the range over which each class stays certified and collision-free, and the ends."""
    cfg, summary, swept = result["config"], result["summary"], result["swept"]
    rc = cfg["run_config"]
    spec_txt = ", ".join(f"`{n}={lo:g}:{hi:g}:{k}`" for n, lo, hi, k in cfg["params"]) or "none"
    lines = [
        f"# youla mismatch: `{cfg['runs']}`", "",
        f"Run: plant {runio.plant_label(rc)}, preset `{rc.get('preset')}`, {rc.get('seeds')} seed(s) x "
        f"{rc.get('epochs')} epochs" + (f", trained with randomization {rc.get('randomize')}" if rc.get(
            "randomize") else "") + f". Swept (scale factors of the MJCF value): {spec_txt}; "
        f"{result['grid_points']} grid point(s) ({'one parameter at a time' if cfg.get('design') == 'star' else 'full product'}), "
        f"{cfg['eval_batch']} held-out initial states each, rollouts of "
        f"{rc.get('goal_factor', 4) * rc.get('horizon_s', 5.0):g} s.",
        "",
        "True plant: MJX of the MJCF with the scaled parameters; the observer and K keep the nominal model"
        + (" (and, in the columns marked so, the identified one)" if result.get("summary_identified") else "")
        + ". "
        "*Margin*: log(spectral radius)/dt of the true closed loop's one-step map at the origin [1/s], "
        "negative = certified decay; it rises toward 0 as the guarantee weakens (worst seed shown). "
        "*Holds*: every seed certified (margin < 0 and the origin an equilibrium), no diverged rollout, and a "
        f"mean time with the tip inside an obstacle at most {100 * cfg['time_inside_slack']['rtol']:g} % "
        f"(+ {cfg['time_inside_slack']['atol_s']:g} s) above that seed's nominal one (the held-out initial "
        "states start at the rim of obstacle 2 and nominal collision rates are near 1, so time inside is "
        "judged against nominal). *Collision rate*: rollouts whose tip is inside an obstacle after t = 0; "
        "*time inside*: its mean [s]. *Collision-free range*: the same without the certificate (for "
        "classes that are not certified by construction).", ""]
    if len(swept) > 1 and cfg.get("design") != "star":
        lines += ["With several parameters, each range is the slice through the grid point nearest nominal "
                  "(the others at their value nearest 1).", ""]
    lines += ["## Nominal point (all scales 1)", "",
              "| policy | seeds certified | worst margin [1/s] | eval cost | collision rate | time inside [s] | "
              "goal rate | diverged seeds |", "|---|---|---|---|---|---|---|---|"]
    nominal = result["nominal"]
    for pol in summary:
        rs = [r for r in nominal if r["policy"] == pol]
        ms = [r["stability_margin"] for r in rs]
        worst = None if any(m is None for m in ms) else max(ms)
        mean = lambda k: sum(r[k] for r in rs) / len(rs)
        lines.append(f"| {pol} | {sum(r['certified'] for r in rs)}/{len(rs)} | {_f(worst, '.3f')} | "
                     f"{mean('eval_cost'):.3f} | {mean('collision_rate'):.2f} | {mean('time_inside'):.3f} | "
                     f"{mean('goal_rate'):.2f} | "
                     f"{sum(r['diverged'] for r in rs)} |")
    ident = result.get("summary_identified")
    if swept:
        lines += ["", "## Range of each parameter over which the class holds", ""]
        head = ("| policy | parameter | swept | certified and collision-free | breaks below | breaks above | "
                "collision-free (no certificate) |")
        if ident is not None:
            lines += ["*Nominal observer*: the observer and K on the MJCF's model; *identified observer*: the "
                      "model identified from each point's own data (all five scales free, "
                      f"{cfg['identify']['episodes']} episodes of {cfg['identify']['duration_s']:g} s, measurement noise "
                      f"{cfg['identify']['noise']:g}) in the "
                      "observer and K = LQR of it, the trained parameters unchanged.", ""]
            head += " holds, identified observer | collision-free, identified observer |"
        lines += [head, "|---|---|---|---|---|---|---|" + ("---|---|" if ident is not None else "")]
        for pol, s in summary.items():
            for name, e in s["params"].items():
                v, (lo, hi, n) = e["values"], e["swept"]
                row = (f"| {pol} | {name} | {_f(lo)} – {_f(hi)} ({n}) | {_range(e, 'range', v)} | "
                       f"{_break(e['below']) if e['range'] else '—'} | "
                       f"{_break(e['above']) if e['range'] else '—'} | {_range(e, 'safe_range', v)} |")
                if ident is not None:
                    ei = ident[pol]["params"][name]
                    row += f" {_range(ei, 'range', ei['values'])} | {_range(ei, 'safe_range', ei['values'])} |"
                lines.append(row)
        lines += ["", "## What happens at the ends of each sweep", "",
                  "| policy | parameter | scale | seeds certified | worst margin [1/s] (change vs nominal) | "
                  "eval cost | collision rate | time inside [s] | goal rate | diverged seeds |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for pol, s in summary.items():
            for name, e in s["params"].items():
                nm = e["nominal"]["worst_margin"]
                for end, scale in (("lo", e["swept"][0]), ("hi", e["swept"][1])):
                    st = e[end]
                    dm = st["worst_margin"] - nm if math.isfinite(st["worst_margin"]) and math.isfinite(nm) else None
                    trend = ("" if dm is None else " unchanged" if abs(dm) < 5e-4 else " weaker" if dm > 0
                             else " stronger")
                    dm = None if dm is None else (0.0 if abs(dm) < 5e-4 else dm)
                    lines.append(f"| {pol} | {name} | {_f(scale)} | {st['certified']}/{st['n_seeds']} | "
                                 f"{_f(st['worst_margin'], '.3f')} ({'—' if dm is None else format(dm, '+.3f')}{trend}) | "
                                 f"{_f(st['eval_cost'], '.3f')} | {_f(st['collision_rate'], '.2f')} | "
                                 f"{_f(st['time_inside'], '.3f')} | {_f(st['goal_rate'], '.2f')} | "
                                 f"{st['diverged']} |")
    others = {m for s in summary.values() for m in s["other_models"]}
    for m in sorted(others):
        lines += ["", f"## Structural variant: `{m}`", "",
                  "| policy | holds | collision-free | seeds certified | worst margin [1/s] | eval cost | "
                  "collision rate | time inside [s] | goal rate | diverged seeds |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for pol, s, tag in [(pol, s, "") for pol, s in summary.items()] + [
                (pol, s, " (identified observer)") for pol, s in (ident or {}).items()]:
            st = s["other_models"].get(m)
            if st is None:
                continue
            lines.append(f"| {pol}{tag} | {'yes' if st['holds'] else 'no (' + str(st['reason']) + ')'} | "
                         f"{'yes' if st['safe'] else 'no (' + str(st['safe_reason']) + ')'} | "
                         f"{st['certified']}/{st['n_seeds']} | {_f(st['worst_margin'], '.3f')} | "
                         f"{_f(st['eval_cost'], '.3f')} | {_f(st['collision_rate'], '.2f')} | "
                         f"{_f(st['time_inside'], '.3f')} | {_f(st['goal_rate'], '.2f')} | {st['diverged']} |")
    rep = result.get("reproduces_run") or {}
    if rep.get("ok") is not None:
        lines += ["", ("The nominal point reproduces the run's held-out figures (summary.json): " + rep["note"] + "."
                       if rep["ok"] else "**Warning**: the nominal point does not reproduce the run's held-out "
                       f"figures (summary.json): {rep['note']}")]
    lines += ["", f"Sweep wall time {result['wall_s']:.1f} s; precision {cfg['matmul_precision']}, devices "
              f"{result['versions'].get('devices')}.", ""]
    return "\n".join(lines)


__all__ = ["Args", "run", "plan", "parse_param", "report"]
