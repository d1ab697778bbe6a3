"""The paper's figures as PNG files (matplotlib, Agg backend: no display needed).

- :func:`tip_paths`: Figure 1a, tip trajectories of every class around the obstacles.
- :func:`training_curves`: Figure 1b, training loss per class (mean over seeds, min-max envelope).
- :func:`seed_distributions`: the per-seed final losses and epochs to < 3 of every class (the numbers the
  statistics of ``summary.json`` are computed from).
- :func:`mismatch_figures`: certificate margin and cost over a model-mismatch sweep.
- :func:`prediction_error_figure`: multi-step prediction error of the nominal and the identified model.

Inputs are plain numpy arrays, the dicts of ``summary.json`` / ``mismatch.json`` and, for the tip paths, the
loaded MJCF (its kinematics by MuJoCo C); nothing here imports rerun.
"""

from __future__ import annotations

import inspect
import io
import math
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: figures are files, never windows

import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import colors as mcolors  # noqa: E402
from matplotlib import ticker  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from youla_train.runio import atomic_write  # noqa: E402
from youla_viz._style import ordered, policy_hex, policy_label  # noqa: E402

DPI = 150
LOSS_THRESHOLD = 3.0  # the paper's sample-efficiency threshold (epochs_to_3 in summary.json)


def _nanstat(fn, a, axis=0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(a, axis=axis)


def _plain_log_ticks(ax) -> None:
    """Log-scale y ticks written as plain numbers (2, 3, 10) rather than 2 x 10^0."""
    def minor(v, _):
        lo, hi = ax.get_ylim()
        decades = np.log10(hi / lo) if lo > 0 and hi > lo else 9.0
        digits = "23456789" if decades < 1.2 else ("25" if decades < 2.5 else "")
        return f"{v:g}" if f"{v:.1e}"[0] in digits else ""

    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(ticker.FuncFormatter(minor))


def _save(fig, out_png) -> Path:
    """The figure as a PNG at ``out_png``, replaced atomically like every file of a run folder: a full disk
    leaves the figure that was there and raises an error naming the file."""
    out = Path(out_png)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
    atomic_write(out, buf.getvalue())
    return out


def _driven_body(mj) -> int:
    """The body of the joint the first actuator drives (the cart)."""
    return int(mj.jnt_bodyid[mj.actuator_trnid[0, 0]])


def _cart_half_extent(system) -> tuple[float, float]:
    """Half width and half height [m] of the cart's box geom in the MJCF (fallback 0.1 x 0.05)."""
    mj = system.mj
    cart = _driven_body(mj)
    for g in range(mj.ngeom):
        if mj.geom_bodyid[g] == cart and mj.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            return float(mj.geom_size[g][0]), float(mj.geom_size[g][2])
    return 0.1, 0.05


def _default_best_seed(x: np.ndarray) -> int:
    """The seed whose rollouts end closest to the equilibrium (mean ||x(T)||^2; non-finite counts as worst)."""
    final = np.sum(np.asarray(x)[:, :, -1, :] ** 2, axis=-1)
    final = np.where(np.isfinite(final), final, np.inf).mean(axis=1)
    return int(np.argmin(final))


def _linkage(system, x) -> tuple[float, np.ndarray]:
    """The cart's x [m] and the linkage's (x, z) points [m], shape (k, 2), of state ``x`` by MuJoCo's
    kinematics: the anchor of every hinge in joint order, then the tip site."""
    mj = system.mj
    d = mujoco.MjData(mj)
    d.qpos[:] = system.qpos(x)
    mujoco.mj_kinematics(mj, d)
    hinges = [j for j in range(mj.njnt) if int(mj.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)]
    pts = [d.xanchor[j] for j in hinges] + [d.site_xpos[system.tip_site]]
    return float(d.xpos[_driven_body(mj)][0]), np.array(pts)[:, [0, 2]]


def tip_paths(rollouts: dict[str, dict], cartpole, out_png, best_seed: dict[str, int] | None = None,
              snapshot_policy="youla_mad", n_snapshots: int = 7, max_rollouts: int = 8) -> Path:
    """Figure 1a: tip trajectories of every class with the obstacles, their safety regions and the goal.

    ``cartpole``: the loaded MJCF (a ``youla_mjx.system.System``, or a ``CartPole`` taken as its system).
    ``rollouts[policy]``: ``{"t": (N+1,), "x": (S, B, N+1, n_x), "u": (S, B, N)}`` (``"xhat"`` is ignored);
    ``best_seed[policy]``: the seed index drawn solid (default: the seed ending closest to x = 0), other
    seeds faint; ``snapshot_policy``: the class whose best-seed first rollout is drawn as cart-and-linkage
    snapshots (the first class if absent); ``max_rollouts``: rollouts drawn per seed. The tip is the MJCF's
    ``tip`` site placed by MuJoCo's kinematics (``System.tip_world``); obstacles are circles of radius R with
    the safety region R + eps_safe shaded. Returns the PNG path.
    """
    from youla_mjx import system as system_lib

    system = system_lib.of(cartpole)
    task = system.task
    R, eps = task.radius, task.eps_safe
    best_seed = dict(best_seed or {})
    names = ordered(rollouts)
    fig, ax = plt.subplots(figsize=(9, 4.2))
    ax.axhline(0.0, color="0.55", lw=1.0, zorder=0)  # the rail
    for i, c in enumerate(task.obstacles):
        ax.add_patch(Circle(c, R + eps, facecolor="#d62728", alpha=0.15, edgecolor="#d62728", lw=0.8, ls="--",
                            zorder=1, label=r"safety region $R+\epsilon_{safe}$" if i == 0 else None))
        ax.add_patch(Circle(c, R, facecolor="#b22222", alpha=0.75, edgecolor="none", zorder=2,
                            label="obstacle" if i == 0 else None))
    ax.plot(*task.goal, marker="*", ms=18, color="gold", mec="black", mew=0.8, ls="none", zorder=6, label="goal")

    all_tips = []
    for name in names:
        x = np.asarray(rollouts[name]["x"], dtype=np.float64)
        best = best_seed.get(name, _default_best_seed(x))
        x = x[:, :max_rollouts]
        tips = system.tip_world(x)[..., [0, 2]]  # (S, B, N+1, 2)
        color = policy_hex(name)
        for s in range(x.shape[0]):
            for b in range(x.shape[1]):
                if s == best:
                    continue
                ax.plot(tips[s, b, :, 0], tips[s, b, :, 1], color=color, lw=0.7, alpha=0.18, zorder=3)
        for b in range(x.shape[1]):
            ax.plot(tips[best, b, :, 0], tips[best, b, :, 1], color=color, lw=1.7, alpha=0.95, zorder=4,
                    label=f"{policy_label(name)} (seed {best})" if b == 0 else None)
        all_tips.append(tips[best].reshape(-1, 2))
        ax.plot(tips[best, :, 0, 0], tips[best, :, 0, 1], "o", ms=3, color=color, zorder=5)

    snap = snapshot_policy if snapshot_policy in rollouts else (names[0] if names else None)
    if snap is not None:
        x = np.asarray(rollouts[snap]["x"], dtype=np.float64)
        best = best_seed.get(snap, _default_best_seed(x))
        traj = x[best, 0]
        hw, hh = _cart_half_extent(system)
        # Snapshots evenly spaced along the tip's path (not in time), so that they spread over the motion.
        idx = np.flatnonzero(np.all(np.isfinite(traj), axis=1))
        tip = system.tip_world(traj[idx])[..., [0, 2]]
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(tip, axis=0), axis=1))]
        at = np.searchsorted(arc, np.linspace(0.0, arc[-1] if len(arc) else 0.0, n_snapshots)).clip(0, len(idx) - 1)
        ks = idx[np.unique(at)] if len(idx) else []
        for j, k in enumerate(ks):
            a = 0.25 + 0.75 * j / max(len(ks) - 1, 1)
            p, links = _linkage(system, traj[k])
            ax.add_patch(Rectangle((p - hw, -hh), 2 * hw, 2 * hh, facecolor="#4c72b0", edgecolor="black",
                                   lw=0.6, alpha=a, zorder=7))
            ax.plot(links[:, 0], links[:, 1], color="0.15", lw=2.0, alpha=a, solid_capstyle="round", zorder=8)
            ax.plot(*links[-1], "o", ms=5, color=policy_hex(snap), mec="black", mew=0.5, alpha=a, zorder=9)
        ax.plot([], [], color="0.15", lw=2.0, label=f"snapshots: {policy_label(snap)}")

    # Frame the task (obstacles, goal, starts, best paths) without letting a diverged rollout zoom out.
    pts = [task.obstacles - (R + eps), task.obstacles + (R + eps), task.goal[None]]
    if all_tips:
        tips = np.concatenate(all_tips)
        tips = tips[np.all(np.isfinite(tips), axis=1)]
        if len(tips):
            lo, hi = np.quantile(tips, 0.005, axis=0), np.quantile(tips, 0.995, axis=0)
            pts += [lo[None], hi[None]]
    pts = np.concatenate(pts)
    (x0, z0), (x1, z1) = pts.min(0), pts.max(0)
    ax.set_xlim(max(x0, task.goal[0] - 6.0) - 0.25, min(x1, task.goal[0] + 6.0) + 0.25)
    ax.set_ylim(min(z0, -hh if snap else 0.0, -0.1) - 0.08, max(z1, task.goal[1]) + 0.12)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title("Pendulum tip trajectories (best seed solid, other seeds faint)")
    ax.grid(alpha=0.25)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return _save(fig, out_png)


