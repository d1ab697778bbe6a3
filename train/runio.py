"""Files of a run folder: resolved config, atomic checkpoints, summary. Applications only (not the library).

Layout of ``DIR``::

    config.json                 the resolved configuration (a re-run with the same DIR must match it)
    checkpoints/{policy}.ckpt   one file per class: header JSON + equinox-serialised TrainState
    summary.json, table.md      results (written at the end)
    rollouts.npz                held-out rollouts shown in figures/recordings
    recording*.rrd, figures/    (viz)

Every file is written to a temporary file in the same folder, fsynced and renamed over the old one, so a
crash or a full disk leaves the last good file intact.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import importlib
import io
import json
import math
import os
import socket
import sys
import tempfile
from pathlib import Path

import numpy as np

CKPT_MAGIC = b"YOULA_MJX_CKPT 1\n"
TMP_SUFFIX = ".tmp"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # mkstemp creates 0600 files; results should be as readable as any other file


class RunFolderError(ValueError):
    """The output folder cannot be used (another run's files, corrupted or foreign checkpoints)."""


def atomic_write(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException as err:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(err, OSError) and err.filename is None:  # e.g. ENOSPC from write(): say which file
            err.filename = str(path)
        raise


def add_cache_access_times(folder: Path) -> int:
    """Give every entry of JAX's persistent compilation cache in ``folder`` that lacks one the access-time
    file that JAX's size-limited cache keeps beside it (``<key>-atime``: ``time.time_ns()``, 8 bytes little
    endian; here the entry's modification time). An unlimited cache writes none, and JAX's eviction cannot
    read a cache with entries missing them (every later write would fail with a warning). Returns how many
    were added; an entry that cannot be read or written is left as it is."""
    added = 0
    for entry in Path(folder).glob("*-cache"):
        atime = entry.with_name(entry.name[: -len("-cache")] + "-atime")
        if atime.exists():
            continue
        try:
            atime.write_bytes(entry.stat().st_mtime_ns.to_bytes(8, "little"))
            added += 1
        except OSError:
            pass
    return added


class ProgramFiles:
    """A ``youla_mjx.aot`` program store: one file per traced program, ``<folder>/<key>.jaxexport``, beside the
    persistent compilation cache. A cache, safe to delete: an unreadable file reads as missing, and a file
    that cannot be written (read-only folder, full disk) is skipped with one warning. ``max_bytes``: after a
    write, the least recently used programs (by modification time, which a read renews) are removed until
    the folder holds at most that much; the program just written is always kept."""

    SUFFIX = ".jaxexport"

    def __init__(self, folder: Path, max_bytes: int | None = None):
        self.folder = Path(folder)
        self.max_bytes = max_bytes
        self.warned = False

    def path(self, key: str) -> Path:
        return self.folder / f"{key}{self.SUFFIX}"

    def get(self, key: str) -> bytes | None:
        path = self.path(key)
        try:
            data = path.read_bytes()
        except OSError:
            return None
        try:
            os.utime(path)  # recently used: the last to be evicted
        except OSError:
            pass
        return data

    def put(self, key: str, data: bytes) -> None:
        try:
            atomic_write(self.path(key), data)
        except OSError as err:
            if not self.warned:
                self.warned = True
                print(f"youla: cannot keep traced programs in {self.folder} ({err.strerror or err}); "
                      "later runs will trace again", file=sys.stderr)
            return
        if self.max_bytes is not None:
            self.evict(keep=self.path(key))

    def evict(self, keep: Path | None = None) -> list[Path]:
        """Remove the least recently used programs until at most ``max_bytes`` are left; returns them."""
        entries = []
        for p in self.folder.glob(f"*{self.SUFFIX}"):
            try:
                st = p.stat()
            except OSError:  # removed meanwhile (another process evicting)
                continue
            entries.append((st.st_mtime_ns, p, st.st_size))
        total = sum(size for _, _, size in entries)
        removed = []
        for _, p, size in sorted(entries, key=lambda e: e[0]):
            if self.max_bytes is None or total <= self.max_bytes:
                break
            if p == keep:
                continue
            try:
                p.unlink()
            except OSError:
                continue
            total -= size
            removed.append(p)
        return removed


def program_store(compilation_cache: str | Path | None, max_mb: int | None = None) -> ProgramFiles | None:
    """The CLI's program store: ``<compilation cache>/youla_programs`` (none when the cache is off), at most
    ``max_mb`` MiB (``None``: no limit)."""
    if not compilation_cache:
        return None
    return ProgramFiles(Path(compilation_cache) / "youla_programs", max_mb * 2**20 if max_mb else None)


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
    """A JSON file of a run folder; ``RunFolderError`` naming the file when it is a folder, not UTF-8 text or
    not JSON."""
    path = Path(path)
    if path.is_dir():
        raise RunFolderError(f"{path}: a folder where a JSON file belongs; move it away or use another folder")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise RunFolderError(f"{path}: not UTF-8 text (byte {err.start}), so not a youla_mjx JSON file") from None
    except json.JSONDecodeError as err:
        raise RunFolderError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None


class FolderLock:
    """The one youla process writing a run folder holds ``<folder>/.youla.lock`` (``fcntl.flock``, released by
    the kernel when the process ends, so a killed run leaves no stale lock). A second run on the same folder
    is refused while the first is alive instead of both writing its checkpoints. Used as a context manager
    around the run (``acquire`` is called by ``claim_folder``; leaving releases it)."""

    NAME = ".youla.lock"

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.fd: int | None = None

    def acquire(self) -> None:
        if self.fd is not None:
            return
        path = self.folder / self.NAME
        fd = os.open(path, os.O_RDWR | os.O_CREAT, _FILE_MODE)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = os.read(fd, 200).decode(errors="replace").strip()
            os.close(fd)
            if err.errno in (errno.EAGAIN, errno.EACCES):
                raise RunFolderError(f"{self.folder} is in use by another youla run ({holder or 'process unknown'});"
                                     " wait for it to end, or use another --out") from None
            print(f"youla: cannot lock {path} ({err.strerror}); a second run on this folder would not be "
                  "detected", file=sys.stderr)
            return
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"process {os.getpid()} on {socket.gethostname()}\n".encode())
        except OSError as err:  # a full disk: os.write's error names no file
            os.close(fd)
            err.filename = err.filename or str(path)
            raise
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor releases the flock
            self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def plant_label(config: dict) -> str:
    """A run config's plant for a table's header: `` `mjx` ``, `` `analytic` `` or, for the analytic plant's
    sampled-data form (``analytic_form``), `` `analytic` (sampled-data form) ``."""
    form = config.get("analytic_form", "continuous")
    return f"`{config.get('plant')}`" + ("" if form == "continuous" else f" ({form}-data form)")


def differences(have, want, prefix: str = "") -> list[str]:
    """The dotted names of the fields where two JSON objects differ; inside a nested object, its fields
    (``model_content.pole_mass``), with a ``sha256`` field named only when nothing else there differs."""
    out = []
    for k in sorted(set(have) | set(want)):
        a, b = have.get(k), want.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            inner = differences(a, b, f"{prefix}{k}.")
            named = [d for d in inner if not d.endswith(".sha256")]
            out += named or inner
        else:
            out.append(f"{prefix}{k}")
    return out


def field_value(obj: dict, dotted: str):
    for part in dotted.split("."):
        obj = obj.get(part) if isinstance(obj, dict) else None
    return obj


def claim_folder(out: Path, config: dict, lock: FolderLock | None = None, ignore: tuple[str, ...] = ()) -> bool:
    """Make ``out`` this run's folder. Returns True when it already held this run (resume).

    Refuses (``RunFolderError``) a folder holding another configuration's run, naming the first field that
    differs (inside a nested object, its field), so nothing of it is overwritten. Fields named in ``ignore``
    are written but not compared (e.g. the model's path, when its content is compared). With ``lock``, takes
    it (refusing a folder another live run holds) before reading or writing anything but the lock file.
    """
    out = Path(out)
    cfg_path = out / "config.json"
    want = _clean(config)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out} is not a folder; use another --out")
    if out.is_symlink() and not out.exists():
        raise RunFolderError(f"{out} is a symbolic link that leads nowhere (dangling, or a loop); use another --out")

    def foreign() -> bool:  # a run killed while claiming the folder leaves at most a temporary config file
        return (out.exists() and not cfg_path.exists()
                and any(not _is_stale_tmp(p, cfg_path.name) and p.name != FolderLock.NAME for p in out.iterdir()))

    if foreign():
        raise RunFolderError(f"{out} is not empty and holds no youla_mjx run (no config.json); use another --out")
    out.mkdir(parents=True, exist_ok=True)
    if lock is not None:
        lock.acquire()
    if cfg_path.exists():
        have = read_json(cfg_path)
        if not isinstance(have, dict):
            raise RunFolderError(f"{cfg_path}: not a youla_mjx run configuration (a JSON {type(have).__name__}, "
                                 "not an object); use another --out")
        diffs = differences({k: v for k, v in have.items() if k not in ignore},
                             {k: v for k, v in want.items() if k not in ignore})
        if diffs:
            diff = diffs[0]
            more = f"; also differs: {', '.join(repr(k) for k in diffs[1:])}" if diffs[1:] else ""
            raise RunFolderError(
                f"{out} holds another run (config field '{diff}': {_short(field_value(have, diff))} there, "
                f"{_short(field_value(want, diff))} now{more}); use another --out, or remove that folder to start over")
        return True
    write_json(cfg_path, want)
    return False


