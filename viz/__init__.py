"""Looking at results: Rerun recordings (``youla_viz.recording``, needs rerun-sdk) and PNG figures (``youla_viz.figures``).

Names are imported lazily, so that ``import youla_viz.figures`` works on machines without rerun-sdk.
"""

_EXPORTS = {
    "RunRecording": "youla_viz.recording",
    "software_versions": "youla_viz.recording",
    "tip_paths": "youla_viz.figures",
    "training_curves": "youla_viz.figures",
    "mismatch_figures": "youla_viz.figures",
    "prediction_error_figure": "youla_viz.figures",
    "identification_recording": "youla_viz.identify_recording",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'viz' has no attribute {name!r}")