def _curves(seeds: list[dict]) -> np.ndarray:
    """Loss curves of the seeds as one array (S, E), padded with NaN; non-finite and non-positive -> NaN."""
    lens = [len(s.get("loss_curve") or []) for s in seeds]
    out = np.full((len(seeds), max(lens, default=0)), np.nan)
    for i, s in enumerate(seeds):
        c = np.asarray([np.nan if v is None else v for v in (s.get("loss_curve") or [])], dtype=np.float64)
        out[i, :len(c)] = np.where(np.isfinite(c) & (c > 0), c, np.nan)
    return out


def training_curves(summary: dict, out_png, threshold: float | None = LOSS_THRESHOLD) -> Path:
    """Figure 1b: training loss per class on a log scale, mean over non-failed seeds with min-max envelope.

    ``summary``: as in ``summary.json``; ``summary["policies"][NAME]["seeds"][i]`` has ``loss_curve`` (list of
    floats, NaN/inf allowed), ``failed`` and ``seed``. Failed seeds are drawn dashed and listed in the legend
    ("failed"), with a cross where the loss stopped being finite; they do not enter the mean. A class
    without curves (the LQR row) is a dotted horizontal line at its final loss. ``threshold``: a reference
    loss drawn as a grey line (the paper's 3.0), or None. Returns the PNG path.
    """
    fig, ax = plt.subplots(figsize=(8, 4.8))
    policies = summary.get("policies", {})
    for name in ordered(policies):
        entry = policies[name]
        seeds = entry.get("seeds", []) or []
        color = policy_hex(name)
        curves = _curves(seeds)
        if curves.shape[1] == 0:
            fl = entry.get("final_loss", {})
            val = fl.get("mean") if isinstance(fl, dict) else fl
            if val is not None and np.isfinite(val) and val > 0:
                ax.axhline(val, color=color, ls=":", lw=1.5, label=f"{policy_label(name)} ({val:.3g})")
            continue
        epochs = np.arange(curves.shape[1])
        failed = np.array([bool(s.get("failed", False)) for s in seeds])
        ok = curves[~failed]
        if len(ok):
            mean = _nanstat(np.nanmean, ok)
            ax.fill_between(epochs, _nanstat(np.nanmin, ok), _nanstat(np.nanmax, ok), color=color, alpha=0.18,
                            lw=0)
            ax.plot(epochs, mean, color=color, lw=1.8,
                    label=f"{policy_label(name)} (mean of {len(ok)} seed{'s' if len(ok) != 1 else ''})")
        for i in np.flatnonzero(failed):
            c = curves[i]
            seed_id = seeds[i].get("seed", i)
            finite = np.flatnonzero(np.isfinite(c))
            raw = seeds[i].get("loss_curve") or []
            went_bad = bool(len(finite)) and finite[-1] < len(raw) - 1  # non-finite after this epoch
            label = f"{policy_label(name)} seed {seed_id}: failed" + (" (x: loss non-finite)" if went_bad else "")
            ax.plot(epochs, c, color=color, lw=1.0, ls="--", alpha=0.8, label=label)
            if went_bad:
                ax.plot(epochs[finite[-1]], c[finite[-1]], "x", color=color, ms=8, mew=2)
    if threshold is not None:
        ax.axhline(threshold, color="0.4", lw=0.8, ls="-.", label=f"loss = {threshold:g}")
    ax.set_yscale("log")
    _plain_log_ticks(ax)
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss")
    cfg = summary.get("config", {}) or {}
    extra = ", ".join(f"{k} {cfg[k]}" for k in ("plant", "preset") if k in cfg)
    ax.set_title("Training loss: mean over seeds, min-max envelope" + (f" ({extra})" if extra else ""))
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return _save(fig, out_png)