def _is_stale_tmp(p: Path, name: str) -> bool:
    return p.name.startswith(f".{name}.") and p.name.endswith(TMP_SUFFIX)


def save_checkpoint(path: Path, state, header: dict) -> None:
    """Header JSON (epoch, history, policy, n_params, ...) + the TrainState leaves, in one atomic file.

    The header also records the length and SHA-256 of the leaves, so a truncated or altered file is
    recognised before anything is read into a run (:func:`check_checkpoint`).
    """
    import equinox as eqx  # here, not at import: youla_viz.figures writes through this module without JAX

    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, state)
    body = buf.getvalue()
    head = json.dumps(_clean({**header, "body_bytes": len(body),
                              "body_sha256": hashlib.sha256(body).hexdigest()})).encode()
    atomic_write(path, CKPT_MAGIC + len(head).to_bytes(8, "little") + head + body)


def _read_checkpoint(path: Path, expect: dict):
    path = Path(path)
    if path.is_dir():
        raise RunFolderError(f"{path}: a folder where a checkpoint file belongs; move it away to start over")
    data = path.read_bytes()
    if not data.startswith(CKPT_MAGIC) or len(data) < len(CKPT_MAGIC) + 8:
        raise RunFolderError(f"{path}: not a youla_mjx checkpoint (bad magic); move it away to start over")
    n = int.from_bytes(data[len(CKPT_MAGIC):len(CKPT_MAGIC) + 8], "little")
    start = len(CKPT_MAGIC) + 8
    try:
        header = json.loads(data[start:start + n])
    except (json.JSONDecodeError, UnicodeDecodeError):
        header = None
    if not isinstance(header, dict):
        raise RunFolderError(f"{path}: corrupted checkpoint header (truncated?); move it away to start over")
    for k, v in expect.items():
        have, want = _clean(header.get(k)), _clean(v)
        if have != want:
            what = k
            if isinstance(have, dict) and isinstance(want, dict):
                sub = next(f for f in sorted(set(have) | set(want)) if have.get(f) != want.get(f))
                what, have, want = f"{k} field '{sub}'", have.get(sub), want.get(sub)
            raise RunFolderError(f"{path}: checkpoint of another run ({what}: {_short(have)} in the file, "
                                 f"{_short(want)} expected); move it away or use another --out")
    body = data[start + n:]
    if "body_bytes" in header and len(body) != header["body_bytes"]:
        raise RunFolderError(f"{path}: truncated checkpoint ({len(body)} of {header['body_bytes']} bytes of "
                             "parameters); move it away to start over")
    if "body_sha256" in header and hashlib.sha256(body).hexdigest() != header["body_sha256"]:
        raise RunFolderError(f"{path}: corrupted checkpoint (checksum mismatch); move it away to start over")
    return header, body


