#!/usr/bin/env python3
"""Identification error over a one-at-a-time sweep of true MJX plants, with and without measurement noise.

    python scripts/identify_sweep.py --param NAME=LO:HI:N [--param ...] [--noise STD ...] [--rigid-pole] --out FILE.json

For every point of the star design (``youla_mjx.mismatch.star``: each ``--param`` swept with the others at
1) the true plant is MJX of ``models/cartpole.xml`` with those scale factors; it is run in closed loop with
the nominal LQR and the multi-sine of ``youla_mjx.identify.Experiment`` (default fields, ``noise`` from
``--noise``), and the scales are fitted by ``youla_mjx.identify.fit_many`` in float64, as
``youla identify`` fits one plant. Cart mass, pole mass, damping and gear are identifiable only up to one
common factor (``youla_mjx.identify``), so one of the four is held at its true value: ``gear`` (1 on every
point), except on the points that scale gear, where ``cart_mass`` (1 there) is held. ``--rigid-pole`` adds
the distributed-mass pole ``models/cartpole_rigid_pole.xml`` (gear held at 1), whose exact point-mass
equivalent is known in closed form (``rigid_pole_equivalent``).

Per point the file holds the identified scales, their standard deviations (Gauss-Newton covariance),
``error`` = identified / true - 1 and ``z`` = (identified - true) / std of every fitted parameter, the
linearization error (``youla_mjx.identify.linearization_error``), the fit's convergence and the largest
|theta| of the data; ``summary`` gives per noise level and swept parameter the largest |error| and |z| over
the sweep's points (the nominal point included), over every fitted parameter and of the swept one alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from youla_mjx import dynamics, identify, mismatch, model as model_lib, plant as plant_lib
from youla_mjx.plant import PARAM_NAMES
from youla_train.cli import MATMUL_PRECISION, Cache, setup_jax
from youla_train.mismatch_app import parse_param


def rigid_pole_equivalent(point: model_lib.CartPole, rigid: model_lib.CartPole) -> dict[str, float]:
    """Scale factors (relative to the point-mass model ``point``) of the point-mass cart-pole whose equations
    of motion equal those of ``rigid`` (pole of mass m, centre of mass at l_c, inertia I_c about it).

    The cart-pole equations involve the pole only through m l_c (coupling, gravity torque), I_c + m l_c^2
    (inertia about the hinge) and M + m (translating mass); a point mass m' at length l' has m' l',
    m' l'^2 and M' + m'. Equal terms give l' = (I_c + m l_c^2) / (m l_c), m' = m l_c / l', M' = M + m - m';
    damping and gear are the same."""
    mj, pid, cid = rigid.mj, rigid.body_ids["pole"], rigid.body_ids["cart"]
    m, M = float(mj.body_mass[pid]), float(mj.body_mass[cid])
    l_c = float(np.linalg.norm(mj.body_ipos[pid]))
    i_c = float(mj.body_inertia[pid][1])  # about the hinge axis y
    l_eq = (i_c + m * l_c ** 2) / (m * l_c)
    m_eq = m * l_c / l_eq
    phys = point.phys
    return {"pole_mass": m_eq / phys.pole_mass, "pole_length": l_eq / phys.pole_length,
            "cart_mass": (M + m - m_eq) / phys.cart_mass,
            "damping": float(rigid.phys.damping) / phys.damping, "gear": float(rigid.phys.gear) / phys.gear}


def fit_group(cp, plant_cp, points: list[dict], fixed_name: str, exp: identify.Experiment, K) -> list[dict]:
    """Collect and fit every true plant of ``points`` (``{name: scale}`` each, the truth relative to ``cp``,
    MJX of ``plant_cp`` scaled by them) with ``fixed_name`` held at its true scale."""
    plant = plant_lib.MjxPlant(plant_cp)
    if plant_cp is cp:
        models, axes = plant_lib.mjx_variants(plant_cp, {n: np.array([pt["truth"][n] for pt in points])
                                                         for n in PARAM_NAMES})
        data = identify.collect(plant, models, K, exp, in_axes=axes)
    else:  # one structural variant, as it is
        assert len(points) == 1
        from youla_mjx._mjx import put_model

        data = jax.tree.map(lambda a: a[None], identify.collect(plant, put_model(plant_cp.mj), K, exp))
    fixed_value = points[0]["truth"][fixed_name]
    assert all(pt["truth"][fixed_name] == fixed_value for pt in points)
    fits = identify.fit_many(cp.phys, cp.dt, data, horizon=exp.horizon, fixed={fixed_name: fixed_value})
    theta = np.max(np.abs(np.asarray(data.x[..., 2], np.float64)), axis=(1, 2))
    out = []
    for pt, fit, th in zip(points, fits, theta):
        truth = pt["truth"]
        free = [n for n in PARAM_NAMES if n != fixed_name]
        err = {n: fit.scales[n] / truth[n] - 1.0 for n in free}
        z = {n: (fit.scales[n] - truth[n]) / fit.std[n] if fit.std[n] > 0 and math.isfinite(fit.std[n])
             else None for n in free}
        out.append({"point": pt["label"], "swept": pt["swept"], "truth": truth, "fixed": {fixed_name: fixed_value},
                    "scales": fit.scales, "std": fit.std, "identifiable": fit.identifiable, "error": err, "z": z,
                    "linearization_error": identify.linearization_error(fit.phys, plant_lib.scale_phys(cp.phys, truth)),
                    "converged": fit.converged, "steps": fit.steps, "noise_std_estimate": fit.sigma,
                    "max_abs_theta": float(th)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--param", action="append", default=[], help="NAME=LO:HI:N, repeatable (a star design)")
    ap.add_argument("--noise", type=float, action="append", default=None,
                    help="measurement noise std (SI units), repeatable (default: 0)")
    ap.add_argument("--rigid-pole", action="store_true", help="add models/cartpole_rigid_pole.xml")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    noises = a.noise or [0.0]
    try:
        specs = mismatch.check_specs([parse_param(p) for p in a.param])
        if any(n < 0 for n in noises):
            raise ValueError(f"noise: must be >= 0 (a standard deviation), got {min(noises)!r}")
    except ValueError as err:
        raise SystemExit(f"identify_sweep: {err}") from None
    design = mismatch.star(specs) if specs else {}
    cp = model_lib.load(None)
    rigid = model_lib.load(model_lib.RIGID_POLE_MODEL) if a.rigid_pole else None
    setup_jax(cache=Cache(), matmul_precision=MATMUL_PRECISION)
    t0 = time.perf_counter()
    results = {}
    with dynamics.x64():
        K = jnp.asarray(dynamics.lqr_gain(cp.phys))
        for noise in noises:
            exp = identify.Experiment(noise=noise).validate(cp.dt)
            points = {"gear": [], "cart_mass": []}
            G = len(next(iter(design.values()))) if design else 0
            for g in range(G):
                sc = {n: float(v[g]) for n, v in design.items()}
                moved = [n for n, v in sc.items() if not math.isclose(v, 1.0)]
                truth = {n: sc.get(n, 1.0) for n in PARAM_NAMES}
                label = ", ".join(f"{n}={sc[n]:g}" for n in moved) or "nominal"
                pt = {"label": label, "swept": moved[0] if moved else None, "truth": truth}
                points["cart_mass" if "gear" in moved else "gear"].append(pt)
            rows = []
            for fixed_name, pts in points.items():
                if pts:
                    rows += fit_group(cp, cp, pts, fixed_name, exp, K)
            if rigid is not None:
                eq = rigid_pole_equivalent(cp, rigid)
                pt = {"label": rigid.path.name, "swept": None, "truth": eq}
                rows += fit_group(cp, rigid, [pt], "gear", exp, K)
            summary = {}
            for name in [s[0] for s in specs]:
                rs = [r for r in rows if r["swept"] == name or r["point"] == "nominal"]
                errs = [abs(e) for r in rs for e in r["error"].values()]
                zs = [abs(v) for r in rs for v in r["z"].values() if v is not None]
                summary[name] = {"points": len(rs), "max_abs_error": max(errs),
                                 "max_abs_error_of_swept": max(abs(r["error"][name]) for r in rs if name in r["error"]),
                                 "max_abs_z": max(zs) if zs else None,
                                 "max_linearization_error": max(r["linearization_error"] for r in rs),
                                 "all_converged": all(r["converged"] for r in rs),
                                 "max_abs_theta": max(r["max_abs_theta"] for r in rs)}
            results[repr(noise)] = {"experiment": dataclasses.asdict(exp), "rows": rows,
                                    "summary": summary}
    wall = time.perf_counter() - t0
    out = {"params": [list(s) for s in specs], "rigid_pole": bool(a.rigid_pole), "noise": noises,
           "wall_s": wall, "versions": {"jax": jax.__version__, "python": platform.python_version(),
                                         "devices": [str(d) for d in jax.devices()]},
           "results": results}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    for noise, res in results.items():
        print(f"noise {noise}:")
        for name, s in res["summary"].items():
            print(f"  {name}: max |error| {s['max_abs_error']:.3g}, max |z| {s['max_abs_z']}, max lin. error "
                  f"{s['max_linearization_error']:.3g}, converged {s['all_converged']}, "
                  f"max |theta| {s['max_abs_theta']:.3g}")
        for r in res["rows"]:
            if r["swept"] is None and r["point"] != "nominal":
                print(f"  {r['point']}: scales {r['scales']}, truth {r['truth']}, z {r['z']}")
    print(f"identify_sweep: {wall:.1f} s, written {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
