"""Rerun recordings of a run: training curves, animated rollouts in the MJCF scene, mismatch sweeps.

One :class:`RunRecording` per ``youla train`` / ``compare`` / ``mismatch`` run writes up to two ``.rrd`` files
(rerun-sdk 0.41), each one recording with one stored default blueprint, and optionally streams both to a viewer
on this machine. All policy classes and seeds of a run share a recording, so their curves overlay in one
time-series view per metric. Only ``viz/`` imports rerun; the trainer reaches this class through the progress
callback that the CLI wires up.

Why two recordings: the viewer's time panel picks one timeline for every view of a recording, and a view shows
nothing on a timeline its data is not logged on. Training curves live on ``epoch``, rollouts on ``sim_time``,
so each gets its own recording (application id), whose blueprint opens on the timeline all its views use:

    DIR/recording.rrd           application "youla_mjx": tabs "Training" (opens on ``epoch``) or "Mismatch"
                                (``scale_pct``), and "Run" (config, versions, MJCF)
    DIR/recording_rollouts.rrd  application "youla_mjx_rollouts": tabs "all classes" and one per class, a 3D
                                view of the scene beside u and the four states (opens on ``sim_time``,
                                playing in a loop)

``rerun DIR/recording*.rrd`` opens both; the viewer's Sources panel switches between them.

Entity paths (each blueprint view selects the first path components, because view contents accept only a
trailing ``/**``)::

    {metric}/{policy}/mean                     mean over the seeds with a finite value, drawn thick
    {metric}/{policy}/each_seed/seed{s}        one curve per seed, faint; {metric} e.g. train/log10_loss
    mismatch/{quantity}/{param}/{policy}/...   the same over a sweep ([/at_{other}_{pct}pct] slices)
    run/config, run/versions, run/mjcf         TextDocuments, static
  and in the rollouts recording:
    world                                      view coordinates (right-handed, z up), static
    world/scene/geoms|sites/{name}             world geoms and sites of the MJCF (rail, obstacles, goal)
    world/scene/safety/{obstacle}, goal_marker safety ring R + eps_safe, goal point, static
    world/rollouts/{policy}/seed{s}/b{b}/cart[/pole]   Transform3D on sim_time + the bodies' geoms (static)
    world/rollouts/{policy}/seed{s}/b{b}/tip_path      LineStrips3D of the tip, static
    world/rollouts/{policy}/seed{s}/b{b}/estimate/...  the same for the observer estimate x_hat (Youla)
    signals/{u|p|p_dot|theta|theta_dot}/{policy}/seed{s}/b{b}[/xhat]   Scalars on sim_time

Scales (:data:`PLOT_SCALE`): metrics that span decades (loss, gradient norm, cost) are logged as log10, so that
one diverging seed does not flatten every converged class; rates in [0, 1] get a fixed y range. The mean is
taken over the raw values, then transformed (log10 of the arithmetic mean). Non-finite values (a diverged loss)
are NaN, i.e. a gap. Every curve of a class carries the class's name and colour, so that a plot's legend lists
each class once.

Blueprints are sent once: the training recording's at the start (a run killed mid-training keeps its layout),
the mismatch and rollouts recordings' at :meth:`RunRecording.close`, when every sweep, class and observer
estimate is known. A metric outside :data:`DEFAULT_METRICS`, or a sweep logged into a training recording,
makes close() send the training blueprint a second time, as the last and default one.
"""

from __future__ import annotations

import ipaddress
import json
import re
import shutil
import socket
import sys
import urllib.parse
import uuid
import warnings
from pathlib import Path

import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from youla_viz._style import ordered, policy_label, policy_rgba8
from youla_mjx import aot
from youla_mjx import system as system_lib

DEFAULT_METRICS = ("train/loss", "train/grad_norm", "eval/cost", "eval/collision_rate", "eval/goal_rate",
                   "eval/stability_margin")
# How a metric (or a mismatch quantity) is plotted: "log10" where values span decades, so that one diverging
# seed does not set the y axis of every class; "rate" for values in [0, 1], drawn on a fixed y range.
PLOT_SCALE = {"train/loss": "log10", "train/grad_norm": "log10", "eval/cost": "log10",
              "eval/collision_rate": "rate", "eval/goal_rate": "rate",
              "eval_cost": "log10", "collision_rate": "rate", "goal_rate": "rate", "certified": "rate",
              "diverged": "rate"}
MISMATCH_QUANTITIES = ("stability_margin", "eval_cost", "collision_rate", "goal_rate", "certified", "diverged")
VERSIONED_PACKAGES = aot.LIBRARIES + ("rerun-sdk",)

_ROLLOUT_ROOT = "world/rollouts"
_SCENE_ROOT = "world/scene"


# --------------------------------------------------------------------------------------------------- helpers

def _part(name) -> str:
    """One entity-path component: characters outside [A-Za-z0-9_-] become '_'."""
    s = re.sub(r"[^A-Za-z0-9_\-]", "_", str(name))
    return s or "_"


def _path(name: str) -> str:
    """A slash-separated name (``train/loss``) as entity-path components."""
    return "/".join(_part(p) for p in str(name).split("/") if p)