def _short(v, n=120) -> str:
    s = repr(v)
    return s if len(s) <= n else s[:n] + "..."


def check_checkpoint(path: Path, expect: dict) -> dict:
    """Check a checkpoint without loading it: magic, header, ``expect`` fields, length and checksum of the
    leaves. Returns the header; raises ``RunFolderError`` (the file is left as it is)."""
    return _read_checkpoint(path, expect)[0]


def load_checkpoint(path: Path, template, expect: dict):
    """Load a checkpoint into ``template`` (same pytree structure). Returns ``(state, header)``.

    ``expect``: header fields that must match (policy, n_params, config); mismatch or a truncated/corrupted
    file raises ``RunFolderError`` and leaves the file as it is.
    """
    path = Path(path)
    header, body = _read_checkpoint(path, expect)
    try:
        import equinox as eqx

        state = eqx.tree_deserialise_leaves(io.BytesIO(body), template)
    except Exception as err:  # equinox/numpy raise various errors on short or foreign data
        raise RunFolderError(f"{path}: corrupted or foreign checkpoint ({type(err).__name__}: "
                             f"{str(err).splitlines()[0] if str(err) else ''})") from None
    return state, header


def optional_viz(module: str, command: str, what: str):
    """The module ``youla_viz.<module>``, or None after one line on stderr saying that ``what`` is skipped
    when the 'viz' extra (rerun-sdk, matplotlib) is missing, as on GPU machines: no result depends on it.
    ``command``: the subcommand named in that line ("" for train and compare)."""
    try:
        return importlib.import_module(f"youla_viz.{module}")
    except ImportError as err:
        print(f"youla{' ' + command if command else ''}: no {what} ({err}); install the 'viz' extra",
              file=sys.stderr)
        return None


def load_cartpole(path, command: str):
    """The cart-pole MJCF at ``path`` (default ``models/cartpole.xml``) for a command that works with the
    cart-pole's hand-written model only (``youla certify``, ``identify``, ``mismatch``, ``bench``): another
    supported system is refused with ``ModelError`` saying so, naming the file; a broken file as
    ``youla_mjx.model.load`` refuses it."""
    from youla_mjx import derived
    from youla_mjx import model as model_lib

    try:
        return model_lib.load(path)
    except model_lib.ModelError as err:
        try:  # a system of another kind (youla_mjx.system), or a broken file
            mj = model_lib.compile_mjcf(path)
            derived.check_supported(mj, path)
            model_lib.read_task(mj, path)
        except model_lib.ModelError:
            raise err from None
        raise model_lib.ModelError(f"`youla {command}` works with cart-pole MJCFs only, and this one is another "
                                   f"system ({err})") from None