# matplotlib 3.10 replaced boxplot's vert=False by orientation="horizontal" (3.11 warns on vert)
_HORIZONTAL = ({"orientation": "horizontal"} if "orientation" in inspect.signature(plt.Axes.boxplot).parameters
               else {"vert": False})


def _seed_row(ax, values, ok, row, jitter, color, missing_at) -> None:
    """One class's row of :func:`seed_distributions`: a box over the seeds with a value (``ok``), a dot per
    seed, and the other seeds as crosses at ``missing_at``."""
    if ok.sum() > 1:
        ax.boxplot(values[ok], positions=[row], widths=0.5, showfliers=False, **_HORIZONTAL,
                   medianprops={"color": color}, boxprops={"color": color}, whiskerprops={"color": color},
                   capprops={"color": color})
    ax.plot(values[ok], row + jitter[ok], "o", color=color, ms=4, alpha=0.8)
    ax.plot(np.full((~ok).sum(), missing_at), row + jitter[~ok], "x", color=color, ms=6)


def seed_distributions(summary: dict, out_png) -> Path:
    """Per-seed distributions behind the comparison's statistics: left, the final loss of every seed (box
    over seeds, each seed a dot, a diverged seed a cross at the top); right, epochs to < 3, with the seeds
    that never got there as crosses in a "never" row above the last epoch. ``summary``: as in
    ``summary.json``. Returns the PNG path."""
    policies = summary.get("policies", {})
    names = ordered(policies)
    epochs = (summary.get("config", {}) or {}).get("epochs")
    fig, (ax_l, ax_e) = plt.subplots(1, 2, figsize=(11, max(2.6, 1.0 + 0.55 * len(names))), sharey=True)
    rng = np.random.default_rng(0)  # vertical jitter of the dots, fixed so that the file is reproducible
    finite_losses = [s["final_loss"] for n in names for s in policies[n].get("seeds", [])
                     if s.get("final_loss") is not None and np.isfinite(s["final_loss"]) and s["final_loss"] > 0]
    top_loss = max(finite_losses, default=1.0) * 1.5
    reached = [s.get("epochs_to_3") or 0 for n in names for s in policies[n].get("seeds", [])]
    never = max([epochs or 0] + reached) * 1.08 + 1
    for row, name in enumerate(names):
        seeds = policies[name].get("seeds", []) or []
        color = policy_hex(name)
        jitter = rng.uniform(-0.15, 0.15, len(seeds))
        loss = np.array([np.nan if s.get("final_loss") is None else s["final_loss"] for s in seeds], float)
        _seed_row(ax_l, loss, np.isfinite(loss) & (loss > 0), row, jitter, color, top_loss)
        e3 = np.array([np.nan if s.get("epochs_to_3") is None else s["epochs_to_3"] for s in seeds], float)
        _seed_row(ax_e, e3, np.isfinite(e3), row, jitter, color, never)
    ax_l.set_xscale("log")
    ax_l.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax_l.xaxis.set_minor_formatter(ticker.NullFormatter())
    ax_l.set_yticks(range(len(names)), [policy_label(n) for n in names])
    ax_l.invert_yaxis()
    ax_l.axvline(LOSS_THRESHOLD, color="0.4", lw=0.8, ls="-.")
    ax_l.set_xlabel("final training loss per seed (x: non-finite)")
    ax_e.axvline(never, color="0.6", lw=0.8, ls=":")
    ax_e.set_xlabel(f"epochs to loss < {LOSS_THRESHOLD:g} per seed (x at the dotted line: never)")
    for ax in (ax_l, ax_e):
        ax.grid(alpha=0.3, axis="x", which="both")
    cfg = summary.get("config", {}) or {}
    fig.suptitle(f"Per-seed results ({cfg.get('seeds', '?')} seeds x {cfg.get('epochs', '?')} epochs"
                 + "".join(f", {k} {cfg[k]}" for k in ("plant", "preset") if k in cfg) + ")")
    fig.tight_layout()
    return _save(fig, out_png)


