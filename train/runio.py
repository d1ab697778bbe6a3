"""Files of a run folder: resolved config, atomic checkpoints, summary. Applications only (not the library).

Layout of ``DIR``::

    config.json                 the resolved configuration (a re-run with the same DIR must match it)
    checkpoints/{policy}.ckpt   one file per class: header JSON + equinox-serialised TrainState
    summary.json, table.md      results (written at the end)
    rollouts.npz                held-out rollouts shown in figures/recordings
    recording.rrd, figures/     (viz)

Every file is written to a temporary file in the same folder, fsynced and renamed over the old one, so a
crash or a full disk leaves the last good file intact.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from pathlib import Path

import equinox as eqx
import numpy as np

CKPT_MAGIC = b"YOULA_MJX_CKPT 1\n"


class RunFolderError(ValueError):
    """The output folder cannot be used (another run's files, corrupted or foreign checkpoints)."""


def atomic_write(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _clean(obj):
    """JSON-safe: numpy to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path, obj) -> None:
    atomic_write(path, (json.dumps(_clean(obj), indent=1) + "\n").encode())


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise RunFolderError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None


def claim_folder(out: Path, config: dict) -> bool:
    """Make ``out`` this run's folder. Returns True when it already held this run (resume).

    Refuses (``RunFolderError``) a folder holding another configuration's run, naming the first field that
    differs, so nothing of it is overwritten.
    """
    out = Path(out)
    cfg_path = out / "config.json"
    want = _clean(config)
    if cfg_path.exists():
        have = read_json(cfg_path)
        if have != want:
            keys = sorted(set(have) | set(want))
            diff = next((k for k in keys if have.get(k) != want.get(k)), "?")
            raise RunFolderError(
                f"{out} holds another run (config field '{diff}': {have.get(diff)!r} there, {want.get(diff)!r} "
                f"now); use another --out, or remove that folder to start over")
        return True
    if out.exists() and any(out.iterdir()):
        raise RunFolderError(f"{out} is not empty and holds no youla_mjx run (no config.json); use another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json(cfg_path, want)
    return False


def save_checkpoint(path: Path, state, header: dict) -> None:
    """Header JSON (epoch, history, policy, n_params, ...) + the TrainState leaves, in one atomic file."""
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, state)
    head = json.dumps(_clean(header)).encode()
    atomic_write(path, CKPT_MAGIC + len(head).to_bytes(8, "little") + head + buf.getvalue())


def load_checkpoint(path: Path, template, expect: dict):
    """Load a checkpoint into ``template`` (same pytree structure). Returns ``(state, header)``.

    ``expect``: header fields that must match (policy, n_params, config); mismatch or a truncated/corrupted
    file raises ``RunFolderError`` and leaves the file as it is.
    """
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(CKPT_MAGIC) or len(data) < len(CKPT_MAGIC) + 8:
        raise RunFolderError(f"{path}: not a youla_mjx checkpoint (bad magic); move it away to start over")
    n = int.from_bytes(data[len(CKPT_MAGIC):len(CKPT_MAGIC) + 8], "little")
    start = len(CKPT_MAGIC) + 8
    try:
        header = json.loads(data[start:start + n])
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise RunFolderError(f"{path}: corrupted checkpoint header (truncated?)") from None
    for k, v in expect.items():
        if _clean(header.get(k)) != _clean(v):
            raise RunFolderError(f"{path}: checkpoint of another run ({k}: {header.get(k)!r} in the file, "
                                 f"{v!r} expected)")
    try:
        state = eqx.tree_deserialise_leaves(io.BytesIO(data[start + n:]), template)
    except Exception as err:  # equinox/numpy raise various errors on short or foreign data
        raise RunFolderError(f"{path}: corrupted or foreign checkpoint ({type(err).__name__}: "
                             f"{str(err).splitlines()[0] if str(err) else ''})") from None
    return state, header