def _nan_if_not_finite(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return np.where(np.isfinite(v), v, np.nan)


def loopback_url(url: str) -> str:
    """Check that a ``rerun+http://HOST:PORT/proxy`` address points at this machine; return it."""
    u = urllib.parse.urlparse(url)
    if not u.scheme.startswith("rerun") or not u.hostname:
        raise ValueError(f"--rerun-connect expects an address like rerun+http://127.0.0.1:9876/proxy, got {url!r}")
    host = u.hostname
    loopback = host == "localhost"
    if not loopback:
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
    if not loopback:
        raise ValueError(f"refusing to stream to {host}: only loopback viewers (127.0.0.1, localhost, ::1) are allowed")
    return url


def probe(url: str, timeout: float = 1.0, spawned: bool = False) -> None:
    """Raise ValueError when nothing listens at the viewer address (rerun would retry for seconds per flush)."""
    u = urllib.parse.urlparse(url)
    port = u.port or 9876
    try:
        with socket.create_connection((u.hostname, port), timeout=timeout):
            pass
    except OSError:
        hint = ("the spawned viewer did not start (no display or GPU here?); write the file only and open it "
                "later with `rerun DIR/recording.rrd`" if spawned else
                f"start one with `rerun --bind 127.0.0.1 --port {port}`")
        raise ValueError(f"no Rerun viewer is listening at {url}: {hint}") from None


def _spawn_viewer(port: int) -> str:
    """Start a native viewer bound to loopback (the ``rerun`` CLI binds 0.0.0.0 unless told); return its URL."""
    import rerun_bindings  # the public rr.spawn() cannot pass --bind

    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    rerun_bindings.spawn(
        port=port, memory_limit="75%", server_memory_limit="1GiB", hide_welcome_screen=True,
        detach_process=True, executable_name="rerun", executable_path=exe if Path(exe).exists() else None,
        extra_args=["--bind", "127.0.0.1"], extra_env=[("RERUN_APP_ONLY", "true")])
    return f"rerun+http://127.0.0.1:{port}/proxy"


def software_versions() -> dict[str, str]:
    """Versions of the packages a run depends on (``"absent"`` where not installed) and of Python."""
    found = aot.library_versions(VERSIONED_PACKAGES)
    return {"python": sys.version.split()[0], **{k: v or "absent" for k, v in found.items()}}


def run_tab(first: str, origin: str) -> rrb.Horizontal:
    """The "Run" tab: the text at ``origin`` (named ``first``) beside the software versions and the MJCF
    (``/run/versions``, ``/run/mjcf``: :func:`log_versions_and_mjcf`)."""
    return rrb.Horizontal(rrb.TextDocumentView(name=first, origin=origin),
                          rrb.Vertical(rrb.TextDocumentView(name="versions", origin="/run/versions"),
                                       rrb.TextDocumentView(name="MJCF", origin="/run/mjcf")),
                          name="Run")


def log_versions_and_mjcf(log, mjcf_path) -> None:
    """Log the software versions and the MJCF source at ``mjcf_path`` as static TextDocuments
    ``run/versions`` and ``run/mjcf``; ``log``: a ``(path, archetype, static=)`` callable."""
    versions = software_versions()
    table = "\n".join(f"| {k} | {v} |" for k, v in versions.items())
    log("run/versions", rr.TextDocument(f"# Software\n\n| package | version |\n|---|---|\n{table}\n\n"
                                        f"MJCF: `{mjcf_path}`", media_type=rr.MediaType.MARKDOWN), static=True)
    try:
        xml = Path(mjcf_path).read_text()
    except OSError:
        xml = f"(MJCF source {mjcf_path} not readable)"
    log("run/mjcf", rr.TextDocument(xml, media_type=rr.MediaType.TEXT), static=True)


# Quaternions (w, x, y, z) as MuJoCo stores them, batched over leading axes.
def _qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _qconj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qrot(q, v):
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    qv = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)
    return _qmul(_qmul(q, qv), _qconj(q))[..., 1:]


def _xyzw(q_wxyz):
    return np.asarray(q_wxyz)[..., [1, 2, 3, 0]]


def _rgba8(rgba, alpha=None):
    c = [int(round(255 * float(np.clip(x, 0, 1)))) for x in rgba]
    if alpha is not None:
        c[3] = int(round(255 * alpha))
    return c


def _shape_archetype(kind, size, pos, quat, color, label=None):
    """A MuJoCo geom/site primitive as a Rerun archetype in its body's frame (None for unsupported types)."""
    G = mujoco.mjtGeom
    q = rr.Quaternion(xyzw=_xyzw(quat))
    solid = rr.components.FillMode.Solid
    labels = [label] if label else None
    if kind == G.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], centers=[pos], quaternions=[q], colors=[color], fill_mode=solid,
                          labels=labels, show_labels=False)
    if kind == G.mjGEOM_CAPSULE:
        start = np.asarray(pos) + _qrot(np.asarray(quat), np.array([0.0, 0.0, -size[1]]))
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[start], quaternions=[q],
                             colors=[color], fill_mode=solid, labels=labels, show_labels=False)
    if kind == G.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[pos], quaternions=[q],
                              colors=[color], fill_mode=solid, labels=labels, show_labels=False)
    if kind == G.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[pos], colors=[color], fill_mode=solid,
                               labels=labels, show_labels=False)
    if kind == G.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], centers=[pos], quaternions=[q], colors=[color],
                               fill_mode=solid, labels=labels, show_labels=False)
    return None


