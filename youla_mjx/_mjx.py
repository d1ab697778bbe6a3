"""The one place ``mujoco.mjx`` is imported.

MJX prints ``Failed to import warp`` (and ``... mujoco_warp``) on stdout when its optional Warp backend is
not installed. This project uses MJX's JAX backend only, and a command's stdout carries that command's own
output (JSON, tables), so the import runs with stdout captured; what it printed goes to the debug log.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys

if "mujoco.mjx" in sys.modules:
    from mujoco import mjx
else:
    _printed = io.StringIO()
    with contextlib.redirect_stdout(_printed):
        from mujoco import mjx
    if _printed.getvalue():
        logging.getLogger(__name__).debug("import mujoco.mjx printed: %s", _printed.getvalue().strip())
    del _printed

__all__ = ["mjx"]
