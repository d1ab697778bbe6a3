"""The one place ``mujoco.mjx`` is imported, and the context the library's calls into it run in.

MJX prints ``Failed to import warp`` (and ``... mujoco_warp``) on stdout when its optional Warp backend is
not installed. This project uses MJX's JAX backend only, and a command's stdout carries that command's own
output (JSON, tables), so the import runs with stdout captured; what it printed goes to the debug log.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys

import jax

if "mujoco.mjx" in sys.modules:
    from mujoco import mjx
else:
    _printed = io.StringIO()
    with contextlib.redirect_stdout(_printed):
        from mujoco import mjx
    if _printed.getvalue():
        logging.getLogger(__name__).debug("import mujoco.mjx printed: %s", _printed.getvalue().strip())
    del _printed



def allow_rank_promotion():
    """Context around a call into MJX: MJX broadcasts arrays of different rank internally (``ximat * inert``
    in ``smooth.com_pos``, (3, 3) by (3,)), and a caller's ``jax_numpy_rank_promotion="raise"`` (the
    tests') must hold for this project's code, not fail inside MuJoCo's. It acts while tracing, so it
    wraps the call inside jitted code."""
    return jax.numpy_rank_promotion("allow")


def put_model(mj) -> "mjx.Model":
    """``mjx.put_model`` on this process's first device. MJX's own default is ``jax.devices()[0]``, the
    first device of the whole cluster: with several processes (``--distributed``) every other process would
    get a model it cannot address, and a compiled program closing over it fails to compile."""
    return mjx.put_model(mj, device=jax.local_devices()[0])


__all__ = ["mjx", "allow_rank_promotion", "put_model"]