# ------------------------------------------------------------------------------------------------ mismatch

def _value(r, key):
    v = r.get(key)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return np.nan
    return v if np.isfinite(v) else np.nan


def _swept_names(rows) -> list[str]:
    names = list(dict.fromkeys(k for r in rows for k in r.get("params", {})))  # first-seen order
    return [n for n in names if len({float(r["params"][n]) for r in rows if n in r.get("params", {})}) > 1]


def _slug(s) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in str(s))


def _curve_figure(rows, param, fixed: dict, out_png) -> Path:
    """Margin and cost vs one parameter's scale, mean over seeds with min-max band, per class."""
    fig, (ax_m, ax_c) = plt.subplots(1, 2, figsize=(11, 4.2))
    policies = ordered(dict.fromkeys(str(r["policy"]) for r in rows))
    any_cost = False
    for name in policies:
        sel = [r for r in rows if str(r["policy"]) == name
               and all(math.isclose(float(r["params"][k]), v) for k, v in fixed.items())]
        scales = np.array(sorted({float(r["params"][param]) for r in sel}))
        if not len(scales):
            continue
        color = policy_hex(name)
        for ax, key in ((ax_m, "stability_margin"), (ax_c, "eval_cost")):
            vals = [[_value(r, key) for r in sel if math.isclose(float(r["params"][param]), s)] for s in scales]
            arr = np.array([[*v, *([np.nan] * (max(map(len, vals)) - len(v)))] for v in vals])
            mean, lo, hi = (_nanstat(f, arr, axis=1) for f in (np.nanmean, np.nanmin, np.nanmax))
            ax.fill_between(scales, lo, hi, color=color, alpha=0.15, lw=0)
            ax.plot(scales, mean, "o-", color=color, ms=3, lw=1.6, label=policy_label(name))
            any_cost |= key == "eval_cost" and bool(np.any(mean > 0))
        div = [s for s in scales if any(bool(r.get("diverged")) for r in sel
                                        if math.isclose(float(r["params"][param]), s))]
        if div:
            ax_c.plot(div, [0.97] * len(div), "x", color=color, ms=7, mew=2, transform=ax_c.get_xaxis_transform(),
                      clip_on=False)
    ax_m.axhline(0.0, color="black", lw=0.8, ls="--", label="margin 0 (certificate lost above)")
    for ax in (ax_m, ax_c):
        ax.axvline(1.0, color="0.5", lw=0.8, ls=":")
        ax.set_xlabel(f"{param} scale (1 = MJCF value)")
        ax.grid(alpha=0.3)
    ax_m.set_ylabel("stability margin")
    ax_c.set_ylabel("held-out cost")
    if any_cost:
        ax_c.set_yscale("log")
        _plain_log_ticks(ax_c)
    fixed_txt = ", ".join(f"{k} x{v:g}" for k, v in fixed.items())
    ax_m.set_title("Certificate margin" + (f" ({fixed_txt})" if fixed_txt else ""))
    ax_c.set_title("Cost (x at top: some seed diverged)")
    handles, labels = ax_m.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.0))
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return _save(fig, out_png)