def _circle_xz(centre_xz, radius, n=64) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    return np.stack([centre_xz[0] + radius * np.cos(a), np.zeros_like(a), centre_xz[1] + radius * np.sin(a)], -1)


# ----------------------------------------------------------------------------------------------- recording

class _Recording:
    """One recording (application id) written to its own ``.rrd`` file and, optionally, to a viewer."""

    def __init__(self, application_id: str, path: Path, url: str | None, name: str, blueprint=None):
        recording_id = str(uuid.uuid4())
        self.file = rr.RecordingStream(application_id, recording_id=recording_id)
        self.file.save(path, default_blueprint=blueprint)
        self.viewer = None
        if url is not None:
            # A second stream with the same recording id: the file never waits on (or fails with) the viewer.
            self.viewer = rr.RecordingStream(application_id, recording_id=recording_id)
            self.viewer.connect_grpc(url, default_blueprint=blueprint)
        self.layout = None  # the key of the blueprint sent (None: none yet)
        for rec in self.streams:
            rec.send_recording_name(name)

    @property
    def streams(self):
        return [self.file] if self.viewer is None else [self.file, self.viewer]

    def log(self, path, *archetypes, static=False):
        for rec in self.streams:
            rec.log(path, *archetypes, static=static)

    def send(self, path, indexes, columns):
        for rec in self.streams:
            rec.send_columns(path, indexes=indexes, columns=columns)

    def send_blueprint(self, blueprint, layout) -> None:
        for rec in self.streams:
            rec.send_blueprint(blueprint, make_active=True, make_default=True)
        self.layout = layout

    def close(self) -> None:
        self.file.flush()
        self.file.disconnect()
        if self.viewer is not None:
            try:
                self.viewer.flush(timeout_sec=5.0)
            except Exception as err:  # a viewer that went away must not fail the run
                warnings.warn(f"Rerun viewer stream: {err}", stacklevel=3)
            self.viewer.disconnect()


def _plotted(name: str) -> str:
    """The entity name a metric is logged under: ``train/loss`` -> ``train/log10_loss`` where it is log10."""
    if PLOT_SCALE.get(name) != "log10":
        return name
    head, _, leaf = name.rpartition("/")
    return f"{head}/log10_{leaf}" if head else f"log10_{leaf}"


def _scale(name: str) -> str | None:
    return PLOT_SCALE.get(name)


def _transform(values: np.ndarray, scale: str | None) -> np.ndarray:
    v = _nan_if_not_finite(values)
    if scale == "log10":
        with np.errstate(divide="ignore", invalid="ignore"):
            v = np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.nan)
    return v


def _seed_mean(v: np.ndarray) -> np.ndarray:
    """Mean over axis 1 of the finite entries; NaN where a row has none. ``v``: shape ``(n, S)``."""
    ok = np.isfinite(v)
    n = ok.sum(axis=1)
    total = np.where(ok, v, 0.0).sum(axis=1)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


