"""The Rerun recording of ``youla identify``: the identified scales and the models' predictions of the data.

One file, ``DIR/recording.rrd`` (rerun-sdk 0.41), one recording (application ``youla_identify``) with one
stored default blueprint that opens on ``sim_time`` (a duration [s] along episode 0), the timeline every
time-series view is logged on (``viz/recording.py`` says why a recording keeps to one timeline):

    tab "Identification"
      scales/{param}/{identified|std_low|std_high|true}   per parameter, the identified scale (1 = the MJCF
                              value), identified -/+ 1 std and the true scale, each a constant line over the
                              episode (the fit uses all the data); the view's y range holds all of them
      states/{p|p_dot|theta|theta_dot}/{measured|nominal|identified}   the measured states (dots), and each
                              model's prediction of each window from its measured first sample (lines, NaN
                              between windows)
      log10_error/{...}/{nominal|identified}   log10 |prediction - measured|: the error before and after the
                              identification, on one log scale however far apart the two are
    tab "Run"
      run/result, run/versions, run/mjcf   TextDocuments, static: the table and identified.json, the software,
                              the identified MJCF

Legends list each series family once (measured, nominal model, identified model; identified, identified
+/- 1 std, true): every curve of a family has its name and colour. The five scale views share one legend,
the first's; each title holds the identified scale, and its y range the identified scale +/- 1 std and the
true scale (:func:`scale_range`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from youla_viz._style import STATE_NAMES, STATE_UNITS
from youla_viz.recording import _nan_if_not_finite, _part, _Recording, _transform, log_versions_and_mjcf, run_tab

APPLICATION_ID = "youla_identify"
# Name and colour (8-bit RGBA) of each series family; the measured dots light grey on the viewer's dark theme.
FAMILIES = {"measured": ("measured", [200, 200, 200, 255]), "nominal": ("nominal model", [31, 119, 180, 255]),
            "identified": ("identified model", [214, 39, 40, 255]), "scale": ("identified", [214, 39, 40, 255]),
            "true": ("true", [44, 160, 44, 255]),
            "std": ("identified ± 1 std", [214, 39, 40, 110])}


def scale_range(scale: float, std: float, true: float | None) -> tuple[float, float]:
    """The y range [scale factor] of a parameter's view: the identified scale -/+ 1 std (where finite) and the
    true scale, with a margin of a quarter of their spread and at least 0.1 % of the scale either side."""
    pts = [scale] + ([scale - std, scale + std] if math.isfinite(std) else []) + ([true] if true is not None else [])
    lo, hi = min(pts), max(pts)
    pad = max(0.25 * (hi - lo), 1e-3 * abs(scale))
    return lo - pad, hi + pad


def _scale_title(name: str, result: dict) -> str:
    """Short enough for a fifth of the window: the std and the true scale are lines of the view (and
    numbers in the Run tab)."""
    s = result["scales"][name]
    if name in result["fixed"]:
        return f"{name}: fixed at {s:.4g}"
    return f"{name}: {s:.4g}" if result["identifiable"][name] else f"{name}: not identifiable"


def identification_recording(path, result: dict, t: np.ndarray, measured: np.ndarray,
                             predictions: dict[str, np.ndarray], *, report: str = "", mjcf_path=None) -> Path:
    """Write the recording (module docstring) and return its path.

    ``t`` shape ``(N,)`` [s]; ``measured`` shape ``(N, 4)`` (p [m], p_dot [m/s], theta [rad], theta_dot
    [rad/s]); ``predictions``: ``{"nominal": array (N, 4), "identified": array (N, 4)}``, NaN where a model
    predicts nothing; ``result``: identified.json's object (``scales``, ``std``, ``identifiable``, ``fixed``
    and ``true``, null when unknown, are drawn); ``report``: markdown shown above the JSON; ``mjcf_path``: the
    MJCF shown in the Run tab (the identified one).
    """
    path = Path(path)
    t = np.asarray(t, float)
    measured = np.asarray(measured, float)
    params = list(result["scales"])
    true = result.get("true") or {}
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = _Recording(APPLICATION_ID, path, None, f"youla identify: {path.parent.name}", _blueprint(result))
    try:
        def send(entity, family, times, values, *, width=1.5):
            name, colour = FAMILIES[family]
            style = (rr.SeriesPoints(names=name, colors=[colour], markers="circle", marker_sizes=width)
                     if family == "measured" else rr.SeriesLines(names=name, colors=[colour], widths=width))
            rec.log(entity, style, static=True)
            rec.send(entity, [rr.TimeColumn("sim_time", duration=times)], rr.Scalars.columns(scalars=values))

        ends = t[[0, -1]]  # a scale is one number for the whole episode: a constant line over it
        for name in params:
            s, std = float(result["scales"][name]), float(result["std"][name])
            base = f"identify/scales/{_part(name)}"
            send(f"{base}/identified", "scale", ends, np.full(2, s), width=2.5)
            if math.isfinite(std) and std > 0:
                send(f"{base}/std_low", "std", ends, np.full(2, s - std))
                send(f"{base}/std_high", "std", ends, np.full(2, s + std))
            if name in true:
                send(f"{base}/true", "true", ends, np.full(2, float(true[name])))
        for k, state in enumerate(STATE_NAMES):
            send(f"identify/states/{state}/measured", "measured", t, _nan_if_not_finite(measured[:, k]), width=2.5)
            for model, pred in predictions.items():
                pred = np.asarray(pred, float)[:, k]
                send(f"identify/states/{state}/{_part(model)}", model, t, _nan_if_not_finite(pred))
                send(f"identify/log10_error/{state}/{_part(model)}", model, t,
                     _transform(np.abs(pred - measured[:, k]), "log10"))
        text = f"{report}\n\n```json\n{json.dumps(result, indent=1)}\n```"
        rec.log("run/result", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
        if mjcf_path is not None:
            log_versions_and_mjcf(rec.log, mjcf_path)
    finally:
        rec.close()
    return path


def _blueprint(result: dict) -> rrb.Blueprint:
    """Tab "Identification" (a row of scales over the states and the log10 errors) and tab "Run"."""
    true = result.get("true") or {}
    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=True)
    # The scale views share their three families: the first view's legend explains the row.
    scales = [rrb.TimeSeriesView(name=_scale_title(n, result), origin=f"/identify/scales/{_part(n)}",
                                 plot_legend=legend if i == 0 else rrb.PlotLegend(visible=False),
                                 axis_y=rrb.ScalarAxis(range=scale_range(result["scales"][n], result["std"][n],
                                                                         true.get(n)), zoom_lock=False))
              for i, n in enumerate(result["scales"])]
    states = [rrb.TimeSeriesView(name=f"{s} [{u}]", origin=f"/identify/states/{s}", plot_legend=legend)
              for s, u in zip(STATE_NAMES, STATE_UNITS)]
    errors = [rrb.TimeSeriesView(name=f"log10 |{s} error| [{u}]", origin=f"/identify/log10_error/{s}",
                                 plot_legend=legend)
              for s, u in zip(STATE_NAMES, STATE_UNITS)]
    main = rrb.Vertical(rrb.Horizontal(*scales), rrb.Horizontal(*states), rrb.Horizontal(*errors),
                        name="Identification")
    return rrb.Blueprint(rrb.Tabs(main, run_tab("result", "/run/result"), active_tab=0),
                         rrb.TimePanel(timeline="sim_time"), rrb.SelectionPanel(state="collapsed"),
                         auto_views=False)