def _heatmap_figure(rows, p1, p2, out_png) -> Path:
    """Heat maps over a 2-D grid of scales: one row per class, columns margin and cost (mean over seeds)."""
    policies = ordered(dict.fromkeys(str(r["policy"]) for r in rows))
    s1 = np.array(sorted({float(r["params"][p1]) for r in rows}))
    s2 = np.array(sorted({float(r["params"][p2]) for r in rows}))
    fig, axes = plt.subplots(len(policies), 2, figsize=(9, 3.0 * len(policies)), squeeze=False)
    grids = {}
    for name in policies:
        for key in ("stability_margin", "eval_cost"):
            acc = [[[] for _ in s2] for _ in s1]
            for r in rows:
                if str(r["policy"]) == name:
                    i = int(np.argmin(abs(s1 - float(r["params"][p1]))))
                    j = int(np.argmin(abs(s2 - float(r["params"][p2]))))
                    acc[i][j].append(_value(r, key))
            grids[name, key] = np.array([[_nanstat(np.nanmean, np.array(c)) if c else np.nan for c in row]
                                         for row in acc])
    margins = np.concatenate([grids[n, "stability_margin"].ravel() for n in policies])
    costs = np.concatenate([grids[n, "eval_cost"].ravel() for n in policies])
    m_abs = np.nanmax(np.abs(margins)) if np.any(np.isfinite(margins)) else 1.0
    m_norm = mcolors.TwoSlopeNorm(vmin=-m_abs - 1e-12, vcenter=0.0, vmax=m_abs + 1e-12)
    pos = costs[np.isfinite(costs) & (costs > 0)]
    c_norm = mcolors.LogNorm(pos.min(), pos.max()) if len(pos) and pos.max() > pos.min() else None
    extent = [-0.5, len(s2) - 0.5, -0.5, len(s1) - 0.5]
    for row, name in enumerate(policies):
        for col, (key, cmap, norm) in enumerate((("stability_margin", "RdBu", m_norm),
                                                 ("eval_cost", "viridis", c_norm))):
            ax = axes[row, col]
            im = ax.imshow(grids[name, key], origin="lower", cmap=cmap, norm=norm, extent=extent, aspect="auto")
            cbar = fig.colorbar(im, ax=ax, fraction=0.046)
            if norm is c_norm and c_norm is not None:
                plain = ticker.FuncFormatter(lambda v, _: f"{v:.3g}")
                cbar.ax.yaxis.set_major_formatter(plain)
                cbar.ax.yaxis.set_minor_formatter(plain)
            g = grids[name, key]
            if col == 0 and np.nanmin(g) < 0 < np.nanmax(g):  # where the certificate is lost
                ax.contour(np.arange(len(s2)), np.arange(len(s1)), g, levels=[0.0], colors="black",
                           linewidths=1.0, linestyles="--")
            ax.set_xticks(range(len(s2)), [f"{v:g}" for v in s2], fontsize=7)
            ax.set_yticks(range(len(s1)), [f"{v:g}" for v in s1], fontsize=7)
            ax.set_xlabel(f"{p2} scale")
            ax.set_ylabel(f"{p1} scale")
            ax.set_title(f"{policy_label(name)}: {'stability margin' if col == 0 else 'held-out cost'}", fontsize=9)
            i1, i2 = np.argmin(abs(s1 - 1.0)), np.argmin(abs(s2 - 1.0))
            ax.plot(i2, i1, "+", color="white", ms=10, mew=2)
    fig.suptitle("Model mismatch, mean over seeds (+: MJCF values; dashed: margin 0; grey: diverged/no value)")
    for ax in axes.ravel():
        ax.set_facecolor("0.8")
    fig.tight_layout()
    return _save(fig, out_png)


