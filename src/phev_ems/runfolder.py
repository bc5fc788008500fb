"""Output and run folders that cannot be lost: checks before work, a writer lock, checksummed
atomic .npz files, strict JSON, and optional TensorBoard scalars.

* :func:`check_out_dir` runs before any computation: a file, a path under a file or an
  unwritable folder is a one-line InputError.
* :class:`RunLock` (``run.lock`` in the folder, JSON: pid, host, start time) admits one writer;
  a lock left by a dead process of this host is taken over with a note on stderr.
* :func:`save_npz` writes ``meta`` (JSON, with the sha256 of the arrays) and the arrays through a
  temporary file that is removed on every failure path; :func:`verify_npz` checks the sha256.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import socket
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .errors import InputError

LOCK_NAME = "run.lock"
TMP_PATTERNS = ("*.tmp", "*.tmp.npz", "*.tmp.png")


def vehicle_fingerprint(veh) -> str:
    """A short hash of every parameter and map of a vehicle (to tell runs on other cars apart)."""
    return veh.digest(layout=False)[:16]


# --------------------------------------------------------------------------- output folders


def check_out_dir(path, what: str = "--out") -> Path:
    """``path`` as a folder that exists (created) and is writable; an InputError otherwise."""
    p = Path(path)
    for parent in (p, *p.parents):
        if parent.exists() and not parent.is_dir():
            where = "is a file" if parent == p else f"is under the file {parent}"
            raise InputError(f"{what} {path} {where}, not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".phev-ems-probe-{os.getpid()}.tmp"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{what} {path} is not a writable folder "
                         f"({exc.strerror or type(exc).__name__})") from None
    return p


def clean_tmp(folder: Path):
    """Remove temporary files an interrupted writer left in ``folder`` (call with the lock)."""
    for pattern in TMP_PATTERNS:
        for f in Path(folder).glob(pattern):
            f.unlink(missing_ok=True)


def display_path(path) -> str:
    """``path`` relative to the working directory when it is below it (no machine paths in
    reports), else as given."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


# --------------------------------------------------------------------------- strict JSON


def finite_or_none(obj, where: str = "", bad: list | None = None):
    """``obj`` with every non-finite float replaced by None; their dotted keys go to ``bad``."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v, f"{where}{k}.", bad) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v, f"{where}{i}.", bad) for i, v in enumerate(obj)]
    if isinstance(obj, (float, np.floating)) and not math.isfinite(float(obj)):
        if bad is not None:
            bad.append(where.rstrip("."))
        return None
    return obj


def dumps(obj) -> str:
    """Strict JSON (no NaN or Infinity): non-finite numbers become null, with a warning."""
    bad: list = []
    clean = finite_or_none(obj, bad=bad)
    if bad:
        warnings.warn(f"not finite, written as null: {', '.join(bad[:5])}"
                      + (" ..." if len(bad) > 5 else ""), RuntimeWarning, stacklevel=2)
    return json.dumps(clean, indent=2, allow_nan=False) + "\n"


def write_json(path, obj) -> Path:
    """Write strict JSON atomically (temporary file removed on failure)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(dumps(obj))
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def require_finite(summary: dict, keys, what: str):
    """An InputError naming the first of ``keys`` whose value is not a finite number."""
    for k in keys:
        v = summary.get(k)
        if isinstance(v, (int, float, np.number)) and not math.isfinite(float(v)):
            raise InputError(f"{what}: {k} = {v} is not finite (a numerical failure; the "
                             "result is not valid)")


# --------------------------------------------------------------------------- checksummed npz


def digest(arrays: dict) -> str:
    """sha256 over names, dtypes, shapes and bytes of ``arrays`` (sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_npz(path: Path, meta: dict, arrays: dict, keep_prev: Path | None = None):
    """``meta`` (plus ``sha256`` of ``arrays``) and ``arrays`` into ``path``, atomically; the
    file it replaces becomes ``keep_prev`` when given."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    meta = dict(meta, sha256=digest(arrays))
    tmp = path.with_name(path.name + ".tmp.npz")
    try:
        with tmp.open("wb") as f:
            np.savez(f, meta=np.asarray(json.dumps(meta)), **arrays)  # NaN: internal meta
            f.flush()
            os.fsync(f.fileno())
        if keep_prev is not None and path.is_file():
            path.replace(keep_prev)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def verify_npz(data, meta: dict, path) -> None:
    """A ValueError when the arrays of an open .npz do not have the sha256 of its meta (files
    written before checksums, without ``sha256``, pass)."""
    want = meta.get("sha256")
    if want is None:
        return
    got = digest({k: data[k] for k in data.files if k != "meta"})
    if got != want:
        raise ValueError(f"checksum mismatch (sha256 {got[:12]}..., recorded {want[:12]}...)")


# --------------------------------------------------------------------------- the writer lock


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunLock:
    """``with RunLock(folder):`` one writer at a time; a clear refusal names the holder."""

    def __init__(self, folder):
        self.path = Path(folder) / LOCK_NAME
        self.held = False

    def _create(self) -> bool:
        info = dict(pid=os.getpid(), host=socket.gethostname(),
                    started=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(info, f)
        return True

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            if self._create():
                self.held = True
                return self
            self._take_over_or_refuse()
        raise InputError(f"{self.path}: could not take the run lock")

    def _take_over_or_refuse(self):
        try:
            info = json.loads(self.path.read_text())
            pid, host, started = int(info["pid"]), str(info["host"]), str(info["started"])
        except FileNotFoundError:
            return
        except (OSError, ValueError, KeyError, TypeError):
            pid, host, started = -1, socket.gethostname(), "unknown"
        if host == socket.gethostname() and (pid < 0 or not _alive(pid)):
            print(f"phev-ems: note: taking over the stale lock of {self.path.parent} (pid {pid} "
                  f"on {host}, started {started}, is not running)", file=sys.stderr)
            self.path.unlink(missing_ok=True)
            return
        raise InputError(f"{self.path.parent} is in use by another run (pid {pid} on {host}, "
                         f"started {started}); wait for it, or delete {self.path} if that "
                         "process is gone")

    def __exit__(self, *exc):
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False
        return False


# --------------------------------------------------------------------------- TensorBoard


def _tb_class():
    for mod, name in (("torch.utils.tensorboard", "SummaryWriter"),
                      ("tensorboardX", "SummaryWriter")):
        try:
            return getattr(__import__(mod, fromlist=[name]), name)
        except Exception:  # not installed, or broken: TensorBoard is optional
            continue
    return None


def scalar_writer(folder: Path):
    """A TensorBoard SummaryWriter into ``folder`` when torch or tensorboardX is importable,
    else None."""
    cls = _tb_class()
    if cls is None:
        return None
    try:
        return cls(str(folder))
    except Exception:
        return None


def write_scalars(writer, rows: list[dict], step_key: str = "global_step"):
    """Every finite numeric value of ``rows`` as a scalar at the row's step."""
    if writer is None:
        return
    for r in rows:
        step = int(r[step_key])
        for k, v in r.items():
            if k != step_key and isinstance(v, (int, float)) and math.isfinite(v):
                writer.add_scalar(k, float(v), step)
    writer.flush()
