"""The Rerun recording of ``youla identify``: measured and predicted states of the identification windows.

One small file, ``DIR/recording.rrd`` (rerun-sdk 0.41). Entity paths::

    identify/{p|p_dot|theta|theta_dot}/measured     Scalars on sim_time: the measured states of episode 0
    identify/{...}/nominal, identify/{...}/identified   each window's prediction from its measured first
                                                    sample (NaN between windows, so windows are not joined)
    identify/result                                 TextDocument: identified.json, static

Timeline ``sim_time`` (duration, seconds).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr

from viz._style import STATE_NAMES


def identification_recording(path, result: dict, t: np.ndarray, measured: np.ndarray,
                             predictions: dict[str, np.ndarray]) -> Path:
    """Write the recording: ``t`` shape ``(N,)`` [s]; ``measured`` shape ``(N, 4)``; ``predictions``:
    ``{name: array (N, 4)}`` with NaN where a name predicts nothing; ``result``: identified.json's object."""
    path = Path(path)
    rec = rr.RecordingStream("youla_identify")
    rec.save(path)
    try:
        times = rr.TimeColumn("sim_time", duration=np.asarray(t, float))
        for k, name in enumerate(STATE_NAMES):
            series = {"measured": measured, **predictions}
            for label, arr in series.items():
                rec.send_columns(f"identify/{name}/{label}", indexes=[times],
                                 columns=rr.Scalars.columns(scalars=np.asarray(arr, float)[:, k]))
        rec.log("identify/result", rr.TextDocument(f"```json\n{json.dumps(result, indent=1)}\n```",
                                                  media_type=rr.MediaType.MARKDOWN), static=True)
    finally:
        rec.flush()
        rec.disconnect()
    return path