def mismatch_figures(rows: list[dict], out_dir, swept: list[str] | None = None) -> list[Path]:
    """``mismatch_*.png`` in ``out_dir``: certificate margin and held-out cost vs parameter scale per class.

    ``rows``: as in ``mismatch.json`` (``policy``, ``seed``, ``params`` {NAME: scale}, ``stability_margin``,
    ``eval_cost``, ``diverged``, ...); ``swept``: the swept names (default: every parameter whose scale
    varies). One swept parameter: ``mismatch_{param}.png`` with curves (mean over seeds, min-max band).
    Two: ``mismatch_{p1}_{p2}.png`` with heat maps per class, plus one curve figure per parameter at the
    other's value nearest 1. More: one curve figure per parameter with the others at their value nearest 1.
    Returns the paths written.
    """
    rows = list(rows)
    swept = list(swept) if swept is not None else _swept_names(rows)
    out_dir = Path(out_dir)
    paths = []
    if not rows or not swept:
        return paths
    if len(swept) == 2:
        name = f"mismatch_{_slug(swept[0])}_{_slug(swept[1])}.png"
        paths.append(_heatmap_figure(rows, swept[0], swept[1], out_dir / name))
    for param in swept:
        fixed = {}
        for other in swept:
            if other != param:
                vals = np.array(sorted({float(r["params"][other]) for r in rows}))
                fixed[other] = float(vals[np.argmin(abs(vals - 1.0))])
        paths.append(_curve_figure(rows, param, fixed, out_dir / f"mismatch_{_slug(param)}.png"))
    return paths