class RunRecording:
    """A run's Rerun recordings: headless ``.rrd`` files, optionally also streamed to a loopback viewer.

    ``path``: the training (or mismatch) recording to write (parent folders are created); the rollouts go to
    ``rollouts_path`` (default: ``{path stem}_rollouts.rrd`` beside it), created by the first
    :meth:`log_rollouts`. ``config``: the resolved configuration (logged as JSON text); ``cartpole``: the
    loaded MJCF (a ``youla_mjx.system.System``, or a ``CartPole`` taken as its system) whose scene, state
    layout and tip site the recording shows; ``kind``: ``"train"``,
    ``"compare"`` or ``"mismatch"`` (the last has no training views and opens on the sweep's timeline);
    ``connect``: a loopback viewer address (``rerun+http://127.0.0.1:9876/proxy``) to stream to as well;
    ``spawn``: start a native viewer (bound to 127.0.0.1:``spawn_port``) and stream to it. Neither happens
    unless asked. ``max_rollouts``: rollouts per seed that :meth:`log_rollouts` keeps.

    Every ``log_*`` call flushes the file, so a run killed between calls leaves a readable recording (without
    the footer that :meth:`close` writes: read it with ``RrdReader(path).stream()``).
    """

    APPLICATION_ID = "youla_mjx"
    ROLLOUTS_APPLICATION_ID = "youla_mjx_rollouts"

    def __init__(self, path, *, config: dict, cartpole, kind: str = "compare", connect: str | None = None,
                 spawn: bool = False, spawn_port: int = 9876, max_rollouts: int = 4,
                 rollouts_path=None):
        if connect and spawn:
            raise ValueError("pass either connect (an existing viewer) or spawn (a new one), not both")
        self.path = Path(path)
        self.rollouts_path = Path(rollouts_path) if rollouts_path else self.path.with_name(
            f"{self.path.stem}_rollouts{self.path.suffix}")
        self.kind = kind
        self.max_rollouts = int(max_rollouts)
        self._cp = system_lib.of(cartpole)
        self._metrics = list(DEFAULT_METRICS) if kind != "mismatch" else []
        self._mismatch_views: list[tuple[str, str]] = []
        self._mismatch_timeline = "scale_pct"
        self._rollout_policies: list[str] = []
        self._with_estimate: set[str] = set()
        self._tips: list[np.ndarray] = []  # x-z extent (lo, hi) of the tip paths logged, for the 3D framing
        self._styled: set[str] = set()
        self._closed = False
        self._body_paths = self._kinematic_paths(self._cp.mj)

        # Check the viewer address before anything is written, so that a bad flag leaves no file behind.
        url = _spawn_viewer(spawn_port) if spawn else (loopback_url(connect) if connect else None)
        if url is not None:
            probe(url, timeout=5.0 if spawn else 1.0, spawned=spawn)
        self._url = url
        self.path.parent.mkdir(parents=True, exist_ok=True)
        title = f"youla {kind}: {self.path.parent.name}"
        # The training layout is known now; a mismatch sweep's views are known at close().
        early = kind != "mismatch"
        self._main = _Recording(self.APPLICATION_ID, self.path, url, title,
                                self._main_blueprint() if early else None)
        if early:
            self._main.layout = self._main_layout()
        self._rollouts: _Recording | None = None
        self._log_run_texts(config)
        self.flush()

    # -- plumbing ----------------------------------------------------------------------------------------

    def _style_once(self, rec: _Recording, path, **series_lines):
        if path not in self._styled:
            self._styled.add(path)
            rec.log(path, rr.SeriesLines(**series_lines), static=True)

    def flush(self) -> None:
        """Write everything logged so far to the files (the viewer stream is not waited on)."""
        self._main.file.flush()
        if self._rollouts is not None:
            self._rollouts.file.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Send each blueprint not yet sent (or out of date), write the file footers, disconnect the viewer;
        later calls do nothing."""
        if self._closed:
            return
        self._closed = True
        if self._main.layout != self._main_layout():
            self._main.send_blueprint(self._main_blueprint(), self._main_layout())
        self._main.close()
        if self._rollouts is not None:
            self._log_class_key(self._rollouts)
            self._rollouts.send_blueprint(self._rollouts_blueprint(), None)
            self._rollouts.close()

    # -- blueprints --------------------------------------------------------------------------------------

    def _main_layout(self):
        return tuple(self._metrics), tuple(self._mismatch_views), self._mismatch_timeline

    def _main_blueprint(self, active_tab: int = 0) -> rrb.Blueprint:
        """Training curves (train, compare) or the sweep (mismatch), then the run's texts."""
        tabs = []
        if self._metrics:
            tabs.append(rrb.Grid(*[self._curve_view(m, f"/{_path(_plotted(m))}") for m in self._metrics],
                                 name="Training"))
        if self._mismatch_views:
            tl = self._mismatch_timeline
            tabs.append(rrb.Grid(*[self._curve_view(q, f"/mismatch/{_part(_plotted(q))}/{_part(param)}",
                                                    title=f"{_plotted(q)} vs {param} ({tl})")
                                   for q, param in self._mismatch_views], name="Mismatch"))
        tabs.append(run_tab("config", "/run/config"))
        timeline = self._mismatch_timeline if self.kind == "mismatch" else "epoch"
        return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active_tab), rrb.TimePanel(timeline=timeline),
                             rrb.SelectionPanel(state="collapsed"), auto_views=False)

    @staticmethod
    def _curve_view(name: str, origin: str, title: str | None = None) -> rrb.TimeSeriesView:
        """One metric's curves of every class: legend in a corner the curves usually leave free."""
        scale = _scale(name)
        corner = rrb.Corner2D.RightBottom if name.endswith(("goal_rate", "certified")) else rrb.Corner2D.RightTop
        return rrb.TimeSeriesView(
            name=title or (f"{name} (log10)" if scale == "log10" else name), origin=origin,
            plot_legend=rrb.PlotLegend(corner=corner, visible=True),
            axis_y=rrb.ScalarAxis(range=(-0.05, 1.05)) if scale == "rate" else None)

    def _rollouts_blueprint(self, active_tab: int = 0) -> rrb.Blueprint:
        """A tab with every class, then one per class: the 3D scene beside u and the four states."""
        # The task region is wide and low (the rail), so the scene spans the width above a row of signals.
        tabs = [rrb.Vertical(self._scene_view(p), rrb.Horizontal(*self._signal_views(p)), row_shares=[1, 1],
                             name=policy_label(p) if p else "all classes")
                for p in [None] + self._rollout_policies]
        return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active_tab),
                             rrb.TimePanel(timeline="sim_time", play_state="playing", loop_mode="all"),
                             rrb.SelectionPanel(state="collapsed"), auto_views=False)

    def _signal_views(self, policy):
        """u and every state entry over sim_time, of every class (x_hat left out) or of one (x_hat faint where the
        class has an observer). No legends: the tab names the class, and the all-classes scene holds a colour
        key (``world/class_key``), which fits where a legend of every class in these short plots would not."""
        views = []
        for s, unit in zip(("u",) + self._cp.state_names, ("N",) + self._cp.state_units):
            origin = f"/signals/{s}" + (f"/{_part(policy)}" if policy else "")
            note = " (faint: x_hat)" if policy in self._with_estimate and s != "u" else ""
            contents = ["+ $origin/**"] + (["- $origin/**/xhat"] if policy is None else [])
            views.append(rrb.TimeSeriesView(name=f"{s} [{unit}]{note}", origin=origin, contents=contents,
                                            plot_legend=rrb.PlotLegend(visible=False)))
        return views

    def task_region(self) -> tuple[np.ndarray, np.ndarray]:
        """The x-z box [m] ``(lo, hi)``, each shape ``(2,)``, that holds the world geoms (the rail), the
        obstacles with their safety rings, the goal, and every tip position with the cart on the rail."""
        mj, task = self._cp.mj, self._cp.task
        pts = [task.goal]
        ring = task.radius + task.eps_safe
        for c in task.obstacles:
            pts += [c - ring, c + ring]
        rail = []
        for g in range(mj.ngeom):
            G, kind = mujoco.mjtGeom, int(mj.geom_type[g])
            if mj.geom_bodyid[g] != 0 or kind == G.mjGEOM_PLANE:
                continue
            axis = _qrot(np.asarray(mj.geom_quat[g]), np.eye(3))  # the geom's axes in the world frame
            size = np.asarray(mj.geom_size[g])
            if kind in (G.mjGEOM_CAPSULE, G.mjGEOM_CYLINDER):
                half = np.abs(axis[2]) * size[1] + size[0]
            elif kind == G.mjGEOM_SPHERE:
                half = np.full(3, size[0])
            else:
                half = np.abs(axis.T) @ size
            centre = np.asarray(mj.geom_pos[g])
            pts += [(centre - half)[[0, 2]], (centre + half)[[0, 2]]]
            rail += [centre[0] - half[0], centre[0] + half[0]]
        ends = [min(rail), max(rail)] if rail else [0.0]
        tip = self.forward_kinematics(self._swing(ends))[2][:, [0, 2]]
        pts = np.vstack([np.reshape(pts, (-1, 2)), tip])
        return pts.min(axis=0), pts.max(axis=0)

    def _swing(self, ends) -> np.ndarray:
        """States with every slide joint at each of ``ends`` [m] and every hinge at one angle of a full turn
        (17 angles), velocities zero: the reach of the tip along the rail."""
        mj, sy = self._cp.mj, self._cp
        states = []
        for p in ends:
            for th in np.linspace(-np.pi, np.pi, 17):
                x = np.zeros(sy.n_x)
                for j in range(mj.njnt):
                    slide = int(mj.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE)
                    x[sy.qpos_index[int(mj.jnt_qposadr[j])]] = p if slide else th
                states.append(x)
        return np.array(states)

    # The view's vertical field of view (Rerun's default eye) and the width / height of the 3D view in the
    # default layout on a 16:10 window, used to place the eye so that the task region fills the view.
    _FOV_Y = np.deg2rad(55.0)
    _ASPECT = 3.5

    def scene_eye(self) -> tuple[np.ndarray, np.ndarray]:
        """Eye position and look target [m] of the 3D views: on -y, far enough that the task region and the
        logged tip paths fit (a path is followed at most one region width beyond it: a diverged rollout must
        not shrink the scene to a dot)."""
        lo, hi = self.task_region()
        if self._tips:
            span = hi - lo
            tips = np.array(self._tips)
            lo = np.minimum(lo, np.maximum(tips[:, 0].min(axis=0), lo - span))
            hi = np.maximum(hi, np.minimum(tips[:, 1].max(axis=0), hi + span))
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        t = np.tan(self._FOV_Y / 2)
        dist = 1.08 * max(half[0] / (t * self._ASPECT), half[1] / t)
        return np.array([centre[0], -dist, centre[1]]), np.array([centre[0], 0.0, centre[1]])

    def _scene_view(self, policy):
        """The 3D scene seen from -y (the x-z plane of the task), with one class's rollouts or all of them."""
        eye, target = self.scene_eye()
        controls = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=eye, look_target=target,
                                     eye_up=[0.0, 0.0, 1.0])
        contents = ([f"+ /{_SCENE_ROOT}/**", f"+ /{_ROLLOUT_ROOT}/{_part(policy)}/**"] if policy else
                    ["+ /world/**"])
        return rrb.Spatial3DView(name=policy_label(policy) if policy else "all classes", origin="/world",
                                 contents=contents, eye_controls=controls, line_grid=rrb.LineGrid3D(visible=False))

    def _note(self, *, metric=None, mismatch=None) -> None:
        if metric is not None and metric not in self._metrics:
            self._metrics.append(metric)
            self._metrics = sorted(self._metrics, key=lambda m: (not m.startswith("train/"), not m.startswith("eval/"),
                                                                 self._metric_rank(m)))
        if mismatch is not None and mismatch not in self._mismatch_views:
            self._mismatch_views.append(mismatch)

    @staticmethod
    def _metric_rank(m):
        return DEFAULT_METRICS.index(m) if m in DEFAULT_METRICS else len(DEFAULT_METRICS)

    # -- static content ----------------------------------------------------------------------------------

    @staticmethod
    def _kinematic_paths(mj) -> dict[int, str]:
        """Entity sub-path of every non-world body: the chain of body names from the root (cart, cart/pole)."""
        paths = {}
        for b in range(1, mj.nbody):
            chain, i = [], b
            while i != 0:
                chain.append(_part(mj.body(i).name or f"body{i}"))
                i = int(mj.body_parentid[i])
            paths[b] = "/".join(reversed(chain))
        return paths

    def _log_run_texts(self, config: dict) -> None:
        cp, log = self._cp, self._main.log
        text = json.dumps(config, indent=2, default=str)
        log("run/config", rr.TextDocument(f"# {self.kind} run: resolved configuration\n\n```json\n{text}\n```",
                                          media_type=rr.MediaType.MARKDOWN), static=True)
        log_versions_and_mjcf(log, cp.path)

    def _log_scene(self, rec: _Recording) -> None:
        """The world geoms and sites of the MJCF, the safety rings and the goal, static."""
        mj, task = self._cp.mj, self._cp.task
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for g in range(mj.ngeom):
            if mj.geom_bodyid[g] != 0:
                continue
            arch = _shape_archetype(mj.geom_type[g], mj.geom_size[g], mj.geom_pos[g], mj.geom_quat[g],
                                    _rgba8(mj.geom_rgba[g]), mj.geom(g).name)
            if arch is not None:
                rec.log(f"{_SCENE_ROOT}/geoms/{_part(mj.geom(g).name or f'geom{g}')}", arch, static=True)
        for s in range(mj.nsite):
            if mj.site_bodyid[s] != 0:
                continue
            name = mj.site(s).name or f"site{s}"
            arch = _shape_archetype(mj.site_type[s], mj.site_size[s], mj.site_pos[s], mj.site_quat[s],
                                    _rgba8(mj.site_rgba[s]), name)
            if arch is not None:
                rec.log(f"{_SCENE_ROOT}/sites/{_part(name)}", arch, static=True)
        for i, c in enumerate(task.obstacles):
            rec.log(f"{_SCENE_ROOT}/safety/obstacle{i + 1}",
                    rr.LineStrips3D([_circle_xz(c, task.radius + task.eps_safe)], radii=0.004,
                                    colors=[[217, 51, 51, 160]],
                                    labels=[f"R + eps_safe = {task.radius + task.eps_safe:g} m"], show_labels=False),
                    static=True)
        rec.log(f"{_SCENE_ROOT}/goal_marker",
                rr.Points3D([[task.goal[0], 0.0, task.goal[1]]], radii=0.012, colors=[[40, 170, 40]],
                            labels=["goal"], show_labels=True), static=True)

    def _log_class_key(self, rec: _Recording) -> None:
        """One labelled point per class with rollouts, in the class colour, along the bottom of the task region:
        the colour key of the all-classes tab."""
        lo, hi = self.task_region()
        n = len(self._rollout_policies)
        xs = lo[0] + (hi[0] - lo[0]) * (np.arange(n) + 0.5) / max(n, 1)
        rec.log("world/class_key", rr.Points3D([[x, 0.0, lo[1] + 0.05] for x in xs], radii=0.03,
                                               colors=[policy_rgba8(p) for p in self._rollout_policies],
                                               labels=[policy_label(p) for p in self._rollout_policies],
                                               show_labels=True), static=True)

    def _log_body_shapes(self, rec: _Recording, base: str, policy: str, *, ghost: bool) -> None:
        """Static geoms and sites of every moving body under ``base`` (ghost: translucent, class colour)."""
        mj = self._cp.mj
        tip = self._cp.tip_site
        for g in range(mj.ngeom):
            b = int(mj.geom_bodyid[g])
            if b == 0:
                continue
            color = policy_rgba8(policy, 0.35) if ghost else _rgba8(mj.geom_rgba[g])
            arch = _shape_archetype(mj.geom_type[g], mj.geom_size[g], mj.geom_pos[g], mj.geom_quat[g], color)
            if arch is not None:
                rec.log(f"{base}/{self._body_paths[b]}/geom_{_part(mj.geom(g).name or g)}", arch, static=True)
        for s in range(mj.nsite):
            b = int(mj.site_bodyid[s])
            if b == 0:
                continue
            color = policy_rgba8(policy, 0.35 if ghost else 1.0) if s == tip else _rgba8(mj.site_rgba[s])
            arch = _shape_archetype(mj.site_type[s], mj.site_size[s], mj.site_pos[s], mj.site_quat[s], color)
            if arch is not None:
                rec.log(f"{base}/{self._body_paths[b]}/site_{_part(mj.site(s).name or s)}", arch, static=True)

    # -- kinematics --------------------------------------------------------------------------------------

    def forward_kinematics(self, x: np.ndarray):
        """MuJoCo forward kinematics of states ``x`` (..., n_x) in the system's layout.

        Returns ``(rel_pos, rel_quat, tip)``: each moving body's pose in its parent's frame, dicts body id ->
        arrays (..., 3) [m] and (..., 4) (w, x, y, z), and the tip site's world position (..., 3) [m].
        """
        cp, mj = self._cp, self._cp.mj
        flat = np.asarray(x, dtype=np.float64).reshape(-1, cp.n_x)
        d = mujoco.MjData(mj)
        nb = mj.nbody
        xpos = np.empty((len(flat), nb, 3))
        xquat = np.empty((len(flat), nb, 4))
        tip = np.empty((len(flat), 3))
        tip_id = cp.tip_site
        for k, xk in enumerate(flat):
            d.qpos[:] = cp.qpos(xk)
            mujoco.mj_kinematics(mj, d)
            xpos[k], xquat[k], tip[k] = d.xpos, d.xquat, d.site_xpos[tip_id]
        lead = np.shape(x)[:-1]
        rel_pos, rel_quat = {}, {}
        for b in range(1, nb):
            par = int(mj.body_parentid[b])
            qp_inv = _qconj(xquat[:, par])
            rel_pos[b] = _qrot(qp_inv, xpos[:, b] - xpos[:, par]).reshape(lead + (3,))
            rel_quat[b] = _qmul(qp_inv, xquat[:, b]).reshape(lead + (4,))
        return rel_pos, rel_quat, tip.reshape(lead + (3,))


    # -- public logging API ------------------------------------------------------------------------------

    def _log_curves(self, base: str, policy: str, index, values: np.ndarray, seeds, scale: str | None) -> None:
        """The mean over seeds (thick) and each seed (faint) of ``values`` (n, S) under ``base``; every curve
        is named after the class. A curve that has never had a finite value is not logged."""
        v = _nan_if_not_finite(values)
        label = policy_label(policy)
        curves = [(f"{base}/mean", _transform(_seed_mean(v), scale), dict(colors=[policy_rgba8(policy)], widths=2.5))]
        if v.shape[1] > 1:
            faint = dict(colors=[policy_rgba8(policy, 0.3)], widths=1.0)
            curves += [(f"{base}/each_seed/seed{_part(seeds[s])}", _transform(v[:, s], scale), faint)
                       for s in range(v.shape[1])]
        for path, y, style in curves:
            if path not in self._styled and not np.isfinite(y).any():
                continue
            self._style_once(self._main, path, names=label, **style)
            self._main.send(path, index, rr.Scalars.columns(scalars=y))

    def _log_metrics(self, policy: str, epochs, metrics: dict, seeds) -> None:
        epochs = np.asarray(epochs, dtype=np.int64).reshape(-1)
        index = [rr.TimeColumn("epoch", sequence=epochs)]
        for name, values in metrics.items():
            v = np.asarray(values, dtype=np.float64)
            v = v[:, None] if v.ndim == 1 else v
            if v.ndim != 2 or v.shape[0] != len(epochs):
                raise ValueError(f"metric {name!r}: expected shape ({len(epochs)}, n_seeds), got {np.shape(values)}")
            self._note(metric=name)
            ids = list(seeds) if seeds is not None else list(range(v.shape[1]))
            self._log_curves(f"{_path(_plotted(name))}/{_part(policy)}", policy, index, v, ids, _scale(name))
        self.flush()

    def log_training(self, policy: str, epochs: np.ndarray, metrics: dict[str, np.ndarray], seeds=None) -> None:
        """Log a chunk of consecutive epochs of training metrics for every seed of one class.

        ``epochs``: shape ``(E,)``, int; ``metrics``: name -> shape ``(E, S)`` (e.g. ``train/loss``,
        ``train/grad_norm``); ``seeds``: the S seed ids for the entity paths (default ``0..S-1``). Per metric
        and class, the mean over seeds and one curve per seed on the ``epoch`` timeline, log10 where
        :data:`PLOT_SCALE` says so (``train/log10_loss/{policy}/mean``, ``.../each_seed/seed{s}``); flushed
        before returning.
        """
        self._log_metrics(policy, epochs, metrics, seeds)

    def log_eval(self, policy: str, epochs: np.ndarray, metrics: dict[str, np.ndarray], seeds=None) -> None:
        """Like :meth:`log_training`, for held-out metrics (``eval/cost``, ``eval/collision_rate``, ...)."""
        self._log_metrics(policy, epochs, metrics, seeds)

    def _rollouts_recording(self) -> _Recording:
        if self._rollouts is None:
            self.rollouts_path.parent.mkdir(parents=True, exist_ok=True)
            self._rollouts = _Recording(self.ROLLOUTS_APPLICATION_ID, self.rollouts_path, self._url,
                                        f"youla {self.kind} rollouts: {self.path.parent.name}")
            self._log_scene(self._rollouts)
        return self._rollouts

    def log_rollouts(self, policy: str, t: np.ndarray, x: np.ndarray, u: np.ndarray, xhat: np.ndarray | None = None,
                     seeds=None) -> None:
        """Log held-out rollouts of one class into the rollouts recording, animated on ``sim_time``.

        ``t``: shape ``(N+1,)`` [s]; ``x``: ``(S, B, N+1, n_x)`` states in the system's layout (cart-pole: p [m],
        p_dot [m/s], theta [rad], theta_dot [rad/s]); ``u``: ``(S, B, N)`` [N], held over each sample interval; ``xhat``: like ``x``, the
        observer estimate of the Youla classes, or None; ``seeds``: the S seed ids. The first
        ``max_rollouts`` rollouts of each seed are logged: body transforms from MuJoCo forward kinematics of the
        MJCF, the tip path, u and the states (x_hat beside x). Call once per class.
        """
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        n_x = self._cp.n_x
        if x.ndim != 4 or x.shape[2] != len(t) or x.shape[3] != n_x:
            raise ValueError(f"x: expected shape (S, B, {len(t)}, {n_x}), got {x.shape}")
        n_u = u.shape[2]
        if u.shape[:2] != x.shape[:2] or n_u not in (len(t) - 1, len(t)):
            raise ValueError(f"u: expected shape {x.shape[:2] + (len(t) - 1,)}, got {u.shape}")
        if xhat is not None:
            xhat = np.asarray(xhat, dtype=np.float64)
            if xhat.shape != x.shape:
                raise ValueError(f"xhat: expected shape {x.shape}, got {xhat.shape}")
        rec = self._rollouts_recording()
        B = min(x.shape[1], self.max_rollouts)
        ids = list(seeds) if seeds is not None else list(range(x.shape[0]))
        if policy not in self._rollout_policies:
            self._rollout_policies = ordered(self._rollout_policies + [policy])
        if xhat is not None:
            self._with_estimate.add(policy)
        pol, label = _part(policy), policy_label(policy)
        t_x = [rr.TimeColumn("sim_time", duration=t)]
        t_u = [rr.TimeColumn("sim_time", duration=t[:n_u])]
        estimates = [(x[:, :B], "", False)] + ([(xhat[:, :B], "/estimate", True)] if xhat is not None else [])
        for states, sub, ghost in estimates:
            rel_pos, rel_quat, tip = self.forward_kinematics(states)
            xz = tip[..., [0, 2]].reshape(-1, 2)
            xz = xz[np.isfinite(xz).all(axis=1)]
            if len(xz):
                self._tips.append(np.stack([xz.min(axis=0), xz.max(axis=0)]))
            for s in range(x.shape[0]):
                for b in range(B):
                    base = f"{_ROLLOUT_ROOT}/{pol}/seed{ids[s]}/b{b}{sub}"
                    self._log_body_shapes(rec, base, policy, ghost=ghost)
                    for body, bpath in self._body_paths.items():
                        rec.send(f"{base}/{bpath}", t_x,
                                 rr.Transform3D.columns(translation=rel_pos[body][s, b],
                                                        quaternion=_xyzw(rel_quat[body][s, b])))
                    rec.log(f"{base}/tip_path",
                            rr.LineStrips3D([tip[s, b]], radii=0.003 if not ghost else 0.002,
                                            colors=[policy_rgba8(policy, 0.9 if not ghost else 0.4)],
                                            labels=[f"{label} seed {ids[s]} #{b}" + (" x_hat" if ghost else "")],
                                            show_labels=False), static=True)
        line = dict(names=label, colors=[policy_rgba8(policy, 0.8)], widths=1.5)
        for s in range(x.shape[0]):
            for b in range(B):
                path = f"signals/u/{pol}/seed{ids[s]}/b{b}"
                self._style_once(rec, path, **line)
                rec.send(path, t_u, rr.Scalars.columns(scalars=_nan_if_not_finite(u[s, b])))
                for k, name in enumerate(self._cp.state_names):
                    path = f"signals/{name}/{pol}/seed{ids[s]}/b{b}"
                    self._style_once(rec, path, **line)
                    rec.send(path, t_x, rr.Scalars.columns(scalars=_nan_if_not_finite(x[s, b, :, k])))
                    if xhat is not None:
                        self._style_once(rec, path + "/xhat", names=label, colors=[policy_rgba8(policy, 0.3)],
                                         widths=1.0)
                        rec.send(path + "/xhat", t_x, rr.Scalars.columns(scalars=_nan_if_not_finite(xhat[s, b, :, k])))
        self.flush()

    def log_mismatch(self, rows: list[dict], swept: list[str]) -> None:
        """Log certificate margin, cost and rates over a model-mismatch sweep.

        ``rows``: as in ``mismatch.json`` (``policy``, ``seed``, ``params`` {NAME: scale}, ``certified``,
        ``stability_margin``, ``eval_cost``, ``collision_rate``, ``goal_rate``, ``diverged``); ``swept``: the
        swept parameter names. For each swept parameter and class, the mean over seeds and one curve per seed
        per quantity (log10 or a fixed range as :data:`PLOT_SCALE` says) on the ``scale_pct`` timeline
        (scale x 100, 100 = the MJCF value; ``grid_index`` when scales are not distinct at 1 %). With several
        swept parameters, each curve is a slice at fixed values of the others (entity suffix
        ``at_{other}_{pct}pct``).
        """
        swept = list(swept)
        if not rows or not swept:
            return
        scales = sorted({float(r["params"][p]) for r in rows for p in swept})
        pct = {s: int(round(100 * s)) for s in scales}
        if len(set(pct.values())) < len(scales):
            self._mismatch_timeline = "grid_index"
            pct = {s: i for i, s in enumerate(scales)}
        tl = self._mismatch_timeline
        for param in swept:
            others = [o for o in swept if o != param]
            groups: dict[tuple, list] = {}
            for r in rows:
                key = (str(r["policy"]), tuple(float(r["params"][o]) for o in others))
                groups.setdefault(key, []).append(r)
            for (policy, other_vals), grp in groups.items():
                xs = sorted({float(r["params"][param]) for r in grp})
                seeds = list(dict.fromkeys(r.get("seed", 0) for r in grp))
                index = [rr.TimeColumn(tl, sequence=[pct[v] for v in xs])]
                suffix = "".join(f"/at_{_part(o)}_{pct[v]}{'pct' if tl == 'scale_pct' else ''}"
                                 for o, v in zip(others, other_vals))
                for q in MISMATCH_QUANTITIES:
                    if not any(q in r for r in grp):
                        continue
                    self._note(mismatch=(q, param))
                    table = np.full((len(xs), len(seeds)), np.nan)
                    for r in grp:
                        if r.get(q) is not None:
                            table[xs.index(float(r["params"][param])), seeds.index(r.get("seed", 0))] = float(r[q])
                    base = f"mismatch/{_part(_plotted(q))}/{_part(param)}/{_part(policy)}{suffix}"
                    self._log_curves(base, policy, index, table, seeds, _scale(q))
        self.flush()
