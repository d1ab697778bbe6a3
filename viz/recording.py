"""Rerun recordings of a run: the MJCF scene, training curves, animated rollouts, mismatch sweeps.

One :class:`RunRecording` per ``youla train`` / ``compare`` / ``mismatch`` run writes ``DIR/recording.rrd``
(rerun-sdk 0.41) with a default blueprint stored in the file, and optionally streams the same recording to a
viewer on this machine. All policy classes and seeds of a run share one recording, so their curves overlay in
one time-series view per metric. Only ``viz/`` imports rerun; the trainer reaches this class through the
progress callback that the CLI wires up.

Entity paths (the grouping each blueprint view selects is the first path components, because view contents
accept only a trailing ``/**``)::

    world                                      view coordinates (right-handed, z up), static
    world/scene/geoms/{geom}                   world geoms of the MJCF (the rail), static
    world/scene/sites/{site}                   world sites of the MJCF (obstacles, goal), static
    world/scene/safety/{obstacle}              safety ring, radius R + eps_safe in the x-z plane, static
    world/scene/goal_marker                    labelled point at the task's goal, static
    world/rollouts/{policy}/seed{s}/b{b}/cart            Transform3D on sim_time + the cart's geoms (static)
    world/rollouts/{policy}/seed{s}/b{b}/cart/pole       Transform3D on sim_time + the pole's geoms and tip
    world/rollouts/{policy}/seed{s}/b{b}/tip_path        LineStrips3D of the tip, static
    world/rollouts/{policy}/seed{s}/b{b}/estimate/...    the same for the observer estimate x_hat (Youla)
    signals/{u|p|p_dot|theta|theta_dot}/{policy}/seed{s}/b{b}[/xhat]   Scalars on sim_time (x_hat beside x)
    {metric}/{policy}/seed{s}                  e.g. train/loss/youla/seed0, eval/cost/...: Scalars on epoch
    mismatch/{quantity}/{param}/{policy}/seed{s}[/at_{other}_{pct}pct]  Scalars on scale_pct
    run/config, run/versions, run/mjcf         TextDocuments, static

Timelines: ``epoch`` (sequence) for training and evaluation metrics; ``sim_time`` (duration, seconds) for
rollouts; ``scale_pct`` (sequence: the swept parameter's scale in percent of its MJCF value, 100 = nominal)
for mismatch sweeps, or ``grid_index`` (position in the sorted grid) when the scales are not distinct at 1 %
resolution. The time panel selects one timeline for every view, so the blueprint starts on ``epoch`` (train,
compare) or ``scale_pct`` (mismatch) and the rollout tabs say that they animate on ``sim_time``.

Default blueprint (stored in the file): tabs "Training (timeline: epoch)" (one time-series view per metric,
all classes and seeds overlaid, coloured by class), "Rollouts (timeline: sim_time)" (a tab with every class,
then one per class: a 3D view of the scene seen from -y beside u and the four states, x_hat overlaid), a
"Mismatch" grid once a sweep is logged, and "Run" (config, versions, MJCF). When a class, metric or swept
parameter appears that the blueprint lacks, the blueprint is sent again; the last one sent is the default.

Non-finite metric values (a diverged loss) are logged as NaN, i.e. a gap in the curve, so that one inf does
not flatten the y axis of every other curve.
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

from viz._style import STATE_NAMES, STATE_UNITS, ordered, policy_label, policy_rgba8
from youla_mjx import aot

DEFAULT_METRICS = ("train/loss", "train/grad_norm", "eval/cost", "eval/collision_rate", "eval/goal_rate")
MISMATCH_QUANTITIES = ("stability_margin", "eval_cost", "collision_rate", "goal_rate", "certified", "diverged")
SIGNALS = ("u",) + STATE_NAMES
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


def _policies_from_config(config: dict) -> list[str]:
    p = config.get("policies") if isinstance(config, dict) else None
    if isinstance(p, str):
        return [s for s in (x.strip() for x in p.split(",")) if s]
    if isinstance(p, (list, tuple)):
        return [str(x) for x in p]
    if isinstance(config, dict) and isinstance(config.get("policy"), str):
        return [config["policy"]]
    return []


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

class RunRecording:
    """A run's Rerun recording: headless ``.rrd`` file, optionally also streamed to a loopback viewer.

    ``path``: the ``.rrd`` file to write (parent folders are created); ``config``: the resolved configuration
    (logged as JSON text); ``cartpole``: a :class:`youla_mjx.model.CartPole` whose MJCF the scene is built from;
    ``kind``: ``"train"``, ``"compare"`` or ``"mismatch"`` (picks the timeline the blueprint opens on);
    ``connect``: a loopback viewer address (``rerun+http://127.0.0.1:9876/proxy``) to stream to as well;
    ``spawn``: start a native viewer (bound to 127.0.0.1:``spawn_port``) and stream to it. Neither happens
    unless asked. ``policies``: classes expected in the run (default: ``config["policies"]``), so that the
    blueprint has their views from the start; classes first seen later are added by re-sending the blueprint.
    ``max_rollouts``: rollouts per seed that :meth:`log_rollouts` keeps.

    Every ``log_*`` call flushes the file, so a run killed between calls leaves a readable recording (without
    the footer that :meth:`close` writes: read it with ``RrdReader(path).stream()``).
    """

    def __init__(self, path, *, config: dict, cartpole, kind: str = "compare", connect: str | None = None,
                 spawn: bool = False, application_id="youla_mjx", policies=None, spawn_port: int = 9876,
                 max_rollouts: int = 4):
        if connect and spawn:
            raise ValueError("pass either connect (an existing viewer) or spawn (a new one), not both")
        self.path = Path(path)
        self.kind = kind
        self.max_rollouts = int(max_rollouts)
        self._cp = cartpole
        self._policies = ordered(dict.fromkeys(list(policies or _policies_from_config(config))))
        self._metrics = list(DEFAULT_METRICS) if kind != "mismatch" else []
        self._mismatch_views: list[tuple[str, str]] = []
        self._mismatch_timeline = "scale_pct"
        self._styled: set[str] = set()
        self._closed = False
        self._body_paths = self._kinematic_paths(cartpole.mj)

        # Check the viewer address before anything is written, so that a bad flag leaves no file behind.
        url = _spawn_viewer(spawn_port) if spawn else (loopback_url(connect) if connect else None)
        if url is not None:
            probe(url, timeout=5.0 if spawn else 1.0, spawned=spawn)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        recording_id = str(uuid.uuid4())
        self._file = rr.RecordingStream(application_id, recording_id=recording_id)
        blueprint = self._blueprint()
        self._file.save(self.path, default_blueprint=blueprint)
        self._viewer = None
        if url is not None:
            # A second stream with the same recording id: the file never waits on (or fails with) the viewer.
            self._viewer = rr.RecordingStream(application_id, recording_id=recording_id)
            self._viewer.connect_grpc(url, default_blueprint=blueprint)
        for rec in self._streams:
            rec.send_recording_name(f"youla {kind}: {self.path.parent.name}")
        self._log_static(config)
        self.flush()

    # -- plumbing ----------------------------------------------------------------------------------------

    @property
    def _streams(self):
        return [self._file] if self._viewer is None else [self._file, self._viewer]

    def _log(self, path, *archetypes, static=False):
        for rec in self._streams:
            rec.log(path, *archetypes, static=static)

    def _send(self, path, indexes, columns):
        for rec in self._streams:
            rec.send_columns(path, indexes=indexes, columns=columns)

    def _style_once(self, path, **series_lines):
        if path not in self._styled:
            self._styled.add(path)
            self._log(path, rr.SeriesLines(**series_lines), static=True)

    def flush(self) -> None:
        """Write everything logged so far to the file (the viewer stream is not waited on)."""
        self._file.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        """Flush, write the file footer and disconnect the viewer; later calls do nothing."""
        if self._closed:
            return
        self._closed = True
        self._file.flush()
        self._file.disconnect()
        if self._viewer is not None:
            try:
                self._viewer.flush(timeout_sec=5.0)
            except Exception as err:  # a viewer that went away must not fail the run
                warnings.warn(f"Rerun viewer stream: {err}", stacklevel=2)
            self._viewer.disconnect()

    # -- blueprint ---------------------------------------------------------------------------------------

    def _blueprint(self) -> rrb.Blueprint:
        """Tabs: training metrics, rollouts (all classes, then one tab per class), mismatch, run info."""
        tabs = []
        if self._metrics:
            metric_views = [rrb.TimeSeriesView(name=m, origin=f"/{_path(m)}") for m in self._metrics]
            tabs.append(rrb.Grid(*metric_views, name="Training (timeline: epoch)"))
        rollout_tabs = [rrb.Horizontal(self._scene_view(None), rrb.Vertical(*self._signal_views(None)),
                                       column_shares=[3, 2], name="all classes")]
        for p in self._policies:
            rollout_tabs.append(rrb.Horizontal(self._scene_view(p), rrb.Vertical(*self._signal_views(p)),
                                               column_shares=[3, 2], name=policy_label(p)))
        tabs.append(rrb.Tabs(*rollout_tabs, name="Rollouts (timeline: sim_time)"))
        active = 0
        if self._mismatch_views:
            tl = self._mismatch_timeline
            if self.kind == "mismatch":
                active = len(tabs)
            tabs.append(rrb.Grid(*[rrb.TimeSeriesView(name=f"{q} vs {param} ({tl})",
                                                      origin=f"/mismatch/{_part(q)}/{_part(param)}")
                                   for q, param in self._mismatch_views], name=f"Mismatch (timeline: {tl})"))
        tabs.append(rrb.Horizontal(rrb.TextDocumentView(name="config", origin="/run/config"),
                                   rrb.Vertical(rrb.TextDocumentView(name="versions", origin="/run/versions"),
                                                rrb.TextDocumentView(name="MJCF", origin="/run/mjcf")),
                                   name="Run"))
        first = self._mismatch_timeline if self.kind == "mismatch" else "epoch"
        return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active), rrb.TimePanel(timeline=first),
                             rrb.SelectionPanel(state="collapsed"), auto_views=False)

    @staticmethod
    def _signal_views(policy):
        """u and the four states over sim_time, for one class (legend on) or all classes (policy None)."""
        return [rrb.TimeSeriesView(name=f"{s} [{unit}]" + (f" ({policy_label(policy)})" if policy else ""),
                                   origin=f"/signals/{s}" + (f"/{_part(policy)}" if policy else ""),
                                   plot_legend=rrb.PlotLegend(visible=policy is not None))
                for s, unit in zip(SIGNALS, ("N",) + STATE_UNITS)]

    def _scene_view(self, policy):
        """The 3D scene seen from -y (the x-z plane of the task), with one class's rollouts or all of them."""
        name = policy_label(policy) if policy else "all classes"
        task = self._cp.task
        xs = np.concatenate([task.obstacles[:, 0], [task.goal[0]]])
        zs = np.concatenate([task.obstacles[:, 1], [task.goal[1]]])
        cx, cz = 0.5 * (xs.min() + xs.max()), 0.5 * (zs.min() + zs.max())
        span = max(xs.max() - xs.min(), 1.0) + 1.0
        eye = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=[cx, -1.6 * span, cz + 0.2],
                                look_target=[cx, 0.0, cz], eye_up=[0.0, 0.0, 1.0])
        contents = [f"+ /{_SCENE_ROOT}/**", f"+ /{_ROLLOUT_ROOT}/{_part(policy)}/**"] if policy else ["+ /world/**"]
        return rrb.Spatial3DView(name=name, origin="/world", contents=contents, eye_controls=eye,
                                 line_grid=rrb.LineGrid3D(visible=False))

    def _refresh_blueprint(self) -> None:
        """Re-send the default blueprint after new classes/metrics appeared (the last one in the file wins)."""
        bp = self._blueprint()
        for rec in self._streams:
            rec.send_blueprint(bp, make_active=True, make_default=True)

    def _note(self, *, policy=None, metric=None, mismatch=None) -> bool:
        changed = False
        if policy is not None and policy not in self._policies:
            self._policies = ordered(self._policies + [policy])
            changed = True
        if metric is not None and metric not in self._metrics:
            self._metrics.append(metric)
            self._metrics = sorted(self._metrics, key=lambda m: (not m.startswith("train/"), not m.startswith("eval/"),
                                                                 self._metric_rank(m)))
            changed = True
        if mismatch is not None and mismatch not in self._mismatch_views:
            self._mismatch_views.append(mismatch)
            changed = True
        return changed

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

    def _log_static(self, config: dict) -> None:
        cp = self._cp
        mj = cp.mj
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for g in range(mj.ngeom):
            if mj.geom_bodyid[g] != 0:
                continue
            arch = _shape_archetype(mj.geom_type[g], mj.geom_size[g], mj.geom_pos[g], mj.geom_quat[g],
                                    _rgba8(mj.geom_rgba[g]), mj.geom(g).name)
            if arch is not None:
                self._log(f"{_SCENE_ROOT}/geoms/{_part(mj.geom(g).name or f'geom{g}')}", arch, static=True)
        for s in range(mj.nsite):
            if mj.site_bodyid[s] != 0:
                continue
            name = mj.site(s).name or f"site{s}"
            arch = _shape_archetype(mj.site_type[s], mj.site_size[s], mj.site_pos[s], mj.site_quat[s],
                                    _rgba8(mj.site_rgba[s]), name)
            if arch is not None:
                self._log(f"{_SCENE_ROOT}/sites/{_part(name)}", arch, static=True)
        task = cp.task
        rings = [_circle_xz(c, task.radius + task.eps_safe) for c in task.obstacles]
        for i, ring in enumerate(rings):
            self._log(f"{_SCENE_ROOT}/safety/obstacle{i + 1}",
                      rr.LineStrips3D([ring], radii=0.004, colors=[[217, 51, 51, 160]],
                                      labels=[f"R + eps_safe = {task.radius + task.eps_safe:g} m"], show_labels=False),
                      static=True)
        self._log(f"{_SCENE_ROOT}/goal_marker",
                  rr.Points3D([[task.goal[0], 0.0, task.goal[1]]], radii=0.012, colors=[[40, 170, 40]],
                              labels=["goal"], show_labels=True), static=True)

        text = json.dumps(config, indent=2, default=str)
        self._log("run/config", rr.TextDocument(f"# {self.kind} run: resolved configuration\n\n```json\n{text}\n```",
                                                media_type=rr.MediaType.MARKDOWN), static=True)
        versions = software_versions()
        table = "\n".join(f"| {k} | {v} |" for k, v in versions.items())
        self._log("run/versions", rr.TextDocument(f"# Software\n\n| package | version |\n|---|---|\n{table}\n\n"
                                                  f"MJCF: `{cp.path}`", media_type=rr.MediaType.MARKDOWN),
                  static=True)
        try:
            xml = Path(cp.path).read_text()
        except OSError:
            xml = f"(MJCF source {cp.path} not readable)"
        self._log("run/mjcf", rr.TextDocument(xml, media_type=rr.MediaType.TEXT), static=True)

    def _log_body_shapes(self, base: str, policy: str, *, ghost: bool) -> None:
        """Static geoms and sites of every moving body under ``base`` (ghost: translucent, class colour)."""
        mj = self._cp.mj
        tip = self._cp.body_ids["tip_site"]
        for g in range(mj.ngeom):
            b = int(mj.geom_bodyid[g])
            if b == 0:
                continue
            color = policy_rgba8(policy, 0.35) if ghost else _rgba8(mj.geom_rgba[g])
            arch = _shape_archetype(mj.geom_type[g], mj.geom_size[g], mj.geom_pos[g], mj.geom_quat[g], color)
            if arch is not None:
                self._log(f"{base}/{self._body_paths[b]}/geom_{_part(mj.geom(g).name or g)}", arch, static=True)
        for s in range(mj.nsite):
            b = int(mj.site_bodyid[s])
            if b == 0:
                continue
            color = policy_rgba8(policy, 0.35 if ghost else 1.0) if s == tip else _rgba8(mj.site_rgba[s])
            arch = _shape_archetype(mj.site_type[s], mj.site_size[s], mj.site_pos[s], mj.site_quat[s], color)
            if arch is not None:
                self._log(f"{base}/{self._body_paths[b]}/site_{_part(mj.site(s).name or s)}", arch, static=True)

    # -- kinematics --------------------------------------------------------------------------------------

    def forward_kinematics(self, x: np.ndarray):
        """MuJoCo forward kinematics of states ``x`` (..., 4) = (p, p_dot, theta, theta_dot).

        Returns ``(rel_pos, rel_quat, tip)``: each moving body's pose in its parent's frame, dicts body id ->
        arrays (..., 3) [m] and (..., 4) (w, x, y, z), and the tip site's world position (..., 3) [m].
        """
        cp, mj = self._cp, self._cp.mj
        flat = np.asarray(x, dtype=np.float64).reshape(-1, 4)
        d = mujoco.MjData(mj)
        nb = mj.nbody
        xpos = np.empty((len(flat), nb, 3))
        xquat = np.empty((len(flat), nb, 4))
        tip = np.empty((len(flat), 3))
        ip, ih = cp.qpos_adr
        tip_id = cp.body_ids["tip_site"]
        for k, (p, _, th, _) in enumerate(flat):
            d.qpos[:] = mj.qpos0
            d.qpos[ip], d.qpos[ih] = p, th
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

    def _log_metrics(self, policy: str, epochs, metrics: dict, seeds) -> None:
        epochs = np.asarray(epochs, dtype=np.int64).reshape(-1)
        changed = self._note(policy=policy)
        index = [rr.TimeColumn("epoch", sequence=epochs)]
        for name, values in metrics.items():
            v = np.asarray(values, dtype=np.float64)
            v = v[:, None] if v.ndim == 1 else v
            if v.ndim != 2 or v.shape[0] != len(epochs):
                raise ValueError(f"metric {name!r}: expected shape ({len(epochs)}, n_seeds), got {np.shape(values)}")
            changed |= self._note(metric=name)
            ids = list(seeds) if seeds is not None else list(range(v.shape[1]))
            for s in range(v.shape[1]):
                path = f"{_path(name)}/{_part(policy)}/seed{ids[s]}"
                self._style_once(path, colors=[policy_rgba8(policy)], names=f"{policy_label(policy)} seed {ids[s]}",
                                 widths=1.5)
                self._send(path, index, rr.Scalars.columns(scalars=_nan_if_not_finite(v[:, s])))
        if changed:
            self._refresh_blueprint()
        self.flush()

    def log_training(self, policy: str, epochs: np.ndarray, metrics: dict[str, np.ndarray], seeds=None) -> None:
        """Log a chunk of consecutive epochs of training metrics for every seed of one class.

        ``epochs``: shape ``(E,)``, int; ``metrics``: name -> shape ``(E, S)`` (e.g. ``train/loss``,
        ``train/grad_norm``); ``seeds``: the S seed ids for the entity paths (default ``0..S-1``). One entity
        ``{metric}/{policy}/seed{s}`` per curve on the ``epoch`` timeline; flushed before returning.
        """
        self._log_metrics(policy, epochs, metrics, seeds)

    def log_eval(self, policy: str, epochs: np.ndarray, metrics: dict[str, np.ndarray], seeds=None) -> None:
        """Like :meth:`log_training`, for held-out metrics (``eval/cost``, ``eval/collision_rate``, ...)."""
        self._log_metrics(policy, epochs, metrics, seeds)

    def log_rollouts(self, policy: str, t: np.ndarray, x: np.ndarray, u: np.ndarray, xhat: np.ndarray | None = None,
                     seeds=None) -> None:
        """Log held-out rollouts of one class, animated on the ``sim_time`` timeline.

        ``t``: shape ``(N+1,)`` [s]; ``x``: ``(S, B, N+1, 4)`` states (p [m], p_dot [m/s], theta [rad],
        theta_dot [rad/s]); ``u``: ``(S, B, N)`` [N], held over each sample interval; ``xhat``: like ``x``, the
        observer estimate of the Youla classes, or None; ``seeds``: the S seed ids. The first
        ``max_rollouts`` rollouts of each seed are logged: body transforms from MuJoCo forward kinematics of the
        MJCF, the tip path, u and the states (x_hat beside x). Call once per class.
        """
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        if x.ndim != 4 or x.shape[2] != len(t) or x.shape[3] != 4:
            raise ValueError(f"x: expected shape (S, B, {len(t)}, 4), got {x.shape}")
        n_u = u.shape[2]
        if u.shape[:2] != x.shape[:2] or n_u not in (len(t) - 1, len(t)):
            raise ValueError(f"u: expected shape {x.shape[:2] + (len(t) - 1,)}, got {u.shape}")
        if xhat is not None:
            xhat = np.asarray(xhat, dtype=np.float64)
            if xhat.shape != x.shape:
                raise ValueError(f"xhat: expected shape {x.shape}, got {xhat.shape}")
        B = min(x.shape[1], self.max_rollouts)
        ids = list(seeds) if seeds is not None else list(range(x.shape[0]))
        changed = self._note(policy=policy)
        pol = _part(policy)
        t_x = [rr.TimeColumn("sim_time", duration=t)]
        t_u = [rr.TimeColumn("sim_time", duration=t[:n_u])]
        estimates = [(x[:, :B], "", False)] + ([(xhat[:, :B], "/estimate", True)] if xhat is not None else [])
        for states, sub, ghost in estimates:
            rel_pos, rel_quat, tip = self.forward_kinematics(states)
            for s in range(x.shape[0]):
                for b in range(B):
                    base = f"{_ROLLOUT_ROOT}/{pol}/seed{ids[s]}/b{b}{sub}"
                    self._log_body_shapes(base, policy, ghost=ghost)
                    for body, bpath in self._body_paths.items():
                        self._send(f"{base}/{bpath}", t_x,
                                   rr.Transform3D.columns(translation=rel_pos[body][s, b],
                                                          quaternion=_xyzw(rel_quat[body][s, b])))
                    label = f"{policy_label(policy)} seed {ids[s]} #{b}" + (" x_hat" if ghost else "")
                    self._log(f"{base}/tip_path",
                              rr.LineStrips3D([tip[s, b]], radii=0.003 if not ghost else 0.002,
                                              colors=[policy_rgba8(policy, 0.9 if not ghost else 0.4)],
                                              labels=[label], show_labels=False), static=True)
        for s in range(x.shape[0]):
            for b in range(B):
                tag = f"{policy_label(policy)} seed {ids[s]} #{b}"
                path = f"signals/u/{pol}/seed{ids[s]}/b{b}"
                self._style_once(path, colors=[policy_rgba8(policy)], names=tag, widths=1.5)
                self._send(path, t_u, rr.Scalars.columns(scalars=_nan_if_not_finite(u[s, b])))
                for k, name in enumerate(STATE_NAMES):
                    path = f"signals/{name}/{pol}/seed{ids[s]}/b{b}"
                    self._style_once(path, colors=[policy_rgba8(policy)], names=tag, widths=1.5)
                    self._send(path, t_x, rr.Scalars.columns(scalars=_nan_if_not_finite(x[s, b, :, k])))
                    if xhat is not None:
                        self._style_once(path + "/xhat", colors=[policy_rgba8(policy, 0.55)], names=tag + " x_hat",
                                         widths=1.0)
                        self._send(path + "/xhat", t_x,
                                   rr.Scalars.columns(scalars=_nan_if_not_finite(xhat[s, b, :, k])))
        if changed:
            self._refresh_blueprint()
        self.flush()

    def log_mismatch(self, rows: list[dict], swept: list[str]) -> None:
        """Log certificate margin, cost and rates over a model-mismatch sweep.

        ``rows``: as in ``mismatch.json`` (``policy``, ``seed``, ``params`` {NAME: scale}, ``certified``,
        ``stability_margin``, ``eval_cost``, ``collision_rate``, ``goal_rate``, ``diverged``); ``swept``: the
        swept parameter names. For each swept parameter, one curve per (quantity, policy, seed) on the
        ``scale_pct`` timeline (scale x 100, 100 = the MJCF value; ``grid_index`` when scales are not distinct
        at 1 %). With several swept parameters, each curve is a slice at fixed values of the others
        (entity suffix ``at_{other}_{pct}pct``).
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
        changed = False
        for param in swept:
            others = [o for o in swept if o != param]
            groups: dict[tuple, list] = {}
            for r in rows:
                key = (str(r["policy"]), r.get("seed", 0), tuple(float(r["params"][o]) for o in others))
                groups.setdefault(key, []).append(r)
            for (policy, seed, other_vals), grp in groups.items():
                changed |= self._note(policy=policy)
                grp = sorted(grp, key=lambda r: float(r["params"][param]))
                index = [rr.TimeColumn(tl, sequence=[pct[float(r["params"][param])] for r in grp])]
                suffix = "".join(f"/at_{_part(o)}_{pct[v]}{'pct' if tl == 'scale_pct' else ''}"
                                 for o, v in zip(others, other_vals))
                for q in MISMATCH_QUANTITIES:
                    if not any(q in r for r in grp):
                        continue
                    changed |= self._note(mismatch=(q, param))
                    vals = [np.nan if r.get(q) is None else float(r.get(q)) for r in grp]
                    path = f"mismatch/{_part(q)}/{_part(param)}/{_part(policy)}/seed{_part(seed)}{suffix}"
                    self._style_once(path, colors=[policy_rgba8(policy)], names=f"{policy_label(policy)} seed {seed}",
                                     widths=1.5)
                    self._send(path, index, rr.Scalars.columns(scalars=_nan_if_not_finite(vals)))
        if changed:
            self._refresh_blueprint()
        self.flush()