def prediction_error_figure(before: np.ndarray, after: np.ndarray, dt: float, out_png,
                            labels: tuple[str, str] = ("nominal model", "identified model")) -> Path:
    """RMS multi-step prediction error of two models per state component against the prediction time
    (``youla identify``). ``before``/``after``: shape ``(H + 1, 4)``, SI units (``youla_mjx.identify.
    prediction_error``); a log y-axis, with zero errors drawn at the axis floor."""
    from youla_viz._style import STATE_NAMES, STATE_UNITS

    before, after = np.asarray(before, float), np.asarray(after, float)
    t = np.arange(before.shape[0]) * dt
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.4))
    positive = np.concatenate([before[before > 0], after[after > 0]])
    floor = float(positive.min()) / 10 if positive.size else 1e-16
    for k, ax in enumerate(axes):
        for err, label, style in ((before, labels[0], "o-"), (after, labels[1], "s-")):
            ax.plot(t, np.maximum(err[:, k], floor), style, ms=3, lw=1.4, label=label)
        ax.set_yscale("log")
        ax.set_xlabel("prediction time [s]")
        ax.set_title(f"{STATE_NAMES[k]} [{STATE_UNITS[k]}]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("RMS prediction error")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=2, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 0.0))
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return _save(fig, out_png)
