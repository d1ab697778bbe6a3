"""Looking at results: Rerun recordings (``viz.recording``, needs rerun-sdk) and PNG figures (``viz.figures``).

Names are imported lazily, so that ``import viz.figures`` works on machines without rerun-sdk.
"""

_EXPORTS = {
    "RunRecording": "viz.recording",
    "software_versions": "viz.recording",
    "tip_paths": "viz.figures",
    "training_curves": "viz.figures",
    "mismatch_figures": "viz.figures",
    "prediction_error_figure": "viz.figures",
    "identification_recording": "viz.identify_recording",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'viz' has no attribute {name!r}")
